"""Place-memory kernels (PatchCore-style): k-NN distances to a memory bank, k-centre coresets.

A query feature far from every feature its place's memory holds is likely a change (docs/design.md
§7). :func:`knn_distances` scores every query feature by the mean Euclidean distance to its ``k``
nearest valid memory rows. All places' memories live in one ``(R, D)`` array; query ``i`` names
its rows with ``rows[i]`` (``(M,)`` indices + mask), so one compiled call serves queries of
different places without materialising a ``(Q, M, D)`` copy. :func:`kcenter` /
:func:`kcenter_batch` pick a memory's coreset by greedy farthest-point (k-centre) selection. How
each loops, and k-centre's exactness and ties on copied rows, are in their docstrings.

Compute is float32 (uint8 / float16 / bfloat16 inputs are cast chunk by chunk). Squared
distances are clamped at 0 before the square root. Masked-out rows never win and never count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .matching import _first_copies, _first_extreme

__all__ = ["knn_distances", "kcenter", "kcenter_batch", "leading_blocks"]

_F32 = jnp.float32
_F_BLOCK = 1024  # query features per k-NN product: a (1024, D) @ (D, m_chunk) tile ...
_F_TAIL = 256  # ... and per product of a query's last features, past its last whole block


def _check_ndim(fn: str, name: str, x, ndim: int) -> None:
    if x.ndim != ndim:
        raise ValueError(f"{fn}: {name} must have {ndim} dims, got shape {tuple(x.shape)}")


def _check_shape(fn: str, name: str, x, shape: tuple[int, ...]) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{fn}: {name} must have shape {tuple(shape)}, got {tuple(x.shape)}")


def _check_static_int(fn: str, name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{fn}: {name} must be an int >= {low}, got {value!r}")


# ----------------------------------------------------------------------------- k-NN distances


def chunk_rows(rows, rows_mask, m_chunk: int):
    """(Q, M) row indices and mask -> (Q, C, c) chunks of ``c = min(m_chunk, M)`` rows, the last
    padded with row 0, masked out: what a kernel's ``lax.scan`` walks."""
    nq_, m = rows.shape
    m_chunk = min(m_chunk, m)
    pad = (-m) % m_chunk
    rows = jnp.pad(rows.astype(jnp.int32), ((0, 0), (0, pad)))  # padding: row 0, masked
    rows_mask = jnp.pad(rows_mask.astype(bool), ((0, 0), (0, pad)))
    return rows.reshape(nq_, -1, m_chunk), rows_mask.reshape(nq_, -1, m_chunk)


def check_knn_inputs(fn, q, q_mask, memory, rows, rows_mask, k, m_chunk, batch_size) -> None:
    """The shape, dtype and static-setting checks every place-memory k-NN kernel makes (``fn``
    names the kernel in the message): (Q, F, D) queries and their mask, (R, D) rows, (Q, M)
    integer row indices and their mask, ``k`` / ``m_chunk`` / ``batch_size`` >= 1."""
    _check_ndim(fn, "q", q, 3)
    _check_ndim(fn, "memory", memory, 2)
    _check_ndim(fn, "rows", rows, 2)
    _check_shape(fn, "q_mask", q_mask, q.shape[:2])
    _check_shape(fn, "rows_mask", rows_mask, (q.shape[0], rows.shape[1]))
    if memory.shape[1] != q.shape[2]:
        raise ValueError(
            f"{fn}: q and memory must share the feature dim D, got {q.shape} and {memory.shape}"
        )
    if not jnp.issubdtype(rows.dtype, jnp.integer):
        raise ValueError(f"{fn}: rows must be an integer array, got dtype {rows.dtype}")
    for name, value in (("k", k), ("m_chunk", m_chunk), ("batch_size", batch_size)):
        _check_static_int(fn, name, value, 1)


def _merge_top_k(best: jax.Array, s: jax.Array, k: int) -> jax.Array:
    """The ``k`` smallest of each row of ``[best, s]``, ascending.

    Args:
      best: (F, k) running smallest squared scores, ascending (+inf where none yet).
      s: (F, c) this chunk's scores.
      k: how many to keep (static).

    Returns:
      (F, k) the new running smallest, ascending.
    """
    if s.shape[1] > k:  # the chunk's own top-k first, so the merge below only sees 2k columns
        s = -jax.lax.top_k(-s, k)[0]  # (F, k)
    merged = jnp.concatenate([best, s], axis=1)  # (F, 2k)
    return -jax.lax.top_k(-merged, k)[0]


