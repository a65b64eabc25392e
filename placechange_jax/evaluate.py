"""Evaluation (DESIGN.md §3): place selection, nuisance filter and the rank metric.

Queries are batched: ``Q`` queries padded to ``F`` features and ``B`` change boxes, with masks.

Tie-breaking (both documented here and used identically by the tests' plain-loop references):

* :func:`nuisance_keep` drops features in the order *score descending, then higher feature index
  first*, i.e. among equal nuisance scores the **lower index is kept**.
* :func:`query_ranks` orders surviving features by *anomaly score descending, then lower feature
  index first*. NaN scores are not supported.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.config import ConfigError

__all__ = ["n_drop", "nuisance_keep", "query_ranks", "rank_metrics", "select_places"]


# ----------------------------------------------------------------------------------------------
# Nuisance filter.


def _keep_one(scores, valid, tn):
    """One query: (F,), (F,) bool, scalar -> (F,) bool keep mask."""
    f = scores.shape[0]
    idx = jnp.arange(f)
    n = valid.sum()
    # ceil(tn/100 * n), computed as ceil(tn * n / 100) so that e.g. tn=30, n=10 gives exactly 3.
    n_drop = jnp.ceil(tn * n.astype(jnp.float32) / 100.0).astype(jnp.int32)
    # Drop order: valid first, score descending, higher index first (lexsort: last key primary).
    order = jnp.lexsort((-idx, -scores, ~valid))  # (F,)
    pos = jnp.zeros(f, jnp.int32).at[order].set(jnp.arange(f, dtype=jnp.int32))  # inverse perm
    return valid & (pos >= n_drop)


@jax.jit
def _keep_batched(scores, valid, tn):
    """(Q, F) float, (Q, F) bool, scalar -> (Q, F) bool."""
    return jax.vmap(_keep_one, in_axes=(0, 0, None))(scores, valid, tn)


def nuisance_keep(scores, n_valid_or_mask, tn: float) -> jax.Array:
    """Keeps all but the top ``ceil(tn/100 * n)`` of a query's ``n`` valid features.

    Higher score = more nuisance. Among equal scores the lower feature index is kept (the higher
    index is dropped first). ``tn = 0`` keeps every valid feature; padded features are never kept.

    Args:
      scores: (F,) or (Q, F) nuisance scores.
      n_valid_or_mask: number of valid (leading) features -- an int, or (Q,) ints for a batch --
        or a bool mask with the shape of ``scores``.
      tn: ``Tn`` in percent, in ``[0, 100)`` (a traced scalar is accepted, unchecked).

    Returns:
      bool mask with the shape of ``scores``.
    """
    if isinstance(tn, int | float | np.number) and not 0 <= float(tn) < 100:
        raise ConfigError(f"nuisance.tn={tn!r}: Tn is a percentage in [0, 100)")
    scores = jnp.asarray(scores, jnp.float32)
    single = scores.ndim == 1
    if scores.ndim not in (1, 2):
        raise ValueError(f"scores: expected (F,) or (Q, F), got shape {scores.shape}")
    s2 = scores[None] if single else scores  # (Q, F)
    m = jnp.asarray(n_valid_or_mask)
    if m.dtype == jnp.bool_:
        if m.shape != scores.shape:
            raise ValueError(f"mask: expected shape {scores.shape} like scores, got {m.shape}")
        valid = m[None] if single else m
    else:
        counts = jnp.broadcast_to(m, s2.shape[:1]) if m.ndim == 0 else m
        if counts.shape != s2.shape[:1]:
            raise ValueError(f"n_valid: expected a scalar or shape {s2.shape[:1]}, got {m.shape}")
        valid = jnp.arange(s2.shape[1])[None, :] < counts[:, None]  # (Q, F)
    keep = _keep_batched(s2, valid, jnp.asarray(tn, jnp.float32))
    return keep[0] if single else keep


# ----------------------------------------------------------------------------------------------
# Rank metric.


def _rank_one(scores, keep, xy, boxes, box_mask):
    """One query. (F,), (F,) bool, (F, 2), (B, 4), (B,) bool -> rank, miss, n_kept."""
    f = scores.shape[0]
    idx = jnp.arange(f)
    x, y = xy[:, 0:1], xy[:, 1:2]  # (F, 1)
    x0, y0, x1, y1 = (boxes[None, :, c] for c in range(4))  # (1, B) each
    inside = (x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1) & box_mask[None, :]  # (F, B)
    hit = keep & inside.any(-1)  # (F,) surviving features inside a box
    n_kept = keep.sum().astype(jnp.int32)
    # The first hit in (score desc, index asc) order: the best hit score, then its lowest index.
    s_hit = jnp.max(jnp.where(hit, scores, -jnp.inf))
    h = jnp.argmax(hit & (scores == s_hit))  # first index with that score
    # Its 1-based position among the survivors = 1 + survivors ordered before it.
    before = keep & ((scores > s_hit) | ((scores == s_hit) & (idx < h)))
    miss = ~hit.any()
    rank = jnp.where(miss, n_kept + 1, before.sum().astype(jnp.int32) + 1)
    return rank.astype(jnp.int32), miss, n_kept


@jax.jit
def _ranks_batched(scores, keep, xy, boxes, box_mask):
    return jax.vmap(_rank_one)(scores, keep, xy, boxes, box_mask)


def query_ranks(anomaly_scores, keep, kp_xy, boxes, box_mask):
    """Rank of the first change feature of each query.

    Surviving features (``keep``) are sorted by anomaly score descending (ties: lower feature index
    first); the rank is the 1-based position of the first feature whose keypoint lies in any
    valid box (inclusive: ``x0 <= x <= x1`` and ``y0 <= y <= y1``). Without such a feature the
    rank is ``n_kept + 1`` and the query is a miss. Computed in O(F * B) per query (no sort).

    Args:
      anomaly_scores: (Q, F) scores (higher = more likely a change).
      keep: (Q, F) bool surviving features (False for padding).
      kp_xy: (Q, F, 2) keypoint ``x, y`` in pixels.
      boxes: (Q, B, 4) change boxes ``x0, y0, x1, y1``.
      box_mask: (Q, B) bool valid boxes.

    Returns:
      ``rank`` (Q,) int32, ``miss`` (Q,) bool, ``n_kept`` (Q,) int32.
    """
    scores = jnp.asarray(anomaly_scores, jnp.float32)
    keep = jnp.asarray(keep, bool)
    kp_xy = jnp.asarray(kp_xy, jnp.float32)
    boxes = jnp.asarray(boxes, jnp.float32)
    box_mask = jnp.asarray(box_mask, bool)
    if scores.ndim != 2:
        raise ValueError(f"anomaly_scores: expected (Q, F), got shape {scores.shape}")
    q, f = scores.shape
    expect = {
        "keep": (keep, (q, f)),
        "kp_xy": (kp_xy, (q, f, 2)),
        "boxes": (boxes, (q, boxes.shape[1] if boxes.ndim == 3 else -1, 4)),
        "box_mask": (box_mask, (q, boxes.shape[1] if boxes.ndim == 3 else -1)),
    }
    for name, (arr, shape) in expect.items():
        if arr.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return _ranks_batched(scores, keep, kp_xy, boxes, box_mask)


def rank_metrics(rank, miss, n_kept) -> dict:
    """Summary of per-query ranks; plain Python numbers (JSON-ready).

    ``mean_normalized_rank`` is the mean of ``rank / (n_kept + 1)``: in ``(0, 1]``, 1 for a miss.
    ``recall@k`` is the fraction of queries with ``rank <= k`` that are not misses.
    """
    rank = np.asarray(rank, np.float64).reshape(-1)
    miss = np.asarray(miss, bool).reshape(-1)
    n_kept = np.asarray(n_kept, np.float64).reshape(-1)
    if not rank.shape == miss.shape == n_kept.shape:
        raise ValueError(
            f"rank/miss/n_kept: shapes differ {rank.shape} {miss.shape} {n_kept.shape}"
        )
    if rank.size == 0:
        raise ValueError("rank_metrics: no queries to summarise (0 ranks given)")
    found = ~miss
    out = {
        "n_queries": int(rank.size),
        "mean_rank": float(rank.mean()),
        "median_rank": float(np.median(rank)),
        "misses": int(miss.sum()),
        "mean_normalized_rank": float(np.mean(rank / (n_kept + 1.0))),
    }
    for k in (1, 10, 100):
        out[f"recall@{k}"] = float(np.mean(found & (rank <= k)))
    return out


# ----------------------------------------------------------------------------------------------
# Place selection.


@functools.partial(jax.jit, static_argnames=("q",))
def _random_places(key, n_places, *, q):
    return jax.random.randint(key, (q,), 0, n_places)


def select_places(ref_frames, place_of_frame, n_places: int, mode: str, seed: int) -> np.ndarray:
    """The place whose classifiers score each query -> (Q,) int64.

    Args:
      ref_frames: (Q,) map frame index of each query's reference.
      place_of_frame: (N,) place id of each map frame.
      n_places: number of places K.
      mode: ``"pose"`` (the place holding the reference frame) or ``"random"`` (a seeded uniformly
        random place per query; the same ``seed`` gives the same places).
      seed: random seed for ``"random"``.
    """
    ref = np.asarray(ref_frames).reshape(-1)
    place = np.asarray(place_of_frame).reshape(-1)
    if int(n_places) < 1:
        raise ValueError(f"n_places={n_places}: need at least one place")
    if mode == "pose":
        if ref.size and (
            not np.issubdtype(ref.dtype, np.integer) or ref.min() < 0 or ref.max() >= place.size
        ):
            bad = ref[(ref < 0) | (ref >= place.size)] if ref.dtype.kind in "iu" else ref
            raise IndexError(
                f"ref_frames: reference frames must be map frame ids in [0, {place.size}); "
                f"got {bad[:5].tolist()}"
            )
        return place[ref].astype(np.int64)
    if mode == "random":
        if ref.size == 0:
            return np.zeros((0,), np.int64)
        key = jax.random.PRNGKey(int(seed))
        return np.asarray(_random_places(key, int(n_places), q=int(ref.size))).astype(np.int64)
    raise ConfigError(f"selection.name={mode!r}: expected pose | random")


def n_drop(n: int, tn: float) -> int:
    """Host-side ``ceil(tn/100 * n)`` as :func:`nuisance_keep` computes it (for reports)."""
    return int(math.ceil(tn * n / 100.0))
