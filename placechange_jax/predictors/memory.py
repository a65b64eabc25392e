"""Each place's memory of its own features: a change scorer with no training (docs/design.md §7).

A place's memory is the SIFT rows of its map frames as extracted (uint8), or a greedy k-centre
coreset of them (``anomaly.coreset``: the share kept; :func:`placechange_jax.ops.kcenter_batch`
on the scaled rows, deterministic). A query feature's change score is its mean Euclidean
distance, after the descriptor scaling, to the ``anomaly.k`` nearest rows of the selected
place's memory (``anomaly.projection=learned``: between rows seen through one learned network,
:mod:`.projection`); ``anomaly.scope=neighbours`` adds the places just before and after it along the
map (a query near a place boundary sees part of the next place). A feature with no near
neighbour is new there: a change, or an unstable feature the nuisance filter exists to remove.

:class:`PlaceMemory` is CSR over places (rows, offsets): what the bank stores and slices like
the predictors' params; :func:`build_memory` makes it, :func:`memory_scores` scores with it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from placechange_jax.names import SCOPES
from placechange_jax.ops.memory import kcenter_batch, knn_distances
from placechange_jax.predictors.projection import project
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.predictors.sets import rows_by_place
from placechange_jax.runtime.budget import per_chunk

__all__ = ["SCOPES", "PlaceMemory", "build_memory", "coreset_size", "memory_scores"]

_ROW_MULTIPLE = 256  # padded sizes (memory rows per place or query) round up to this: few shapes
# k-centre selection runs on a fixed random projection of the scaled rows to this many dimensions
# (PatchCore's speed-up: the greedy loop is memory-bound, 4x less to read per step at 128 -> 32).
PROJECTION_DIM = 32


class PlaceMemory(NamedTuple):
    """Every place's memory: place ``p`` owns ``rows[offsets[p]:offsets[p + 1]]``."""

    rows: np.ndarray  # (R, D) uint8 descriptors, as extracted
    offsets: np.ndarray  # (P + 1,) int64
    # anomaly.projection=learned: the shared metric's params (predictors.projection); None = the
    # scaled descriptors' own Euclidean distance
    projection: dict[str, np.ndarray] | None = None

    @property
    def n_places(self) -> int:
        return int(self.offsets.shape[0] - 1)

    def sizes(self) -> np.ndarray:
        """(P,) rows per place."""
        return np.diff(self.offsets)

    def nbytes(self) -> int:
        extra = sum(v.nbytes for v in (self.projection or {}).values())
        return int(self.rows.nbytes + self.offsets.nbytes + extra)

    def take(self, ids) -> PlaceMemory:
        """The memory of places ``ids`` (in that order)."""
        ids = np.asarray(ids, np.int64)
        parts = [np.arange(self.offsets[i], self.offsets[i + 1]) for i in ids]
        rows = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        sizes = self.sizes()[ids]
        return PlaceMemory(
            self.rows[rows], np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
            self.projection,
        )  # fmt: skip

    def concat(self, other: PlaceMemory) -> PlaceMemory:
        """This memory's places, then ``other``'s (this one's rows stay bit-identical).

        The rows are raw descriptors, so one metric scores them all: this memory's projection
        (a learned one is a property of the bank, not of a place).
        """
        offsets = np.concatenate([self.offsets, self.offsets[-1] + other.offsets[1:]])
        return PlaceMemory(np.concatenate([self.rows, other.rows]), offsets.astype(np.int64),
                           self.projection)  # fmt: skip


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
) -> PlaceMemory:
    """Every place's memory from its map frames' SIFT rows (CSR ``descriptors``/``offsets``).

    With ``coreset < 1`` each place keeps :func:`coreset_size` rows chosen by greedy k-centre
    selection on the scaled rows seen through :func:`projection` (first centre its first row;
    then the row farthest from the chosen ones; ties to the lower index), in their frame order. Places go through the kernel in
    chunks of one padded shape (one compile), as many per chunk as ``max_bytes`` allows.
    """
    per_place = rows_by_place(np.asarray(offsets), np.asarray(place_of_frame), n_places)
    if coreset < 1:
        per_place = _coresets(descriptors, per_place, coreset, scaling, max_bytes)
    sizes = np.array([len(r) for r in per_place], np.int64)
    rows = np.concatenate(per_place) if per_place else np.zeros(0, np.int64)
    out = np.asarray(descriptors[rows])
    return PlaceMemory(out.astype(np.uint8), np.concatenate([[0], np.cumsum(sizes)]))


def projection(dim: int, out: int = PROJECTION_DIM) -> np.ndarray:
    """The fixed (dim, out) Gaussian projection the coreset selection works in (seed 0)."""
    rng = np.random.default_rng(0)
    return (rng.standard_normal((dim, out)) / np.sqrt(out)).astype(np.float32)


def _coresets(descriptors, per_place, coreset, scaling, max_bytes) -> list[np.ndarray]:
    """Each place's k-centre rows (sorted), in padded chunks of places through the kernel."""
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
        idx = np.asarray(kcenter_batch(jnp.asarray(x), jnp.asarray(mask), jnp.asarray(want),
                                       n_select))  # fmt: skip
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
) -> np.ndarray:
    """Each query feature's mean distance to its ``k`` nearest memory rows -> (Q, F) float32.

    Args:
      memory: every place's memory.
      x: (Q, F, D) the queries' scaled descriptors (0 where padded).
      mask: (Q, F) bool real features.
      place: (Q,) the selected place of each query.
      k: neighbours averaged (``anomaly.k``).
      scope: ``place`` (the selected place's memory) or ``neighbours`` (with the places before
        and after it along the map; of the same ``source`` map where one is given).
      scaling: the descriptor scaling the queries had (the memory is scaled the same way).
      source: optional (P,) map of each place (a bank joined from several maps).
      m_chunk: memory rows per kernel step.

    Returns:
      (Q, F) float32 scores, higher = farther from everything the place remembers; 0 where
      padded.
    """
    place = np.asarray(place, np.int64).reshape(-1)
    groups = _query_places(place, memory.n_places, scope, source)
    needed = np.unique(np.concatenate(groups)) if groups else np.zeros(0, np.int64)
    # Only the memories the queries read are scaled (float32, as the queries).
    local = memory.take(needed)
    rows = scale_descriptors(local.rows, scaling)
    if memory.projection is not None:  # the learned metric: both sides through the network
        rows = np.asarray(project(memory.projection, rows))
        x = project(memory.projection, x) * jnp.asarray(mask)[..., None]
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
    if len(rows) == 0:  # no place has a memory row: nothing is known, every feature is new
        return np.where(np.asarray(mask), np.float32(np.inf), np.float32(0)).astype(np.float32)
    d = knn_distances(jnp.asarray(x), jnp.asarray(mask), jnp.asarray(rows), jnp.asarray(idx),
                      jnp.asarray(valid), k=int(k), m_chunk=m_chunk)  # fmt: skip
    return np.asarray(d)
