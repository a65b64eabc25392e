"""NBNN image-to-class distance (DESIGN.md §3): D(j -> k) = sum_{a in j} min_{b in k} |a - b|_1.

Simple first version; kept API: nbnn_distance, nbnn_distances.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _ones(x: jax.Array) -> jax.Array:
    return jnp.ones(x.shape[:-1], bool)


@jax.jit
def nbnn_distance(q, k, q_mask=None, k_mask=None) -> jax.Array:
    """(M, C), (K, C) -> scalar."""
    q_mask = _ones(q) if q_mask is None else q_mask
    k_mask = _ones(k) if k_mask is None else k_mask
    q = q.astype(jnp.float32)
    k = k.astype(jnp.float32)

    def row(a):
        d = jnp.abs(a[None, :] - k).sum(-1)  # (K,)
        return jnp.min(jnp.where(k_mask, d, jnp.inf))

    mins = jax.lax.map(row, q)  # (M,)
    mins = jnp.where(q_mask & jnp.any(k_mask), mins, 0.0)
    return mins.sum()


@jax.jit
def nbnn_distances(q, k, q_mask=None, k_mask=None) -> jax.Array:
    """(B, M, C), (B, K, C) -> (B,)."""
    q_mask = _ones(q) if q_mask is None else q_mask
    k_mask = _ones(k) if k_mask is None else k_mask
    return jax.vmap(nbnn_distance)(q, k, q_mask, k_mask)
