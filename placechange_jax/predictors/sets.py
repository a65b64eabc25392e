"""Training sets of the place-specific predictors (DESIGN.md §3), as row indices into a pool.

A training set of P places is three padded arrays: ``rows (P, N)`` indexes a descriptor pool
(the map's SIFT rows, followed by mined rows of another table), ``y (P, N)`` in {-1, +1} and
``mask (P, N)``. The descriptors themselves are gathered per chunk of places right before
training (:func:`gather`), so memory stays bounded by one chunk whatever the place count.

* **Nuisance set** of place P: negatives (-1) are P's *non-nuisance* features — those taking part
  in a mutual-NN match between successive map frames — and pseudo-positives (+1) are, for each
  negative ``q``, ``argmax_{s in S} |q - s|_2`` over the visual experience ``S``.
* **Anomaly set** of place P: normals (-1) are P's features; anomalies (+1) are mined from the map
  outside P, leaving out the frames that revisit P (within ``max_ref_dist_m`` of one of P's frames
  but at least ``min_travel_m`` of travel away from it), so a revisit is never taught as a change.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from placechange_jax.ops import farthest_points, mutual_nn_batch
from placechange_jax.predictors.scaling import scale_descriptors

__all__ = [
    "TrainingSets",
    "anomaly_sets",
    "gather",
    "matched_rows",
    "nuisance_sets",
    "revisit_frames",
    "rows_by_place",
]


class TrainingSets(NamedTuple):
    rows: np.ndarray  # (P, N) int64 rows of the pool; 0 where padded
    y: np.ndarray  # (P, N) float32 labels in {-1, +1}; 0 where padded
    mask: np.ndarray  # (P, N) bool

    @property
    def sizes(self) -> np.ndarray:
        """(P,) valid points per place."""
        return self.mask.sum(1)


def _frame_of_row(offsets: np.ndarray) -> np.ndarray:
    counts = np.diff(offsets)
    return np.repeat(np.arange(len(counts)), counts)


def rows_by_place(
    offsets: np.ndarray, place_of_frame: np.ndarray, n_places: int
) -> list[np.ndarray]:
    """Feature rows of each place. ``place_of_frame`` (N,) holds -1 for frames outside the map."""
    place_of_row = place_of_frame[_frame_of_row(offsets)]
    order = np.argsort(place_of_row, kind="stable")
    bounds = np.searchsorted(place_of_row[order], np.arange(n_places + 1))
    return [order[bounds[p] : bounds[p + 1]] for p in range(n_places)]


def _subsample(rows: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    if len(rows) <= k:
        return rows
    return np.sort(rng.choice(rows, size=k, replace=False))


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


def gather(pool: np.ndarray, sets: TrainingSets, places: np.ndarray, scaling: str) -> tuple:
    """Descriptors of some places' training points -> (x (p, N, 128) f32, y (p, N), mask (p, N))."""
    x = scale_descriptors(pool[sets.rows[places]], scaling)
    x = np.where(sets.mask[places][..., None], x, 0.0).astype(np.float32)
    return x, sets.y[places], sets.mask[places]


# ----------------------------------------------------------------------------- nuisance


