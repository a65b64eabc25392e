"""The dcd solver of the SVM bank: liblinear's dual coordinate descent, vectorised over places.

One ``lax.scan`` step updates dual coordinate ``i`` of every place of a block at once ((C, D)
vector ops), in a pseudo-random order shared by the places, so a place's iterates do not depend
on which places share its block. A block runs ``full_epochs`` full sweeps
(:func:`_full_epoch`), then working-set phases (shrinking in bulk, :func:`_ws_phase`): each
starts with the duality-gap certificate over all points (:func:`_full_check`), keeps per place
the coordinates least settled at a bound (:func:`_select_working_set`), copies their points into
one contiguous block and sweeps only those. A place stops when liblinear's projected-gradient gap
drops below ``tol`` or its relative duality gap below ``gap_tol`` (weak duality makes the latter
a certificate: ``P(w) ≤ P* / (1 − gap_tol)``). ``docs/notes/svm-solver.md`` has the timings
behind the defaults and what was tried and not kept.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from placechange_jax.ops.chunks import map_place_chunks

from .objective import SVMInfo, _loss_terms
from .primitives import _compact_below, _lane_sum, _smallest, _sweep_order, _uniform

_ORDERS = 16  # random slot orders the working-set sweeps cycle through
_CHUNK = 32  # steps per static scan in a working-set sweep of traced length
DCD_BLOCK = 16  # places per dcd cache block (train_svm_bank's default)


class _DCDState(NamedTuple):
    alpha: jax.Array  # (C, N) dual variables, 0 <= alpha <= U
    w: jax.Array  # (C, D) w = sum_i alpha_i y_i x_i
    wb: jax.Array  # (C,) weight of the constant feature s
    active: jax.Array  # (C,) bool, place not yet converged
    epochs: jax.Array  # (C,) int32 sweeps (full or working-set) the place ran
    pg_gap: jax.Array  # (C,)
    rel_gap: jax.Array  # (C,)
    sweeps: jax.Array  # () int32 sweeps the block ran (the epoch cap counts these)
    phase: jax.Array  # () int32 working-set phases done


class _Block(NamedTuple):
    """One block's dual problem, fixed while it is solved (built by :func:`_block`)."""

    x: jax.Array  # (C, N, D) points, input dtype (cast one row at a time)
    mask: jax.Array  # (C, N) bool valid points
    yy: jax.Array  # (C, N) labels ±1 in the compute dtype
    c: jax.Array  # (C,) cost
    upper: jax.Array  # (C,) box bound of α: C (hinge) or +inf (squared hinge)
    diag: jax.Array  # (C,) diagonal of the dual Hessian: 0 (hinge) or 1 / (2C)
    qd: jax.Array  # (C, N) Q_ii of the augmented point [x_i, s]
    s: float  # intercept_scaling
    loss: str
    unroll: int

    @property
    def dtype(self) -> Any:
        return self.yy.dtype


def _block(x, y, mask, c, *, loss, s, dtype, unroll) -> _Block:
    """The block's fixed problem data: labels ±1, box bounds, diagonal and Q_ii."""
    yy = jnp.where(y > 0, 1.0, -1.0).astype(dtype)  # (C, N)
    c = c.astype(dtype)
    # L1 loss (hinge): box [0, C], no diagonal. L2 loss: [0, inf), diagonal 1 / (2C).
    if loss == "hinge":
        upper, diag = c, jnp.zeros_like(c)
    else:
        upper, diag = jnp.full_like(c, jnp.inf), 0.5 / c
    sq = jnp.sum(jnp.square(x.astype(dtype)), axis=-1)  # (C, N) ‖x_i‖²
    qd = sq + s * s + diag[:, None]  # Q_ii of the augmented point [x_i, s] (>= s² > 0)
    return _Block(x, mask, yy, c, upper, diag, qd, s, loss, unroll)


def _projected(g, a, ub):
    """liblinear's projected gradient: ``g`` clipped where ``a`` sits at a bound of [0, ub]."""
    return jnp.where(a <= 0, jnp.minimum(g, 0.0), jnp.where(a >= ub, jnp.maximum(g, 0.0), g))


