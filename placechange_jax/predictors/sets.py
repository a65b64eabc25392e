"""Training sets of the place-specific predictors (docs/design.md §3), as row indices into a pool.

A training set of P places is three padded arrays: ``rows (P, N)`` indexes a descriptor pool
(the map's SIFT rows, followed by mined rows of another table), ``y (P, N)`` in {-1, +1} and
``mask (P, N)``. The descriptors themselves are gathered per chunk of places right before
training (:func:`gather`), so memory stays bounded by one chunk whatever the place count.

:func:`nuisance_sets` pairs each place's matched (non-nuisance) features with pseudo-positives
(docs/design.md §3.13); :func:`anomaly_sets` pairs its features with anomalies mined from the map
outside the place and its revisits (:func:`revisit_frames`), so a revisit is never taught as a
change (§3.14). Points beyond a cap are a seeded or a strided subsample (§3.12).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from placechange_jax.features.store import FeatureError
from placechange_jax.ops import farthest_points, mutual_nn_batch
from placechange_jax.ops.matching import track_lengths
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.runtime.budget import per_chunk
from placechange_jax.runtime.progress import progress_bar, track

__all__ = [
    "RowPool",
    "TrainingSets",
    "anomaly_sets",
    "experience_rows",
    "gather",
    "match_links",
    "matched_from_links",
    "matched_rows",
    "nuisance_sets",
    "revisit_frames",
    "rows_by_place",
    "strided",
]


class TrainingSets(NamedTuple):
    rows: np.ndarray  # (P, N) int64 rows of the pool; 0 where padded
    y: np.ndarray  # (P, N) float32 labels in {-1, +1}; 0 where padded
    mask: np.ndarray  # (P, N) bool

    @property
    def sizes(self) -> np.ndarray:
        """(P,) valid points per place."""
        return self.mask.sum(1)


def rows_by_place(
    offsets: np.ndarray, place_of_frame: np.ndarray, n_places: int
) -> list[np.ndarray]:
    """Feature rows of each place. ``place_of_frame`` (N,) holds -1 for frames outside the map.

    Each place's rows in ascending order, built from its frames' CSR ranges: O(frames + rows),
    with no feature-sized temporaries (a 26 M-row map would need three 200 MB index arrays).
    """
    counts = np.diff(offsets)
    frames = np.flatnonzero(place_of_frame >= 0)
    by_place, bounds = _group_by_place(place_of_frame[frames], n_places)
    out = []
    for p in range(n_places):
        fr = frames[by_place[bounds[p] : bounds[p + 1]]]
        n = counts[fr]
        total = int(n.sum())
        # row k of the place = offsets[frame] + (k - rows of the place's earlier frames)
        shift = np.repeat(offsets[fr] - (np.cumsum(n) - n), n)
        out.append(shift + np.arange(total, dtype=np.int64))
    return out


def _group_by_place(place: np.ndarray, n_places: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions grouped by ``place`` (stable) and each place's bounds: place p owns
    ``order[bounds[p]:bounds[p + 1]]``."""
    order = np.argsort(place, kind="stable")
    return order, np.searchsorted(place[order], np.arange(n_places + 1))


SAMPLINGS = ("seeded", "strided")