def matched_rows(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    frames: np.ndarray,
    *,
    batch: int = 8,
    multiple: int = 512,
    ratio: float | None = None,
) -> np.ndarray:
    """Rows taking part in a mutual-NN match between successive frames of ``frames`` -> (F,) bool.

    Every pair ``(frames[i], frames[i+1])`` is matched by ``mutual_nn_batch`` in batches of a
    fixed shape. Pairs are bucketed by their larger feature count rounded up to ``multiple``,
    so the kernel compiles once per bucket (a handful) and a few crowded frames do not make
    every pair pay for their padding (the cost is quadratic in the padded size).
    """
    counts = np.diff(offsets)
    matched = np.zeros(len(descriptors), bool)
    if len(frames) < 2:
        return matched
    a_frames, b_frames = frames[:-1], frames[1:]
    size = np.maximum(np.maximum(counts[a_frames], counts[b_frames]), 1)
    bucket = -(-size // multiple) * multiple
    kwargs = {} if ratio is None else {"ratio": ratio}
    for fmax in np.unique(bucket):
        sel = np.flatnonzero(bucket == fmax)
        for s in range(0, len(sel), batch):
            pairs = sel[s : s + batch]
            fa = _pad_index(a_frames[pairs], batch)
            fb = _pad_index(b_frames[pairs], batch)
            valid_pair = np.arange(batch) < len(pairs)
            da, ma, ra = _padded(descriptors, offsets, fa, int(fmax), valid_pair)
            db, mb, rb = _padded(descriptors, offsets, fb, int(fmax), valid_pair)
            idx = np.asarray(mutual_nn_batch(jnp.asarray(da), jnp.asarray(db), ma, mb, **kwargs))
            hit = idx >= 0  # (batch, fmax) a-side matches
            matched[ra[hit]] = True
            matched[np.take_along_axis(rb, np.maximum(idx, 0), 1)[hit]] = True
    return matched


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


def nuisance_sets(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    place_of_frame: np.ndarray,
    n_places: int,
    matched: np.ndarray,
    experience: np.ndarray,
    *,
    max_negatives: int,
    scaling: str,
    seed: int = 0,
) -> tuple[TrainingSets, np.ndarray]:
    """-> (sets, pool): pool = [map descriptors; experience descriptors] (uint8, 128 columns).

    ``experience`` is the (S, 128) descriptor sample of the visual experience. Pseudo-positives of
    every place are mined in one ``farthest_points`` call over all places' negatives.
    """
    per_place = rows_by_place(offsets, place_of_frame, n_places)
    negatives = []
    for p, rows in enumerate(per_place):
        rng = np.random.default_rng([seed, 1, p])
        negatives.append(_subsample(rows[matched[rows]], max_negatives, rng))
    all_neg = np.concatenate(negatives) if negatives else np.zeros(0, np.int64)
    if len(experience) == 0:
        raise ValueError("the visual experience has no SIFT features: nuisance mining needs some")
    far = _farthest(descriptors[all_neg], experience, scaling)
    split = np.cumsum([len(n) for n in negatives])[:-1]
    positives = np.split(len(descriptors) + far, split)
    pool = np.concatenate([descriptors, experience])
    width = max(1, max(2 * len(n) for n in negatives))
    width = -(-width // 64) * 64
    return _pack(list(zip(negatives, positives, strict=True)), width), pool


def _farthest(queries: np.ndarray, pool: np.ndarray, scaling: str, chunk: int = 8192) -> np.ndarray:
    """argmax_s |q - s|_2 over the pool, in fixed-size query chunks (one compile) -> (n,) int64."""
    s = jnp.asarray(scale_descriptors(pool, scaling))
    out = np.zeros(len(queries), np.int64)
    chunk = min(chunk, max(len(queries), 1))
    for i in range(0, len(queries), chunk):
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
) -> tuple[TrainingSets, np.ndarray]:
    """-> (sets, pool) with pool = the map descriptors.

    ``mining="other_places"``: anomalies are a seeded uniform sample of the allowed rows (map rows
    outside P and outside its revisits), ``ratio`` per normal. ``mining="farthest"``: for each normal,
    the farthest (L2) row of a seeded sample of ``farthest_pool`` allowed rows.
    """
    counts = np.diff(offsets)
    per_place = rows_by_place(offsets, place_of_frame, n_places)
    map_frames = np.flatnonzero(place_of_frame >= 0)
    n_normal_max = max(1, int(max_points / (1.0 + ratio)))
    parts = []
    for p, rows in enumerate(per_place):
        rng = np.random.default_rng([seed, 2, p])
        normals = _subsample(rows, n_normal_max, rng)
        frames_p = np.flatnonzero(place_of_frame == p)
        others = map_frames[place_of_frame[map_frames] != p]
        if len(others) and len(frames_p):
            keep = ~revisit_frames(
                frames_p, xy, travelled, others,
                max_ref_dist_m=max_ref_dist_m, min_travel_m=min_travel_m,
            )  # fmt: skip
            others = others[keep]
        if mining == "other_places":
            n_anom = int(np.ceil(ratio * len(normals)))
            anomalies = _sample_rows(offsets, counts, others, n_anom, rng)
        elif mining == "farthest":
            cand = _sample_rows(offsets, counts, others, farthest_pool, rng)
            anomalies = _farthest_masked(
                descriptors, normals, cand, farthest_pool, max_points, scaling
            )
        else:
            raise ValueError(f"anomaly.mining={mining!r}: expected other_places | farthest")
        parts.append((normals, anomalies))
    width = max(1, max(len(n) + len(a) for n, a in parts))
    width = -(-width // 64) * 64
    return _pack(parts, width), descriptors


def _sample_rows(offsets, counts, frames, k, rng) -> np.ndarray:
    """Seeded uniform sample (without replacement) of up to k rows of the given frames."""
    cum = np.cumsum(counts[frames])
    total = int(cum[-1]) if len(cum) else 0
    if total == 0 or k <= 0:
        return np.zeros(0, np.int64)
    r = np.sort(rng.choice(total, size=min(k, total), replace=False))
    which = np.searchsorted(cum, r, side="right")
    before = cum[which] - counts[frames][which]
    return offsets[frames[which]] + (r - before)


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
