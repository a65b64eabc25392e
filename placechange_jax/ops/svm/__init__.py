"""Hinge-loss linear SVM banks: every place's SVM trained in one compiled call (docs/design.md §3).

Each place minimises liblinear's primal ``½ (‖w‖² + (b/s)²) + c_p Σ hinge`` (:mod:`.objective`;
the same function as scikit-learn's ``LinearSVC``, so the two compare directly). Two solvers:
``"dcd"`` (default), liblinear's dual coordinate descent vectorised over blocks of places with a
duality-gap certificate (:mod:`.dcd`, its XLA:CPU building blocks in :mod:`.primitives`), and
``"optax"``, primal L-BFGS (:mod:`.lbfgs`). Memory stays bounded: places go a block or a chunk
at a time through ``lax.map``, the last one aligned to the end, so ``x`` is never padded or
copied whole. Host-level spreading over threads and devices is
:mod:`placechange_jax.predictors.train`'s (with the ``linear_svm`` family). What was tuned, measured and dropped:
``docs/notes/svm-solver.md``.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from placechange_jax.ops.chunks import _balanced_chunk as _balanced_chunk
from placechange_jax.ops.chunks import map_place_chunks

from .dcd import DCD_BLOCK, dcd_bank
from .dcd import _dcd_chunk as _dcd_chunk
from .dcd import _DCDState as _DCDState
from .lbfgs import _lbfgs_place as _lbfgs_place
from .lbfgs import _optax_chunk as _optax_chunk
from .lbfgs import _smooth_hinge as _smooth_hinge
from .lbfgs import lbfgs_bank
from .objective import (
    LOSSES,
    SVMInfo,
    SVMParams,
    _check_loss,
    svm_objective,
    svm_scores,
    svm_scores_matrix,
    svmlight_c,
)
from .objective import _loss_terms as _loss_terms
from .primitives import _compact_below as _compact_below
from .primitives import _feistel as _feistel
from .primitives import _lane_sum as _lane_sum
from .primitives import _prefix_count as _prefix_count
from .primitives import _prefix_sum as _prefix_sum
from .primitives import _put_rows as _put_rows
from .primitives import _smallest as _smallest
from .primitives import _sweep_order as _sweep_order
from .primitives import _uniform as _uniform

SOLVERS = ("dcd", "optax")

__all__ = [
    "DCD_BLOCK",
    "LOSSES",
    "SOLVERS",
    "SVMInfo",
    "SVMParams",
    "map_place_chunks",
    "svm_objective",
    "svm_scores",
    "svm_scores_matrix",
    "svmlight_c",
    "train_svm_bank",
]


# train_svm_bank's static arguments (shapes and code paths); the numeric ones stay traced.
_STATIC = (
    "loss",
    "solver",
    "max_epochs",
    "place_chunk",
    "intercept_scaling",
    "dtype",
    "unroll",
    "gap_every",
    "dcd_block",
    "full_epochs",
    "working_set",
    "ws_epochs",
    "ws_margin",
    "steps",
    "stages",
    "return_info",
)


def _check_ws_margin(margin: float) -> None:
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"train_svm_bank: ws_margin={margin!r}: expected a finite value >= 0")


def _ws_size(n: int, fraction: float) -> int:
    """Working-set size of the dcd solver's shrinking phases: ``fraction`` of N, at least 32."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"train_svm_bank: working_set={fraction!r}: expected a fraction in (0, 1]")
    return min(n, max(32, math.ceil(fraction * n)))


def _check_shapes(x, y, mask, c) -> None:
    if x.ndim != 3:
        raise ValueError(f"train_svm_bank: x must be (P, N, D), got shape {x.shape}")
    if y.shape != x.shape[:2]:
        raise ValueError(f"train_svm_bank: y must be (P, N) = {x.shape[:2]}, got {y.shape}")
    if mask.shape != x.shape[:2]:
        raise ValueError(f"train_svm_bank: mask must be (P, N) = {x.shape[:2]}, got {mask.shape}")
    if c.shape not in ((), (x.shape[0],)):
        raise ValueError(
            f"train_svm_bank: c must be a scalar or (P,) = ({x.shape[0]},), got {c.shape}"
        )


