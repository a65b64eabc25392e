"""Unsupervised place discovery (UPD, docs/design.md §3): baseline, time cue and appearance cue.

A *place* is a contiguous run of map frames. Every cue returns ``labels``: an (N,) int32 place id
per frame, ``0..K-1``, non-decreasing and contiguous; :func:`place_table` turns labels into a
:class:`PlaceTable` and :func:`make_places` dispatches on a
:class:`~placechange_jax.config.UPDConfig`.

The appearance cue (docs/design.md §3.8) cuts where the L1 NBNN image-to-class distance between
LCF grids (:mod:`placechange_jax.ops.nbnn`, docs/design.md §3.7) to the current keyframe exceeds
``Ts``. Its sequential rule is evaluated in fixed-shape *bands* of frames, one compiled call each
(:meth:`AppearanceDistances.segment`), and the bands are cached, so that the threshold search of
:func:`threshold_for_target` never recomputes an NBNN band it has seen.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.config import ConfigError, UPDConfig
from placechange_jax.ops.nbnn import nbnn_distances

__all__ = [
    "AppearanceDistances",
    "PlaceTable",
    "appearance_distances",
    "appearance_labels",
    "baseline_labels",
    "make_places",
    "place_table",
    "threshold_for_target",
    "time_labels",
]


class PlaceTable(NamedTuple):
    """The places of a map.

    Attributes:
      place: (N,) int32 place id per map frame, ``0..K-1``, non-decreasing and contiguous.
      keyframe: (K,) int64 keyframe of each place (its first frame for time cue / baseline).
      first: (K,) int64 first frame of each place.
      last: (K,) int64 last frame of each place (inclusive).
      mean_xy: (K, 2) float64 mean position of the place's frames.
    """

    place: np.ndarray
    keyframe: np.ndarray
    first: np.ndarray
    last: np.ndarray
    mean_xy: np.ndarray

    @property
    def n_places(self) -> int:
        return int(self.first.shape[0])


# ----------------------------------------------------------------------------------------------
# Baseline and time cue.


def baseline_labels(n: int, chunk: int = 10) -> np.ndarray:
    """Fixed places of ``chunk`` frames (the last one may be shorter) -> (n,) int32."""
    if n < 1:
        raise ConfigError(f"baseline places need at least one map frame, got n={n}")
    if chunk < 1:
        raise ConfigError(f"upd.chunk={chunk!r}: must be >= 1")
    return (np.arange(n) // chunk).astype(np.int32)


def time_labels(n: int, k: int) -> np.ndarray:
    """Time cue: ``k`` contiguous chunks of near-equal length -> (n,) int32.

    Frame ``i`` goes to place ``floor(i * k / n)``: the ``k - 1`` cuts are spread uniformly over the
    image ids (the paper: "uniformly sample K-1 partitions"), chunk lengths differ by at most one.
    """
    if n < 1:
        raise ConfigError(f"time-cue places need at least one map frame, got n={n}")
    if k < 1:
        raise ConfigError(f"upd.num_places={k!r}: must be >= 1")
    if k > n:
        raise ConfigError(f"upd.num_places={k}: more places than map frames (n={n})")
    return (np.arange(n, dtype=np.int64) * k // n).astype(np.int32)


# ----------------------------------------------------------------------------------------------
# Appearance cue: batched NBNN bands.


def _check_lcf(lcf, n: int | None = None, mask=None) -> None:
    shape = getattr(lcf, "shape", None)
    if shape is None or len(shape) != 3:
        raise ValueError(f"lcf: expected an (N, G, C) array of LCF grids, got shape {shape}")
    if shape[0] < 1 or shape[1] < 1 or shape[2] < 1:
        raise ValueError(f"lcf: every axis of (N, G, C) must be non-empty, got shape {shape}")
    if not np.issubdtype(np.dtype(lcf.dtype), np.floating):
        raise ValueError(f"lcf: expected a floating dtype, got {lcf.dtype}")
    if n is not None and shape[0] != n:
        raise ValueError(f"lcf: has {shape[0]} frames but the map has n_map={n} frames")
    if mask is not None and tuple(np.shape(mask)) != tuple(shape[:2]):
        raise ValueError(
            f"lcf mask: expected shape (N, G)={tuple(shape[:2])}, got {np.shape(mask)}"
        )


@functools.partial(jax.jit, static_argnames=("normalized",))
def _band_kernel(q, q_mask, key, key_mask, *, normalized: bool) -> jax.Array:
    """NBNN distances of a band of frames to one keyframe.

    Args:
      q: (B, G, C) LCF grids of the band (any float dtype; cast to float32).
      q_mask: (B, G) bool valid cells of the band (all False for padding).
      key: (G, C) LCF grid of the keyframe.
      key_mask: (G,) bool valid cells of the keyframe.
      normalized: mean over each band frame's valid cells instead of the sum.

    Returns:
      (B,) float32 ``D(q_b -> key)``.
    """
    q = q.astype(jnp.float32)
    keys = jnp.broadcast_to(key.astype(jnp.float32), q.shape)  # (G, C) -> (B, G, C)
    key_masks = jnp.broadcast_to(key_mask, q_mask.shape)  # (G,) -> (B, G)
    d = nbnn_distances(q, keys, q_mask, key_masks)  # (B,)
    if normalized:
        d = d / jnp.maximum(q_mask.sum(-1), 1).astype(jnp.float32)
    return d


class AppearanceDistances:
    """LCF grids plus a cache of NBNN bands ``D(j -> k)``, keyed by ``(keyframe, block)``.

    Block ``b`` of keyframe ``k`` holds ``D(j -> k)`` for ``j = k+1+b*band .. k+(b+1)*band``
    (entries past the map's end are padding). The LCF stays where it is (a NumPy array or a
    memmap); only one band of ``(band, G, C)`` goes to the device per call.

    Attributes:
      n: number of frames N.
      band: frames per compiled call.
      normalized: NBNN mean (True) or sum (False).
      n_calls: compiled NBNN calls made so far (cache misses).
    """

    def __init__(self, lcf, *, normalized: bool = True, band: int = 64, mask=None):
        _check_lcf(lcf, mask=mask)
        if int(band) < 1:
            raise ConfigError(f"upd.band={band!r}: must be >= 1")
        self.lcf = lcf  # (N, G, C)
        n, g, _ = lcf.shape
        self.mask = np.ones((n, g), bool) if mask is None else np.asarray(mask, bool)  # (N, G)
        self.n = int(n)
        self.band = int(band)
        self.normalized = bool(normalized)
        self.n_calls = 0
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    @property
    def nbnn(self) -> str:
        return "mean" if self.normalized else "sum"

    def block(self, k: int, b: int) -> np.ndarray:
        """(band,) float32 ``D(j -> k)`` for ``j = k+1+b*band ..`` (padding past the end is 0)."""
        hit = self._cache.get((k, b))
        if hit is not None:
            return hit
        start = k + 1 + b * self.band
        stop = min(start + self.band, self.n)
        if not 0 <= k < self.n or start >= self.n:
            raise IndexError(f"band (keyframe={k}, block={b}) lies outside the map of {self.n}")
        q = np.asarray(self.lcf[start:stop])  # (<=band, G, C)
        q_mask = self.mask[start:stop]  # (<=band, G)
        pad = self.band - (stop - start)
        if pad:
            q = np.concatenate([q, np.zeros((pad,) + q.shape[1:], q.dtype)])
            q_mask = np.concatenate([q_mask, np.zeros((pad, q_mask.shape[1]), bool)])
        d = _band_kernel(
            q, q_mask, np.asarray(self.lcf[k]), self.mask[k], normalized=self.normalized
        )
        self.n_calls += 1
        out = np.asarray(d)
        self._cache[(k, b)] = out
        return out

    def segment(self, threshold: float) -> np.ndarray:
        """Keyframes of the appearance segmentation at ``Ts = threshold`` -> (K,) int64.

        Keyframe ``k = 0``; for ``j = 1..N-1``: if ``D(j -> k) > Ts`` frame ``j`` starts a new
        place and becomes the keyframe. The rule is evaluated in bands: for the current keyframe
        ``k`` the distances ``D(j -> k)`` for ``j = k+1 .. k+band`` come from ONE compiled,
        batched call with a fixed band shape (:meth:`block`; the tail of the map is padded and
        masked), so the kernel compiles once per ``(band, G, C)``. The first ``j`` above ``Ts``
        (a cheap host-side scan of ``band`` numbers) becomes the next keyframe; if none exceeds
        ``Ts`` the next band is compared against the same keyframe. The number of compiled calls
        is therefore at most ``K + ceil(N / band)``.
        """
        keyframes = [0]
        k, j0 = 0, 1  # current keyframe; first frame not yet compared with it
        while j0 < self.n:
            d = self.block(k, (j0 - k - 1) // self.band)  # j0 = k + 1 + b * band always
            valid = min(self.band, self.n - j0)
            over = np.flatnonzero(d[:valid] > threshold)
            if over.size:  # first frame above Ts starts a new place
                k = j0 + int(over[0])
                keyframes.append(k)
                j0 = k + 1
            else:
                j0 += valid
        return np.asarray(keyframes, np.int64)


def _labels_from_keyframes(n: int, keyframes: np.ndarray) -> np.ndarray:
    starts = np.zeros(n, np.int32)
    starts[keyframes] = 1
    return (np.cumsum(starts) - 1).astype(np.int32)


def _distances(lcf, normalized: bool, band: int, mask) -> AppearanceDistances:
    if isinstance(lcf, AppearanceDistances):
        return lcf
    return AppearanceDistances(lcf, normalized=normalized, band=band, mask=mask)


def _check_threshold(threshold) -> float:
    if threshold is None or not float(threshold) > 0 or not math.isfinite(float(threshold)):
        raise ConfigError(f"upd.threshold={threshold!r}: Ts must be a finite number > 0")
    return float(threshold)


def appearance_labels(
    lcf, threshold: float, *, normalized: bool = True, band: int = 64, mask=None
) -> np.ndarray:
    """Appearance-cue places at ``Ts = threshold`` -> (N,) int32.

    Args:
      lcf: (N, G, C) LCF grids (float16 fine; cast to float32 per band), or a prepared
        :class:`AppearanceDistances` (then its own normalized / band / mask and cache are used).
      threshold: ``Ts`` > 0, compared with ``D(j -> k)`` (strictly greater starts a new place).
      normalized: mean over ``j``'s valid cells instead of the sum.
      band: frames compared with the keyframe per compiled call.
      mask: optional (N, G) bool valid cells. A frame with no valid cell has ``D = 0``.
    """
    ts = _check_threshold(threshold)
    dist = _distances(lcf, normalized, band, mask)
    return _labels_from_keyframes(dist.n, dist.segment(ts))


def appearance_distances(
    lcf, pairs, *, normalized: bool = True, mask=None, batch: int = 64
) -> np.ndarray:
    """NBNN ``D(j -> k)`` for explicit pairs, batched in fixed-size compiled calls.

    Args:
      lcf: (N, G, C) LCF grids.
      pairs: (P, 2) int rows ``(j, k)``.
      normalized: mean over ``j``'s valid cells instead of the sum.
      mask: optional (N, G) bool valid cells.
      batch: pairs per compiled call (the last call is padded).

    Returns:
      (P,) float32 distances.
    """
    _check_lcf(lcf, mask=mask)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    n, g, _ = lcf.shape
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n):
        raise IndexError(f"pairs: frame ids must lie in [0, {n}), got {pairs.min()}..{pairs.max()}")
    mask = np.ones((n, g), bool) if mask is None else np.asarray(mask, bool)
    out = np.zeros(len(pairs), np.float32)
    for s in range(0, len(pairs), batch):  # host loop over fixed-size chunks (one compile)
        chunk = pairs[s : s + batch]
        m = len(chunk)
        chunk = np.concatenate([chunk, np.zeros((batch - m, 2), np.int64)])
        q, k = np.asarray(lcf[chunk[:, 0]]), np.asarray(lcf[chunk[:, 1]])  # (batch, G, C)
        q_mask = mask[chunk[:, 0]] & (np.arange(batch) < m)[:, None]
        d = nbnn_distances(q.astype(np.float32), k.astype(np.float32), q_mask, mask[chunk[:, 1]])
        d = np.asarray(d)
        if normalized:
            d = d / np.maximum(q_mask.sum(-1), 1)
        out[s : s + m] = d[:m]
    return out


def threshold_for_target(
    lcf,
    target_places: int,
    *,
    normalized: bool = True,
    band: int = 64,
    mask=None,
    max_iter: int = 100,
) -> float:
    """``Ts`` whose appearance segmentation gives ``target_places`` places (or the closest).

    Bisection on ``Ts`` in ``(0, max_j D(j -> 0)]``: at the upper end nothing exceeds ``Ts`` against
    the first keyframe, so there is one place. The place count is a step function of ``Ts`` (and
    not strictly monotone in general), so the search keeps the threshold with the closest count
    (ties: the first found). Every NBNN band is cached in the :class:`AppearanceDistances`, so
    thresholds that revisit keyframes cost no NBNN.

    Args:
      lcf: (N, G, C) LCF grids or a prepared :class:`AppearanceDistances` (pass one to read
        ``n_calls`` afterwards or to reuse the cache for :func:`appearance_labels`).
      target_places: wanted K, in ``[1, N]``.
      normalized, band, mask: as in :func:`appearance_labels`.
      max_iter: bisection steps.

    Returns:
      The threshold (a Python float > 0).
    """
    dist = _distances(lcf, normalized, band, mask)
    if not 1 <= int(target_places) <= dist.n:
        raise ConfigError(
            f"upd.target_places={target_places!r}: must be in [1, number of map frames={dist.n}]"
        )
    target = int(target_places)
    dist.segment(math.inf)  # fills all bands of keyframe 0
    d0 = [dist.block(0, b)[: min(dist.band, dist.n - 1 - b * dist.band)] for b in range(_nb(dist))]
    d_max = float(max((float(x.max()) for x in d0 if x.size), default=0.0))
    hi = d_max if d_max > 0 else 1.0  # Ts = hi -> one place
    if target == 1:
        return hi
    lo = 0.0
    best_ts, best_err = hi, abs(1 - target)
    for _ in range(max_iter):
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:  # float resolution reached
            break
        k = len(dist.segment(mid))
        err = abs(k - target)
        if err < best_err:
            best_ts, best_err = mid, err
        if err == 0:
            break
        if k > target:
            lo = mid
        else:
            hi = mid
    return float(best_ts)


def _nb(dist: AppearanceDistances) -> int:
    """Number of bands after keyframe 0."""
    return -(-(dist.n - 1) // dist.band)


# ----------------------------------------------------------------------------------------------
# Place table and dispatch.


def place_table(labels, xy, keyframes=None) -> PlaceTable:
    """Builds a :class:`PlaceTable` from per-frame labels.

    Args:
      labels: (N,) int place ids, ``0..K-1``, non-decreasing, every id used.
      xy: (N, 2) frame positions in metres.
      keyframes: optional (K,) keyframe of each place (default: its first frame); each must lie
        inside its place.
    """
    labels = np.asarray(labels)
    xy = np.asarray(xy, np.float64)
    if labels.ndim != 1 or labels.size == 0:
        raise ValueError(f"labels: expected a non-empty (N,) array, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels: expected integer place ids, got dtype {labels.dtype}")
    n = labels.shape[0]
    if xy.shape != (n, 2):
        raise ValueError(f"xy: expected shape ({n}, 2) for {n} frames, got {xy.shape}")
    steps = np.diff(labels)
    if labels[0] != 0 or np.any((steps != 0) & (steps != 1)):
        bad = 0 if labels[0] != 0 else int(np.flatnonzero((steps != 0) & (steps != 1))[0]) + 1
        raise ValueError(
            f"labels: place ids must start at 0 and grow by 0 or 1 per frame; frame {bad} has "
            f"{labels[bad]} after {labels[bad - 1] if bad else 'nothing'}"
        )
    k = int(labels[-1]) + 1
    first = np.flatnonzero(np.r_[True, steps != 0]).astype(np.int64)  # (K,)
    last = np.r_[first[1:] - 1, n - 1].astype(np.int64)  # (K,)
    if keyframes is None:
        keyframes = first.copy()
    keyframes = np.asarray(keyframes, np.int64)
    if keyframes.shape != (k,) or np.any(keyframes < first) or np.any(keyframes > last):
        raise ValueError(f"keyframes: expected one frame inside each of the {k} places")
    counts = (last - first + 1).astype(np.float64)
    mean_xy = np.stack([np.bincount(labels, xy[:, c], minlength=k) / counts for c in range(2)], 1)
    return PlaceTable(labels.astype(np.int32), keyframes, first, last, mean_xy)


def _one_of(cfg: UPDConfig, names: tuple[str, ...]) -> str:
    """The first setting of ``names`` that is given: they are listed most specific first.

    ``upd.places_per_frame`` is the group's default, so ``upd.threshold=TS`` or
    ``upd.target_places=K`` on the command line override it without having to null it.
    """
    given = [s for s in names if getattr(cfg, s) is not None]
    if not given:
        opts = " | ".join(f"upd.{s}" for s in names)
        raise ConfigError(f"upd.name={cfg.name}: give one of {opts} (all are null)")
    return given[0]


def _target_from_fraction(cfg: UPDConfig, n: int) -> int:
    f = cfg.places_per_frame
    if not 0 < f <= 1:
        raise ConfigError(f"upd.places_per_frame={f!r}: must be in (0, 1]")
    return max(1, round(f * n))


def make_places(cfg: UPDConfig, n_map: int, xy, lcf=None, *, mask=None) -> tuple[PlaceTable, dict]:
    """Cuts the map into places as ``cfg`` says.

    Args:
      cfg: the ``upd`` config group (``name`` = baseline | time | appearance).
      n_map: number of map frames N.
      xy: (N, 2) map frame positions.
      lcf: (N, G, C) LCF grids; needed by the appearance cue only.
      mask: optional (N, G) bool valid LCF cells.

    Returns:
      ``(table, info)``; ``info`` is JSON-ready: ``{"upd", "threshold", "n_places", "nbnn",
      "n_nbnn_calls"}`` (``threshold`` / ``nbnn`` are None for baseline and time cue).
    """
    n = int(n_map)
    if n < 1:
        raise ConfigError(f"place discovery needs at least one map frame, got n_map={n_map}")
    xy = np.asarray(xy, np.float64)
    if xy.shape != (n, 2):
        raise ValueError(f"xy: expected shape ({n}, 2) for n_map={n} frames, got {xy.shape}")
    info: dict = {"upd": cfg.name, "threshold": None, "nbnn": None, "n_nbnn_calls": 0}
    keyframes = None
    if cfg.name == "baseline":
        labels = baseline_labels(n, cfg.chunk)
        info["chunk"] = int(cfg.chunk)
    elif cfg.name == "time":
        which = _one_of(cfg, ("num_places", "places_per_frame"))
        k = cfg.num_places if which == "num_places" else _target_from_fraction(cfg, n)
        labels = time_labels(n, int(k))
    elif cfg.name == "appearance":
        which = _one_of(cfg, ("threshold", "target_places", "places_per_frame"))
        if lcf is None:
            raise ConfigError("upd.name=appearance needs LCF grids (lcf=None given)")
        _check_lcf(lcf, n, mask)
        if which == "threshold":
            ts = _check_threshold(cfg.threshold)
        dist = AppearanceDistances(lcf, normalized=cfg.normalized, band=cfg.band, mask=mask)
        if which != "threshold":
            target = cfg.target_places if which == "target_places" else None
            target = _target_from_fraction(cfg, n) if target is None else target
            if not 1 <= target <= n:
                raise ConfigError(
                    f"upd.target_places={target!r}: must be in [1, number of map frames={n}]"
                )
            ts = threshold_for_target(dist, target)
            info["target_places"] = int(target)
        keyframes = dist.segment(ts)
        labels = _labels_from_keyframes(n, keyframes)
        info.update(threshold=float(ts), nbnn=dist.nbnn, n_nbnn_calls=dist.n_calls, band=dist.band)
    else:
        raise ConfigError(f"upd.name={cfg.name!r}: expected baseline | time | appearance")
    table = place_table(labels, xy, keyframes)
    info["n_places"] = table.n_places
    return table, info
