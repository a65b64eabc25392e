"""Mutual-NN matching and farthest-point mining (docs/design.md §3), as blocked matmul kernels.

Both reduce a squared-L2 score matrix built with the matmul expansion
``|a − b|² = |a|² − 2 a·b + |b|²`` without ever materialising it whole: :func:`mutual_nn` walks
the rows of ``a`` in tiles, :func:`farthest_points` scans ``s`` in chunks in two phases (each
one's docstring says how). Ties go to the lowest index (NumPy ``argmin``/``argmax``
semantics): within a tile the first extremal index is taken, across tiles only a strictly
better value replaces the running best. uint8 SIFT descriptors are cast to float32; for them
every term of the expansion is an integer below 2**24, so float32 distances are exact and ties
are resolved exactly. For float rows ``farthest_points`` maps its winner to the first valid
copy of that row (§3.11). Masked-out rows never win and never count; rows with nothing valid
to match get −1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["sq_l2_distances", "mutual_nn", "mutual_nn_batch", "track_lengths", "farthest_points"]


def _compute_dtype(*xs: jax.Array) -> jnp.dtype:
    """float64 if any input is float64 (x64 mode), else float32 (uint8 / f16 / bf16 are cast)."""
    if any(x.dtype == jnp.float64 for x in xs):
        return jnp.dtype(jnp.float64)
    return jnp.dtype(jnp.float32)


def _check(fn: str, a_name: str, a, b_name: str, b, ndim: int = 2) -> None:
    if a.ndim != ndim or b.ndim != ndim:
        raise ValueError(
            f"{fn}: {a_name} and {b_name} must have {ndim} dims, got {a.shape} and {b.shape}"
        )
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"{fn}: {a_name} and {b_name} must share the last dim, got {a.shape} and {b.shape}"
        )


def _check_mask(fn: str, name: str, mask, shape: tuple[int, ...]) -> None:
    if mask is not None and tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{fn}: {name} must have shape {shape}, got {tuple(mask.shape)}")


def _pad_rows(x: jax.Array, size: int, fill=0) -> jax.Array:
    """Pads axis 0 of ``x`` up to a multiple of ``size`` with ``fill``."""
    pad = (-x.shape[0]) % size
    return jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1), constant_values=fill)


def _first_extreme(x: jax.Array, axis: int, mode: str) -> tuple[jax.Array, jax.Array]:
    """(min|max, first index attaining it) along ``axis``.

    Two plain reductions (value, then the smallest index equal to it) vectorise far better on
    XLA:CPU than the variadic ``argmin`` reduce.
    """
    v = x.min(axis, keepdims=True) if mode == "min" else x.max(axis, keepdims=True)
    n = x.shape[axis]
    shape = [1] * x.ndim
    shape[axis] = n
    iota = jnp.arange(n, dtype=jnp.int32).reshape(shape)
    idx = jnp.min(jnp.where(x == v, iota, n), axis=axis)
    return v.squeeze(axis), idx


def sq_l2_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """Pairwise squared L2 distances by the matmul expansion.

    Args:
      a: (N, D) rows (any real dtype; cast to float32, float64 kept under x64).
      b: (M, D) rows.

    Returns:
      (N, M) ``|a_i|² − 2 a_i·b_j + |b_j|²`` (may be slightly negative by rounding for
      near-duplicates of float inputs; exact for uint8 inputs).
    """
    _check("sq_l2_distances", "a", a, "b", b)
    dtype = _compute_dtype(a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    na, nb = (a * a).sum(1), (b * b).sum(1)  # (N,), (M,)
    return na[:, None] - 2.0 * (a @ b.T) + nb[None, :]  # (N, D) @ (D, M) -> (N, M)


# ----------------------------------------------------------------------------- mutual NN


def _mutual_nn(
    a: jax.Array,
    b: jax.Array,
    a_mask: jax.Array | None = None,
    b_mask: jax.Array | None = None,
    *,
    ratio: float | None = None,
    symmetric: bool = False,
    tile: int = 512,
) -> jax.Array:
    """Mutual L2 nearest neighbours (the cross-check of ``cv2.BFMatcher(crossCheck=True)``).

    ``a_i`` and ``b_j`` match iff ``j = argmin_j' |a_i − b_j'|`` and ``i = argmin_i' |a_i' − b_j|``
    over valid rows (ties: lowest index). With ``ratio`` (Lowe's test, a→b side) a match also
    needs ``|a_i − b_j| < ratio · |a_i − b_second|``; a row with a single valid candidate passes.
    With ``symmetric`` the test is also applied b→a: ``|a_i − b_j| < ratio · |a_second − b_j|``.

    A ``lax.scan`` walks the rows of ``a`` in tiles; each ``(tile, M)`` block gives the row
    argmins directly and updates a running column (min, argmin) for ``b``'s side.

    Args:
      a: (N, D) descriptors of the first frame (uint8 SIFT or float).
      b: (M, D) descriptors of the second frame.
      a_mask: (N,) bool valid rows of ``a`` (None: all valid).
      b_mask: (M,) bool valid rows of ``b`` (None: all valid).
      ratio: Lowe ratio threshold in (0, 1], or None for no ratio test (static).
      symmetric: apply the ratio test on both sides (static; needs ``ratio``).
      tile: rows of ``a`` per scan step (static; bounds memory at ``tile × M``).

    Returns:
      (N,) int32 index into ``b`` of ``a_i``'s mutual nearest neighbour, −1 where none.
    """
    _check("mutual_nn", "a", a, "b", b)
    _check_mask("mutual_nn", "a_mask", a_mask, a.shape[:1])
    _check_mask("mutual_nn", "b_mask", b_mask, b.shape[:1])
    if ratio is not None and not 0.0 < ratio <= 1.0:
        raise ValueError(f"mutual_nn: ratio must lie in (0, 1] or be None, got {ratio}")
    if symmetric and ratio is None:
        raise ValueError("mutual_nn: symmetric=True needs a ratio")
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return jnp.full((n,), -1, jnp.int32)
    dtype = _compute_dtype(a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    a_mask = jnp.ones((n,), bool) if a_mask is None else a_mask.astype(bool)
    b_mask = jnp.ones((m,), bool) if b_mask is None else b_mask.astype(bool)
    # Masked rows get an infinite norm: their whole row / column of the distance matrix is +inf.
    na = jnp.where(a_mask, (a * a).sum(1), jnp.inf)  # (N,)
    nb = jnp.where(b_mask, (b * b).sum(1), jnp.inf)  # (M,)
    tile = max(1, min(tile, n))
    a_t = _pad_rows(a, tile).reshape(-1, tile, a.shape[1])  # (T, tile, D)
    na_t = _pad_rows(na, tile, jnp.inf).reshape(-1, tile)  # (T, tile)
    b2 = -2.0 * b  # fold the −2 into b once

    def step(carry, x):
        col_min, col_arg, col_second, offset = carry
        at, nat = x
        d = nat[:, None] + at @ b2.T + nb[None, :]  # (tile, D) @ (D, M) -> (tile, M)
        row_min, row_arg = _first_extreme(d, 1, "min")  # (tile,), (tile,)
        if ratio is None:
            second = jnp.full_like(row_min, jnp.inf)
        else:
            taken = jnp.arange(m)[None, :] == row_arg[:, None]
            second = jnp.where(taken, jnp.inf, d).min(1)  # (tile,)
        c_min, c_arg = _first_extreme(d, 0, "min")  # (M,), (M,)
        better = c_min < col_min  # strict: an earlier tile keeps ties
        if symmetric:
            # Running second-smallest of each column: the tile's own second, or the old best.
            taken = jnp.arange(tile)[:, None] == c_arg[None, :]
            c_second = jnp.where(taken, jnp.inf, d).min(0)  # (M,)
            col_second = jnp.where(
                better, jnp.minimum(col_min, c_second), jnp.minimum(col_second, c_min)
            )
        carry = (
            jnp.where(better, c_min, col_min),
            jnp.where(better, c_arg + offset, col_arg),
            col_second,
            offset + tile,
        )
        return carry, (row_min, row_arg, second)

    inf_m = jnp.full((m,), jnp.inf, dtype)
    init = (inf_m, jnp.zeros((m,), jnp.int32), inf_m, jnp.int32(0))
    (_, col_arg, col_second, _), (row_min, row_arg, second) = jax.lax.scan(step, init, (a_t, na_t))
    row_min, row_arg, second = (x.reshape(-1)[:n] for x in (row_min, row_arg, second))
    mutual = jnp.isfinite(row_min) & (col_arg[row_arg] == jnp.arange(n, dtype=jnp.int32))
    if ratio is not None:
        # |a − b1| < r |a − b2|  <=>  d1 < r² d2 on squared distances (clamped at 0).
        d1, d2 = jnp.maximum(row_min, 0.0), jnp.maximum(second, 0.0)
        mutual = mutual & (d1 < (ratio * ratio) * d2)
    if symmetric:
        # b→a side: the match distance against b_j's second-nearest row of a.
        mutual = mutual & (d1 < (ratio * ratio) * jnp.maximum(col_second[row_arg], 0.0))
    return jnp.where(mutual, row_arg, -1).astype(jnp.int32)


def _mutual_nn_batch(
    a: jax.Array,
    b: jax.Array,
    a_mask: jax.Array | None = None,
    b_mask: jax.Array | None = None,
    *,
    ratio: float | None = None,
    symmetric: bool = False,
    tile: int = 512,
    batch_size: int = 1,
) -> jax.Array:
    """:func:`mutual_nn` over a batch of frame pairs (``lax.map``, ``batch_size`` pairs vmapped).

    Args:
      a: (B, N, D) first frames, padded.
      b: (B, M, D) second frames, padded.
      a_mask: (B, N) bool valid rows (None: all valid).
      b_mask: (B, M) bool valid rows (None: all valid).
      ratio, symmetric, tile: as :func:`mutual_nn` (static).
      batch_size: pairs computed together (static; memory ~ batch_size × tile × M).

    Returns:
      (B, N) int32 indices into each pair's ``b``, −1 where no mutual match.
    """
    _check("mutual_nn_batch", "a", a, "b", b, ndim=3)
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"mutual_nn_batch: a and b must have the same batch size, got {a.shape} and {b.shape}"
        )
    _check_mask("mutual_nn_batch", "a_mask", a_mask, a.shape[:2])
    _check_mask("mutual_nn_batch", "b_mask", b_mask, b.shape[:2])
    a_mask = jnp.ones(a.shape[:2], bool) if a_mask is None else a_mask
    b_mask = jnp.ones(b.shape[:2], bool) if b_mask is None else b_mask

    def pair(x):
        return _mutual_nn(*x, ratio=ratio, symmetric=symmetric, tile=tile)

    return jax.lax.map(pair, (a, b, a_mask, b_mask), batch_size=max(1, min(batch_size, a.shape[0])))


# ----------------------------------------------------------------------------- tracks


def _track_lengths(next_row: jax.Array, cap: int) -> jax.Array:
    """Length (in frames) of the chain of matches through each row, capped at ``cap``.

    ``next_row[r]`` is the row that ``r`` matches in the next frame (−1: none). Links must be
    one-to-one, as mutual matches are: every row has at most one successor and one predecessor,
    so the rows split into disjoint chains ``r → next_row[r] → …``. Each row walks ``cap − 1``
    links forward and backward (a gather per step, ``lax.scan``); its chain's length is
    ``1 + forward + backward``, exact below ``cap``. Cost: ``2 (cap − 1)`` gathers of R rows.

    Args:
      next_row: (R,) int32 successor of each row, −1 where none.
      cap: the largest length worth counting (static, ≥ 1).

    Returns:
      (R,) int32 ``min(chain length, cap)``; 1 for a row matched to nothing.
    """
    if next_row.ndim != 1:
        raise ValueError(f"track_lengths: next_row must have 1 dim, got {next_row.shape}")
    if cap < 1:
        raise ValueError(f"track_lengths: cap must be >= 1, got {cap}")
    r = next_row.shape[0]
    next_row = next_row.astype(jnp.int32)
    rows = jnp.arange(r, dtype=jnp.int32)
    # Predecessors by scatter: row next_row[i] has predecessor i (−1 links go out of bounds).
    prev_row = (
        jnp.full((r,), -1, jnp.int32)
        .at[jnp.where(next_row >= 0, next_row, r)]
        .set(rows, mode="drop")
    )

    def walk(links):  # (R,) -> (R,) min(links that can be followed from each row, cap - 1)
        def step(carry, _):
            pos, steps = carry  # pos: the row reached after `steps` links, −1 once off the end
            alive = pos >= 0
            pos = jnp.where(alive, links[jnp.maximum(pos, 0)], -1)
            return (pos, steps + alive), None

        init = (links, jnp.zeros((r,), jnp.int32))
        (_, steps), _ = jax.lax.scan(step, init, None, length=cap - 1)
        return steps

    return jnp.minimum(1 + walk(next_row) + walk(prev_row), cap).astype(jnp.int32)


# ----------------------------------------------------------------------------- farthest points


def _mix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser: an avalanche of every bit of ``h`` (uint32, wrapping)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _row_hashes(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two independent 32-bit hashes of each row's bit pattern: (M, D) float -> 2 × (M,) uint32."""
    x = jnp.where(x == 0, jnp.zeros((), x.dtype), x)  # −0.0 and +0.0 are the same point
    bits = jax.lax.bitcast_convert_type(x, jnp.uint32).reshape(x.shape[0], -1)  # (M, D | 2D)
    col = jnp.arange(bits.shape[1], dtype=jnp.uint32)
    return tuple(  # sum of per-element mixes (salted by column): order-sensitive, not linear
        _mix32(bits ^ _mix32(col * jnp.uint32(2) + jnp.uint32(k))).sum(1, dtype=jnp.uint32)
        for k in (1, 2)
    )


def _first_copies(s: jax.Array, valid: jax.Array) -> jax.Array:
    """For each row of ``s``, the lowest index of a valid row equal to it (itself if none).

    Rows are grouped by (validity, two 32-bit hashes) with one stable sort; a group's first
    index is its lowest. The result is checked by exact row equality, so a hash collision can
    only miss a duplicate (probability ~2**-64 per pair), never map a row to a different one.

    Args:
      s: (M, D) float rows.
      valid: (M,) bool; a valid row's first copy is valid.

    Returns:
      (M,) int32 indices.
    """
    m = s.shape[0]
    iota = jnp.arange(m, dtype=jnp.int32)
    h1, h2 = _row_hashes(s)
    keys = ((~valid).astype(jnp.uint32), h1, h2)
    *sk, order = jax.lax.sort((*keys, iota), num_keys=3, is_stable=True)  # (M,) each
    changed = (sk[0][1:] != sk[0][:-1]) | (sk[1][1:] != sk[1][:-1]) | (sk[2][1:] != sk[2][:-1])
    new = jnp.concatenate([jnp.ones((1,), bool), changed])  # (M,) a group starts here
    start = jax.lax.cummax(jnp.where(new, iota, 0))  # sorted position of the group's first row
    first = jnp.zeros((m,), jnp.int32).at[order].set(order[start])
    same = (s[first] == s).all(1)
    return jnp.where(same, first, iota)


def _farthest_points(
    q: jax.Array,
    s: jax.Array,
    q_mask: jax.Array | None = None,
    s_mask: jax.Array | None = None,
    *,
    q_chunk: int = 4096,
    s_chunk: int = 256,
    refine_batch: int = 128,
) -> jax.Array:
    """Farthest valid point of ``s`` for every query: ``argmax_s |q − s|_2``.

    ``|q − s|² = |q|² + (|s|² − 2 q·s)`` and ``|q|²`` is constant per query, so the kernel
    maximises the score ``|s|² − 2 q·s`` (the inner product of ``[s, |s|²]`` with ``[−2q, 1]``).

    Two phases. Phase 1 scans ``s`` in chunks and keeps, per query, only the best score and
    *which chunk* holds it (a plain max per tile: the fastest reduction XLA's CPU backend
    emits, no index pass over the big tile). Phase 2 recomputes the scores of each query
    against its winning chunk alone (``s_chunk`` rows, <1 % of the work) and takes the first
    argmax there. For float rows a matmul may round two identical rows differently, so the
    winner is mapped to the first valid copy of its row: exact ties from duplicated rows,
    whatever the chunking.

    Args:
      q: (N, D) queries (any real dtype; float32 compute, float64 under x64).
      s: (M, D) candidate points.
      q_mask: (N,) bool valid queries (None: all valid).
      s_mask: (M,) bool valid candidates (None: all valid).
      q_chunk: queries per ``lax.map`` step (static).
      s_chunk: candidates per scan step (static); the score tile is ``q_chunk × s_chunk``.
      refine_batch: queries re-scored together in phase 2 (static; memory
        ``refine_batch × s_chunk × D``).

    Returns:
      (N,) int32 index into ``s``; −1 for masked queries or when no candidate is valid.
    """
    _check("farthest_points", "q", q, "s", s)
    _check_mask("farthest_points", "q_mask", q_mask, q.shape[:1])
    _check_mask("farthest_points", "s_mask", s_mask, s.shape[:1])
    n, m, d = q.shape[0], s.shape[0], q.shape[1]
    if n == 0 or m == 0:
        return jnp.full((n,), -1, jnp.int32)
    dtype = _compute_dtype(q, s)
    q, s = q.astype(dtype), s.astype(dtype)
    s_mask = jnp.ones((m,), bool) if s_mask is None else s_mask.astype(bool)
    s_chunk = max(1, min(s_chunk, m))
    q_chunk = max(1, min(q_chunk, n))
    ns = jnp.where(s_mask, (s * s).sum(1), -jnp.inf)  # (M,): masked candidates never win
    s_c = _pad_rows(s, s_chunk).reshape(-1, s_chunk, d)  # (C, s_chunk, D)
    ns_c = _pad_rows(ns, s_chunk, -jnp.inf).reshape(-1, s_chunk)  # (C, s_chunk)
    n_chunks = s_c.shape[0]
    q2 = _pad_rows(-2.0 * q, q_chunk).reshape(-1, q_chunk, d)  # (Q, q_chunk, D)

    def query_chunk(qq):  # (q_chunk, D) -> (q_chunk,)
        # Phase 1: best score and the chunk holding it (strict >: earlier chunks keep ties).
        def step(carry, x):
            best, best_chunk = carry
            sc, nsc, c = x
            score = (nsc[None, :] + qq @ sc.T).max(1)  # (q_chunk, D) @ (D, s_chunk) -> max
            better = score > best
            return (jnp.where(better, score, best), jnp.where(better, c, best_chunk)), None

        init = (jnp.full((qq.shape[0],), -jnp.inf, dtype), jnp.zeros((qq.shape[0],), jnp.int32))
        xs = (s_c, ns_c, jnp.arange(n_chunks, dtype=jnp.int32))
        (best, best_chunk), _ = jax.lax.scan(step, init, xs)

        # Phase 2: re-score each query against its winning chunk only; first argmax there.
        def refine(x):
            qr, c = x  # (D,), ()
            score = ns_c[c] + s_c[c] @ qr  # (s_chunk, D) @ (D,) -> (s_chunk,)
            return _first_extreme(score, 0, "max")[1] + c * s_chunk

        idx = jax.lax.map(refine, (qq, best_chunk), batch_size=min(refine_batch, qq.shape[0]))
        return jnp.where(jnp.isfinite(best), idx, -1)

    idx = jax.lax.map(query_chunk, q2).reshape(-1)[:n]
    # Identical rows may round differently in different tile columns: the first copy wins.
    idx = jnp.where(idx >= 0, _first_copies(s, s_mask)[jnp.maximum(idx, 0)], -1)
    if q_mask is not None:
        idx = jnp.where(q_mask.astype(bool), idx, -1)
    return idx.astype(jnp.int32)


mutual_nn = jax.jit(_mutual_nn, static_argnames=("ratio", "symmetric", "tile"))
mutual_nn_batch = jax.jit(
    _mutual_nn_batch, static_argnames=("ratio", "symmetric", "tile", "batch_size")
)
track_lengths = jax.jit(_track_lengths, static_argnames=("cap",))
farthest_points = jax.jit(_farthest_points, static_argnames=("q_chunk", "s_chunk", "refine_batch"))
sq_l2_distances = jax.jit(sq_l2_distances)