@functools.partial(jax.jit, static_argnames=_STATIC)
def train_svm_bank(
    x: jax.Array,
    y: jax.Array,
    mask: jax.Array | None,
    c: jax.Array | float,
    key: jax.Array | None = None,
    *,
    loss: str = "hinge",
    solver: str = "dcd",
    tol: float = 1e-3,
    gap_tol: float = 1e-3,
    max_epochs: int = 1000,
    place_chunk: int = 256,
    intercept_scaling: float = 1.0,
    dtype: Any = jnp.float32,
    unroll: int = 1,
    gap_every: int = 2,
    dcd_block: int = DCD_BLOCK,
    full_epochs: int = 4,
    working_set: float = 0.2,
    ws_epochs: int = 10,
    ws_margin: float = 0.0,
    steps: int = 100,
    stages: int = 4,
    mu0: float = 0.1,
    return_info: bool = False,
) -> SVMParams | tuple[SVMParams, SVMInfo]:
    """Trains one linear SVM per place, all places in one compiled call.

    Minimises ``½ (‖w‖² + (b/s)²) + c_p Σ_valid max(0, 1 − y (w·x + b))`` per place (see
    :func:`svm_objective`; liblinear's intercept handling). ``c``, ``key``, ``tol``, ``gap_tol``
    and ``mu0`` are traced: ``jax.vmap(train_svm_bank, in_axes=(None, None, None, 0))(x, y, m,
    cs)`` sweeps C without retracing.

    Places that cannot be trained (all valid labels equal, or no valid point) get ``w = 0`` and
    ``b`` = their single label (±1), or 0 when empty, and ``trained = False``; never NaN.

    Args:
      x: (P, N, D) padded points; any float or integer dtype (uint8 SIFT, float16, ...). Cast to
        ``dtype`` one (P, D) row at a time inside each chunk, so narrow inputs stay narrow.
      y: (P, N) labels; ``y > 0`` is the positive class (+1), anything else negative (−1).
      mask: (P, N) bool, True for valid points; None: all valid. Masked points keep α = 0.
      c: scalar or (P,) cost (e.g. :func:`svmlight_c`).
      key: PRNG key for the coordinate permutations (default ``PRNGKey(0)``).
      loss: ``"hinge"`` (L1-loss SVM) or ``"squared_hinge"`` (L2-loss).
      solver: ``"dcd"`` (exact dual coordinate descent) or ``"optax"`` (primal L-BFGS).
      tol: dcd: stop a place when liblinear's projected-gradient gap is <= tol.
      gap_tol: dcd: stop a place when its relative duality gap is <= gap_tol (certifies
        ``P(w) <= P*/(1 − gap_tol)``).
      max_epochs: dcd: cap on the sweeps (full or working-set) a block of places runs.
      place_chunk: optax: most places trained together per ``lax.map`` step (memory bound);
        the chunks are made as even as their count allows. dcd ignores it: its ``dcd_block``
        blocks, one at a time, already bound the memory.
      intercept_scaling: liblinear's ``s``: value of the appended constant feature.
      dtype: compute dtype (float32; float64 with ``jax_enable_x64``).
      unroll: dcd: ``lax.scan`` unroll of the coordinate loop.
      gap_every: dcd: epochs between duality-gap checks (each costs one pass over the data).
      dcd_block: dcd: places solved together inside a chunk (``lax.map`` over blocks). Every
        epoch streams the block's points once, so a block small enough to stay in cache
        (16 × 2,048 × 128 float32 = 16 MiB) runs each coordinate step about 2× faster than
        a 256-place block streamed from DRAM; a place's result does not depend on it.
      full_epochs: dcd hinge: full sweeps before the working-set phases.
      working_set: dcd hinge: fraction of each place's points (at least 32) its working-set
        phases sweep; 1 turns shrinking off (full sweeps until convergence). squared_hinge
        always sweeps fully (most of its α are free, so there is little to shrink).
      ws_epochs: dcd hinge: sweeps over the working set per phase (the stopping rules are
        checked on all points between phases).
      ws_margin: dcd hinge: besides its unsettled slots (free, or pushed off their bound), a
        place's working-set sweeps visit this fraction of their count more of the least firmly
        bound ones (capped at the working set); 0 sweeps the unsettled ones only.
      steps: optax: L-BFGS iterations per smoothing stage.
      stages: optax hinge: smoothing stages, ``μ = mu0 · 10^−k``.
      mu0: optax hinge: first smoothing width.
      return_info: also return :class:`SVMInfo`.

    Returns:
      ``SVMParams(w (P, D), b (P,), trained (P,))`` in ``dtype``, and an :class:`SVMInfo` when
      ``return_info``.
    """
    _check_loss(loss)
    if solver not in SOLVERS:
        raise ValueError(f"train_svm_bank: solver={solver!r}: expected one of {SOLVERS}")
    x = jnp.asarray(x)
    y = jnp.asarray(y)
    mask = jnp.ones(y.shape, bool) if mask is None else jnp.asarray(mask, bool)
    c = jnp.asarray(c, dtype)
    _check_shapes(x, y, mask, c)
    ws_size = _ws_size(x.shape[1], working_set)
    _check_ws_margin(ws_margin)
    c = jnp.broadcast_to(c, (x.shape[0],))
    key = jax.random.PRNGKey(0) if key is None else key
    s = float(intercept_scaling)

    if solver == "dcd":
        w, b, info = dcd_bank(
            x, y, mask, c, key, dcd_block=dcd_block, loss=loss, tol=tol, gap_tol=gap_tol,
            max_epochs=max_epochs, s=s, dtype=dtype, unroll=unroll,
            gap_every=max(1, int(gap_every)), full_epochs=max(0, int(full_epochs)),
            ws_size=ws_size if loss == "hinge" else x.shape[1],
            ws_epochs=max(1, int(ws_epochs)), ws_margin=float(ws_margin),
        )  # fmt: skip
    else:
        solver_kw = dict(loss=loss, steps=steps, stages=stages, mu0=mu0, s=s, dtype=dtype)
        w, b, info = lbfgs_bank(x, y, mask, c, key, place_chunk=place_chunk, **solver_kw)
    params = _untrainable_as_labels(w, b, y, mask, dtype)
    return (params, info) if return_info else params


def _untrainable_as_labels(w, b, y, mask, dtype) -> SVMParams:
    """``SVMParams`` with ``trained``; a one-class or empty place gets w = 0, b = its label."""
    pos = jnp.any(mask & (y > 0), axis=1)  # (P,)
    neg = jnp.any(mask & (y <= 0), axis=1)
    trained = pos & neg
    w = jnp.where(trained[:, None], w, 0.0).astype(dtype)
    label = jnp.where(pos, 1.0, jnp.where(neg, -1.0, 0.0))
    b = jnp.where(trained, b, label).astype(dtype)
    return SVMParams(w, b, trained)
