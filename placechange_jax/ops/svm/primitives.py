"""Elementwise building blocks of the dcd solver, each cheaper on XLA:CPU than the obvious op.

On XLA:CPU every kernel costs ~60 ns to dispatch and some reductions, sorts and threefry draws
are slow, so the solver's inner loops use: 16-wide lane sums instead of ``jnp.sum``
(:func:`_lane_sum`); keyed Feistel bijections for sweep orders and random ranks instead of sorted
permutations and ``jax.random.uniform`` (:func:`_sweep_order`, :func:`_uniform`); prefix counts
by triangular matmuls (:func:`_prefix_count`); and a bisected threshold instead of ``lax.top_k``
(:func:`_smallest`). Each docstring gives its measured gain; ``docs/notes/svm-solver.md`` the
alternatives that were tried.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

_LANES = 16  # one AVX-512 register of float32 (two AVX2 ones)


def _lane_sum(v: jax.Array) -> jax.Array:
    """``jnp.sum(v, axis=-1)`` as 16-wide slice adds, then one 16-element reduce.

    XLA:CPU emits a scalar loop for a reduce over a long minor axis (about 1 element per cycle);
    adding the 16-wide slices is one vectorised elementwise fusion, and only 16 elements are left
    for the reduce. In the coordinate step (a (16, 128) row dot) this is 1.5-1.9x faster than
    ``jnp.sum``; wider slices (64+) fall back to the slow reduce. Sums in a different order than
    ``jnp.sum`` (rounding differs in the last bits).
    """
    n = v.shape[-1]
    if n < 2 * _LANES:
        return jnp.sum(v, axis=-1)
    full = n - n % _LANES
    acc = v[..., :_LANES]
    for i in range(_LANES, full, _LANES):
        acc = acc + v[..., i : i + _LANES]
    out = jnp.sum(acc, axis=-1)
    return out + jnp.sum(v[..., full:], axis=-1) if full < n else out


def _feistel(v: jax.Array, keys: jax.Array, half: int) -> jax.Array:
    """A Feistel bijection of ``[0, 2^(2·half))``, one round per key (uint32 in and out)."""
    low = jnp.uint32((1 << half) - 1)
    left, right = v >> half, v & low
    for i in range(keys.shape[0]):
        h = (right ^ keys[i]) * jnp.uint32(0x9E3779B1)  # multiply-xorshift mixing, mod 2^32
        h = (h ^ (h >> 15)) * jnp.uint32(0x85EBCA77)
        left, right = right, left ^ ((h ^ (h >> 13)) & low)
    return (left << half) | right


def _sweep_order(key: jax.Array, n: int) -> jax.Array:
    """A pseudo-random permutation of ``range(n)`` (int32) for one sweep, without a sort.

    ``jax.random.permutation`` sorts random keys: on XLA:CPU that costs ~0.8 ms for 2,048 slots,
    as much as half a coordinate sweep of a 16-place block. Here each index goes through a keyed
    6-round Feistel network on the next even power of two of bits, and indices that land at or
    above ``n`` walk the cycle until they are back in range (fewer than 2 steps on average), so
    the result is a bijection made of elementwise integer ops. (Affine orders
    ``(a·t + b) mod n`` are cheaper still and were as good on the benchmark, but on an 80-point
    place they needed 8× the sweeps of random orders: consecutive visits a fixed stride apart.)
    """
    if n <= 1:
        return jnp.zeros((n,), jnp.int32)
    bits = max(2, (n - 1).bit_length())
    half = (bits + 1) // 2
    keys = jax.random.bits(key, (6,), jnp.uint32)  # 6 rounds: 4 left positions biased for n < 20
    first = _feistel(jnp.arange(n, dtype=jnp.uint32), keys, half)
    walk = lambda v: jnp.where(v >= n, _feistel(v, keys, half), v)
    order = lax.while_loop(lambda v: jnp.any(v >= n), walk, first)
    return order.astype(jnp.int32)


def _prefix_count(m: jax.Array, block: int = 64) -> jax.Array:
    """Inclusive prefix counts of a (..., N) bool array along its last axis, as int32.

    Blocks of 64 are summed by a matmul with a triangular matrix of ones, and the block totals'
    prefix sums come from the same function, recursively (two levels for N <= 4,096), instead of
    ``jnp.cumsum``'s reduce-window or an ``associative_scan`` over all N: on XLA:CPU two
    associative scans of (16, 2,048) masks cost ~0.5 ms, these ~0.15 ms. Exact for N < 2^24
    (the partial sums are integers in float32).
    """
    return _prefix_sum(m.astype(jnp.float32), block).astype(jnp.int32)


def _prefix_sum(v: jax.Array, block: int) -> jax.Array:
    *lead, n = v.shape
    nb = -(-n // block)
    v = jnp.pad(v, [(0, 0)] * len(lead) + [(0, nb * block - n)]).reshape(*lead, nb, block)
    tri = jnp.triu(jnp.ones((block, block), jnp.float32))
    within = jnp.matmul(v, tri, precision=lax.Precision.HIGHEST)
    if nb > 1:
        totals = within[..., -1]
        within = within + (_prefix_sum(totals, block) - totals)[..., None]  # earlier blocks
    return within.reshape(*lead, nb * block)[..., :n]


def _uniform(key: jax.Array, n: int, dtype: Any) -> jax.Array:
    """``n`` distinct pseudo-random values in [0, 1): a keyed Feistel bijection of the indices.

    Elementwise integer ops; ``jax.random.uniform`` runs threefry over all n values (~0.3 ms for
    2,048 on XLA:CPU, most of a late-phase sweep). Distinct for n <= 2^24 (as float32).
    """
    if n > 1 << 24:
        raise ValueError(f"_uniform: n={n}: at most 2^24 distinct float32 values in [0, 1)")
    keys = jax.random.bits(key, (6,), jnp.uint32)
    v = _feistel(jnp.arange(n, dtype=jnp.uint32), keys, 12)  # a bijection of [0, 2^24)
    return (v.astype(jnp.float32) * (1.0 / (1 << 24))).astype(dtype)  # exact in float32


def _put_rows(values: jax.Array, pos: jax.Array, size: int) -> jax.Array:
    """``out[r, pos[r, i]] = values[r, i]`` into zeros (R, size); positions >= size are dropped."""
    rows = jnp.arange(values.shape[0])[:, None]
    out = jnp.zeros((values.shape[0], size), values.dtype)
    return out.at[rows, pos].set(values, mode="drop")


def _compact_below(orders: jax.Array, bound: jax.Array) -> jax.Array:
    """Each row of ``orders`` (R, M) with its entries ``< bound`` moved to the front, in order.

    The rows' remaining slots are 0. For a permutation of ``range(M)`` the first ``bound``
    entries are then a permutation of ``range(bound)``: the same relative order for any bound,
    which is what keeps a place's sweep order independent of its block's sweep length.
    """
    keep = orders < bound
    return _put_rows(
        orders, jnp.where(keep, _prefix_count(keep) - 1, orders.shape[1]), orders.shape[1]
    )


def _smallest(
    score: jax.Array, k: int, iters: int = 16, lead: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Indices of the ``k`` smallest finite-or-``-inf`` entries per row; cheaper than top_k.

    A bisection on the threshold (``iters`` compare-and-count passes over (C, N)) narrows a band
    ``(lo, hi]`` with ``#{score <= lo} <= k < #{score <= hi}``. Every entry ``<= lo`` is taken,
    then entries of the band fill the remaining slots in index order, so the slots are always
    filled when there are ``k`` candidates, even when many entries tie (or nearly tie, closer
    than the bisection resolution) at the threshold. Within the band the choice is by index, not
    value: the result is the k smallest up to ``(max − min)·2^−iters``. ``+inf`` entries are
    never selected; if more than ``k`` entries are ``-inf`` the first ``k`` of them are kept.
    (``lax.top_k`` over (16, 2048) costs about half a coordinate sweep on XLA:CPU; this costs
    about a tenth of one.)

    Slots hold the selected entries in index order; with a ``lead`` mask (C, N), the selected
    entries where it is True come first (in index order), then the others.

    Returns:
      ``idx (C, k)`` int32 (unfilled slots point at 0) and ``filled (C, k)`` bool.
    """
    finite = jnp.isfinite(score)
    lo = jnp.min(jnp.where(finite, score, jnp.inf), axis=1)
    hi = jnp.max(jnp.where(finite, score, -jnp.inf), axis=1)
    lo, hi = jnp.where(jnp.isfinite(lo), lo, 0.0), jnp.where(jnp.isfinite(hi), hi, 0.0)
    count = lambda t: _lane_sum((score <= t[:, None]).astype(jnp.int32))

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        ok = count(mid) <= k
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo = jnp.nextafter(lo, -jnp.inf)  # count(lo) counts only the -inf entries
    lo, hi = lax.fori_loop(0, iters, bisect, (lo, hi))
    lo = jnp.where(count(hi) <= k, hi, lo)  # everything fits: no band
    below = score <= lo[:, None]
    band = (score > lo[:, None]) & (score <= hi[:, None])
    n_below = _lane_sum(below.astype(jnp.int32))[:, None]
    chosen = below | (band & (_prefix_count(band) <= k - n_below))  # at most k per row
    first = chosen & (False if lead is None else lead)
    counts = _prefix_count(jnp.stack([first, chosen]))  # inclusive; the last column = totals
    n_first = counts[0, :, -1:]
    pos = jnp.where(first, counts[0] - 1, n_first + counts[1] - counts[0] - 1)
    index = jnp.broadcast_to(jnp.arange(score.shape[1], dtype=jnp.int32), score.shape)
    idx = _put_rows(index, jnp.where(chosen, pos, k), k)
    filled = jnp.arange(k)[None, :] < counts[1, :, -1:]
    return idx, filled
