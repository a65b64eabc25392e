"""NBNN image-to-class distance (docs/design.md §3): ``D(j -> k) = Σ_{a ∈ j} min_{b ∈ k} |a − b|_1``.

There is no matmul trick for L1, so the kernel is a blocked brute force whose inner loop is
shaped for XLA's CPU backend: the feature axis ``C`` outermost, a ``lax.scan`` over it in steps
of ``unroll`` channels accumulating an L1 distance tile, and tiles over both grids' cells that
keep the accumulator under ``block_bytes`` (:func:`nbnn_min_distances` says how, and what was
measured).

Compute is float32 (float64 when given float64 under ``jax.experimental.enable_x64``); uint8,
float16 and bfloat16 inputs are cast. Masked-out cells never win and never count; a query with
no valid cell, or a key with none, gives 0 (no NaN, no inf).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["nbnn_distance", "nbnn_distances", "nbnn_min_distances"]

_BLOCK_BYTES = 16 * 2**20  # accumulator tile budget: (chunk_m, chunk_k) float32 ≤ 16 MiB
_MAX_CHUNK_K = 4096


def _compute_dtype(*xs: jax.Array) -> jnp.dtype:
    """float64 if any input is float64 (x64 mode), else float32 (uint8 / f16 / bf16 are cast)."""
    if any(x.dtype == jnp.float64 for x in xs):
        return jnp.dtype(jnp.float64)
    return jnp.dtype(jnp.float32)


def _check_grid(name: str, x: jax.Array, ndim: int) -> None:
    if x.ndim != ndim:
        raise ValueError(f"nbnn: {name} must have {ndim} dims, got shape {x.shape}")


def _check_mask(name: str, mask: jax.Array | None, shape: tuple[int, ...]) -> None:
    if mask is not None and tuple(mask.shape) != tuple(shape):
        raise ValueError(f"nbnn: {name} must have shape {shape}, got {tuple(mask.shape)}")


def _chunks(x: jax.Array, size: int, fill=0) -> jax.Array:
    """(N, ...) -> (ceil(N / size), size, ...), padding the first axis with ``fill``."""
    pad = (-x.shape[0]) % size
    x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1), constant_values=fill)
    return x.reshape((-1, size) + x.shape[1:])


def _l1_tile(qt: jax.Array, kt: jax.Array) -> jax.Array:
    """L1 distances of a tile, accumulated over channels.

    Args:
      qt: (S, U, m) query cells, channels split into S scan steps of U channels.
      kt: (S, U, k) key cells, same channel split.

    Returns:
      (m, k) ``Σ_c |q_c − k_c|``.
    """
    unroll = qt.shape[1]

    def step(acc, x):
        a, b = x  # (U, m), (U, k)
        for u in range(unroll):  # unrolled: one fused loop over the (m, k) accumulator
            acc = acc + jnp.abs(a[u][:, None] - b[u][None, :])
        return acc, None

    acc0 = jnp.zeros((qt.shape[2], kt.shape[2]), qt.dtype)
    acc, _ = jax.lax.scan(step, acc0, (qt, kt))
    return acc


def _split_channels(x: jax.Array, unroll: int) -> jax.Array:
    """(N, C) -> (ceil(C / U), U, N): channels outermost, zero-padded (|0 − 0| adds nothing)."""
    pad = (-x.shape[1]) % unroll
    xt = jnp.pad(x, ((0, 0), (0, pad))).T  # (C', N)
    return xt.reshape(-1, unroll, x.shape[0])


def _nbnn_min_distances(
    q: jax.Array,
    k: jax.Array,
    k_mask: jax.Array | None = None,
    *,
    unroll: int = 16,
    block_bytes: int = _BLOCK_BYTES,
    chunk_k: int = _MAX_CHUNK_K,
) -> jax.Array:
    """``min_{valid b ∈ k} |a − b|_1`` for every row ``a`` of ``q``.

    Both grids are transposed to put the feature axis ``C`` outermost, ``(C, M)`` and
    ``(C, K)``; a ``lax.scan`` walks ``C`` in steps of ``unroll`` channels and accumulates the
    ``(chunk_m, chunk_k)`` L1 distance tile,
    ``acc += Σ_{c in step} |q[c][:, None] − k[c][None, :]|``.
    The ``unroll`` terms are one fused elementwise loop vectorised over ``K`` (one load/store of
    the accumulator per ``unroll`` channels instead of one per channel). Measured on a 2-core
    AVX-512 CPU (713×713×512): ``unroll=16`` (or 32) is 2-3× faster than ``unroll=1`` or than
    reducing a ``(chunk_m, K, C)`` block over its minor axis, and ~13× faster than scipy's
    float64 ``cdist``; ``unroll=4`` or ``8`` fuse badly and are ~8× slower than 16. Tiles over
    ``M`` (``lax.map``) and ``K`` (``lax.scan`` with a running min) keep the accumulator under
    ``block_bytes`` whatever the grid sizes.

    Args:
      q: (M, C) query cells (any real dtype).
      k: (K, C) key cells.
      k_mask: (K,) bool valid key cells (None: all valid).
      unroll: channels per scan step (static).
      block_bytes: budget for the (chunk_m, chunk_k) accumulator tile (static).
      chunk_k: most key cells per tile; longer keys are scanned with a running min (static).

    Returns:
      (M,) minimum L1 distance per query row; +inf where ``k`` has no valid cell.
    """
    _check_grid("q", q, 2)
    _check_grid("k", k, 2)
    if q.shape[1] != k.shape[1]:
        raise ValueError(f"nbnn: q and k must share the feature dim C, got {q.shape} and {k.shape}")
    _check_mask("k_mask", k_mask, k.shape[:1])
    dtype = _compute_dtype(q, k)
    m, kk = q.shape[0], k.shape[0]
    if m == 0:
        return jnp.zeros((0,), dtype)
    if kk == 0:
        return jnp.full((m,), jnp.inf, dtype)
    k_mask = jnp.ones((kk,), bool) if k_mask is None else k_mask.astype(bool)
    unroll = max(1, min(unroll, q.shape[1]))
    chunk_k = max(1, min(kk, chunk_k))
    chunk_m = max(1, min(m, block_bytes // (dtype.itemsize * chunk_k)))

    qt = _chunks(q.astype(dtype), chunk_m)  # (nm, chunk_m, C)
    qt = jax.vmap(lambda x: _split_channels(x, unroll))(qt)  # (nm, S, U, chunk_m)
    kt = _chunks(k.astype(dtype), chunk_k)  # (nk, chunk_k, C)
    kt = jax.vmap(lambda x: _split_channels(x, unroll))(kt)  # (nk, S, U, chunk_k)
    # Masked / padded key cells get +inf added to their column before the min.
    k_pen = _chunks(
        jnp.where(k_mask, 0.0, jnp.inf).astype(dtype), chunk_k, jnp.inf
    )  # (nk, chunk_k)

    def query_chunk(qc):  # (S, U, chunk_m) -> (chunk_m,)
        def key_chunk(best, x):
            kc, pen = x
            tile = _l1_tile(qc, kc) + pen[None, :]  # (chunk_m, chunk_k)
            return jnp.minimum(best, tile.min(axis=1)), None

        best0 = jnp.full((qc.shape[-1],), jnp.inf, dtype)
        best, _ = jax.lax.scan(key_chunk, best0, (kt, k_pen))
        return best

    mins = jax.lax.map(query_chunk, qt)  # (nm, chunk_m)
    return mins.reshape(-1)[:m]


def _reduce(mins: jax.Array, q_mask: jax.Array | None, normalized: bool) -> jax.Array:
    """(M,) per-row minima -> scalar sum (or mean) over valid rows; 0 when nothing is valid."""
    valid = jnp.isfinite(mins)
    if q_mask is not None:
        valid = valid & q_mask.astype(bool)
    total = jnp.where(valid, mins, 0.0).sum()
    if normalized:
        total = total / jnp.maximum(valid.sum(), 1).astype(mins.dtype)
    return total


def _nbnn_distance(
    q: jax.Array,
    k: jax.Array,
    q_mask: jax.Array | None = None,
    k_mask: jax.Array | None = None,
    *,
    normalized: bool = False,
    unroll: int = 16,
    block_bytes: int = _BLOCK_BYTES,
    chunk_k: int = _MAX_CHUNK_K,
) -> jax.Array:
    """NBNN image-to-class L1 distance of one grid pair.

    ``D(q -> k) = Σ_{valid a ∈ q} min_{valid b ∈ k} |a − b|_1``; with ``normalized=True`` the
    *mean* over ``q``'s valid cells instead of the sum (the labelled "mean" variant).

    Args:
      q: (M, C) query grid (float32/float16/bfloat16/uint8; float64 under x64).
      k: (K, C) key grid.
      q_mask: (M,) bool valid query cells (None: all valid).
      k_mask: (K,) bool valid key cells (None: all valid).
      normalized: mean instead of sum (static).
      unroll: channels per scan step (static; a speed knob, not a result).
      block_bytes: accumulator tile budget in bytes (static).
      chunk_k: most key cells per tile (static).

    Returns:
      () float32 distance; 0 if ``q`` or ``k`` has no valid cell.
    """
    _check_mask("q_mask", q_mask, q.shape[:1])
    mins = _nbnn_min_distances(
        q, k, k_mask, unroll=unroll, block_bytes=block_bytes, chunk_k=chunk_k
    )  # (M,)
    return _reduce(mins, q_mask, normalized)


def _nbnn_distances(
    q: jax.Array,
    k: jax.Array,
    q_mask: jax.Array | None = None,
    k_mask: jax.Array | None = None,
    *,
    normalized: bool = False,
    unroll: int = 16,
    block_bytes: int = _BLOCK_BYTES,
    chunk_k: int = _MAX_CHUNK_K,
) -> jax.Array:
    """NBNN distances of a batch of grid pairs, one pair at a time (``lax.map``: bounded memory).

    Args:
      q: (B, M, C) query grids.
      k: (B, K, C) key grids.
      q_mask: (B, M) bool (None: all valid).
      k_mask: (B, K) bool (None: all valid).
      normalized: mean instead of sum (static).
      unroll, block_bytes, chunk_k: as :func:`nbnn_distance` (static).

    Returns:
      (B,) ``D(q_b -> k_b)``.
    """
    _check_grid("q", q, 3)
    _check_grid("k", k, 3)
    if q.shape[0] != k.shape[0]:
        raise ValueError(
            f"nbnn: q and k must have the same batch size, got {q.shape} and {k.shape}"
        )
    _check_mask("q_mask", q_mask, q.shape[:2])
    _check_mask("k_mask", k_mask, k.shape[:2])
    b, m, kk = q.shape[0], q.shape[1], k.shape[1]
    q_mask = jnp.ones((b, m), bool) if q_mask is None else q_mask
    k_mask = jnp.ones((b, kk), bool) if k_mask is None else k_mask

    def pair(x):
        qb, kb, qm, km = x
        return _nbnn_distance(
            qb,
            kb,
            qm,
            km,
            normalized=normalized,
            unroll=unroll,
            block_bytes=block_bytes,
            chunk_k=chunk_k,
        )

    return jax.lax.map(pair, (q, k, q_mask, k_mask))


_STATIC = ("normalized", "unroll", "block_bytes", "chunk_k")
nbnn_distance = jax.jit(_nbnn_distance, static_argnames=_STATIC)
nbnn_distances = jax.jit(_nbnn_distances, static_argnames=_STATIC)
nbnn_min_distances = jax.jit(
    _nbnn_min_distances, static_argnames=("unroll", "block_bytes", "chunk_k")
)
