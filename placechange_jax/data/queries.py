"""Loop-closing queries and their reference map frames (docs/design.md §3).

For a frame ``q`` the candidate references are the map frames ``r`` with
``d_q - d_r >= min_travel_m`` (``d`` = travelled distance): the robot has driven at least that far
since it saw ``r``. The reference is the candidate nearest to ``p_q``; ``q`` is a valid query when
that distance is ``<= max_ref_dist_m``. Evaluated queries are valid queries with ground truth
(change boxes or a change mask), a seeded sample of ``n_queries`` of them. A dataset with a ``split`` column names its query
frames instead, and their reference is the nearest map frame (no travel rule).

Plain NumPy: this runs once per dataset, on (N, 2) positions. The all-pairs search is chunked over
queries so that memory stays ~``_CHUNK_ELEMS`` elements per array even for N = 17,000.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from placechange_jax.config import ConfigError
from placechange_jax.data.sequence import DatasetError, Sequence, travelled_distance

__all__ = ["Queries", "loop_closing_refs", "nearest_map_refs", "select_queries"]

_CHUNK_ELEMS = 1 << 22  # (queries per chunk) x N elements per temporary array: 32 MiB in float64


class Queries(NamedTuple):
    """The evaluated queries of a sequence.

    Attributes:
      frames: (Q,) int64 query frame indices, sorted.
      refs: (Q,) int64 reference map frame of each query.
      ref_dist: (Q,) float64 distance in metres from each query to its reference.
    """

    frames: np.ndarray
    refs: np.ndarray
    ref_dist: np.ndarray


def _check_xy(xy) -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must have shape (N, 2), got {xy.shape}")
    return xy


def _nearest_candidate(
    xy: np.ndarray, candidates, only_earlier: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """For every frame, the nearest frame among its candidates.

    Args:
      xy: (N, 2) positions.
      candidates: ``f(q0, q1, m) -> (q1 - q0, m) bool``, which of frames ``0..m-1`` are
        candidate references of queries ``q0..q1-1``.
      only_earlier: candidates are always earlier frames (``r < q``), so a chunk of queries
        only looks at the frames before its last query (half the work of all pairs).

    Returns:
      ``ref`` (N,) int64 (-1 where a frame has no candidate; ties go to the lowest index) and
      ``dist`` (N,) float64 (inf where none).
    """
    n = len(xy)
    ref = np.full(n, -1, np.int64)
    dist = np.full(n, np.inf)
    step = max(1, _CHUNK_ELEMS // max(n, 1))
    for q0 in range(0, n, step):
        q1 = min(n, q0 + step)
        m = q1 if only_earlier else n
        if m == 0:
            continue
        dx = xy[q0:q1, None, 0] - xy[None, :m, 0]  # (c, 1) - (1, m) -> (c, m)
        dy = xy[q0:q1, None, 1] - xy[None, :m, 1]
        d2 = np.where(candidates(q0, q1, m), dx * dx + dy * dy, np.inf)  # (c, m)
        r = np.argmin(d2, axis=1)  # (c,) first minimum: lowest index on ties
        best = d2[np.arange(q1 - q0), r]
        found = np.isfinite(best)
        ref[q0:q1] = np.where(found, r, -1)
        dist[q0:q1] = np.sqrt(best)
    return ref, dist


def loop_closing_refs(
    xy, min_travel_m: float, max_ref_dist_m: float, map_mask=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Loop-closing reference of every frame (docs/design.md §3).

    Args:
      xy: (N, 2) positions in metres, in time order.
      min_travel_m: a candidate reference ``r`` of ``q`` has ``d_q - d_r >= min_travel_m``.
      max_ref_dist_m: ``q`` is valid when its nearest candidate is at most this far.
      map_mask: (N,) bool frames allowed as references (default: all).

    Returns:
      ``valid`` (N,) bool; ``ref`` (N,) int64, the nearest candidate (-1 where a frame has no
      candidate; note it is set for frames with a candidate that is too far, where ``valid`` is
      False); ``dist`` (N,) float64 metres to ``ref`` (inf where none).
    """
    xy = _check_xy(xy)
    n = len(xy)
    d = travelled_distance(xy) if n else np.zeros(0)
    mask = np.ones(n, bool) if map_mask is None else np.asarray(map_mask, bool)
    if mask.shape != (n,):
        raise ValueError(f"map_mask must have shape ({n},), got {mask.shape}")

    def candidates(q0, q1, m):
        return ((d[q0:q1, None] - d[None, :m]) >= min_travel_m) & mask[None, :m]  # (c, m)

    # d is non-decreasing, so with min_travel_m > 0 a candidate r has d_r < d_q, hence r < q.
    ref, dist = _nearest_candidate(xy, candidates, only_earlier=min_travel_m > 0)
    return dist <= max_ref_dist_m, ref, dist