def leading_blocks(valid: jax.Array, block: int) -> jax.Array:
    """How many leading ``block``-sized pieces of ``valid`` (N,) hold its last True (0: none)."""
    iota = jnp.arange(valid.shape[0], dtype=jnp.int32)
    last = jnp.max(jnp.where(valid, iota, -1))
    return (last + block) // block


def _knn_one(q, q_mask, memory, rows_c, rows_mask_c, k: int) -> jax.Array:
    """:func:`knn_distances` for one query.

    A query computes only what its masks leave: the chunks of memory rows up to its last valid
    row and, in each, its features up to its last valid one, in whole blocks of ``_F_BLOCK`` and
    then blocks of ``_F_TAIL`` for the rest (``fori_loop``s with the query's own trip counts). A
    skipped chunk or block has no valid row or feature, so it could not change a valid
    feature's top-k: the distances are the full product's, while the padding of a batch
    (features padded to its longest query, rows to its largest memory) costs nothing and a
    query's last block is at most ``_F_TAIL − 1`` features longer than it. Each step multiplies
    a (block, D) slice by the gathered (m_chunk, D) rows, a tile small enough to stay in cache;
    the large blocks run nearer the matmul rate (K = D is short), the tail keeps the rounding
    small.

    Args:
      q: (F, D) the query's features.
      q_mask: (F,) bool valid features.
      memory: (R, D) all memory rows.
      rows_c: (C, m_chunk) int32 the query's memory rows, in chunks (padding masked).
      rows_mask_c: (C, m_chunk) bool valid rows.
      k: neighbours averaged (static).

    Returns:
      (F,) float32 mean distance to the ``k`` nearest valid rows (+inf: none), 0 where padded.
    """
    f = q.shape[0]
    tail = min(_F_TAIL, f)
    fb = min(_F_BLOCK, -(-f // tail) * tail)  # a multiple of the tail's blocks
    f_pad = -(-f // fb) * fb  # so the tail's blocks never run past the padding
    qf = q.astype(_F32)
    nq = (qf * qf).sum(1)  # (F,)
    q2 = jnp.pad(-2.0 * qf, ((0, f_pad - f), (0, 0)))  # fold the −2 into the query once
    extent = leading_blocks(q_mask, 1)  # the last valid feature + 1 (0: none)
    n_blocks = extent // fb
    n_tail = (extent - n_blocks * fb + tail - 1) // tail  # within the next block: fb % tail == 0
    n_chunks = leading_blocks(jnp.any(rows_mask_c, axis=1), 1)

    def chunk(c, best):
        r, rm = rows_c[c], rows_mask_c[c]  # (m_chunk,), (m_chunk,)
        mc = jnp.take(memory, r, axis=0, mode="clip").astype(_F32)  # (m_chunk, D) gathered here
        nm = jnp.where(rm, (mc * mc).sum(1), jnp.inf)  # (m_chunk,): masked rows never win

        def blocks(size, start, count, best):
            def block(i, best):
                at = start + i * size
                qb = jax.lax.dynamic_slice_in_dim(q2, at, size)  # (size, D)
                s = nm[None, :] + qb @ mc.T  # (size, D) @ (D, m_chunk) = |m|² − 2 q·m
                cur = jax.lax.dynamic_slice_in_dim(best, at, size)
                new = jnp.minimum(cur, s.min(1)) if k == 1 else _merge_top_k(cur, s, k)
                return jax.lax.dynamic_update_slice_in_dim(best, new, at, 0)

            return jax.lax.fori_loop(0, count, block, best)

        return blocks(tail, n_blocks * fb, n_tail, blocks(fb, 0, n_blocks, best))

    best0 = jnp.full((f_pad,) if k == 1 else (f_pad, k), jnp.inf, _F32)
    best = jax.lax.fori_loop(0, n_chunks, chunk, best0)[:f]
    if k == 1:
        out = jnp.sqrt(jnp.maximum(nq + best, 0.0))  # +inf stays +inf
    else:
        found = jnp.isfinite(best)  # (F, k): fewer than k valid rows leave +inf slots
        d = jnp.sqrt(jnp.maximum(nq[:, None] + jnp.where(found, best, 0.0), 0.0))  # (F, k)
        n = found.sum(1)  # (F,)
        mean = jnp.where(found, d, 0.0).sum(1) / jnp.maximum(n, 1).astype(_F32)
        out = jnp.where(n > 0, mean, jnp.inf)
    return jnp.where(q_mask, out, 0.0)


def _knn_distances(
    q: jax.Array,
    q_mask: jax.Array,
    memory: jax.Array,
    rows: jax.Array,
    rows_mask: jax.Array,
    *,
    k: int = 1,
    m_chunk: int = 1024,
    batch_size: int = 1,
) -> jax.Array:
    """Mean Euclidean distance of every query feature to its ``k`` nearest memory rows.

    ``d(a, m)² = |a|² + |m|² − 2 a·m`` in float32, clamped at 0; the running top-k (``k = 1``: a
    running min) is kept across chunks of ``m_chunk`` memory rows, gathered inside the loop,
    1,024 query features at a time (256 for a query's last ones); each query stops at its own
    last valid row and feature, so a batch's padding costs nothing (:func:`_knn_one`).
    ``lax.map`` walks the queries.

    Args:
      q: (Q, F, D) query features (any real dtype; already scaled like the memory).
      q_mask: (Q, F) bool valid features.
      memory: (R, D) the rows of all memories (float32, float16 or uint8; cast per chunk).
      rows: (Q, M) int index into ``memory`` of query ``i``'s memory rows, in ``[0, R)`` where
        valid (masked entries may hold anything; they are clipped and never count).
      rows_mask: (Q, M) bool valid rows.
      k: neighbours averaged (static, ≥ 1).
      m_chunk: memory rows per scan step (static; the score tile is ``F × m_chunk``).
      batch_size: queries computed together in ``lax.map`` (static; memory ~ batch_size ×
        F × m_chunk).

    Returns:
      (Q, F) float32: the mean of the distances to the ``min(k, valid rows)`` nearest valid
      rows; +inf for a valid feature whose query has no valid row; 0 for padded features.

    Raises:
      ValueError: wrong ranks, mismatched shapes, a non-integer ``rows``, or ``k`` /
        ``m_chunk`` / ``batch_size`` below 1.
    """
    fn = "knn_distances"
    check_knn_inputs(fn, q, q_mask, memory, rows, rows_mask, k, m_chunk, batch_size)
    nq_, f = q.shape[:2]
    m = rows.shape[1]
    q_mask = q_mask.astype(bool)
    if nq_ == 0 or f == 0:
        return jnp.zeros((nq_, f), _F32)
    if m == 0 or memory.shape[0] == 0:
        return jnp.where(q_mask, jnp.inf, 0.0).astype(_F32)
    rows_c, rows_mask_c = chunk_rows(rows, rows_mask, m_chunk)  # (Q, C, m_chunk) each

    def one(x):
        return _knn_one(*x[:2], memory, *x[2:], k)

    return jax.lax.map(
        one, (q, q_mask, rows_c, rows_mask_c), batch_size=max(1, min(batch_size, nq_))
    )


# ----------------------------------------------------------------------------- k-centre


def _kcenter_core(x: jax.Array, mask: jax.Array, n_select: int, count=None) -> jax.Array:
    """Greedy k-centre of one set of rows; slots at or beyond ``count`` (if given) get −1.

    The loop runs ``min(n_select, valid rows, count)`` steps (a ``while_loop``), not
    ``n_select``: a slot that is set to −1 afterwards costs nothing, and the steps before it
    do not depend on how many follow, so the selection is the full loop's.
    """
    n = x.shape[0]
    if n_select == 0:
        return jnp.zeros((0,), jnp.int32)
    if n == 0:
        return jnp.full((n_select,), -1, jnp.int32)
    xf = x.astype(_F32)
    nx = (xf * xf).sum(1)  # (N,)
    iota = jnp.arange(n, dtype=jnp.int32)
    # first[i]: lowest valid index holding the same row as i (a copy's group), itself if none.
    first = _first_copies(xf, mask)  # (N,)
    n_valid = mask.sum().astype(jnp.int32)
    start = jnp.min(jnp.where(mask, iota, n)).astype(jnp.int32)  # lowest valid index (n: none)
    start = jnp.minimum(start, n - 1)
    limit = n_valid if count is None else jnp.minimum(n_valid, count)
    steps = jnp.minimum(limit, n_select)  # slots the loop fills; the rest stay −1

    def add_centre(c, mind):
        """Distances to centre ``c`` folded into ``mind``; every copy of ``c`` at exactly 0."""
        d = nx + nx[c] - 2.0 * (xf @ xf[c])  # (N, D) @ (D,) -> (N,)
        mind = jnp.minimum(mind, jnp.maximum(d, 0.0))
        # min(mind, 0) on c's copies (rounding may leave them above 0), in the same pass (a
        # lax.cond that skipped it for centres without copies was no faster); for c itself the
        # set below wins
        mind = jnp.where(first == first[c], jnp.minimum(mind, 0.0), mind)
        return mind.at[c].set(-jnp.inf)  # a chosen row is never chosen again

    def body(carry):
        i, mind, idx = carry
        best, w = _first_extreme(mind, 0, "max")
        # A positive winner's copies are all unchosen: take the first one (rounding-proof ties).
        w = jnp.where(best > 0, first[w], w).astype(jnp.int32)
        return i + 1, add_centre(w, mind), idx.at[i].set(w)

    mind0 = jnp.where(mask, jnp.inf, -jnp.inf).astype(_F32)  # masked rows never win
    idx0 = jnp.zeros((n_select,), jnp.int32).at[0].set(start)
    init = (jnp.int32(1), add_centre(start, mind0), idx0)
    _, _, idx = jax.lax.while_loop(lambda c: c[0] < steps, body, init)
    return jnp.where(jnp.arange(n_select) < limit, idx, -1).astype(jnp.int32)


def _check_kcenter(fn: str, x, mask, n_select, ndim: int) -> None:
    _check_ndim(fn, "x", x, ndim)
    _check_shape(fn, "mask", mask, x.shape[:-1])
    _check_static_int(fn, "n_select", n_select, 0)


def _kcenter(x: jax.Array, mask: jax.Array, n_select: int) -> jax.Array:
    """Greedy k-centre (farthest-point) coreset of one memory.

    The first centre is the lowest valid index; each next one is the valid, not yet chosen row
    with the largest squared distance to its nearest chosen centre (ties: lowest index; copies
    of a chosen row are at distance 0). Distances ``|x|² + |c|² − 2 x·c`` in float32, clamped
    at 0. A ``lax.while_loop`` keeps each row's squared distance to its nearest chosen centre:
    ``O(count · N · D)``.

    For uint8-valued rows every term of the expansion is an integer below 2**24, so distances
    and ties are exact. For float rows identical rows may round differently inside a matmul, so
    a winner is mapped to the first valid copy of its row and every copy of a chosen row is set
    to distance 0 exactly: ties from duplicated rows go to the lowest index, whatever the
    rounding.

    Args:
      x: (N, D) rows (any real dtype; float32 compute).
      mask: (N,) bool valid rows.
      n_select: centres to pick (static, ≥ 0).

    Returns:
      (n_select,) int32 indices into ``x`` in the order chosen; −1 in slots beyond the number
      of valid rows.

    Raises:
      ValueError: ``x`` not 2-D, ``mask`` not ``(N,)``, or ``n_select`` not an int ≥ 0.
    """
    _check_kcenter("kcenter", x, mask, n_select, 2)
    return _kcenter_core(x, mask.astype(bool), n_select)


def _kcenter_batch(x: jax.Array, mask: jax.Array, counts: jax.Array, n_select: int) -> jax.Array:
    """:func:`kcenter` for every place in one call, each place keeping its own count.

    The places go one at a time (``lax.map``), so each place's rows stay in cache across its
    steps.

    Args:
      x: (P, N, D) each place's rows, padded.
      mask: (P, N) bool valid rows.
      counts: (P,) int centres each place wants (≤ ``n_select``; larger acts as ``n_select``).
      n_select: the most centres any place wants (static, ≥ 0).

    Returns:
      (P, n_select) int32 indices into each place's rows; −1 beyond ``min(counts[p], valid
      rows of p)``.

    Raises:
      ValueError: ``x`` not 3-D, ``mask`` not ``(P, N)``, ``counts`` not ``(P,)`` integers, or
        ``n_select`` not an int ≥ 0.
    """
    fn = "kcenter_batch"
    _check_kcenter(fn, x, mask, n_select, 3)
    _check_shape(fn, "counts", counts, x.shape[:1])
    if not jnp.issubdtype(counts.dtype, jnp.integer):
        raise ValueError(f"{fn}: counts must be an integer array, got dtype {counts.dtype}")
    # One place at a time (lax.map, not vmap): each place's rows (N × D float32, a few MiB)
    # stay in cache across its steps instead of every step streaming all P places from memory,
    # and each place runs its own number of steps (vmap would run the largest count for all).
    one = lambda a: _kcenter_core(a[0], a[1], n_select, a[2])
    return jax.lax.map(one, (x, mask.astype(bool), counts.astype(jnp.int32)))


knn_distances = jax.jit(_knn_distances, static_argnames=("k", "m_chunk", "batch_size"))
kcenter = jax.jit(_kcenter, static_argnames=("n_select",))
kcenter_batch = jax.jit(_kcenter_batch, static_argnames=("n_select",))