def _sweep(pb: _Block, row: Callable, w, wb, perm, alpha, yv, qv):
    """DCD steps on the coordinates ``perm`` (T,), ``row(j)`` -> (C, D); returns new α (T, C).

    ``alpha/yv/qv (T, C)`` are the visited coordinates' values, in visiting order.

    ``qv`` is Q_ii, or +inf for a slot that must not move (padding, a converged place):
    its step ``g / Q_ii`` is then exactly 0, so no mask is needed in the step. Returns the
    new ``w, wb`` and the visited coordinates' new α. The step is kept to as few XLA
    kernels as possible (each costs ~60 ns of dispatch on XLA:CPU).
    """
    dtype, s, diag, upper = pb.dtype, pb.s, pb.diag, pb.upper

    def step(carry, inp):
        w, wb = carry
        j, a, yi, qi = inp  # () and (C,) x3: slot j of every place
        xi = row(j).astype(dtype)  # (C, D)
        g = yi * (_lane_sum(w * xi) + wb * s) - 1.0 + diag * a  # dual gradient
        a_new = jnp.clip(a - g / qi, 0.0, upper)
        d = (a_new - a) * yi  # (C,)
        return (w + d[:, None] * xi, wb + d * s), a_new

    (w, wb), a_new = lax.scan(step, (w, wb), (perm, alpha, yv, qv), unroll=pb.unroll)
    return w, wb, a_new