def nearest_map_refs(
    xy, map_mask, max_ref_dist_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest map frame of every frame, no travel rule (datasets with a ``split`` column).

    Returns ``(valid, ref, dist)`` as :func:`loop_closing_refs` does.
    """
    xy = _check_xy(xy)
    mask = np.asarray(map_mask, bool)
    ref, dist = _nearest_candidate(xy, lambda q0, q1, m: np.broadcast_to(mask[:m], (q1 - q0, m)))
    return dist <= max_ref_dist_m, ref, dist


def _sample(frames: np.ndarray, n: int, seed: int) -> np.ndarray:
    if len(frames) <= n:
        return np.sort(frames)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(frames, size=n, replace=False))


def select_queries(
    seq: Sequence,
    *,
    min_travel_m: float = 400.0,
    max_ref_dist_m: float = 10.0,
    n_queries: int = 109,
    seed: int = 0,
) -> Queries:
    """The evaluated queries of ``seq``: valid queries with ground truth, seeded sample.

    Ground truth is change boxes or a change mask (``seq.truth_frames``). Without a ``split``
    column, queries are loop-closing frames (see module doc). With one, the
    ``split == "query"`` frames that have ground truth, each with its nearest map frame within
    ``max_ref_dist_m``. ``n_queries`` are drawn uniformly with ``seed`` (all if fewer), sorted.

    Raises:
      ConfigError: for an out-of-range setting.
      DatasetError: when no frame qualifies, saying how far the data came from qualifying.
    """
    if not min_travel_m > 0:
        raise ConfigError(f"dataset.min_travel_m={min_travel_m!r}: must be > 0")
    if not max_ref_dist_m > 0:
        raise ConfigError(f"dataset.max_ref_dist_m={max_ref_dist_m!r}: must be > 0")
    if n_queries < 1:
        raise ConfigError(f"dataset.n_queries={n_queries!r}: must be >= 1")
    n = len(seq)
    has_box = seq.truth_frames  # (N,) bool: boxes or a mask
    n_masks = 0 if seq.masks is None else sum(m is not None for m in seq.masks)
    boxed = (
        f"{len(seq.boxes)} change boxes and {n_masks} change masks on {int(has_box.sum())} frames"
    )
    where = f"sequence {seq.name!r} ({n} frames)"

    if seq.split is None:
        valid, ref, dist = loop_closing_refs(seq.xy, min_travel_m, max_ref_dist_m)
        if not valid.any():
            total = float(travelled_distance(seq.xy)[-1]) if n else 0.0
            if not np.isfinite(dist).any():
                raise DatasetError(
                    f"{where}: no loop closure: the path travelled {total:.1f} m in all "
                    f"(min_travel_m={min_travel_m:g}), so no frame is {min_travel_m:g} m of "
                    "travel past an earlier frame"
                )
            q = int(np.argmin(dist))
            raise DatasetError(
                f"{where}: no loop closure: the path travelled {total:.1f} m in all "
                f"(min_travel_m={min_travel_m:g}); closest approach to an earlier frame >= "
                f"{min_travel_m:g} m back was {dist[q]:.1f} m (frame {q} to frame {ref[q]}; "
                f"max_ref_dist_m={max_ref_dist_m:g})"
            )
        ok = valid & has_box
        if not ok.any():
            raise DatasetError(
                f"{where}: {int(valid.sum())} frames are valid loop-closing queries but none "
                f"of them has a change box or mask ({boxed}; add boxes to changes.csv or masks/)"
            )
    else:
        is_query = seq.split == "query"
        is_map = seq.map_mask
        if not is_query.any():
            raise DatasetError(f"{where}: the split column names no 'query' frame")
        if not is_map.any():
            raise DatasetError(f"{where}: the split column names no 'map' frame")
        if not (is_query & has_box).any():
            raise DatasetError(
                f"{where}: {int(is_query.sum())} query frames but none has a change box or mask ({boxed})"
            )
        valid, ref, dist = nearest_map_refs(seq.xy, is_map, max_ref_dist_m)
        ok = valid & is_query & has_box
        if not ok.any():
            cand = np.flatnonzero(is_query & has_box)
            q = int(cand[np.argmin(dist[cand])])
            raise DatasetError(
                f"{where}: no query frame with ground truth lies within max_ref_dist_m="
                f"{max_ref_dist_m:g} of a map frame (closest: frame {q}, {dist[q]:.1f} m from "
                f"map frame {ref[q]})"
            )
        far = int((is_query & has_box & ~valid).sum())
        if far:
            warnings.warn(
                f"{where}: {far} query frames with ground truth are farther than "
                f"max_ref_dist_m={max_ref_dist_m:g} from every map frame and are not evaluated",
                stacklevel=2,
            )
    frames = _sample(np.flatnonzero(ok), n_queries, seed).astype(np.int64)
    return Queries(frames=frames, refs=ref[frames].astype(np.int64), ref_dist=dist[frames])
