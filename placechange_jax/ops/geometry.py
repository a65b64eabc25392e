"""Position-aware place-memory distances: "seen here", not only "seen anywhere" (issue 30 §2).

:func:`geometric_distances` scores every query feature twice against its place's memory rows:
``plain``, the Euclidean distance to the nearest valid row (:func:`.memory.knn_distances` with
``k = 1``), and ``near``, the distance to the nearest valid row *that the geometry puts at the
feature*. Each memory row carries its keypoint and the map frame it came from; each query
carries up to ``K`` models from map frames to the query image (the :func:`.ransac.ransac` fits
to its reference frame, or to several of the place's frames) with an ok mask. A row counts when
its frame's ok model maps its keypoint within ``radius`` px of the feature (homography) or its
epipolar line passes that near (fundamental matrix); a feature with no counting row gets +inf
and the caller falls back (docs/design.md §7, Geometry). :func:`geometric_distances` states the
exact rules, the choice among a frame's models and the compute.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..errors import ConfigError
from .memory import _check_ndim, _check_shape, _check_static_int
from .ransac import MODELS

__all__ = ["GeometricDistances", "geometric_distances"]

_F32 = jnp.float32


class GeometricDistances(NamedTuple):
    """(Q, F) float32 each: nearest row placed at the feature by the model, and nearest row."""

    near: jax.Array
    plain: jax.Array


def _placed(kp_f, kp_r, model_r, kind: str, radius) -> jax.Array:
    """(F, c) whether each row's keypoint, through its frame's model, lands at each feature.

    Args:
      kp_f: (F, 2) the query's keypoints.
      kp_r: (c, 2) the rows' keypoints in their own frames.
      model_r: (c, 3, 3) each row's model (its frame -> the query).
    """
    xr = jnp.concatenate([kp_r, jnp.ones_like(kp_r[:, :1])], 1)  # (c, 3)
    p = (model_r @ xr[:, :, None])[..., 0]  # (c, 3)
    if kind == "homography":
        w = jnp.where(jnp.abs(p[:, 2]) > 1e-12, p[:, 2], jnp.nan)  # at infinity: never placed
        u, v = p[:, 0] / w, p[:, 1] / w  # (c,)
        d2 = (kp_f[:, 0, None] - u) ** 2 + (kp_f[:, 1, None] - v) ** 2  # (F, c)
        return d2 <= radius * radius
    norm = jnp.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)  # a line in the query: l0 x + l1 y + l2 = 0
    line = p / jnp.where(norm > 0, norm, jnp.nan)[:, None]
    dist = jnp.abs(kp_f[:, 0, None] * line[:, 0] + kp_f[:, 1, None] * line[:, 1] + line[:, 2])
    return dist <= radius


def _one(x, memory, memory_kp, memory_frame, kind: str, radius):
    """Both distances for one query; ``x`` holds its arrays (rows already in chunks)."""
    q, kp_f, q_mask, rows_c, rows_mask_c, models, model_frame, model_mask = x
    qf = q.astype(_F32)
    nq = (qf * qf).sum(1)  # (F,)
    q2 = -2.0 * qf

    def step(best, r_rm):
        r, rm = r_rm  # (c,), (c,)
        mc = jnp.take(memory, r, axis=0, mode="clip").astype(_F32)  # (c, D)
        nm = jnp.where(rm, (mc * mc).sum(1), jnp.inf)  # masked rows never win
        s = nm[None, :] + q2 @ mc.T  # (F, D) @ (D, c) -> (F, c) = |m|² − 2 q·m
        frame = jnp.take(memory_frame, r, mode="clip")  # (c,)
        hit = (frame[:, None] == model_frame[None, :]) & model_mask[None, :]  # (c, K)
        kp_r = jnp.take(memory_kp, r, axis=0, mode="clip").astype(_F32)
        placed = _placed(kp_f, kp_r, models[jnp.argmax(hit, 1)], kind, radius)  # (F, c)
        placed = placed & hit.any(1)[None, :]
        near = jnp.where(placed, s, jnp.inf).min(1)
        return (jnp.minimum(best[0], near), jnp.minimum(best[1], s.min(1))), None

    inf = jnp.full(q.shape[:1], jnp.inf, _F32)
    best, _ = jax.lax.scan(step, (inf, inf), (rows_c, rows_mask_c))
    out = [jnp.where(q_mask, jnp.sqrt(jnp.maximum(nq + b, 0.0)), 0.0) for b in best]
    return GeometricDistances(*out)


def _geometric_distances(q, q_kp, q_mask, memory, memory_kp, memory_frame, rows, rows_mask,
                         models, model_frame, model_mask, radius, *, kind, m_chunk,
                         batch_size):  # fmt: skip
    nq_, f = q.shape[:2]
    m = rows.shape[1]
    m_chunk = min(m_chunk, m)
    pad = (-m) % m_chunk
    rows = jnp.pad(rows.astype(jnp.int32), ((0, 0), (0, pad)))  # padding: row 0, masked
    rows_mask = jnp.pad(rows_mask.astype(bool), ((0, 0), (0, pad)))
    xs = (q, q_kp.astype(_F32), q_mask.astype(bool), rows.reshape(nq_, -1, m_chunk),
          rows_mask.reshape(nq_, -1, m_chunk), models.astype(_F32), model_frame,
          model_mask.astype(bool))  # fmt: skip
    radius = jnp.asarray(radius, _F32)

    def one(x):
        return _one(x, memory, memory_kp, memory_frame, kind, radius)

    return jax.lax.map(one, xs, batch_size=max(1, min(batch_size, nq_)))


_jit = jax.jit(_geometric_distances, static_argnames=("kind", "m_chunk", "batch_size"))


def geometric_distances(
    q: jax.Array,
    q_kp: jax.Array,
    q_mask: jax.Array,
    memory: jax.Array,
    memory_kp: jax.Array,
    memory_frame: jax.Array,
    rows: jax.Array,
    rows_mask: jax.Array,
    models: jax.Array,
    model_frame: jax.Array,
    model_mask: jax.Array,
    *,
    kind: str,
    radius: float,
    m_chunk: int = 1024,
    batch_size: int = 1,
) -> GeometricDistances:
    """Distances of every query feature to its nearest memory row placed at it, and to any row.

    A row counts for ``near`` when its frame has an ok model and, for a homography ``H``, its
    keypoint maps within ``radius`` px of the feature (``|π(H x_r) − x_f| ≤ radius``); for a
    fundamental matrix ``F``, the feature lies within ``radius`` px of the row's epipolar line
    ``F x_r`` in the query. Rows of frames without an ok model never count; a row whose frame
    appears several times among a query's models uses the first ok one. Compute is float32;
    like :func:`.memory.knn_distances`, one ``lax.scan`` walks the query's rows in chunks of
    ``m_chunk`` (gathered inside the scan, squared distances by the matmul expansion) and
    ``lax.map`` walks the queries.

    Args:
      q: (Q, F, D) query descriptors (scaled like the memory).
      q_kp: (Q, F, 2) their keypoints in the query image (pixels).
      q_mask: (Q, F) bool valid features.
      memory: (R, D) all memory rows (float32, float16 or uint8).
      memory_kp: (R, 2) each row's keypoint in its own map frame (pixels).
      memory_frame: (R,) int the map frame each row came from.
      rows: (Q, M) int the query's candidate rows in ``[0, R)`` (masked entries: anything).
      rows_mask: (Q, M) bool valid rows.
      models: (Q, K, 3, 3) per query, models from map frame ``model_frame[q, k]`` to the query
        (homographies ``x_q ~ H x_r`` or fundamental matrices ``x_qᵀ F x_r = 0``).
      model_frame: (Q, K) int the map frame of each model.
      model_mask: (Q, K) bool which models are usable (the fits' ``ok``).
      kind: ``"homography"`` or ``"fundamental"`` (static).
      radius: pixels (traced): transfer distance, or distance to the epipolar line (the
        setting ``anomaly.radius``; no default here, the config holds it).
      m_chunk: rows per scan step (static; the tile is ``F × m_chunk``).
      batch_size: queries per ``lax.map`` step (static).

    Returns:
      :class:`GeometricDistances` ``(near, plain)``, each (Q, F) float32: +inf for a valid
      feature with no counting row, 0 for padded features.

    Raises:
      ConfigError: an unknown ``kind`` or a radius that is not > 0 (names it).
      ValueError: wrong ranks or mismatched shapes.
    """
    fn = "geometric_distances"
    if kind not in MODELS:
        raise ConfigError(f"{fn}: kind must be one of {MODELS}, got {kind!r}")
    if isinstance(radius, int | float) and not 0 < radius < float("inf"):
        raise ConfigError(f"{fn}: radius must be > 0 and finite (pixels), got {radius!r}")
    for name, x, nd in (("q", q, 3), ("memory", memory, 2), ("rows", rows, 2),
                        ("models", models, 4)):  # fmt: skip
        _check_ndim(fn, name, x, nd)
    nq_, f = q.shape[:2]
    k = models.shape[1]
    for name, x, shape in (("q_kp", q_kp, (nq_, f, 2)), ("q_mask", q_mask, (nq_, f)),
                           ("memory_kp", memory_kp, (memory.shape[0], 2)),
                           ("memory_frame", memory_frame, (memory.shape[0],)),
                           ("rows_mask", rows_mask, rows.shape), ("models", models, (nq_, k, 3, 3)),
                           ("model_frame", model_frame, (nq_, k)),
                           ("model_mask", model_mask, (nq_, k))):  # fmt: skip
        _check_shape(fn, name, x, shape)
    if memory.shape[1] != q.shape[2]:
        raise ValueError(f"{fn}: q and memory must share D, got {q.shape} and {memory.shape}")
    for name, value in (("m_chunk", m_chunk), ("batch_size", batch_size)):
        _check_static_int(fn, name, value, 1)
    q_mask = jnp.asarray(q_mask, bool)
    if nq_ == 0 or f == 0 or rows.shape[1] == 0 or memory.shape[0] == 0 or k == 0:
        none = jnp.where(q_mask, jnp.inf, 0.0).astype(_F32)
        if rows.shape[1] == 0 or memory.shape[0] == 0 or nq_ == 0 or f == 0:
            return GeometricDistances(none, none)
        k, models = 1, jnp.zeros((nq_, 1, 3, 3), _F32)  # no model: nothing is placed
        model_frame, model_mask = jnp.zeros((nq_, 1), jnp.int32), jnp.zeros((nq_, 1), bool)
    return _jit(q, q_kp, q_mask, memory, memory_kp, memory_frame, rows, rows_mask, models,
                model_frame, model_mask, radius, kind=kind, m_chunk=m_chunk,
                batch_size=batch_size)  # fmt: skip
