"""The geometry-verified place memory: "seen *here*", not only "seen in this place" (issue 30 §2).

``anomaly.geometry=homography|fundamental`` scores a query feature by its distance to the nearest
memory row that the camera's motion puts at the feature, with only the bank's memory (rows,
their keypoints and map frame ids; no map images or features). Per query,
:func:`geometric_memory_scores` matches its features with the memory rows of each frame of its
selected place, fits one model per (query, frame) pair by batched RANSAC and measures ``near``
(the nearest row placed at the feature) and ``plain`` (the nearest row at all); a query with no
ok model falls back to ``plain`` and is counted (docs/design.md §7, "Geometry"). A moved
object's parts match rows elsewhere in the place (small ``plain``) but no row at its new
position (large ``near``); a static feature has its own row placed at it.
"""

from __future__ import annotations

import functools
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import BankError, ConfigError
from placechange_jax.ops.geometry import geometric_distances
from placechange_jax.ops.matching import mutual_nn_batch
from placechange_jax.ops.ransac import MODELS, matched_points, ransac
from placechange_jax.predictors.memory import PlaceMemory, _query_places, _rows_of_queries
from placechange_jax.predictors.scaling import scale_descriptors

__all__ = ["GeometricScores", "geometric_memory_scores", "query_frames"]

log = logging.getLogger(__name__)

_ROW_MULTIPLE = 128  # a frame's rows are padded to a multiple of this (few compiled shapes)


class GeometricScores(NamedTuple):
    """The geometry-verified memory's scores of a query batch."""

    scores: np.ndarray  # (Q, F) float32, higher = more novel here; 0 where padded
    n_fallback: int  # queries with no ok model (scored by the plain distance alone)
    ok: np.ndarray  # (Q, K) bool which (query, frame) fits were ok
    frames: np.ndarray  # (Q, K) int32 the map frame of each fit (−1: padding)


