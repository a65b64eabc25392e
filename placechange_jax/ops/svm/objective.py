"""The SVM bank's model and objective: params, diagnostics, scores, the primal and SVMlight's C.

Per place ``p`` with padded points ``x[p] (N, D)``, labels ``y[p] (N,)`` and a validity mask, the
bank minimises the liblinear primal

    P(w, b) = ½ (‖w‖² + (b / s)²) + c_p Σ_{valid i} max(0, 1 − y_i (w·x_i + b))

where ``s = intercept_scaling`` (default 1). This is how liblinear, and therefore scikit-learn's
``LinearSVC``, handles the intercept: it appends a constant feature ``s`` to every point and
learns its weight ``w_b`` like any other, so the bias ``b = s·w_b`` is regularised too. We do the
same, so our objective and liblinear's are the same function and can be compared directly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from placechange_jax.names import LOSSES


class SVMParams(NamedTuple):
    """A bank of linear classifiers, stacked on a leading place axis.

    Attributes:
      w: (P, D) weights (or (D,) for a single classifier).
      b: (P,) intercepts (or () for a single classifier).
      trained: (P,) bool, False for places that could not be trained (one class or no valid
        points); ``None`` when not known (e.g. params built by hand). Scoring ignores it.
    """

    w: jax.Array
    b: jax.Array
    trained: jax.Array | None = None


class SVMInfo(NamedTuple):
    """Solver diagnostics per place (returned with ``return_info=True``).

    Attributes:
      epochs: (P,) int32, sweeps (dcd: full and working-set sweeps; a working-set sweep visits
        only ``working_set`` of the points) or L-BFGS iterations (optax) the place ran.
      pg_gap: (P,) liblinear's projected-gradient gap at the last epoch (dcd); the final
        gradient norm of the (smoothed) objective (optax).
      rel_gap: (P,) relative duality gap (P(w) − D(α)) / P(w) at the end (dcd); −1 (optax, no
        dual iterate).
    """

    epochs: jax.Array
    pg_gap: jax.Array
    rel_gap: jax.Array


def svm_scores(params: SVMParams, x: jax.Array) -> jax.Array:
    """Decision values of each place's classifier on that place's own points.

    Args:
      params: ``w (P, D)``, ``b (P,)`` (or ``w (D,)``, ``b ()`` for one classifier).
      x: (P, N, D) points, any real or integer dtype (or (N, D) with a single classifier).

    Returns:
      (P, N) float32 scores ``w_p · x_pn + b_p`` (or (N,)); higher = positive class.
    """
    w = jnp.asarray(params.w)
    x = jnp.asarray(x)
    dt = jnp.promote_types(w.dtype, jnp.float32)
    if w.ndim == 1:
        return x.astype(dt) @ w.astype(dt) + params.b  # (N, D) @ (D,) -> (N,)
    # (P, N, D) . (P, D) -> (P, N)
    return jnp.einsum("pnd,pd->pn", x.astype(dt), w.astype(dt)) + jnp.asarray(params.b)[:, None]


def svm_scores_matrix(params: SVMParams, x: jax.Array) -> jax.Array:
    """Scores every feature against every place: ``(N, D) @ (D, P) + b``.

    Args:
      params: ``w (P, D)``, ``b (P,)``.
      x: (N, D) features (e.g. one query image's SIFT descriptors).

    Returns:
      (N, P) float32 scores.
    """
    w = jnp.asarray(params.w)
    dt = jnp.promote_types(w.dtype, jnp.float32)
    return jnp.asarray(x).astype(dt) @ w.astype(dt).T + jnp.asarray(params.b)[None, :]


def _loss_terms(margin: jax.Array, loss: str) -> jax.Array:
    """Per-point loss of margins ``y f(x)``: hinge ``max(0, 1 − m)`` or its square."""
    h = jnp.maximum(0.0, 1.0 - margin)
    return h if loss == "hinge" else h * h


def svm_objective(
    params: SVMParams,
    x: jax.Array,
    y: jax.Array,
    mask: jax.Array | None,
    c: jax.Array | float,
    *,
    loss: str = "hinge",
    regularize_bias: bool = True,
    intercept_scaling: float = 1.0,
) -> jax.Array:
    """Primal SVM objective of each place.

    ``½ (‖w‖² + (b/s)²) + c Σ_valid max(0, 1 − y (w·x + b))`` with ``s = intercept_scaling``.
    With ``regularize_bias=True`` (default) this is exactly the function liblinear /
    scikit-learn ``LinearSVC(loss="hinge", dual=True, intercept_scaling=s)`` minimises, because
    liblinear learns the intercept as the weight of an appended constant feature ``s`` (so
    ``b = s · w_b`` is regularised). To compare with a fitted ``LinearSVC``, evaluate this
    function on ``SVMParams(clf.coef_[0], clf.intercept_[0])``. ``regularize_bias=False`` gives
    the textbook ``½‖w‖² + c Σ hinge`` (the form in docs/design.md §3; it differs by ``½ (b/s)²``).
    ``loss="squared_hinge"`` squares each hinge term (liblinear's L2-loss SVM).

    Args:
      params: ``w (P, D)``, ``b (P,)`` (or ``w (D,)``, ``b ()`` with ``x (N, D)``).
      x: (P, N, D) points.
      y: (P, N) labels; ``y > 0`` is the positive class, anything else negative.
      mask: (P, N) bool, True for valid points (None: all valid).
      c: scalar or (P,) misclassification cost.
      loss: ``"hinge"`` or ``"squared_hinge"``.
      regularize_bias: include ``½ (b/s)²``.
      intercept_scaling: liblinear's ``s``.

    Returns:
      (P,) float32 objective (or a scalar for a single classifier).
    """
    _check_loss(loss)
    y = jnp.asarray(y)
    mask = jnp.ones(y.shape, bool) if mask is None else jnp.asarray(mask, bool)
    yy = jnp.where(y > 0, 1.0, -1.0)
    terms = jnp.where(mask, _loss_terms(yy * svm_scores(params, x), loss), 0.0)  # (P, N)
    w = jnp.asarray(params.w, jnp.float32)
    b = jnp.asarray(params.b, jnp.float32)
    reg = 0.5 * jnp.sum(w * w, axis=-1)
    if regularize_bias:
        reg = reg + 0.5 * (b / intercept_scaling) ** 2
    return reg + jnp.asarray(c, jnp.float32) * jnp.sum(terms, axis=-1)


def svmlight_c(
    x: jax.Array, mask: jax.Array | None = None, *, per_place: bool = False
) -> jax.Array:
    """SVMlight's default cost ``C = 1 / mean(x·x)`` over the valid points.

    Args:
      x: (P, N, D) or (N, D) points.
      mask: (P, N) / (N,) bool validity (None: all valid).
      per_place: one C per place ((P,)) instead of one over all valid points (scalar).

    Returns:
      Scalar (or (P,)) float32. A place (or input) with no valid points or all-zero points gets
      ``C = 1`` so the result is always finite.
    """
    x = jnp.asarray(x)
    sq = jnp.sum(jnp.square(x.astype(jnp.float32)), axis=-1)  # (..., N)
    mask = jnp.ones(sq.shape, bool) if mask is None else jnp.asarray(mask, bool)
    axes = (-1,) if per_place and x.ndim == 3 else None
    tot = jnp.sum(jnp.where(mask, sq, 0.0), axis=axes)
    cnt = jnp.sum(mask, axis=axes)
    mean = tot / jnp.maximum(cnt, 1)
    return jnp.where(mean > 0, 1.0 / jnp.where(mean > 0, mean, 1.0), 1.0)


def _check_loss(loss: str) -> None:
    if loss not in LOSSES:
        raise ValueError(f"svm loss={loss!r}: expected one of {LOSSES}")
