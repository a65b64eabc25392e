"""Classifier families: what a place classifier is, independent of how the bank trains it.

A family is a pair of pure functions ``init(key, d) -> params`` and
``apply(params, x (N, D)) -> scores (N,)`` (higher = positive class) plus its training objective
``loss(params, x, y, mask, c) -> scalar``. :func:`placechange_jax.predictors.train.train_bank`
trains any family for every place at once; a family may also carry an exact batched solver
(``fit``), which the bank uses with ``solver="auto"`` without knowing which family it has.

The factories are cached, so ``linear_svm() is linear_svm()``: a family is hashable and equal
across calls, and the bank's jitted trainer compiles once per family and shape.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from placechange_jax.names import FAMILIES
from placechange_jax.ops import svm


class ClassifierFamily(NamedTuple):
    """A classifier family (see the module docstring).

    Attributes:
      name: label recorded in results (``"linear_svm"``, ``"mlp"``).
      init: ``init(key, d) -> params`` (a pytree).
      apply: ``apply(params, x (N, D)) -> (N,)`` scores, higher = positive class.
      loss: ``loss(params, x (N, D), y (N,), mask (N,), c) -> ()`` objective to minimise.
      fit: optional exact bank solver ``fit(x (P, N, D), y, mask, c (P,), key, *, tol,
        place_chunk) -> (params stacked on P, trained (P,))``; ``None`` = generic optax loop.
    """

    name: str
    init: Callable[[jax.Array, int], Any]
    apply: Callable[[Any, jax.Array], jax.Array]
    loss: Callable[..., jax.Array]
    fit: Callable[..., tuple[Any, jax.Array]] | None = None


def _hinge_terms(scores: jax.Array, y: jax.Array, mask: jax.Array, loss: str) -> jax.Array:
    """Σ over valid points of max(0, 1 − y·score) (or its square). y > 0 is positive."""
    yy = jnp.where(y > 0, 1.0, -1.0)
    h = jnp.maximum(0.0, 1.0 - yy * scores)
    h = h if loss == "hinge" else h * h
    return jnp.sum(jnp.where(mask, h, 0.0))


@functools.cache
def linear_svm(loss: str = "hinge", intercept_scaling: float = 1.0) -> ClassifierFamily:
    """Linear SVM: params ``SVMParams(w (D,), b ())``; exact dual-CD solver as ``fit``.

    The loss is liblinear's primal ``½ (‖w‖² + (b/s)²) + c Σ hinge`` (regularised intercept, as
    :func:`placechange_jax.ops.svm.svm_objective` with ``regularize_bias=True``).
    """
    if loss not in svm.LOSSES:
        raise ValueError(f"classifier.loss={loss!r}: expected one of {svm.LOSSES}")

    def init(key: jax.Array, d: int) -> svm.SVMParams:
        del key
        return svm.SVMParams(jnp.zeros((d,), jnp.float32), jnp.zeros((), jnp.float32))

    def apply(params: svm.SVMParams, x: jax.Array) -> jax.Array:
        return x.astype(jnp.float32) @ params.w + params.b  # (N, D) @ (D,) -> (N,)

    def objective(params, x, y, mask, c):
        return svm.svm_objective(
            params, x, y, mask, c, loss=loss, intercept_scaling=intercept_scaling
        )

    def fit(x, y, mask, c, key, *, tol, place_chunk):
        p = svm.train_svm_bank(
            x,
            y,
            mask,
            c,
            key,
            loss=loss,
            gap_tol=tol,
            place_chunk=place_chunk,
            intercept_scaling=intercept_scaling,
        )
        return svm.SVMParams(p.w, p.b), p.trained

    return ClassifierFamily("linear_svm", init, apply, objective, fit)


class _MLP(nn.Module):
    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.relu(nn.Dense(self.hidden)(x))  # (N, D) -> (N, H)
        return nn.Dense(1)(h)[:, 0]  # (N,)


@functools.cache
def mlp(hidden: int = 64, loss: str = "hinge") -> ClassifierFamily:
    """A one-hidden-layer ReLU network (flax linen) with the SVM's objective.

    Loss: ``½ Σ‖kernel‖² + c Σ hinge`` (weight decay on the kernels, not the biases): the linear
    SVM's objective with the linear map replaced by the network, so the same ``c`` applies.
    """
    if loss not in svm.LOSSES:
        raise ValueError(f"classifier.loss={loss!r}: expected one of {svm.LOSSES}")
    net = _MLP(hidden)

    def init(key: jax.Array, d: int) -> Any:
        return net.init(key, jnp.zeros((1, d), jnp.float32))["params"]

    def apply(params: Any, x: jax.Array) -> jax.Array:
        return net.apply({"params": params}, x.astype(jnp.float32))

    def objective(params, x, y, mask, c):
        decay = sum(
            jnp.sum(jnp.square(leaf))
            for path, leaf in jax.tree_util.tree_leaves_with_path(params)
            if "kernel" in jax.tree_util.keystr(path)
        )
        return 0.5 * decay + c * _hinge_terms(apply(params, x), y, mask, loss)

    return ClassifierFamily("mlp", init, apply, objective)


def family_from(name: str, *, loss: str = "hinge", hidden: int = 64) -> ClassifierFamily:
    """The family called ``name`` with the ``classifier`` settings that shape it.

    The one name -> factory registry: the pipeline (``classifier.family``, ``nuisance.family``)
    and a loaded bank (its manifest) both build their families here, so a setting such as
    ``classifier.loss`` reaches every family that has it.

    Raises:
      ValueError: an unknown family name (callers re-raise it naming their setting).
    """
    if name == "linear_svm":
        return linear_svm(loss=loss)
    if name == "mlp":
        return mlp(hidden=hidden, loss=loss)
    raise ValueError(f"family={name!r}: expected {' | '.join(FAMILIES)}")
