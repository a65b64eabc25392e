"""Each place's memory of its own features: a change scorer with no training (docs/design.md §7).

A place's memory is the SIFT rows of its map frames as extracted (uint8), or a greedy k-centre
coreset of them (``anomaly.coreset``: the share kept; :func:`build_memory`). A query feature's
change score is its mean Euclidean distance, after the descriptor scaling, to the ``anomaly.k``
nearest rows of the selected place's memory, or of its neighbours along the map too
(:func:`memory_scores`). A feature with no near neighbour is new there: a change, or an unstable
feature the nuisance filter exists to remove.

:class:`PlaceMemory` is CSR over places (rows, offsets): what the bank stores and slices like
the predictors' params. Each row may carry its map frame, keypoint and *self-novelty*
(:func:`self_novelty`): foliage or glare is novel in every pass, in the map as much as in a
query, so ``anomaly.normalise`` scores a query feature against the novelty of the rows it lands
on instead of by its distance alone.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import BankError, ConfigError
from placechange_jax.names import NORMALISE, SCOPES
from placechange_jax.ops.memory import kcenter_batch, knn_distances
from placechange_jax.ops.novelty import far_nearest, knn_pairs
from placechange_jax.ops.spatial import grid_shape, local_novelty
from placechange_jax.predictors.projection import project
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.predictors.sets import rows_by_place
from placechange_jax.runtime.budget import budget_bytes, per_chunk
from placechange_jax.runtime.shard import shard_places
from placechange_jax.runtime.spread import thread_place_slices

__all__ = [
    "PER_ROW",
    "PlaceMemory",
    "SCOPES",
    "build_memory",
    "coreset_size",
    "far_groups",
    "full_self_novelty",
    "measured_rows",
    "memory_scores",
    "normalised",
    "novelty_from_pairs",
    "pairs_by_group",
    "self_novelty",
    "with_self_novelty",
]

_ROW_MULTIPLE = 256  # padded sizes (memory rows per place or query) round up to this: few shapes
# k-centre selection runs on a fixed random projection of the scaled rows to this many dimensions
# (PatchCore's speed-up: the greedy loop is memory-bound, 4x less to read per step at 128 -> 32).
PROJECTION_DIM = 32


class PlaceMemory(NamedTuple):
    """Every place's memory: place ``p`` owns ``rows[offsets[p]:offsets[p + 1]]``.

    The per-row extras (``frame``, ``keypoints``, ``novelty``, ``reach``, ``near``) are None
    when not built; where present each has one entry per row, aligned with ``rows`` through
    :meth:`take` and :meth:`concat`.
    """

    rows: np.ndarray  # (R, D) uint8 descriptors, as extracted
    offsets: np.ndarray  # (P + 1,) int64
    # anomaly.projection=learned: the shared metric's params (predictors.projection); None = the
    # scaled descriptors' own Euclidean distance
    projection: dict[str, np.ndarray] | None = None
    frame: np.ndarray | None = None  # (R,) int32 map frame of each row (index into the sequence)
    keypoints: np.ndarray | None = None  # (R, 5) float32 x, y, size, angle, response (pixels)
    novelty: np.ndarray | None = None  # (R,) float32 self-novelty (:func:`self_novelty`)
    reach: np.ndarray | None = None  # (R,) float32 mean reachability distance to its neighbours
    gap: int = 0  # frames between a row and the rows its novelty is measured on (0: none)
    novelty_k: int = 0  # neighbours averaged in the self-novelty (0: none)
    # (R,) float32 each row's distance to the nearest row of its place's ``near_frames`` other
    # frames nearest to its own (NaN: none): what the head's absence subtracts
    # (placechange_jax.ranking.absent.neighbour_distances), stored so a query need not measure it
    near: np.ndarray | None = None
    near_frames: int = 0  # the other frames ``near`` was measured on (0: none)

    @property
    def n_places(self) -> int:
        return int(self.offsets.shape[0] - 1)

    def sizes(self) -> np.ndarray:
        """(P,) rows per place."""
        return np.diff(self.offsets)

    def nbytes(self) -> int:
        extra = sum(v.nbytes for v in (self.projection or {}).values())
        extra += sum(getattr(self, f).nbytes for f in PER_ROW if getattr(self, f) is not None)
        return int(self.rows.nbytes + self.offsets.nbytes + extra)

    def take(self, ids) -> PlaceMemory:
        """The memory of places ``ids`` (in that order), each row with its extras."""
        ids = np.asarray(ids, np.int64)
        parts = [np.arange(self.offsets[i], self.offsets[i + 1]) for i in ids]
        rows = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        sizes = self.sizes()[ids]
        extras = {f: None if getattr(self, f) is None else getattr(self, f)[rows] for f in PER_ROW}
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        return self._replace(rows=self.rows[rows], offsets=offsets, **extras)

    def concat(self, other: PlaceMemory) -> PlaceMemory:
        """This memory's places, then ``other``'s (this one's rows stay bit-identical).

        The rows are raw descriptors, so one metric scores them all: this memory's projection
        (a learned one is a property of the bank, not of a place). An extra is kept only where
        both sides have it (the self-novelty: measured with the same ``gap`` and ``novelty_k``;
        ``near``: on as many frames); otherwise the joined memory lacks it.
        """
        offsets = np.concatenate([self.offsets, self.offsets[-1] + other.offsets[1:]])
        same = (self.gap, self.novelty_k) == (other.gap, other.novelty_k)
        same_near = self.near_frames == other.near_frames
        extras = {}
        for f in PER_ROW:
            a, b = getattr(self, f), getattr(other, f)
            keep = a is not None and b is not None and (same or f not in _NOVELTY)
            keep &= same_near or f != "near"
            extras[f] = np.concatenate([a, b]) if keep else None
        settings = (self.gap, self.novelty_k) if extras["novelty"] is not None else (0, 0)
        near_frames = self.near_frames if extras["near"] is not None else 0
        return PlaceMemory(np.concatenate([self.rows, other.rows]), offsets.astype(np.int64),
                           self.projection, **extras, gap=settings[0], novelty_k=settings[1],
                           near_frames=near_frames)  # fmt: skip


PER_ROW = ("frame", "keypoints", "novelty", "reach", "near")  # PlaceMemory's (R, ...) extras
_NOVELTY = ("novelty", "reach")


def coreset_size(n: int, coreset: float) -> int:
    """Rows kept of a place's ``n``: all at ``coreset = 1``, else ``max(1, ceil(coreset · n))``."""
    if coreset >= 1 or n == 0:
        return int(n)
    return max(1, math.ceil(coreset * n))


def _round_up(n: int, multiple: int = _ROW_MULTIPLE) -> int:
    return max(multiple, -(-int(n) // multiple) * multiple)


def build_memory(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    place_of_frame: np.ndarray,
    n_places: int,
    *,
    coreset: float = 1.0,
    scaling: str = "l2",
    max_bytes: int | None = None,
    keypoints: np.ndarray | None = None,
    gap: int | None = None,
    k: int = 1,
    full_novelty: tuple[np.ndarray, np.ndarray] | None = None,
    sample: int | None = None,
    seed: int = 0,
    shard: bool = False,
) -> PlaceMemory:
    """Every place's memory from its map frames' SIFT rows (CSR ``descriptors``/``offsets``).

    With ``coreset < 1`` each place keeps :func:`coreset_size` rows chosen by greedy k-centre
    selection on the scaled rows seen through :func:`projection` (first centre its first row;
    then the row farthest from the chosen ones; ties to the lower index), in their frame order.
    Places go through the kernel in chunks of one padded shape (one compile), as many per chunk
    as ``max_bytes`` allows; each chunk's places in one slice per core, or with ``shard``
    (``compute.shard``) split over every device as the banks are. Either way the same rows.

    With ``keypoints`` ((F, 5), the SIFT keypoints beside ``descriptors``) each row keeps its
    keypoint and map frame; with ``gap`` its frame and its :func:`self_novelty` (``k``
    neighbours, frames at least ``gap`` away), measured in the scaled descriptors against the
    place's *full* rows, also under a coreset: a kept row is as novel as the map showed it, not
    as the thinned memory would make it look. With neither, the memory is today's, bit for bit.
    ``full_novelty`` is :func:`full_self_novelty`'s result for these arguments, where a caller
    has it already (the pipeline caches it beside the features); ``sample`` / ``seed`` measure
    only a sample of each place's rows (:func:`full_self_novelty`).
    """
    per_place = rows_by_place(np.asarray(offsets), np.asarray(place_of_frame), n_places)
    full = per_place
    if coreset < 1:
        per_place = _coresets(descriptors, per_place, coreset, scaling, max_bytes, shard)
    sizes = np.array([len(r) for r in per_place], np.int64)
    rows = np.concatenate(per_place) if per_place else np.zeros(0, np.int64)
    out = np.asarray(descriptors[rows])
    memory = PlaceMemory(out.astype(np.uint8), np.concatenate([[0], np.cumsum(sizes)]))
    if keypoints is None and gap is None:
        return memory
    frame = (np.searchsorted(np.asarray(offsets), rows, side="right") - 1).astype(np.int32)
    memory = memory._replace(frame=frame)
    if keypoints is not None:
        memory = memory._replace(keypoints=np.asarray(keypoints[rows], np.float32))
    if gap is None:
        return memory
    if full_novelty is None:
        full_novelty = _full_novelty(descriptors, offsets, full, scaling, gap, k, max_bytes,
                                     sample, seed)  # fmt: skip
    novelty, reach = full_novelty
    full_offsets = np.concatenate([[0], np.cumsum([len(r) for r in full])]).astype(np.int64)
    # each kept row's position among its place's full rows (both ascending within a place)
    at = [full_offsets[p] + np.searchsorted(full[p], per_place[p]) for p in range(n_places)]
    at = np.concatenate(at) if at else np.zeros(0, np.int64)
    return memory._replace(novelty=novelty[at], reach=reach[at], gap=int(gap), novelty_k=int(k))


def full_self_novelty(
    descriptors: np.ndarray,
    offsets: np.ndarray,
    place_of_frame: np.ndarray,
    n_places: int,
    *,
    scaling: str = "l2",
    gap: int = 1,
    k: int = 1,
    max_bytes: int | None = None,
    sample: int | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`self_novelty` of every map row of every place (the full rows, before any coreset),
    place by place in :func:`build_memory`'s order: ``(novelty, reach)``, each (R_full,) float32.
    A function of the map alone, so a caller may cache it (``build_memory(full_novelty=)``).

    With ``sample`` only :func:`measured_rows` of each place (at most ``sample`` rows, a seeded
    draw) are measured, each against all of its place's far rows; the others hold NaN
    (``anomaly.novelty_rows``: the local map, ``normalise=local``, needs only a sample of
    positions; at k = 1 the pass then costs ``sample / R_p`` of the full one)."""
    per_place = rows_by_place(np.asarray(offsets), np.asarray(place_of_frame), n_places)
    return _full_novelty(descriptors, offsets, per_place, scaling, gap, k, max_bytes, sample, seed)


def measured_rows(n: int, sample: int | None, *, place: int, seed: int = 0) -> np.ndarray:
    """The positions (ascending) among a place's ``n`` rows whose self-novelty is measured: all
    of them, or ``sample`` drawn without replacement by ``default_rng([seed, place])``."""
    if sample is None or n <= sample:
        return np.arange(n)
    return np.sort(np.random.default_rng([int(seed), int(place)]).choice(n, sample, replace=False))


def _full_novelty(descriptors, offsets, full, scaling, gap, k, max_bytes, sample=None, seed=0):
    raw = []  # (novelty, reach) of every full row, NaN where no far row, place by place
    picked = {}  # place -> the positions among its rows that are measured
    for group in _place_groups([len(r) for r in full], descriptors.shape[1], max_bytes):
        rows_g = np.concatenate([full[p] for p in group])
        offsets_g = np.concatenate([[0], np.cumsum([len(full[p]) for p in group])])
        frame_g = np.searchsorted(np.asarray(offsets), rows_g, side="right") - 1
        x = scale_descriptors(np.asarray(descriptors[rows_g]), scaling)  # these places only
        picked.update({p: measured_rows(len(full[p]), sample, place=p, seed=seed) for p in group})
        raw.append(_raw_novelty(x, frame_g, offsets_g, int(k), int(gap), 1024, max_bytes,
                                None if sample is None else [picked[p] for p in group]))  # fmt: skip
    full_offsets = np.concatenate([[0], np.cumsum([len(r) for r in full])]).astype(np.int64)
    out = tuple(_fill(np.concatenate([g[j] for g in raw]) if raw else np.zeros(0), full_offsets)
                for j in (0, 1))  # fmt: skip
    if sample is None:
        return out
    unmeasured = np.ones(int(full_offsets[-1]), bool)
    for p, at in picked.items():
        unmeasured[full_offsets[p] + at] = False
    # a reach reads its neighbours' self-novelty, which a sampled place has only for some of
    # them: not measured there (only lof reads it, and lof refuses a sampled memory)
    thinned = np.repeat([len(r) > sample for r in full], [len(r) for r in full]).astype(bool)
    novelty, reach = out
    return (np.where(unmeasured, np.float32(np.nan), novelty),
            np.where(unmeasured | thinned, np.float32(np.nan), reach))  # fmt: skip


def _place_groups(sizes, dim: int, max_bytes: int | None) -> list[list[int]]:
    """Consecutive places whose scaled rows (float32) take at most a quarter of the budget
    together (at least one place per group): the self-novelty never scales the whole map."""
    room = budget_bytes(max_bytes) // 4
    groups, size = [], 0
    for p, n in enumerate(sizes):
        if groups and size + 4 * dim * n <= room:
            groups[-1].append(p)
            size += 4 * dim * n
        else:
            groups.append([p])
            size = 4 * dim * n
    return groups


def with_self_novelty(
    memory: PlaceMemory, *, gap: int, k: int = 1, scaling: str = "l2", max_bytes=None
) -> PlaceMemory:
    """``memory`` with its rows' :func:`self_novelty` measured among its own rows, through its
    projection where it has one (``anomaly.projection=learned``: the space the queries are
    scored in). Under a coreset this is against the *kept* rows (:func:`build_memory` measures
    against the full ones). Needs ``memory.frame``."""
    if memory.frame is None:
        raise ValueError(
            "with_self_novelty: the memory has no frame ids (build it with keypoints= or gap=)"
        )
    x = scale_descriptors(memory.rows, scaling)
    if memory.projection is not None:
        x = np.asarray(project(memory.projection, x))
    novelty, reach = self_novelty(x, memory.frame, memory.offsets, k=k, gap=gap,
                                  max_bytes=max_bytes)  # fmt: skip
    return memory._replace(novelty=novelty, reach=reach, gap=int(gap), novelty_k=int(k))


def self_novelty(
    x: np.ndarray,
    frame: np.ndarray,
    offsets: np.ndarray,
    *,
    k: int = 1,
    gap: int = 2,
    m_chunk: int = 1024,
    max_bytes: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Each row's novelty within its own place, leaving its neighbouring frames out.

    Row ``j`` of place ``p`` (frame ``f_j``) is compared with the rows of ``p`` whose frame is
    at least ``gap`` away (``|f_o - f_j| >= gap``; ``gap = 1``: every other frame). Its
    *self-novelty* ``s_j`` is the mean distance to its ``k`` nearest such rows ``N(j)`` (the
    statistic the query score uses, so ``d / s`` is unit-free); its *reach* is LOF's mean
    reachability distance ``r_j = mean_{o in N(j)} max(s_o, d(j, o))``, with ``s_o`` standing
    for ``o``'s k-distance (``1 / r_j`` is LOF's local reachability density). One
    :func:`~placechange_jax.ops.novelty.knn_pairs` pass: a query per (place, frame), its memory
    rows the place's rows of the far frames.

    A row with no far row (a place of fewer than ``gap + 1`` frames' span) gets its place's
    median ``s`` and ``r`` over the rows that have one; a place with none the median over all
    places; a memory with none 0 (a constant: the normalised scores then order a query's
    features as the plain distance does).

    Args:
      x: (R, D) float32 rows (scaled; through the projection where the queries are).
      frame: (R,) frame of each row.
      offsets: (P + 1,) CSR over places.
      k: neighbours averaged (``anomaly.k``).
      gap: frames left out on each side, ``>= 1``.
      m_chunk: memory rows per kernel step.
      max_bytes: working-set bound of one kernel call (None: the runtime budget).

    Returns:
      ``(novelty, reach)``, each (R,) float32.
    """
    offsets = np.asarray(offsets, np.int64)
    raw = _raw_novelty(np.asarray(x, np.float32), frame, offsets, int(k), int(gap), m_chunk,
                       max_bytes)  # fmt: skip
    return _fill(raw[0], offsets), _fill(raw[1], offsets)


def _raw_novelty(x, frame, offsets, k, gap, m_chunk, max_bytes, picked=None):
    """:func:`self_novelty` before the fallbacks: NaN where a row has no far row. ``picked``:
    per place, the positions measured (k = 1 measures only those; k > 1 measures all)."""
    if gap < 1:
        raise ValueError(f"anomaly.gap={gap}: frames between a row and its far rows, >= 1")
    if k == 1:  # each place's (rows × rows) distances in blocks: the matmul rate
        dist, idx = _far_nearest_by_place(x, np.asarray(frame), np.asarray(offsets), gap,
                                          picked=picked)  # fmt: skip
        return novelty_from_pairs(dist, idx, offsets, fill=False)
    queries, far = far_groups(np.asarray(frame, np.int64), np.asarray(offsets, np.int64), gap)
    dist, idx = pairs_by_group(x, queries, far, k, m_chunk, max_bytes)
    return novelty_from_pairs(dist, idx, offsets, fill=False)


def _far_nearest_by_place(x, frame, offsets, gap: int, chunk: int = 512, picked=None):
    """(R, 1) distances and indices of each row's nearest far row (:func:`far_nearest`), one
    place at a time, padded to a few bucketed sizes (one compile each). ``picked``: per place,
    the positions measured (the others keep ``(+inf, -1)``); None: all."""
    r = x.shape[0]
    dist = np.full((r, 1), np.inf, np.float32)
    idx = np.full((r, 1), -1, np.int64)
    for p in range(len(offsets) - 1):
        lo, hi = int(offsets[p]), int(offsets[p + 1])
        if hi == lo:
            continue
        n = _bucket(hi - lo, chunk)
        xp = np.zeros((n, x.shape[1]), np.float32)
        xp[: hi - lo] = x[lo:hi]
        fp = np.zeros(n, np.int32)
        fp[: hi - lo] = frame[lo:hi]
        valid = np.arange(n) < hi - lo
        at = np.arange(hi - lo) if picked is None else np.asarray(picked[p], np.int64)
        if picked is None or len(at) == hi - lo:
            d, j = far_nearest(jnp.asarray(xp), jnp.asarray(fp), jnp.asarray(valid),
                               gap=int(gap), chunk=chunk)  # fmt: skip
        else:  # only the picked rows, against all of the place's rows
            nq = _bucket(max(len(at), 1), chunk)
            q, qf = np.zeros((nq, x.shape[1]), np.float32), np.zeros(nq, np.int32)
            q[: len(at)], qf[: len(at)] = xp[at], fp[at]
            d, j = far_nearest(jnp.asarray(xp), jnp.asarray(fp), jnp.asarray(valid),
                               gap=int(gap), chunk=chunk, q=jnp.asarray(q),
                               q_frame=jnp.asarray(qf),
                               q_valid=jnp.asarray(np.arange(nq) < len(at)))  # fmt: skip
        d, j = np.asarray(d)[: len(at)], np.asarray(j)[: len(at)]
        dist[lo + at, 0] = d
        idx[lo + at, 0] = np.where(j >= 0, j + lo, -1)
    return dist, idx


def novelty_from_pairs(dist, idx, offsets, *, fill: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """:func:`self_novelty`'s ``(novelty, reach)`` from each row's (R, k) nearest far rows
    (distances, indices; −1: none); the fallbacks filled in (``fill=False``: NaN there)."""
    found = idx >= 0  # (R, k)
    n = found.sum(1)
    novelty = np.where(found, dist, 0).sum(1) / np.maximum(n, 1)
    # every neighbour o of j lies >= gap frames from j, so j is one of o's far rows: s_o is set
    s_nb = novelty[np.where(found, idx, 0)]
    reach = np.where(found, np.maximum(s_nb, dist), 0).sum(1) / np.maximum(n, 1)
    novelty, reach = np.where(n > 0, novelty, np.nan), np.where(n > 0, reach, np.nan)
    return (_fill(novelty, offsets), _fill(reach, offsets)) if fill else (novelty, reach)


def far_groups(frame, offsets, gap: int, until: int | None = None):
    """Per (place, frame): its rows, and the place's rows whose frame is at least ``gap``
    (and, with ``until``, less than ``until``) frames away. Lists of index arrays."""
    queries, far = [], []
    for p in range(len(offsets) - 1):
        lo, hi = offsets[p], offsets[p + 1]
        if hi == lo:
            continue
        order = lo + np.argsort(frame[lo:hi], kind="stable")  # the place's rows by frame
        fs = frame[order]
        starts = np.flatnonzero(np.r_[True, fs[1:] != fs[:-1]])
        for a, b in zip(starts, np.r_[starts[1:], len(fs)], strict=True):
            f = fs[a]
            left = [np.searchsorted(fs, f - gap, side="right")]  # frames <= f - gap
            right = [np.searchsorted(fs, f + gap, side="left")]  # frames >= f + gap
            if until is not None:  # ... and within until - 1 frames
                left.insert(0, np.searchsorted(fs, f - until, side="right"))
                right.append(np.searchsorted(fs, f + until, side="left"))
            lo_rows = order[left[0] : left[1]] if until is not None else order[: left[0]]
            hi_rows = order[right[0] : right[1]] if until is not None else order[right[0] :]
            queries.append(order[a:b])
            far.append(np.concatenate([lo_rows, hi_rows]))
    return queries, far


def _bucket(n: int, unit: int) -> int:
    """``n`` rounded up to ``unit`` times a number of three significant bits (1 .. 8, 10, 12,
    14, 16, 20 ...): four padded shapes per octave, under 25 % padding."""
    steps = max(1, -(-int(n) // unit))
    grain = 1 << max(0, steps.bit_length() - 3)  # keep the top three bits
    return unit * grain * -(-steps // grain)


def pairs_by_group(x, queries, far, k, m_chunk=1024, max_bytes=None):
    """(R, k) distances and indices of each row's ``k`` nearest rows among its group's ``far``
    rows (:func:`~placechange_jax.ops.novelty.knn_pairs`): groups sorted by their far rows'
    count, in chunks padded to a few bucketed shapes (one compile each)."""
    r = x.shape[0]
    dist = np.full((r, k), np.inf, np.float32)
    idx = np.full((r, k), -1, np.int64)
    order = sorted((g for g in range(len(queries)) if len(far[g])), key=lambda g: -len(far[g]))
    if not order or r == 0:
        return dist, idx
    f_all = _bucket(max(len(queries[g]) for g in order), 64)
    m_all = _bucket(len(far[order[0]]), m_chunk)
    per = f_all * (4 * x.shape[1] + 4 * min(m_chunk, m_all) + 16 * k) + 5 * m_all
    chunk = min(len(order), 64, per_chunk(per, max_bytes, len(order)))
    rows_dev = jnp.asarray(x)
    for start in range(0, len(order), chunk):
        group = order[start : start + chunk]
        f_max = _bucket(max(len(queries[g]) for g in group), 64)
        m_max = _bucket(max(len(far[g]) for g in group), min(m_chunk, m_all))
        pos = np.full((chunk, f_max), -1, np.int64)
        mem = np.zeros((chunk, m_max), np.int32)
        valid = np.zeros((chunk, m_max), bool)
        for i, g in enumerate(group):
            pos[i, : len(queries[g])] = queries[g]
            mem[i, : len(far[g])], valid[i, : len(far[g])] = far[g], True
        real = pos >= 0
        q = x[np.maximum(pos, 0)] * real[..., None]  # (chunk, f_max, D)
        d, j = knn_pairs(jnp.asarray(q), jnp.asarray(real), rows_dev, jnp.asarray(mem),
                         jnp.asarray(valid), k=k, m_chunk=min(m_chunk, m_max))  # fmt: skip
        dist[pos[real]], idx[pos[real]] = np.asarray(d)[real], np.asarray(j)[real]
    return dist, idx


def _fill(value, offsets) -> np.ndarray:
    """(R,) float32 ``value`` where finite, else its place's median over the finite rows (else
    all places' median, else 0)."""
    out = np.asarray(value, np.float64).copy()
    known = np.isfinite(out)
    overall = float(np.median(out[known])) if known.any() else 0.0
    for p in range(len(offsets) - 1):
        lo, hi = offsets[p], offsets[p + 1]
        have = known[lo:hi]
        if not have.all():
            out[lo:hi][~have] = np.median(out[lo:hi][have]) if have.any() else overall
    return out.astype(np.float32)


def projection(dim: int, out: int = PROJECTION_DIM) -> np.ndarray:
    """The fixed (dim, out) Gaussian projection the coreset selection works in (seed 0)."""
    rng = np.random.default_rng(0)
    return (rng.standard_normal((dim, out)) / np.sqrt(out)).astype(np.float32)


def _kcenter_share(x, mask, counts, *, n_select):
    """One device's places of a coreset chunk (``shard_places`` wants a module-level function)."""
    return kcenter_batch(x, mask, counts, n_select)


def _coresets(descriptors, per_place, coreset, scaling, max_bytes, shard) -> list[np.ndarray]:
    """Each place's k-centre rows (sorted), in padded chunks of places through the kernel
    (:func:`placechange_jax.ops.kcenter_batch` on the scaled rows, deterministic)."""
    n_max = _round_up(max(len(r) for r in per_place))
    counts = np.array([coreset_size(len(r), coreset) for r in per_place], np.int32)
    n_select = _round_up(int(counts.max()), 64)
    proj = projection(descriptors.shape[1])
    dim = proj.shape[1]
    # per place: float32 rows + the kernel's distances; at least one place per chunk
    chunk = min(len(per_place), 64, per_chunk(n_max * (4 * dim + 16), max_bytes, len(per_place)))
    out = []
    for start in range(0, len(per_place), chunk):
        group = per_place[start : start + chunk]
        x = np.zeros((chunk, n_max, dim), np.float32)
        mask = np.zeros((chunk, n_max), bool)
        for i, r in enumerate(group):
            x[i, : len(r)] = scale_descriptors(descriptors[r], scaling) @ proj
            mask[i, : len(r)] = True
        want = np.zeros(chunk, np.int32)
        want[: len(group)] = counts[start : start + len(group)]
        # the chunk's places in one slice per core, each slice's call from its own thread (one
        # place's loop keeps one core busy: its steps are too small to split), or one share per
        # device; the places are independent, so the rows chosen are the one call's
        if shard:
            idx = shard_places(_kcenter_share, (x, mask, want), chunk,
                               static=(("n_select", n_select),))  # fmt: skip
        else:
            idx = thread_place_slices(lambda *a: kcenter_batch(*a, n_select), (x, mask, want),
                                      chunk)  # fmt: skip
        idx = np.asarray(idx)
        for i, r in enumerate(group):
            chosen = idx[i][idx[i] >= 0]
            out.append(r[np.sort(chosen)])
    return out


def _query_places(place: np.ndarray, n_places: int, scope: str, source=None) -> list[np.ndarray]:
    """The places whose memories score each query: its own, or with its map neighbours."""
    if scope == "place":
        return [np.array([p]) for p in place]
    if scope != "neighbours":
        raise ValueError(f"anomaly.scope={scope!r}: expected {' | '.join(SCOPES)}")
    out = []
    for p in place:
        near = np.array([q for q in (p - 1, p, p + 1) if 0 <= q < n_places])
        if source is not None:  # a bank joined from several maps: neighbours of the same map only
            near = near[np.asarray(source)[near] == source[p]]
        out.append(near)
    return out


def memory_scores(
    memory: PlaceMemory,
    x,
    mask,
    place,
    *,
    k: int = 1,
    scope: str = "place",
    scaling: str = "l2",
    source=None,
    m_chunk: int = 1024,
    normalise: str = "none",
    eps: float = 0.05,
    alpha: float = 1.0,
    kp=None,
    sigma: float = 64.0,
) -> np.ndarray:
    """Each query feature's distance to its ``k`` nearest memory rows, as is or normalised by
    those rows' own novelty -> (Q, F) float32. With a learned projection
    (``anomaly.projection=learned``, :mod:`.projection`) both sides are seen through the
    memory's one network first.

    With ``d`` the mean distance to the ``k`` nearest rows ``N(q)`` and ``s_o``, ``r_o`` the
    rows' self-novelty and reach (:func:`self_novelty`), ``s* = mean_{o in N(q)} s_o``:

    * ``none``: ``d`` (bit-identical to the memory before self-novelty existed);
    * ``ratio``: ``d / (s* + eps) ** alpha`` (``alpha = 1``: the plain ratio; ``alpha < 1`` a
      blend that keeps part of ``d``'s own scale);
    * ``diff``: ``d − s*``;
    * ``lof``: LOF (Breunig et al., SIGMOD 2000) with ``s_o`` as ``o``'s k-distance: the
      query's mean reachability distance ``mean_o max(s_o, d(q, o))`` times the rows' mean local
      reachability density ``mean_o 1 / (r_o + eps)``;
    * ``local``: ``d / (u(p) + eps) ** alpha``, ``u(p)`` the self-novelty of the rows the query
      searches *where the feature stands* in the image (a Gaussian of ``sigma`` px over the
      rows' keypoints; :func:`placechange_jax.ops.spatial.local_novelty`): a leaf lands where
      the map's own rows were leaves, a new object where the map showed a steady wall;
    * ``both``: ``d / ((s* + eps) (u(p) + eps)) ** (alpha / 2)``, the geometric mean of the
      two: unstable as a descriptor *and* where it stands.

    Args:
      memory: every place's memory (``normalise != none``: with its self-novelty).
      x: (Q, F, D) the queries' scaled descriptors (0 where padded).
      mask: (Q, F) bool real features.
      place: (Q,) the selected place of each query.
      k: neighbours averaged (``anomaly.k``).
      scope: ``place`` (the selected place's memory) or ``neighbours`` (with the places before
        and after it along the map, so a query near a place boundary sees part of the next
        place; of the same ``source`` map where one is given).
      scaling: the descriptor scaling the queries had (the memory is scaled the same way).
      source: optional (P,) map of each place (a bank joined from several maps).
      m_chunk: memory rows per kernel step.
      normalise: ``none | ratio | diff | lof | local | both`` (``anomaly.normalise``).
      eps: added to the denominators of every form but ``diff`` (distances of unit-norm rows).
      alpha: the exponent of ``ratio``'s, ``local``'s and ``both``'s denominator.
      kp: (Q, F, 2+) the features' keypoints (pixels, x, y first); ``local`` / ``both`` read them.
      sigma: their Gaussian in pixels (``anomaly.sigma``).

    Returns:
      (Q, F) float32 scores, higher = more novel here; +inf for a feature whose query has no
      memory row; 0 where padded.

    Raises:
      ValueError: an unknown ``scope`` or ``normalise``.
      BankError: ``normalise != none`` on a memory without self-novelty (a bank's
        ``memory.npz`` written before it existed).
    """
    if normalise not in NORMALISE:
        raise ValueError(f"anomaly.normalise={normalise!r}: expected {' | '.join(NORMALISE)}")
    if normalise != "none" and memory.novelty is None:
        raise BankError(
            f"anomaly.normalise={normalise} needs each memory row's self-novelty, which this "
            "place memory lacks (a bank's memory.npz written before it existed, or a memory "
            "built without gap=): retrain / rebuild the bank, or use anomaly.normalise=none"
        )
    if normalise not in ("none", "local") and np.isnan(memory.novelty).any():
        raise BankError(
            f"anomaly.normalise={normalise} reads the nearest rows' own self-novelty, but this "
            "memory measured it on a sample of each place's rows (anomaly.novelty_rows, for "
            "normalise=local): rebuild it with anomaly.novelty_rows=null"
        )
    place = np.asarray(place, np.int64).reshape(-1)
    groups = _query_places(place, memory.n_places, scope, source)
    needed = np.unique(np.concatenate(groups)) if groups else np.zeros(0, np.int64)
    # Only the memories the queries read are scaled (float32, as the queries).
    local = memory.take(needed)
    rows = scale_descriptors(local.rows, scaling)
    if memory.projection is not None:  # the learned metric: both sides through the network
        rows = np.asarray(project(memory.projection, rows))
        x = project(memory.projection, x) * jnp.asarray(mask)[..., None]
    idx, valid = _rows_of_queries(local, needed, groups, m_chunk)
    if len(rows) == 0:  # no place has a memory row: nothing is known, every feature is new
        return np.where(np.asarray(mask), np.float32(np.inf), np.float32(0)).astype(np.float32)
    args = (jnp.asarray(x), jnp.asarray(mask), jnp.asarray(rows), jnp.asarray(idx),
            jnp.asarray(valid))  # fmt: skip
    if normalise == "none":
        return np.asarray(knn_distances(*args, k=int(k), m_chunk=m_chunk))
    if normalise == "local":  # no neighbour's own novelty: the plain distance over u(p)
        d = knn_distances(*args, k=int(k), m_chunk=m_chunk)
        u = _local_novelty(local, kp, mask, idx, valid, sigma, normalise)
        out = jnp.where(jnp.asarray(mask), d / (u + eps) ** alpha, 0.0)
        return np.asarray(out, np.float32)
    dist, near = knn_pairs(*args, k=int(k), m_chunk=m_chunk)
    u = (
        _local_novelty(local, kp, mask, idx, valid, sigma, normalise)
        if normalise == "both"
        else None
    )
    out = normalised(dist, near, jnp.asarray(local.novelty), jnp.asarray(local.reach),
                     jnp.asarray(mask), normalise=normalise, eps=eps, alpha=alpha, local=u)  # fmt: skip
    return np.asarray(out)


def _local_novelty(local: PlaceMemory, kp, mask, idx, valid, sigma: float, normalise: str):
    """``u(p)`` of every query feature (``anomaly.normalise=local | both``), cells of
    ``sigma / 2``."""
    if kp is None:
        raise ConfigError(
            f"anomaly.normalise={normalise} needs the query features' keypoints, which the caller "
            "did not pass (anomaly_scores(..., kp=batch.xy))"
        )
    if local.keypoints is None:
        raise BankError(
            f"anomaly.normalise={normalise} needs each memory row's keypoint, which this place "
            "memory lacks (a bank built with another anomaly.normalise): retrain the bank with "
            f"anomaly.normalise={normalise}, or choose another"
        )
    q_kp = np.asarray(kp, np.float32)[..., :2]
    cell = float(sigma) / 2
    shape = grid_shape(q_kp, local.keypoints, cell=cell)
    weight = np.where(valid, _sample_weights(local)[idx], np.float32(0))
    return local_novelty(jnp.asarray(q_kp), jnp.asarray(mask), jnp.asarray(local.keypoints[:, :2]),
                         jnp.asarray(local.novelty), jnp.asarray(idx), jnp.asarray(weight),
                         cell=cell, shape=shape, sigma=float(sigma))  # fmt: skip


def _sample_weights(memory: PlaceMemory) -> np.ndarray:
    """(R,) float32 each row's weight in ``u(p)``: 0 where its self-novelty was not measured
    (NaN: ``anomaly.novelty_rows``), else its place's rows over its measured rows (exactly 1
    where every row was measured), so the weighted sums estimate the full ones."""
    measured = np.isfinite(memory.novelty)
    sizes = memory.sizes()
    place = np.repeat(np.arange(len(sizes)), sizes)
    counts = np.bincount(place, weights=measured, minlength=len(sizes))
    rate = sizes / np.maximum(counts, 1)
    return np.where(measured, rate[place], 0).astype(np.float32)


def _rows_of_queries(local: PlaceMemory, needed, groups, m_chunk):
    """(Q, M) int32 rows of ``local`` each query searches, and their (Q, M) mask."""
    where = {int(p): i for i, p in enumerate(needed)}
    parts = [
        np.concatenate([np.arange(local.offsets[where[int(p)]], local.offsets[where[int(p)] + 1])
                        for p in g])
        for g in groups
    ]  # fmt: skip
    width = _round_up(max((len(r) for r in parts), default=1), m_chunk)
    idx = np.zeros((len(parts), width), np.int32)
    valid = np.zeros((len(parts), width), bool)
    for i, r in enumerate(parts):
        idx[i, : len(r)], valid[i, : len(r)] = r, True
    return idx, valid


@functools.partial(jax.jit, static_argnames=("normalise",))
def normalised(dist, near, novelty, reach, mask, *, normalise: str, eps, alpha=1.0, local=None):
    """The normalised scores of :func:`memory_scores` from the k nearest (distance, row) pairs.

    Args:
      dist: (Q, F, k) distances to the nearest rows, ascending (+inf: no row).
      near: (Q, F, k) int32 their rows (−1: none).
      novelty, reach: (R,) the rows' self-novelty and reach.
      mask: (Q, F) bool real features.
      normalise: ``ratio | diff | lof | both`` (static).
      eps, alpha: as in :func:`memory_scores`.
      local: (Q, F) ``both``'s local self-novelty ``u(p)`` (:func:`_local_novelty`).

    Returns:
      (Q, F) float32: +inf where a real feature has no row, 0 where padded.
    """
    found = near >= 0  # (Q, F, k)
    n = found.sum(-1)
    row = jnp.where(found, near, 0)

    def mean(v):  # over the found neighbours
        return jnp.where(found, v, 0.0).sum(-1) / jnp.maximum(n, 1).astype(jnp.float32)

    s = novelty[row]  # (Q, F, k) the neighbours' self-novelty
    if normalise == "ratio":
        out = mean(dist) / (mean(s) + eps) ** alpha
    elif normalise == "both":
        out = mean(dist) / ((mean(s) + eps) * (local + eps)) ** (alpha / 2)
    elif normalise == "diff":
        out = mean(dist) - mean(s)
    else:  # lof: reach-dist_k(q, o) = max(k-distance(o), d(q, o)), k-distance(o) := s_o
        out = mean(jnp.maximum(s, dist)) * mean(1.0 / (reach[row] + eps))
    out = jnp.where(n > 0, out, jnp.inf)
    return jnp.where(mask, out, 0.0).astype(jnp.float32)