def strided(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` evenly spaced positions in ``range(n)``: the middle of each of k equal bins.

    The deterministic rule of ``sampling="strided"``: rows are in frame order, so a strided
    subsample takes every frame's features in proportion to its count, whatever the seed.
    """
    if n <= k:
        return np.arange(n)
    return ((np.arange(k) + 0.5) * (n / k)).astype(np.int64)  # strictly increasing: n / k > 1


def _subsample(rows: np.ndarray, k: int, rng: np.random.Generator, sampling: str) -> np.ndarray:
    """Up to k of ``rows``: all of them if they fit, else a seeded or strided subsample."""
    if len(rows) <= k:
        return rows
    if sampling == "strided":
        return rows[strided(len(rows), k)]
    return np.sort(rng.choice(rows, size=k, replace=False))


def _check_sampling(sampling: str) -> None:
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling={sampling!r}: expected {' | '.join(SAMPLINGS)}")


def experience_rows(n: int, cap: int, *, sampling: str = "seeded", seed: int = 0) -> np.ndarray:
    """Rows of the visual experience searched for pseudo-positives: all n, or ``cap`` of them.

    ``seeded`` draws them with ``default_rng([seed, 3])`` (the paper's run); ``strided`` takes
    :func:`strided` rows, independent of the seed.
    """
    _check_sampling(sampling)
    rows = np.arange(n)
    return _subsample(rows, cap, np.random.default_rng([seed, 3]), sampling)


def _pack(parts: list[tuple[np.ndarray, np.ndarray]], width: int) -> TrainingSets:
    """[(negative rows, positive rows)] per place -> padded TrainingSets of the given width."""
    p = len(parts)
    rows = np.zeros((p, width), np.int64)
    y = np.zeros((p, width), np.float32)
    mask = np.zeros((p, width), bool)
    for i, (neg, pos) in enumerate(parts):
        n, m = len(neg), len(pos)
        rows[i, :n], rows[i, n : n + m] = neg, pos
        y[i, :n], y[i, n : n + m] = -1.0, 1.0
        mask[i, : n + m] = True
    return TrainingSets(rows, y, mask)


class RowPool:
    """Two row tables read as one, without copying either: rows ``< len(first)`` are ``first``'s.

    The nuisance pool is the map's descriptors (memory-mapped, up to gigabytes) followed by the
    sampled experience; concatenating them would copy the map into memory.
    """

    def __init__(self, first: np.ndarray, second: np.ndarray) -> None:
        if first.shape[1:] != second.shape[1:] or first.dtype != second.dtype:
            raise ValueError(f"RowPool: tables of {first.shape}/{first.dtype} and "
                             f"{second.shape}/{second.dtype} do not stack")  # fmt: skip
        self.first, self.second = first, second
        self.shape = (len(first) + len(second), *first.shape[1:])
        self.dtype = first.dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.asarray(rows)
        out = np.empty(rows.shape + self.shape[1:], self.dtype)
        low = rows < len(self.first)
        out[low] = self.first[rows[low]]
        out[~low] = self.second[rows[~low] - len(self.first)]
        return out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = np.concatenate([self.first, self.second])
        return out if dtype is None else out.astype(dtype)


def gather(pool: np.ndarray, sets: TrainingSets, places: np.ndarray, scaling: str) -> tuple:
    """Descriptors of some places' training points -> (x (p, N, 128) f32, y (p, N), mask (p, N))."""
    x = scale_descriptors(pool[sets.rows[places]], scaling)
    x = np.where(sets.mask[places][..., None], x, 0.0).astype(np.float32)
    return x, sets.y[places], sets.mask[places]


# ----------------------------------------------------------------------------- nuisance


MATCHERS = ("mutual", "ratio", "track")


def matched_rows(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    frames: np.ndarray,
    *,
    matcher: str = "mutual",
    ratio: float | None = None,
    min_track: int = 3,
    batch: int = 8,
    multiple: int = 512,
) -> np.ndarray:
    """Non-nuisance rows of ``frames`` under a matcher of successive frames -> (F,) bool.

    * ``mutual`` (the paper): rows taking part in a mutual-NN match between ``frames[i]`` and
      ``frames[i+1]``; ``ratio``, if given, adds Lowe's test on the a→b side only (also to the
      links of ``track``).
    * ``ratio``: mutual NN plus Lowe's test on both sides (``ratio``, default 0.8): the match
      distance is below ``ratio`` times the second-nearest distance of either row.
    * ``track``: rows on a chain of mutual matches spanning ≥ ``min_track`` successive frames.
    """
    if matcher not in MATCHERS:
        raise ValueError(f"matcher={matcher!r}: expected {' | '.join(MATCHERS)}")
    if matcher == "ratio":
        ratio = 0.8 if ratio is None else ratio
    nxt = match_links(
        descriptors, offsets, frames, ratio=ratio, symmetric=matcher == "ratio",
        batch=batch, multiple=multiple,
    )  # fmt: skip
    return matched_from_links(nxt, matcher, min_track)


def matched_from_links(nxt: np.ndarray, matcher: str, min_track: int = 3) -> np.ndarray:
    """(F,) successor rows of :func:`match_links` -> (F,) bool non-nuisance rows.

    ``track``: rows whose chain of links spans ≥ ``min_track`` frames; otherwise every row with
    a successor or a predecessor.
    """
    if matcher == "track":
        lengths = track_lengths(jnp.asarray(nxt, jnp.int32), cap=int(min_track))
        return np.asarray(lengths) >= min_track
    matched = nxt >= 0
    matched[nxt[matched]] = True
    return matched


def match_links(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    frames: np.ndarray,
    *,
    ratio: float | None = None,
    symmetric: bool = False,
    batch: int = 8,
    multiple: int = 512,
    max_bytes: int | None = None,
) -> np.ndarray:
    """Mutual-NN match of every row in the next frame of ``frames`` -> (F,) int64 row, −1 if none.

    Every pair ``(frames[i], frames[i+1])`` is matched by ``mutual_nn_batch`` in batches of a
    fixed shape. Pairs are bucketed by their larger feature count rounded up to ``multiple``,
    so the kernel compiles once per bucket (a handful) and a few crowded frames do not make
    every pair pay for their padding (the cost is quadratic in the padded size). A batch holds
    at most ``batch`` pairs and no more than fit ``max_bytes`` (``compute.max_bytes``: each
    pair's fmax² distance matrix, three float32 copies while the kernel runs).
    """
    counts = np.diff(offsets)
    nxt = np.full(len(descriptors), -1, np.int64)
    if len(frames) < 2:
        return nxt
    a_frames, b_frames = frames[:-1], frames[1:]
    size = np.maximum(np.maximum(counts[a_frames], counts[b_frames]), 1)
    bucket = -(-size // multiple) * multiple
    kwargs = {} if ratio is None else {"ratio": ratio, "symmetric": symmetric}
    with progress_bar("matching successive frames", len(a_frames), unit="pairs") as advance:
        for fmax in np.unique(bucket):
            sel = np.flatnonzero(bucket == fmax)
            fit = per_chunk(12 * int(fmax) * (int(fmax) + descriptors.shape[1]), max_bytes, batch)
            for s in range(0, len(sel), fit):
                pairs = sel[s : s + fit]
                fa = _pad_index(a_frames[pairs], fit)
                fb = _pad_index(b_frames[pairs], fit)
                valid_pair = np.arange(fit) < len(pairs)
                da, ma, ra = _padded(descriptors, offsets, fa, int(fmax), valid_pair)
                db, mb, rb = _padded(descriptors, offsets, fb, int(fmax), valid_pair)
                idx = np.asarray(
                    mutual_nn_batch(jnp.asarray(da), jnp.asarray(db), ma, mb, **kwargs)
                )
                hit = idx >= 0  # (batch, fmax) a-side matches
                nxt[ra[hit]] = np.take_along_axis(rb, np.maximum(idx, 0), 1)[hit]
                advance(len(pairs))
    return nxt


def _pad_index(frames: np.ndarray, batch: int) -> np.ndarray:
    out = np.zeros(batch, np.int64)
    out[: len(frames)] = frames
    return out


def _padded(descriptors, offsets, frames, fmax, valid_pair):
    """(B,) frames -> descriptors (B, fmax, 128) f32, mask (B, fmax), global rows (B, fmax)."""
    start = offsets[frames]
    count = np.minimum(offsets[frames + 1] - start, fmax) * valid_pair
    pos = np.arange(fmax)
    mask = pos[None, :] < count[:, None]
    rows = np.where(mask, start[:, None] + pos[None, :], 0)
    desc = np.where(mask[..., None], descriptors[rows], 0).astype(np.float32)
    return desc, mask, rows


POSITIVES = ("farthest_experience", "unmatched", "random_experience")


def nuisance_sets(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    place_of_frame: np.ndarray,
    n_places: int,
    matched: np.ndarray,
    experience: np.ndarray | None,
    *,
    max_negatives: int,
    scaling: str,
    seed: int = 0,
    positives: str = "farthest_experience",
    sampling: str = "seeded",
) -> tuple[TrainingSets, np.ndarray | RowPool]:
    """-> (sets, pool): pool = [map descriptors; experience] (uint8, 128 columns; a RowPool).

    Negatives are up to ``max_negatives`` of the place's ``matched`` rows. Positives:

    * ``farthest_experience`` (the paper): for each negative, its farthest (L2) row of the
      (S, 128) ``experience``, mined in one ``farthest_points`` call over all places' negatives;
    * ``unmatched`` (place-specific positive-unlabelled learning): up to ``max_negatives`` of the
      place's own rows that ``matched`` leaves out (matched in neither neighbour frame); the pool
      is then the map's descriptors alone and ``experience`` may be None;
    * ``random_experience``: a uniform sample of the experience, as many as the negatives.

    ``sampling`` picks every subsample beyond a cap: ``seeded`` (keyed by ``seed`` and the place)
    or ``strided`` (evenly spaced rows, :func:`strided`: two seeds give the same sets).
    """
    if positives not in POSITIVES:
        raise ValueError(f"positives={positives!r}: expected {' | '.join(POSITIVES)}")
    _check_sampling(sampling)
    per_place = rows_by_place(offsets, place_of_frame, n_places)
    rngs = [np.random.default_rng([seed, 1, p]) for p in range(n_places)]
    negatives = [
        _subsample(rows[matched[rows]], max_negatives, rng, sampling)
        for rows, rng in zip(per_place, rngs, strict=True)
    ]
    if positives == "unmatched":
        pos = [
            _subsample(rows[~matched[rows]], max_negatives, rng, sampling)
            for rows, rng in zip(per_place, rngs, strict=True)
        ]
        return _pack_balanced(negatives, pos), descriptors
    if experience is None or len(experience) == 0:
        raise FeatureError(
            f"nuisance.positives={positives}: the visual experience has no SIFT features "
            "to mine from (check its images, or use nuisance.positives=unmatched)"
        )
    if positives == "farthest_experience":
        all_neg = np.concatenate(negatives) if negatives else np.zeros(0, np.int64)
        far = _farthest(descriptors[all_neg], experience, scaling)
        pos = np.split(far, np.cumsum([len(n) for n in negatives])[:-1])
    else:
        pos = [
            _sample_experience(len(experience), len(n), p, seed, sampling)
            for p, n in enumerate(negatives)
        ]
    pos = [len(descriptors) + q for q in pos]
    return _pack_balanced(negatives, pos), RowPool(descriptors, np.asarray(experience))


def _pack_balanced(negatives: list[np.ndarray], positives: list[np.ndarray]) -> TrainingSets:
    """Packs per-place (negatives, positives) at a width that fits every place, rounded to 64."""
    width = max([1] + [len(n) + len(q) for n, q in zip(negatives, positives, strict=True)])
    width = -(-width // 64) * 64
    return _pack(list(zip(negatives, positives, strict=True)), width)


def _sample_experience(n: int, k: int, place: int, seed: int, sampling: str) -> np.ndarray:
    """``random_experience`` positives of one place: min(k, n) experience rows.

    ``seeded``: a uniform sample keyed by (seed, place); ``strided``: the same evenly spaced
    rows for every place (independent of the seed).
    """
    if sampling == "strided":
        return strided(n, k)
    rng = np.random.default_rng([seed, 4, place])
    return np.sort(rng.choice(n, size=min(k, n), replace=False))


def _farthest(queries: np.ndarray, pool: np.ndarray, scaling: str, chunk: int = 8192) -> np.ndarray:
    """argmax_s |q - s|_2 over the pool, in fixed-size query chunks (one compile) -> (n,) int64."""
    s = jnp.asarray(scale_descriptors(pool, scaling))
    out = np.zeros(len(queries), np.int64)
    chunk = min(chunk, max(len(queries), 1))
    for i in track(range(0, len(queries), chunk), f"farthest experience rows ({chunk:,} a step)"):
        q = scale_descriptors(queries[i : i + chunk], scaling)
        n = len(q)
        q = np.pad(q, ((0, chunk - n), (0, 0)))
        mask = np.arange(chunk) < n
        out[i : i + n] = np.asarray(farthest_points(jnp.asarray(q), s, mask, None))[:n]
    return out


# ----------------------------------------------------------------------------- anomaly


def revisit_frames(
    frames: np.ndarray,
    xy: np.ndarray,
    travelled: np.ndarray,
    candidates: np.ndarray,
    *,
    max_ref_dist_m: float,
    min_travel_m: float,
) -> np.ndarray:
    """Candidate frames that revisit ``frames`` -> (len(candidates),) bool.

    A candidate j revisits the set if, for some i in it, |p_j - p_i| <= max_ref_dist_m and
    |d_j - d_i| >= min_travel_m.
    """
    dist = np.linalg.norm(xy[candidates][:, None, :] - xy[frames][None, :, :], axis=-1)
    travel = np.abs(travelled[candidates][:, None] - travelled[frames][None, :])
    return np.any((dist <= max_ref_dist_m) & (travel >= min_travel_m), axis=1)


class _NearIndex:
    """Map frames bucketed on a grid of ``radius``-sized cells: the frames near a set in O(set)."""

    def __init__(self, frames: np.ndarray, xy: np.ndarray, radius: float) -> None:
        self.frames = frames
        self.radius = radius if np.isfinite(radius) and radius > 0 else np.inf
        if not np.isfinite(self.radius):
            return
        self.key_of = self._keys(np.floor(xy[frames] / self.radius).astype(np.int64))
        self.order = np.argsort(self.key_of, kind="stable")
        self.sorted_keys = self.key_of[self.order]

    @staticmethod
    def _keys(cells: np.ndarray) -> np.ndarray:
        # a prime stride above 2^32: distinct keys for |cell| < 2^31
        return cells[:, 0] * 4_294_967_311 + cells[:, 1]

    def near(self, xy: np.ndarray) -> np.ndarray:
        """Sorted positions (into ``frames``) of the frames in the 3x3 cells around ``xy``."""
        if not np.isfinite(self.radius):
            return np.arange(len(self.frames))
        cells = np.floor(xy / self.radius).astype(np.int64)
        around = (cells[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 2)
        keys = np.unique(self._keys(around))
        lo = np.searchsorted(self.sorted_keys, keys, "left")
        hi = np.searchsorted(self.sorted_keys, keys, "right")
        hits = [self.order[a:b] for a, b in zip(lo, hi, strict=True) if b > a]
        return np.sort(np.concatenate(hits)) if hits else np.zeros(0, np.int64)


_NEIGHBOURS = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], np.int64)


def anomaly_sets(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    place_of_frame: np.ndarray,
    n_places: int,
    xy: np.ndarray,
    travelled: np.ndarray,
    *,
    max_points: int,
    ratio: float,
    mining: str,
    max_ref_dist_m: float,
    min_travel_m: float,
    scaling: str,
    seed: int = 0,
    farthest_pool: int = 20_000,
    sampling: str = "seeded",
) -> tuple[TrainingSets, np.ndarray]:
    """-> (sets, pool) with pool = the map descriptors.

    ``mining="other_places"``: anomalies are a seeded uniform sample of the allowed rows (map rows
    outside P and outside its revisits), ``ratio`` per normal. ``mining="farthest"``: for each normal,
    the farthest (L2) row of a seeded sample of ``farthest_pool`` allowed rows. With
    ``sampling="strided"`` the normals beyond the cap and both samples of allowed rows are evenly
    spaced rows instead (:func:`strided`), so the sets do not depend on ``seed``.

    Linear in frames: a place's revisits are looked up on a grid of ``max_ref_dist_m`` cells and
    its samples are drawn from positions among the allowed rows, mapped to rows past the left-out
    frames (:class:`_AllowedRows`), so no place scans the whole map.
    """
    _check_sampling(sampling)
    if mining not in ("other_places", "farthest"):
        raise ValueError(f"anomaly.mining={mining!r}: expected other_places | farthest")
    counts = np.diff(offsets)
    per_place = rows_by_place(offsets, place_of_frame, n_places)
    map_frames = np.flatnonzero(place_of_frame >= 0)
    allowed = _AllowedRows(offsets, counts, map_frames)
    near = _NearIndex(map_frames, xy, max_ref_dist_m)
    map_place = place_of_frame[map_frames]
    by_place, bounds = _group_by_place(map_place, n_places)
    n_normal_max = max(1, int(max_points / (1.0 + ratio)))
    parts = []
    for p, rows in track(enumerate(per_place), f"anomaly sets ({mining})", total=n_places):
        rng = np.random.default_rng([seed, 2, p])
        normals = _subsample(rows, n_normal_max, rng, sampling)
        own = by_place[bounds[p] : bounds[p + 1]]  # positions of P's frames in map_frames
        frames_p = map_frames[own]
        cand = near.near(xy[frames_p]) if len(frames_p) else np.zeros(0, np.int64)
        cand = cand[map_place[cand] != p]
        if len(cand):
            revisit = revisit_frames(
                frames_p, xy, travelled, map_frames[cand],
                max_ref_dist_m=max_ref_dist_m, min_travel_m=min_travel_m,
            )  # fmt: skip
            cand = cand[revisit]
        left_out = np.union1d(own, cand)
        if mining == "other_places":
            n_anom = int(np.ceil(ratio * len(normals)))
            anomalies = allowed.sample(left_out, n_anom, rng, sampling)
        else:
            pool = allowed.sample(left_out, farthest_pool, rng, sampling)
            anomalies = _farthest_masked(
                descriptors, normals, pool, farthest_pool, max_points, scaling
            )
        parts.append((normals, anomalies))
    width = max(1, max(len(n) + len(a) for n, a in parts))
    width = -(-width // 64) * 64
    return _pack(parts, width), descriptors


class _AllowedRows:
    """The rows of the map frames in frame order, less some left-out frames, sampled by position.

    A sample draws positions in ``[0, allowed rows)`` — seeded or :func:`strided`, exactly as a
    sample of the concatenated allowed frames' rows would — and maps each position past the
    left-out frames before it, in O(sample + left-out frames) instead of O(map frames).
    """

    def __init__(self, offsets: np.ndarray, counts: np.ndarray, frames: np.ndarray) -> None:
        self.offsets, self.frames = offsets, frames
        self.counts = counts[frames]
        self.end = np.cumsum(self.counts)  # position after each frame's rows
        self.total = int(self.end[-1]) if len(self.end) else 0

    def sample(self, left_out: np.ndarray, k: int, rng: np.random.Generator, sampling: str):
        """Up to k rows of the frames not at positions ``left_out`` (sorted indices of frames)."""
        out_counts = self.counts[left_out]
        total = self.total - int(out_counts.sum())
        if total <= 0 or k <= 0:
            return np.zeros(0, np.int64)
        if sampling == "strided":
            r = strided(total, k)
        else:
            r = np.sort(rng.choice(total, size=min(k, total), replace=False))
        # allowed position at which each left-out frame begins; positions at or past it skip it
        before = np.concatenate([[0], np.cumsum(out_counts)])
        starts = self.end[left_out] - out_counts - before[:-1]
        g = r + before[np.searchsorted(starts, r, side="right")]
        which = np.searchsorted(self.end, g, side="right")
        return self.offsets[self.frames[which]] + (g - (self.end[which] - self.counts[which]))


def _farthest_masked(descriptors, normals, cand, pool_size, max_points, scaling) -> np.ndarray:
    """For each normal, the farthest candidate row (fixed padded shapes: compiles once)."""
    if len(normals) == 0 or len(cand) == 0:
        return np.zeros(0, np.int64)
    q = np.zeros((max_points, descriptors.shape[1]), np.float32)
    q[: len(normals)] = scale_descriptors(descriptors[normals], scaling)
    s = np.zeros((pool_size, descriptors.shape[1]), np.float32)
    s[: len(cand)] = scale_descriptors(descriptors[cand], scaling)
    qm = np.arange(max_points) < len(normals)
    sm = np.arange(pool_size) < len(cand)
    idx = np.asarray(farthest_points(jnp.asarray(q), jnp.asarray(s), qm, sm))[: len(normals)]
    return cand[idx]
