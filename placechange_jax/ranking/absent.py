"""What the query no longer shows of its reference map frame (``head.absent_*``).

A removed or moved object leaves map features that the revisit does not show, and the memory
(which asks "has the place shown this query feature?") cannot see that. :func:`absence` gives
each memory row of the query's reference frame its *absence* (its distance to the nearest query
feature less its distance to the nearest row of the place's ``FRAMES`` other frames nearest to
it), spreads it over the query's features and z-scores it over the query. The head re-ordering
adds ``absent_weight`` × this z to its order (:func:`.head.absent_order`), so only the order
inside the head can move. :func:`neighbour_distances` measures the second distance for every
row of the map once, so that a bank can store it. The rule and its gate: docs/design.md §3.17
("What the query no longer shows, inside the head").
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import ConfigError
from placechange_jax.ops.memory import knn_distances
from placechange_jax.ops.spatial import gaussian_sums
from placechange_jax.predictors.memory import PlaceMemory
from placechange_jax.predictors.scaling import scale_descriptors

__all__ = ["FRAMES", "Absence", "absence", "neighbour_distances", "place_neighbours", "spread"]

FRAMES = 4  # the other frames of the place whose rows say what the place itself shows
_MULTIPLE = 256  # padded row counts round up to this: few compiled shapes
_CHUNK = 16  # queries per compiled call (bounds the padded rows held at once)


class Absence(NamedTuple):
    z: np.ndarray  # (Q, F) float32 the spread absence, z-scored over the query; 0 where off
    level: np.ndarray  # (Q,) the reference frame's median absence (NaN: no row to measure)
    on: np.ndarray  # (Q,) bool the queries that take it (level below the gate)


def place_neighbours(frames: np.ndarray, ref: int, n: int = FRAMES) -> np.ndarray:
    """The ``n`` frames of ``frames`` (a place's frame ids) nearest to ``ref`` by index, ``ref``
    itself left out, ties to the lower index."""
    f = np.unique(np.asarray(frames))
    f = f[f != ref]
    return f[np.argsort(np.abs(f - ref), kind="stable")][:n]


def _round_up(n: int) -> int:
    return max(_MULTIPLE, -(-n // _MULTIPLE) * _MULTIPLE)


def spread(e, p, q, sigma, valid=None):
    """(F,) the Gaussian-weighted mean of the absences ``e`` (R,; NaN: none) placed at ``p``
    (R, 2; NaN: nowhere in the query) around each query keypoint ``q`` (F, 2), shrunk to their
    median by one unit of weight (a feature with no row near it gets the median).

    By :func:`~placechange_jax.ops.spatial.gaussian_sums`, up to the tile that holds the last
    ``valid`` (F,) feature (every one when None; past it every feature gets the median) and the
    last row with an absence, so a batch's padding costs nothing."""
    ok = jnp.isfinite(e) & jnp.isfinite(p).all(1)
    c = q.mean(0)  # centred: less cancellation in the expansion
    e0, p0 = jnp.where(ok, e, 0.0), jnp.where(ok[:, None], p - c, 0.0)
    prior = jnp.nanmedian(jnp.where(ok, e, jnp.nan))
    sums = gaussian_sums(q - c, p0, jnp.stack([e0, ok.astype(e0.dtype)], 1), sigma, valid, ok)
    return (sums[:, 0] + prior) / (sums[:, 1] + 1.0)


@functools.partial(jax.jit, static_argnames="scaling")
def _scaled(rows, scaling: str):
    return scale_descriptors(rows, scaling)


def _gathered(table, ref, ref_mask):
    return jnp.where(ref_mask[..., None], jnp.take(table, ref, axis=0, mode="clip"), 0.0)


@jax.jit
def _to_own(table, ref, ref_mask, own, own_mask):
    """(Q, n) each reference row's distance to its nearest own row (+inf: none; 0: padding):
    the memory's k-NN kernel (k = 1), which skips each query's padding."""
    return knn_distances(_gathered(table, ref, ref_mask), ref_mask, table, own, own_mask)


@jax.jit
def _absences(table, ref, ref_mask, to_own, xq, mq):
    """One chunk of queries: each reference row's absence (Q, n; NaN: nothing to measure) and
    its median (Q,). ``table`` (U, D) holds the batch's scaled map rows; ``ref`` (Q, n) indexes
    it; ``to_own`` (Q, n) is :func:`_to_own` or the memory's stored ``near``."""
    c, f, d = xq.shape
    xr = _gathered(table, ref, ref_mask)
    features = jnp.arange(c * f, dtype=jnp.int32).reshape(c, f)  # query i's rows of the flat xq
    to_query = knn_distances(xr, ref_mask, xq.reshape(c * f, d), features, mq)
    ok = ref_mask & jnp.isfinite(to_query) & jnp.isfinite(to_own)  # +inf / NaN: nothing to measure
    e = jnp.where(ok, to_query - to_own, jnp.nan)
    return e, jax.lax.map(jnp.nanmedian, e)


@jax.jit
def _spreads(e, pr, kq, mq, sigma):
    """One chunk of queries: :func:`spread` of each query's absences over its valid features
    (Q, F)."""
    return jax.lax.map(lambda t: spread(*t[:3], sigma, t[3]), (e, pr, kq, mq))


def _table(memory: PlaceMemory, used: np.ndarray, scaling: str, n: int) -> jax.Array:
    """(n, D) the memory rows ``used`` scaled (on the device), zero-padded to ``n`` rows."""
    raw = np.zeros((n, memory.rows.shape[1]), memory.rows.dtype)
    raw[: len(used)] = memory.rows[used]
    return _scaled(jnp.asarray(raw), scaling)  # as extracted over the wire, scaled there


def _union(ids: list[np.ndarray], n_rows: int) -> np.ndarray:
    """The sorted union of the row lists ``ids`` (each within ``range(n_rows)``)."""
    flags = np.zeros(n_rows, bool)
    for i in ids:
        flags[i] = True
    return np.flatnonzero(flags)


def neighbour_distances(memory: PlaceMemory, scaling: str, frames: int = FRAMES) -> np.ndarray:
    """(R,) float32 each memory row's distance to the nearest row of its place's ``frames``
    other frames nearest to its own (:func:`place_neighbours`; NaN: none), in ``scaling``'s
    space: what :func:`absence` subtracts, for every frame of the map at once, so a bank can
    store it (``PlaceMemory.near``) and a query need not measure it. The same kernel, rows and
    order as :func:`absence`'s own measurement."""
    if memory.frame is None:
        raise ConfigError("neighbour_distances reads the memory rows' frames; this memory has none")
    out = np.full(len(memory.rows), np.nan, np.float32)
    pairs = []  # per place: (its frame's rows, its neighbours' rows) of each of its frames
    for p in range(memory.n_places):
        frame = memory.frame[memory.offsets[p] : memory.offsets[p + 1]]
        pairs.append([_rows(memory, p, int(f), frames) for f in np.unique(frame)])
    # one shape for the whole map (its largest frame, neighbourhood and place): one compile
    n_ref = _round_up(max((len(a) for place in pairs for a, _ in place), default=0))
    n_own = _round_up(max((len(b) for place in pairs for _, b in place), default=0))
    n_rows = _round_up(int(np.diff(memory.offsets).max(initial=0)))
    for p, place in enumerate(pairs):  # every row of the place is some frame's: its own table
        used = np.arange(memory.offsets[p], memory.offsets[p + 1])
        table = _table(memory, used, scaling, n_rows)
        ref_idx, ref_mask = _indexed([a for a, _ in place], used, n_ref)
        own_idx, own_mask = _indexed([b for _, b in place], used, n_own)
        for c in range(0, len(place), _CHUNK):
            n = min(_CHUNK, len(place) - c)
            d = np.asarray(_to_own(table, *(_chunk(a, c, n) for a in (ref_idx, ref_mask, own_idx,
                                                                       own_mask))))  # fmt: skip
            for i, (a, _) in enumerate(place[c : c + n]):
                out[a] = np.where(np.isfinite(d[i, : len(a)]), d[i, : len(a)], np.nan)
    return out


def _rows(
    memory: PlaceMemory, place: int, ref: int, frames: int = FRAMES
) -> tuple[np.ndarray, np.ndarray]:
    """The memory rows of ``place`` from frame ``ref`` and from its :func:`place_neighbours`."""
    lo, hi = int(memory.offsets[place]), int(memory.offsets[place + 1])
    frame = memory.frame[lo:hi]
    own = np.isin(frame, place_neighbours(frame, ref, frames))
    return _ref_rows(memory, place, ref), lo + np.flatnonzero(own)


def _ref_rows(memory: PlaceMemory, place: int, ref: int) -> np.ndarray:
    """The memory rows of ``place`` from frame ``ref`` (:func:`_rows`' first half)."""
    lo, hi = int(memory.offsets[place]), int(memory.offsets[place + 1])
    return lo + np.flatnonzero(memory.frame[lo:hi] == ref)


def _indexed(ids: list[np.ndarray], used: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(len(ids), n) int32 positions of each list's rows in ``used`` (sorted), and their mask."""
    idx = np.zeros((len(ids), n), np.int32)
    m = np.zeros((len(ids), n), bool)
    for i, r in enumerate(ids):
        idx[i, : len(r)], m[i, : len(r)] = np.searchsorted(used, r), True
    return idx, m


def _chunk(a: np.ndarray, start: int, n: int) -> np.ndarray:
    """``a[start : start + n]`` padded with zeros to ``_CHUNK`` rows (the compiled shape)."""
    return np.pad(a[start : start + n], [(0, _CHUNK - n)] + [(0, 0)] * (a.ndim - 1))


def absence(
    memory: PlaceMemory, x, mask, kp, place, ref, *, scaling: str, sigma: float, gate: float
) -> Absence:
    """Each query's absence map.

    Each memory row of the query's reference frame gets its *absence*: its distance to the
    nearest query feature less its distance to the nearest row of the place's :data:`FRAMES`
    other frames nearest to it (a leaf no frame of the place sees twice is no news). The
    absences are spread over the query's features by a Gaussian (``sigma`` px) around the rows'
    keypoints, in image coordinates (the revisit sees the place from about where the map did),
    shrunk to the frame's median absence by one unit of weight (:func:`spread`), and z-scored
    over the query (only for the queries that take it: the others' is 0). The second distance
    is the memory's stored ``near`` (:func:`neighbour_distances`) where it has one, else
    measured here; both go through the memory's k-NN kernel, which skips padding. A query
    whose reference frame's median absence is ``gate`` or more takes none: it does not find
    most of its frame at all (another side of the path, another season, light), and then the
    pattern is the scene's matchability, not the change (docs/results.md, "Ninth pass").

    Args:
      memory: the place memory; it must carry its rows' frames and keypoints.
      x: (Q, F, D) the query features, scaled as ``scaling``; mask (Q, F) bool valid.
      kp: (Q, F, 2+) the features' keypoints in pixels (x, y first).
      place: (Q,) each query's selected place; ref (Q,) its reference map frame (−1: none; a
        frame with no row in the place measures nothing).
      sigma: the spread's Gaussian in pixels; gate: the reference frame's median absence below
        which a query takes it.
    """
    if memory.frame is None or memory.keypoints is None:
        raise ConfigError(
            "head.absent_weight reads the memory rows' frames and keypoints, and this memory "
            "carries none (a bank written without them); set head.absent_weight=0"
        )
    x, mask = np.asarray(x, np.float32), np.asarray(mask, bool)
    kq = np.nan_to_num(np.asarray(kp, np.float32)[..., :2])
    place, ref = np.asarray(place, np.int64), np.asarray(ref, np.int64)
    q = len(place)
    level = np.full(q, np.nan)
    u = np.zeros(mask.shape, np.float32)  # the spread absence of each feature
    none = np.zeros(0, np.int64)
    # A memory that stores its rows' neighbour distances needs only the reference rows; one
    # without them measures them here against the place's other frames' rows.
    stored = memory.near is not None and memory.near_frames == FRAMES

    def rows_of(p: int, r: int) -> tuple[np.ndarray, np.ndarray]:
        if r < 0:
            return none, none
        return (_ref_rows(memory, p, r), none) if stored else _rows(memory, p, r)

    rows = [rows_of(int(p), int(r)) for p, r in zip(place, ref, strict=True)]
    refs = [a for a, _ in rows]
    n_ref = _round_up(max(map(len, refs), default=0))
    owns = [] if stored else [b for _, b in rows]
    # the batch's map rows, scaled once; every chunk one shape (the batch's largest frame and
    # neighbourhood, the table rounded up), one compile
    used = _union(refs + owns, len(memory.rows))
    table = _table(memory, used, scaling, _round_up(len(used)))
    ref_idx, ref_mask = _indexed(refs, used, n_ref)
    pr = np.zeros((q, n_ref, 2), np.float32)
    near = np.full((q, n_ref), np.nan, np.float32)
    for i, a in enumerate(refs):
        pr[i, : len(a)] = memory.keypoints[a, :2]
        if stored:
            near[i, : len(a)] = memory.near[a]
    if not stored:
        own_idx, own_mask = _indexed(owns, used, _round_up(max(map(len, owns), default=0)))
    e = np.full((q, n_ref), np.nan, np.float32)
    for c in range(0, q, _CHUNK):
        n = min(_CHUNK, q - c)
        ri, rm, xc, mc = (_chunk(a, c, n) for a in (ref_idx, ref_mask, x, mask))
        to_own = (_chunk(near, c, n) if stored else
                  _to_own(table, ri, rm, _chunk(own_idx, c, n), _chunk(own_mask, c, n)))  # fmt: skip
        ec, lv = _absences(table, ri, rm, to_own, xc, mc)
        e[c : c + n], level[c : c + n] = np.asarray(ec)[:n], np.asarray(lv)[:n]
    on = level < gate  # NaN (nothing measured) is never below
    taken = np.flatnonzero(on)  # only these are spread: the others' z is 0 whatever it is
    parts = [a[taken] for a in (e, pr, kq, mask)]  # gathered once, chunked below
    for c in range(0, len(taken), _CHUNK):
        n = min(_CHUNK, len(taken) - c)
        ec, pc, kc, mc = (_chunk(a, c, n) for a in parts)
        u[taken[c : c + n]] = np.asarray(_spreads(ec, pc, kc, mc, jnp.float32(sigma)))[:n]
    s = np.where(mask, u, np.nan)
    with warnings.catch_warnings():  # a query without a valid feature: its z stays 0
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, sd = np.nanmean(s, 1, keepdims=True), np.nanstd(s, 1, keepdims=True)
    z = np.where(on[:, None] & mask, (u - mean) / np.maximum(sd, 1e-6), 0.0)
    return Absence(np.nan_to_num(z).astype(np.float32), level, on)