def _sweep_prefix(pb: _Block, xs, w, wb, perm, length, lengths, alpha, yv, qv):
    """:func:`_sweep` over the first ``length`` (traced) entries of ``perm``, slot-major.

    ``xs (M, C, D)``, ``alpha/yv/qv (M, C)``; place ``c`` moves only at slots below
    ``lengths[c]`` (<= length). Runs whole static scans of ``_CHUNK`` steps (a ``lax.scan``
    step is about half the cost of a ``fori_loop`` step with a traced bound) until
    ``length`` is covered; the steps past it are masked (Q = +inf).
    """
    inf = jnp.asarray(jnp.inf, pb.dtype)
    m = perm.shape[0]
    pad = -(-m // _CHUNK) * _CHUNK - m
    live = jnp.arange(m + pad) < length
    perm_p = jnp.pad(perm, (0, pad))
    take = lambda a: jnp.pad(a, ((0, pad), (0, 0)))[perm_p]  # (M', C) in visiting order
    a_v, y_v = take(alpha), take(yv)
    moves = live[:, None] & (perm_p[:, None] < lengths[None, :])
    q_v = jnp.where(moves, take(qv), inf)
    row = lambda j: lax.dynamic_index_in_dim(xs, j, axis=0, keepdims=False)

    def chunk(carry):
        k, w, wb, out = carry
        sl = lambda a: lax.dynamic_slice_in_dim(a, k * _CHUNK, _CHUNK, axis=0)
        w, wb, a_new = _sweep(pb, row, w, wb, sl(perm_p), sl(a_v), sl(y_v), sl(q_v))
        return k + 1, w, wb, lax.dynamic_update_slice_in_dim(out, a_new, k * _CHUNK, 0)

    n_chunks = (length + _CHUNK - 1) // _CHUNK
    _, w, wb, out = lax.while_loop(lambda c: c[0] < n_chunks, chunk, (0, w, wb, a_v))
    alpha = alpha.at[jnp.where(live, perm_p, m)].set(out, mode="drop")
    return w, wb, alpha


def _full_check(pb: _Block, alpha, w, wb):
    """(pg_gap, rel_gap, g) per place from one pass over all points at the current iterate.

    pg_gap: liblinear's max PG − min PG over all valid coordinates. rel_gap:
    (P(w) − D(α)) / P(w) with the dual D(α) = Σα − ½‖w̃‖² − ½ Σ diag α²; weak duality makes
    it >= 0 up to rounding (the duality-gap certificate). g: (C, N) dual gradient.
    """
    dtype, mask, yy, diag = pb.dtype, pb.mask, pb.yy, pb.diag
    inf = jnp.asarray(jnp.inf, dtype)
    f = jnp.einsum("cnd,cd->cn", pb.x.astype(dtype), w) + (wb * pb.s)[:, None]  # (C, N)
    g = yy * f - 1.0 + diag[:, None] * alpha  # (C, N) dual gradient
    pg = _projected(g, alpha, pb.upper[:, None])
    pg_gap = jnp.max(jnp.where(mask, pg, -inf), axis=1) - jnp.min(jnp.where(mask, pg, inf), axis=1)
    pg_gap = jnp.where(jnp.any(mask, axis=1), pg_gap, 0.0)
    terms = jnp.where(mask, _loss_terms(yy * f, pb.loss), 0.0)
    half_w2 = 0.5 * (jnp.sum(w * w, axis=-1) + wb * wb)
    primal = half_w2 + pb.c * jnp.sum(terms, axis=1)
    dual = jnp.sum(alpha, axis=1) - half_w2 - 0.5 * diag * jnp.sum(alpha * alpha, axis=1)
    return pg_gap, (primal - dual) / jnp.maximum(primal, jnp.finfo(dtype).tiny), g


def _record(st: _DCDState, pg_gap, rel_gap, check, *, tol, gap_tol) -> _DCDState:
    """Stores a check's gaps (where ``check``) and freezes the places it found converged."""
    done = check & ((pg_gap <= tol) | (rel_gap <= gap_tol))
    keep = lambda new, old: jnp.where(st.active & check, new, old)
    return st._replace(
        active=st.active & ~done,
        pg_gap=keep(pg_gap, st.pg_gap),
        rel_gap=keep(rel_gap, st.rel_gap),
    )


def _full_epoch(
    pb: _Block, st: _DCDState, key, *, gap_every, full_cap, max_epochs, tol, gap_tol
) -> _DCDState:
    """Stage 1: one sweep over all N coordinates, then the gap check every ``gap_every``."""
    inf = jnp.asarray(jnp.inf, pb.dtype)
    n = pb.x.shape[1]
    perm = _sweep_order(jax.random.fold_in(key, st.sweeps), n)
    row = lambda j: lax.dynamic_index_in_dim(pb.x, j, axis=1, keepdims=False)
    q = jnp.where(pb.mask & st.active[:, None], pb.qd, inf)
    take = lambda a: a[:, perm].T  # (N, C) in visiting order
    w, wb, a_new = _sweep(pb, row, st.w, st.wb, perm, take(st.alpha), take(pb.yy), take(q))
    alpha = st.alpha.at[:, perm].set(a_new.T, unique_indices=True)
    st = st._replace(
        alpha=alpha,
        w=w,
        wb=wb,
        epochs=st.epochs + st.active.astype(jnp.int32),
        sweeps=st.sweeps + 1,
    )
    # The first working-set phase starts with a full check: none needed just before it.
    check = ((st.sweeps % gap_every == 0) & (st.sweeps < full_cap)) | (st.sweeps == max_epochs)
    pg_gap, rel_gap = lax.cond(
        check,
        lambda *a: _full_check(pb, *a)[:2],
        lambda *_: (jnp.full_like(pb.c, inf), jnp.full_like(pb.c, inf)),
        alpha,
        w,
        wb,
    )
    return _record(st, pg_gap, rel_gap, check, tol=tol, gap_tol=gap_tol)


def _select_working_set(pb: _Block, st: _DCDState, g, key, *, ws_size, ws_margin):
    """Stage 2's selection: each place's ``ws_size`` coordinates least settled at a bound.

    Returns ``idx, filled (C, M)`` (the slots' coordinates, unsettled ones first),
    ``lengths (C,)`` (how many slots each place sweeps) and their max ``length`` ().
    """
    dtype, mask = pb.dtype, pb.mask
    n = mask.shape[1]
    inf = jnp.asarray(jnp.inf, dtype)
    # Which coordinates to sweep: the free ones first, in a random order, so when they
    # outnumber M each phase takes a fresh random subset of them; then those whose gradient
    # pushes them off their bound, most pushed first; then the bound ones held least firmly.
    # Ranking the free ones by |g| instead picked one class's points whenever w passed near
    # 0 (all free points of a class then share g = ±b − 1), and a phase on those swung b
    # between ±1: some places crawled at a 50 % gap to max_epochs; the random ranks also need
    # ~15 % fewer sweeps on the benchmark. (Mixing the pushed-off ones into the random ranks
    # too was as fast there but slow at tight tolerances, where tiny pushes abound.) One rank
    # per coordinate index, shared by the places (as the sweep orders are), so a place's
    # working sets do not depend on its block.
    k_free = jax.random.fold_in(key, -1 - st.phase)
    top = jnp.max(jnp.where(mask, jnp.abs(g), 0.0), axis=1, keepdims=True) + 1.0
    push = jnp.where(st.alpha <= 0, g, -g)  # at a bound: how firmly it is held there
    free = (st.alpha > 0) & (st.alpha < pb.upper[:, None])
    rank = -top * (1.0 + _uniform(k_free, n, dtype))  # below every push
    settled = jnp.where(mask, jnp.where(free, rank, push), inf)
    # The unsettled ones (free, or pushed off their bound: settled < 0) take the first
    # slots, and place p sweeps only its first L_p (them plus a ws_margin of the next least
    # firmly bound): late phases need ~40 % of the slots (an optimum has at most about D + 1
    # free points). The block's sweeps run max L_p steps; each visits the slots in the order
    # of one fixed random permutation of all M restricted below that, so a place's visits
    # (and its iterates) do not depend on the other places' L.
    idx, filled = _smallest(settled, ws_size, lead=settled < 0)  # (C, M)
    n_unsettled = jnp.sum(filled & (jnp.take_along_axis(settled, idx, axis=1) < 0), axis=1)
    extra = (n_unsettled * ws_margin).astype(jnp.int32) + 1
    lengths = jnp.where(st.active, jnp.minimum(ws_size, n_unsettled + extra), 0)
    return idx, filled, lengths, jnp.max(lengths)


def _ws_phase(
    pb: _Block,
    st: _DCDState,
    key,
    orders_table,
    *,
    ws_size,
    ws_epochs,
    ws_margin,
    max_epochs,
    tol,
    gap_tol,
) -> _DCDState:
    """Stage 2: one working-set phase: full check, selection, gather, ``ws_epochs`` sweeps."""
    inf = jnp.asarray(jnp.inf, pb.dtype)
    cp, n = pb.mask.shape
    lanes = jnp.arange(cp)[:, None]
    pg_gap, rel_gap, g = _full_check(pb, st.alpha, st.w, st.wb)
    st = _record(st, pg_gap, rel_gap, jnp.bool_(True), tol=tol, gap_tol=gap_tol)
    idx, filled, lengths, length = _select_working_set(
        pb, st, g, key, ws_size=ws_size, ws_margin=ws_margin
    )
    rows = (st.phase * ws_epochs + jnp.arange(ws_epochs)) % orders_table.shape[0]
    orders = _compact_below(orders_table[rows], length)  # (E, M): slots < length first
    xw = pb.x[lanes.T, idx.T]  # (M, C, D): slot j of every place is one contiguous slab
    pick = lambda a: jnp.take_along_axis(a, idx, axis=1).T  # (M, C)
    yw = pick(pb.yy)
    qw = jnp.where((filled & st.active[:, None]).T, pick(pb.qd), inf)

    def inner(carry):
        aw, w, wb, e, sweeps = carry
        w, wb, aw = _sweep_prefix(pb, xw, w, wb, orders[e], length, lengths, aw, yw, qw)
        return aw, w, wb, e + 1, sweeps + 1

    carry = (pick(st.alpha), st.w, st.wb, 0, st.sweeps)
    aw, w, wb, ran, sweeps = lax.while_loop(
        lambda cr: (cr[3] < ws_epochs) & (cr[4] < max_epochs), inner, carry
    )
    return st._replace(
        alpha=st.alpha.at[lanes, jnp.where(filled, idx, n)].set(aw.T, mode="drop"),
        w=w,
        wb=wb,
        epochs=st.epochs + jnp.where(st.active, ran, 0).astype(jnp.int32),
        sweeps=sweeps,
        phase=st.phase + 1,
    )


def _dcd_chunk(
    start,
    x,
    y,
    mask,
    c,
    key,
    *,
    loss,
    tol,
    gap_tol,
    max_epochs,
    s,
    dtype,
    unroll,
    gap_every,
    full_epochs,
    ws_size,
    ws_epochs,
    ws_margin,
):
    """Dual coordinate descent on one block of places. x (C, N, D), y/mask (C, N), c (C,).

    liblinear's L1/L2-loss dual CD vectorised over the C places: step ``t`` of a sweep updates
    coordinate ``perm[t]`` of every place at once (a (C, D) slice of points, one dot and one
    axpy), in a random order per sweep shared by the places (:func:`_sweep_order`, seeded by
    ``key``, the phase and the sweep only, so a place's iterates do not depend on its block).

    Two stages:

    1. ``full_epochs`` sweeps over all N coordinates (a duality-gap check every ``gap_every``).
    2. Working-set phases (shrinking, done in bulk): from the gradient of a full pass over the
       data, each place keeps the ``ws_size`` coordinates least settled at a bound (the free
       ones first, in a random order — a random subset when they outnumber the slots — then
       those whose gradient pushes them off their bound, then those held least firmly there),
       gathers their points into a contiguous (ws_size, C, D) copy, the unsettled ones (free
       or pushed off) first, and runs ``ws_epochs`` sweeps over only those. Place p's sweeps
       visit its first ``L_p`` slots (its unsettled count plus ``ws_margin`` of it), each in a
       random order; the block's sweeps run ``max L_p`` steps. The other α stay fixed.
       Every phase starts with the full check, so a place stops only on a full-data
       certificate: ``pg_gap <= tol`` or ``rel_gap <= gap_tol`` over all of its points.

    Why bulk phases instead of liblinear's per-step shrinking: skipping coordinates one at a
    time needs a per-place row gather every step (several times a contiguous slice on
    XLA:CPU); one gather per phase costs a fraction of a sweep, and a working set of a fifth of
    the points makes each of its sweeps ~5× cheaper. A place's iterates do not depend on its
    block except through the block's sweep cap (``max_epochs`` counts the block's sweeps).
    """
    del start  # the permutations are shared by all places
    cp, n, _ = x.shape
    pb = _block(x, y, mask, c, loss=loss, s=s, dtype=dtype, unroll=unroll)
    gaps = {"tol": tol, "gap_tol": gap_tol}

    # Stage 1: full sweeps.
    full_cap = max_epochs if ws_size >= n else min(full_epochs, max_epochs)
    full_epoch = lambda st: _full_epoch(
        pb, st, key, gap_every=gap_every, full_cap=full_cap, max_epochs=max_epochs, **gaps
    )

    # Stage 2: working-set phases. Their sweeps cycle through a table of random orders of the
    # M slots, made once per block (a fresh Feistel order per sweep cost ~0.1 ms of key
    # derivation and cycle walking, a quarter of a late-phase sweep).
    order_keys = jax.random.split(jax.random.fold_in(key, 1 << 30), _ORDERS)
    orders_table = jax.vmap(lambda k: _sweep_order(k, ws_size))(order_keys)  # (T, M)
    phase = lambda st: _ws_phase(
        pb,
        st,
        key,
        orders_table,
        ws_size=ws_size,
        ws_epochs=ws_epochs,
        ws_margin=ws_margin,
        max_epochs=max_epochs,
        **gaps,
    )

    st = _DCDState(
        alpha=jnp.zeros((cp, n), dtype),
        w=jnp.zeros((cp, x.shape[2]), dtype),
        wb=jnp.zeros((cp,), dtype),
        active=jnp.any(mask, axis=1),
        epochs=jnp.zeros((cp,), jnp.int32),
        pg_gap=jnp.zeros((cp,), dtype),
        rel_gap=jnp.zeros((cp,), dtype),
        sweeps=jnp.int32(0),
        phase=jnp.int32(0),
    )
    st = lax.while_loop(lambda s_: jnp.any(s_.active) & (s_.sweeps < full_cap), full_epoch, st)
    if ws_size < n:
        st = lax.while_loop(lambda s_: jnp.any(s_.active) & (s_.sweeps < max_epochs), phase, st)
        # The epoch cap can end a phase before its check: one last full check records the gap.
        last_check = lambda s_: _record(
            s_, *_full_check(pb, s_.alpha, s_.w, s_.wb)[:2], s_.active, **gaps
        )
        st = lax.cond(jnp.any(st.active), last_check, lambda s_: s_, st)
    return st.w, st.wb * s, SVMInfo(st.epochs, st.pg_gap, st.rel_gap)


def dcd_bank(x, y, mask, c, key, *, dcd_block: int = DCD_BLOCK, **solver) -> tuple:
    """:func:`_dcd_chunk` over blocks of ``dcd_block`` places; returns ``(w, b, SVMInfo)``.

    Cache blocking: the places are solved ``dcd_block`` at a time (``lax.map``), so one block's
    points (dcd_block·N·D values) stay in cache across its epochs. The blocks also bound the
    memory, so no place chunks are cut around them: a chunk level only added a copy of each
    chunk (1,731 places in chunks of 224: 0.77x the time without it). The same key for every
    block: a place's permutations do not depend on its block.
    """
    block_fn = functools.partial(_dcd_chunk, **solver)
    fn = lambda start, *a: block_fn(start, *a, key)
    return map_place_chunks(fn, (x, y, mask, c), x.shape[0], dcd_block)
