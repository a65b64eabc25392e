"""The nuisance rules' kernels: which of a query's features survive (``docs/design.md`` §3.17).

:func:`nuisance_keep` (``nuisance.drop=percent``) keeps all but the top ``ceil(tn/100 * n)`` of a
query's ``n`` valid features by nuisance score; :func:`nuisance_keep_decision` (``decision``) drops
those scored > 0, at most ``max_drop`` of them. Among equal scores the lower feature index is kept.
Both are jitted over padded (Q, F) batches with a mask; :mod:`.rule` picks one.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import ConfigError

__all__ = ["n_drop", "nuisance_keep", "nuisance_keep_decision", "survivor_order"]


def _keep_one(scores, valid, tn):
    """One query: (F,), (F,) bool, scalar -> (F,) bool keep mask."""
    f = scores.shape[0]
    idx = jnp.arange(f)
    n = valid.sum()
    # ceil(tn/100 * n), computed as ceil(tn * n / 100) so that e.g. tn=30, n=10 gives exactly 3.
    n_drop = jnp.ceil(tn * n.astype(jnp.float32) / 100.0).astype(jnp.int32)
    # Drop order: valid first, score descending, higher index first (lexsort: last key primary).
    order = jnp.lexsort((-idx, -scores, ~valid))  # (F,)
    pos = jnp.zeros(f, jnp.int32).at[order].set(jnp.arange(f, dtype=jnp.int32))  # inverse perm
    return valid & (pos >= n_drop)


@jax.jit
def _keep_batched(scores, valid, tn):
    """(Q, F) float, (Q, F) bool, scalar -> (Q, F) bool."""
    return jax.vmap(_keep_one, in_axes=(0, 0, None))(scores, valid, tn)


def nuisance_keep(scores, n_valid_or_mask, tn: float) -> jax.Array:
    """Keeps all but the top ``ceil(tn/100 * n)`` of a query's ``n`` valid features.

    Higher score = more nuisance. Among equal scores the lower feature index is kept (the higher
    index is dropped first). ``tn = 0`` keeps every valid feature; padded features are never kept.

    Args:
      scores: (F,) or (Q, F) nuisance scores.
      n_valid_or_mask: number of valid (leading) features -- an int, or (Q,) ints for a batch --
        or a bool mask with the shape of ``scores``.
      tn: ``Tn`` in percent, in ``[0, 100)`` (a traced scalar is accepted, unchecked).

    Returns:
      bool mask with the shape of ``scores``.
    """
    if isinstance(tn, int | float | np.number) and not 0 <= float(tn) < 100:
        raise ConfigError(f"nuisance.tn={tn!r}: Tn is a percentage in [0, 100)")
    scores = jnp.asarray(scores, jnp.float32)
    single = scores.ndim == 1
    if scores.ndim not in (1, 2):
        raise ValueError(f"scores: expected (F,) or (Q, F), got shape {scores.shape}")
    s2 = scores[None] if single else scores  # (Q, F)
    m = jnp.asarray(n_valid_or_mask)
    if m.dtype == jnp.bool_:
        if m.shape != scores.shape:
            raise ValueError(f"mask: expected shape {scores.shape} like scores, got {m.shape}")
        valid = m[None] if single else m
    else:
        counts = jnp.broadcast_to(m, s2.shape[:1]) if m.ndim == 0 else m
        if counts.shape != s2.shape[:1]:
            raise ValueError(f"n_valid: expected a scalar or shape {s2.shape[:1]}, got {m.shape}")
        valid = jnp.arange(s2.shape[1])[None, :] < counts[:, None]  # (Q, F)
    keep = _keep_batched(s2, valid, jnp.asarray(tn, jnp.float32))
    return keep[0] if single else keep


def _keep_decision_one(scores, valid, max_drop):
    """One query: drop score > 0, at most ``floor(max_drop * n)`` of its ``n`` valid features.

    Beyond the cap the highest-scoring are dropped, in the percent rule's order (score
    descending, higher index first), so among equal scores the lower index is kept.
    """
    f = scores.shape[0]
    idx = jnp.arange(f)
    cap = jnp.floor(max_drop * valid.sum().astype(jnp.float32) + 1e-6).astype(jnp.int32)
    order = jnp.lexsort((-idx, -scores, ~valid))  # drop order (as _keep_one)
    pos = jnp.zeros(f, jnp.int32).at[order].set(jnp.arange(f, dtype=jnp.int32))
    return valid & ~((scores > 0) & (pos < cap))


_keep_decision = jax.jit(jax.vmap(_keep_decision_one, in_axes=(0, 0, None)))


def nuisance_keep_decision(scores, mask, max_drop: float = 1.0) -> jax.Array:
    """``nuisance.drop=decision``: drops the features the predictor itself calls nuisance.

    A feature is dropped when its nuisance score is ``> 0`` (the SVM's decision), so a place with
    few nuisances loses few features — but never more than ``max_drop`` (``nuisance.max_drop``)
    of a query's valid features: past that share the highest-scoring go first (ties: the lower
    index is kept), so a predictor that calls everything nuisance cannot empty a query
    (``docs/design.md`` §3.17). Padded features (``mask`` False) are never kept.

    Args:
      scores: (F,) or (Q, F) nuisance scores (higher = more nuisance).
      mask: bool with the shape of ``scores``, True for real features.
      max_drop: the largest share of a query's features dropped, in (0, 1]; 1 = no cap.

    Returns:
      bool keep mask with the shape of ``scores``.
    """
    if isinstance(max_drop, int | float | np.number) and not 0 < float(max_drop) <= 1:
        raise ConfigError(f"nuisance.max_drop={max_drop!r}: a share of the features in (0, 1]")
    scores = jnp.asarray(scores, jnp.float32)
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_ or mask.shape != scores.shape:
        raise ValueError(
            f"mask: expected a bool mask of shape {scores.shape} like scores, "
            f"got {mask.dtype} {mask.shape}"
        )
    single = scores.ndim == 1
    s2, m2 = (scores[None], mask[None]) if single else (scores, mask)
    keep = _keep_decision(s2, m2, jnp.asarray(max_drop, jnp.float32))
    return keep[0] if single else keep


def n_drop(n: int, tn: float) -> int:
    """Host-side ``ceil(tn/100 * n)`` as :func:`nuisance_keep` computes it (for reports)."""
    return int(math.ceil(tn * n / 100.0))


def survivor_order(score: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Feature indices along the last axis, survivors first, best score first.

    Ties keep the lower feature index first (a stable sort), as the rank metric orders them.
    """
    return np.argsort(-np.where(keep, score, -np.inf), axis=-1, kind="stable")