def query_frames(memory: PlaceMemory, idx: np.ndarray, valid: np.ndarray):
    """Each query's map frames and, per frame, its memory rows, padded: every frame that left
    a row among the rows the query searches (its selected place's; with
    ``anomaly.scope=neighbours`` the neighbouring places' too).

    Args:
      memory: the memory ``idx`` indexes (with ``frame``).
      idx, valid: (Q, M) the rows each query searches and their mask.

    Returns:
      ``frames`` (Q, K) int32 (−1: padding), ``rows`` (Q, K, N) int32 rows of each frame
      (0 where padded) and ``rows_mask`` (Q, K, N) bool; ``N`` a multiple of 128.
    """
    per_query = []
    for r in (i[v] for i, v in zip(idx, valid, strict=True)):
        f = memory.frame[r]
        per_query.append([(int(u), r[f == u]) for u in np.unique(f)])
    k = max(1, max((len(p) for p in per_query), default=1))
    most = max((len(rr) for p in per_query for _, rr in p), default=1)
    n = max(_ROW_MULTIPLE, -(-most // _ROW_MULTIPLE) * _ROW_MULTIPLE)
    frames = np.full((len(per_query), k), -1, np.int32)
    rows = np.zeros((len(per_query), k, n), np.int32)
    rows_mask = np.zeros((len(per_query), k, n), bool)
    for i, p in enumerate(per_query):
        for j, (u, rr) in enumerate(p):
            frames[i, j], rows[i, j, : len(rr)], rows_mask[i, j, : len(rr)] = u, rr, True
    return frames, rows, rows_mask


@functools.partial(jax.jit, static_argnames=("kind", "hypotheses", "ratio", "chunk", "batch_size"))
def _fit_models(keys, x, mask, kp, rows, rows_mask, memory, memory_kp, threshold, min_inliers,
                *, kind, hypotheses, ratio, chunk, batch_size):  # fmt: skip
    """Per query, one model from each of its frames to it: (Q, K, 3, 3) models, (Q, K) ok.

    Mutual nearest neighbours between each frame's memory rows and the query's features
    (:func:`placechange_jax.ops.mutual_nn_batch`, scaled descriptors), then one batched RANSAC
    (:func:`placechange_jax.ops.ransac.ransac`) over all (query, frame) pairs, padded: a model
    per pair from the map frame to the query (``x_q ~ H x_r`` or ``x_qᵀ F x_r = 0``), query
    ``i`` drawing from its own key (``keys[i]``: the caller's ``fold_in(key, index[i])``).
    """

    def one(a):  # one query's K pairs, vmapped inside ransac
        key, xq, qm, qkp, fr, fm = a  # (F, D), (F,), (F, 2), (K, N), (K, N)
        k = fr.shape[0]
        b = jnp.take(memory, fr, axis=0)  # (K, N, D) the frames' rows
        xb = jnp.broadcast_to(xq, (k,) + xq.shape)
        # each frame row's mutual nearest query feature (K, N), −1: none
        match = mutual_nn_batch(b, xb, fm, jnp.broadcast_to(qm, (k,) + qm.shape), ratio=ratio)
        src, dst, valid = matched_points(jnp.take(memory_kp, fr, axis=0),
                                         jnp.broadcast_to(qkp, (k,) + qkp.shape), match)  # fmt: skip
        fit = ransac(key, src, dst, valid, model=kind, threshold=threshold,
                     hypotheses=hypotheses, min_inliers=min_inliers, chunk=chunk)  # fmt: skip
        return fit.model, fit.ok

    xs = (keys, x, mask, kp, rows, rows_mask)
    return jax.lax.map(one, xs, batch_size=max(1, min(batch_size, x.shape[0])))


def _check_inputs(memory: PlaceMemory, kp, *, kind: str, k: int, normalise: str) -> None:
    """The settings and inputs the geometry-verified memory needs, each refusal one line."""
    if kind not in MODELS:
        raise ConfigError(f"anomaly.geometry={kind!r}: expected none | {' | '.join(MODELS)}")
    projection = "none" if memory.projection is None else "learned"
    for setting, value, want in (("anomaly.k", int(k), 1), ("anomaly.normalise", normalise, "none"),
                                 ("anomaly.projection", projection, "none")):  # fmt: skip
        if value != want:
            raise ConfigError(
                f"anomaly.geometry={kind} is not combined with {setting}={value}: set {setting}="
                f"{want} or anomaly.geometry=none"
            )
    if kp is None:
        raise ConfigError(
            f"anomaly.geometry={kind} needs the query features' keypoints, which the caller did "
            "not pass (anomaly_scores(..., kp=batch.xy))"
        )
    if memory.frame is None or memory.keypoints is None:
        raise BankError(
            f"anomaly.geometry={kind} needs each memory row's map frame and keypoint, which this "
            "place memory lacks (a bank built with anomaly.geometry=none): rebuild the bank with "
            "anomaly.geometry set, or use anomaly.geometry=none"
        )


def geometric_memory_scores(
    memory: PlaceMemory,
    x,
    mask,
    kp,
    place,
    *,
    kind: str,
    radius: float,
    scaling: str = "l2",
    k: int = 1,
    scope: str = "place",
    source=None,
    normalise: str = "none",
    weight: float = 1.0,
    key: jax.Array | None = None,
    index=None,
    hypotheses: int = 500,
    threshold: float = 4.0,
    min_inliers: int = 15,
    ratio: float | None = None,
    chunk: int = 64,
    batch_size: int = 1,
    m_chunk: int = 1024,
) -> GeometricScores:
    """The geometry-verified memory distance of every query feature (``anomaly.geometry``).

    Per query: its frames (:func:`query_frames`), one model per (query, frame) pair
    (:func:`_fit_models`), then :func:`placechange_jax.ops.geometry.geometric_distances` with
    those models: ``near`` (the nearest row whose keypoint its frame's model maps within
    ``radius`` px of the feature, or whose epipolar line passes that near) and ``plain`` (the
    nearest row at all). A feature with no row placed at it scores ``plain`` (the plain memory,
    ``k = 1``); a query none of whose pairs gives an ok model falls back entirely and is counted.

    Args:
      memory: every place's memory, with each row's ``frame`` and ``keypoints`` (a bank built
        with ``anomaly.geometry`` set).
      x: (Q, F, D) the queries' scaled descriptors (0 where padded).
      mask: (Q, F) bool real features.
      kp: (Q, F, 2+) the features' keypoints in the query image (pixels; x, y first).
      place: (Q,) each query's selected place.
      kind: ``homography`` or ``fundamental`` (``anomaly.geometry``).
      radius: pixels (``anomaly.radius``).
      scaling: the descriptor scaling of ``x`` (the memory's rows are scaled alike).
      k: ``anomaly.k``; only 1 (the geometry scores the nearest placed row).
      scope: ``place`` or ``neighbours`` (``anomaly.scope``: which places' frames are fitted).
      source: optional (P,) map of each place (a bank joined from several maps).
      normalise: ``anomaly.normalise``; only ``none``.
      weight: the score is ``plain + weight · (near − plain)`` where a row is placed at the
        feature (1: ``near`` itself; city 100's pilot preferred 0.25, docs/notes/geometry-memory.md).
      key: the RANSAC key (None: ``jax.random.key(0)``); query ``i`` draws from
        ``fold_in(key, index[i])``, pair ``j`` of it from ``fold_in(that, j)``.
      index: (Q,) each query's index for its key (None: ``0 .. Q − 1``), so a query scores the
        same in any batch.
      hypotheses, threshold, min_inliers, chunk: :func:`~placechange_jax.ops.ransac.ransac`'s
        (threshold in pixels on the transfer / Sampson error).
      ratio: Lowe's ratio for the mutual matches (None: mutual nearest neighbours alone).
      batch_size: queries fitted together (memory ~ batch_size × K × chunk × N).
      m_chunk: memory rows per distance-kernel step.

    Returns:
      :class:`GeometricScores`: ``scores`` (Q, F) float32 (+inf for a feature whose query has
      no memory row, 0 where padded), ``n_fallback``, and the fits' ``ok`` and ``frames``.

    Raises:
      ConfigError: an unknown ``kind``, ``k != 1``, ``normalise != none`` or a learned
        projection (not combined with the geometry).
      BankError: a memory without rows' frames / keypoints.
    """
    _check_inputs(memory, kp, kind=kind, k=k, normalise=normalise)
    mask = np.asarray(mask, bool)
    q_, f_ = mask.shape
    place = np.asarray(place, np.int64).reshape(-1)
    groups = _query_places(place, memory.n_places, scope, source)
    needed = np.unique(np.concatenate(groups)) if groups else np.zeros(0, np.int64)
    local = memory.take(needed)
    if q_ == 0 or len(local.rows) == 0:
        empty = np.zeros((q_, 1), np.int32)
        out = np.where(mask, np.float32(np.inf), np.float32(0)).astype(np.float32)
        return GeometricScores(out, int(q_), empty > 0, empty - 1)
    rows = jnp.asarray(scale_descriptors(local.rows, scaling), jnp.float32)
    memory_kp = jnp.asarray(local.keypoints[:, :2], jnp.float32)
    idx, valid = _rows_of_queries(local, needed, groups, m_chunk)
    frames, frame_rows, frame_mask = query_frames(local, idx, valid)
    key = jax.random.key(0) if key is None else key
    index = np.arange(q_) if index is None else np.asarray(index, np.int64)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.asarray(index, jnp.int32))
    x = jnp.asarray(x, jnp.float32)
    q_kp = jnp.asarray(np.asarray(kp, np.float32)[..., :2])
    models, ok = _fit_models(keys, x, jnp.asarray(mask), q_kp, jnp.asarray(frame_rows),
                             jnp.asarray(frame_mask), rows, memory_kp, float(threshold),
                             int(min_inliers), kind=kind, hypotheses=int(hypotheses),
                             ratio=ratio, chunk=int(chunk), batch_size=int(batch_size))  # fmt: skip
    ok = np.asarray(ok) & (frames >= 0)
    near, plain = geometric_distances(
        x, q_kp, jnp.asarray(mask), rows, memory_kp, jnp.asarray(local.frame, jnp.int32),
        jnp.asarray(idx), jnp.asarray(valid), models, jnp.asarray(np.maximum(frames, 0)),
        jnp.asarray(ok), kind=kind, radius=float(radius), m_chunk=m_chunk,
    )  # fmt: skip
    near, plain = np.asarray(near), np.asarray(plain)
    placed = np.isfinite(near)
    near = np.where(placed, near, plain)  # no row placed at it: the plain distance
    if weight != 1:  # a blend: part of the plain distance's scale, part of "seen here"
        with np.errstate(invalid="ignore"):  # inf − inf where the place has no row at all
            near = np.where(np.isfinite(plain), plain + np.float32(weight) * (near - plain), plain)
    scores = np.where(mask, near, 0).astype(np.float32)
    fallback = ~ok.any(1)
    n_fallback = int(fallback.sum())
    log.info("anomaly.geometry=%s radius %g: %d of %d queries had no ok model (plain distance); "
             "%.1f %% of the others' features had a row placed at them", kind, radius,
             n_fallback, q_, 100 * _placed_share(placed, mask, ~fallback))  # fmt: skip
    return GeometricScores(scores, n_fallback, ok, frames)


def _placed_share(placed: np.ndarray, mask: np.ndarray, queries: np.ndarray) -> float:
    """Share of the real features of ``queries`` with some row placed at them."""
    m = mask & queries[:, None]
    return float((placed & m).sum() / max(1, m.sum()))
