"""The k nearest memory rows of every query feature, as (distance, index) pairs.

:func:`placechange_jax.ops.memory.knn_distances` keeps only the mean distance; scoring a feature
against the novelty of the rows it lands on (a ratio to their self-novelty, LOF's reachability)
needs *which* rows those are. :func:`knn_pairs` has the same structure: all memories in one
``(R, D)`` array, query ``i`` names its rows with ``rows[i]`` (indices + mask), a ``lax.scan``
gathers ``m_chunk`` rows per step and keeps a running top-k of the squared distances
``|q|² + (|m|² − 2 q·m)`` together with the rows' indices, ``lax.map`` walks the queries.

Compute is float32, squared distances clamped at 0 before the square root; masked-out rows
never win. Ties keep the row met first (the lower position in ``rows[i]``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .memory import check_knn_inputs, chunk_rows

__all__ = ["far_nearest", "knn_pairs"]

_F32 = jnp.float32


def _merge(best, best_i, s, s_i, k: int):
    """The ``k`` smallest of ``[best, s]`` per row with their indices, ascending.

    Args:
      best, best_i: (F, k) running smallest squared scores (+inf: none yet) and their rows.
      s, s_i: (F, c) this chunk's scores and rows.
      k: how many to keep (static).

    Returns:
      (F, k) scores and (F, k) int32 rows.
    """
    if s.shape[1] > k:  # the chunk's own top-k first: the merge sees 2k columns
        neg, j = jax.lax.top_k(-s, k)
        s, s_i = -neg, jnp.take_along_axis(s_i, j, axis=1)
    merged = jnp.concatenate([best, s], axis=1)  # (F, k + c)
    merged_i = jnp.concatenate([best_i, s_i], axis=1)
    neg, j = jax.lax.top_k(-merged, k)
    return -neg, jnp.take_along_axis(merged_i, j, axis=1)


def _pairs_one(q, q_mask, memory, rows_c, rows_mask_c, k: int):
    """:func:`knn_pairs` for one query: (F, k) distances and (F, k) int32 rows."""
    qf = q.astype(_F32)
    nq = (qf * qf).sum(1)  # (F,)
    q2 = -2.0 * qf  # the −2 folded into the query once

    def step(carry, x):
        r, rm = x  # (m_chunk,) rows of this step, (m_chunk,) valid
        mc = jnp.take(memory, r, axis=0, mode="clip").astype(_F32)  # (m_chunk, D)
        nm = jnp.where(rm, (mc * mc).sum(1), jnp.inf)  # masked rows never win
        s = nm[None, :] + q2 @ mc.T  # (F, D) @ (D, m_chunk) -> (F, m_chunk) = |m|² − 2 q·m
        if k == 1:  # fast path: a running (min, argmin); a later chunk wins only if strictly nearer
            best, best_i = carry
            v = s.min(1, keepdims=True)  # (F, 1)
            # the first column holding it: a plain min over positions (argmin is a slow
            # variadic reduction on CPU)
            iota = jnp.arange(s.shape[1], dtype=jnp.int32)
            j = jnp.where(s == v, iota[None, :], s.shape[1]).min(1)  # (F,)
            nearer = v < best
            row = jnp.take(r, j, mode="clip")[:, None]
            return (jnp.where(nearer, v, best), jnp.where(nearer, row, best_i)), None
        s_i = jnp.broadcast_to(r[None, :], s.shape)
        return _merge(*carry, s, s_i, k), None

    f = q.shape[0]
    init = (jnp.full((f, k), jnp.inf, _F32), jnp.full((f, k), -1, jnp.int32))
    (best, best_i), _ = jax.lax.scan(step, init, (rows_c, rows_mask_c))
    found = jnp.isfinite(best) & q_mask[:, None]  # fewer than k valid rows leave +inf slots
    d = jnp.sqrt(jnp.maximum(nq[:, None] + jnp.where(found, best, 0.0), 0.0))
    return jnp.where(found, d, jnp.inf), jnp.where(found, best_i, -1)


def _knn_pairs(
    q: jax.Array,
    q_mask: jax.Array,
    memory: jax.Array,
    rows: jax.Array,
    rows_mask: jax.Array,
    *,
    k: int = 1,
    m_chunk: int = 1024,
    batch_size: int = 1,
) -> tuple[jax.Array, jax.Array]:
    """The ``k`` nearest valid memory rows of every query feature: distances and indices.

    Args:
      q: (Q, F, D) query features (any real dtype; already scaled like the memory).
      q_mask: (Q, F) bool valid features.
      memory: (R, D) the rows of all memories (float32, float16 or uint8; cast per chunk).
      rows: (Q, M) int index into ``memory`` of query ``i``'s rows, in ``[0, R)`` where valid.
      rows_mask: (Q, M) bool valid rows.
      k: neighbours kept (static, ≥ 1).
      m_chunk: memory rows per scan step (static).
      batch_size: queries computed together in ``lax.map`` (static).

    Returns:
      ``(dist, index)``: (Q, F, k) float32 Euclidean distances, ascending, and (Q, F, k) int32
      indices into ``memory``; slots beyond the valid rows, and padded features, hold
      ``(+inf, -1)``.

    Raises:
      ValueError: wrong ranks, mismatched shapes, a non-integer ``rows``, or ``k`` /
        ``m_chunk`` / ``batch_size`` below 1.
    """
    fn = "knn_pairs"
    check_knn_inputs(fn, q, q_mask, memory, rows, rows_mask, k, m_chunk, batch_size)
    nq_, f = q.shape[:2]
    m = rows.shape[1]
    if nq_ == 0 or f == 0 or m == 0 or memory.shape[0] == 0:
        return jnp.full((nq_, f, k), jnp.inf, _F32), jnp.full((nq_, f, k), -1, jnp.int32)
    rows_c, rows_mask_c = chunk_rows(rows, rows_mask, m_chunk)  # (Q, C, m_chunk) each

    def one(x):
        return _pairs_one(*x[:2], memory, *x[2:], k)

    return jax.lax.map(
        one, (q, q_mask.astype(bool), rows_c, rows_mask_c), batch_size=max(1, min(batch_size, nq_))
    )


knn_pairs = jax.jit(_knn_pairs, static_argnames=("k", "m_chunk", "batch_size"))


def _far_nearest(x, frame, valid, *, gap: int, chunk: int, q=None, q_frame=None, q_valid=None):
    """Each row's nearest row of the same place at least ``gap`` frames away (k = 1).

    One place's rows, padded: the (R, R) squared distances in (chunk, R) blocks of one matrix
    product each, the rows of near frames and the padding masked out, a running min with the
    first column holding it (the lowest row: :func:`knn_pairs`' tie rule, its formula
    ``|q|² + (|m|² − 2 q·m)``). With ``q`` only those rows (a sample of the place's rows) are
    measured against all of them: (Q, R) instead, each block's arithmetic unchanged.

    Args:
      x: (R, D) float32 rows of one place (scaled); R a multiple of ``chunk`` without ``q``.
      frame: (R,) int32 each row's frame.
      valid: (R,) bool real rows.
      gap: frames between a row and the rows it is compared with (static, >= 1).
      chunk: rows per block (static).
      q, q_frame, q_valid: optional (Q, D), (Q,), (Q,) the rows measured (Q a multiple of
        ``chunk``); default ``x``, ``frame``, ``valid``.

    Returns:
      (Q,) float32 distances (+inf: no far row) and (Q,) int32 rows of ``x`` (−1: none).
    """
    if q is None:
        q, q_frame, q_valid = x, frame, valid
    r = x.shape[0]
    nm = jnp.where(valid, (x * x).sum(1), jnp.inf)  # padded rows never win
    iota = jnp.arange(r, dtype=jnp.int32)

    def block(a):
        xc, fc = a  # (chunk, D), (chunk,)
        s = nm[None, :] + (-2.0 * xc) @ x.T  # (chunk, R) = |m|² − 2 q·m
        far = jnp.abs(fc[:, None] - frame[None, :]) >= gap
        s = jnp.where(far, s, jnp.inf)
        v = s.min(1)
        j = jnp.where(s == v[:, None], iota[None, :], r).min(1)
        return v, j

    xs = (q.reshape(-1, chunk, q.shape[1]), q_frame.reshape(-1, chunk))
    v, j = jax.lax.map(block, xs)
    v, j = v.reshape(-1), j.reshape(-1)
    found = jnp.isfinite(v) & q_valid
    d = jnp.sqrt(jnp.maximum((q * q).sum(1) + jnp.where(found, v, 0.0), 0.0))
    return jnp.where(found, d, jnp.inf), jnp.where(found, j, -1)


far_nearest = jax.jit(_far_nearest, static_argnames=("gap", "chunk"))
