"""A learned metric for the place memory (``anomaly.projection=learned``, docs/design.md §7).

One small network, shared by every place, maps a scaled SIFT descriptor to a unit vector; the
memory's distances are then taken between projected rows. It is learned from the map itself:
each successive-frame match (one physical point seen from two nearby poses) is a positive pair,
and the batch's other pairs whose anchor lies in another place are its negatives (InfoNCE at
temperature ``tau``, both directions). So the distance learns to ignore what varies between two
views of one point and to keep what tells it from points elsewhere. Training is one jitted call
(optax Adam under ``lax.scan``), deterministic for a seed.

:func:`match_pairs` collects the pairs, :func:`train_projection` fits the network,
:func:`project` applies it (params are a plain dict of arrays: what the bank stores).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from placechange_jax.names import PROJECTIONS
from placechange_jax.predictors.scaling import scale_descriptors

__all__ = ["PROJECTIONS", "Projection", "match_pairs", "project", "train_projection"]


class Projection(nn.Module):
    """x (..., D) -> unit (..., dim): a one-hidden-layer MLP beside a linear map of x."""

    dim: int = 32
    hidden: int = 128

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.relu(nn.Dense(self.hidden, name="hidden")(x))
        y = nn.Dense(self.dim, name="out")(h) + nn.Dense(self.dim, use_bias=False, name="skip")(x)
        return y / jnp.maximum(jnp.linalg.norm(y, axis=-1, keepdims=True), 1e-6)


def match_pairs(
    links: np.ndarray,
    offsets: np.ndarray,
    place_of_frame: np.ndarray,
    max_pairs: int,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The map's successive-frame matches as (row, matched row, place of the row), at most
    ``max_pairs`` of them (a seeded uniform sample, in row order).

    Args:
      links: (F,) row of each row's match in the next map frame, -1 if none (``match_links``).
      offsets: (N + 1,) CSR frame offsets; place_of_frame: (N,) place of each frame (-1: none).
    """
    a = np.flatnonzero(np.asarray(links) >= 0)
    frame = np.searchsorted(np.asarray(offsets), a, side="right") - 1
    place = np.asarray(place_of_frame)[frame]
    a, place = a[place >= 0], place[place >= 0]
    if len(a) > max_pairs:
        pick = np.sort(np.random.default_rng(seed).choice(len(a), max_pairs, replace=False))
        a, place = a[pick], place[pick]
    return a, np.asarray(links)[a], place.astype(np.int32)


def _flat(params: Any) -> dict[str, np.ndarray]:
    return {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(params).items()}


def _nested(flat: dict[str, Any]) -> Any:
    return traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})


@functools.partial(jax.jit, static_argnames=("dim", "hidden", "steps", "batch", "lr", "tau"))
def _fit(key, a, b, place, *, dim, hidden, steps, batch, lr, tau):
    model = Projection(dim, hidden)
    init_key, key = jax.random.split(key)
    params = model.init(init_key, a[:1])
    opt = optax.adam(lr)

    def loss_fn(params, xa, xb, pa):
        za, zb = model.apply(params, xa), model.apply(params, xb)
        logits = za @ zb.T / tau  # (B, B): row i's positive is column i
        same = (pa[:, None] == pa[None, :]) & ~jnp.eye(len(pa), dtype=bool)
        logits = jnp.where(same, -1e9, logits)  # a same-place pair is no negative
        labels = jnp.arange(len(pa))
        ce = optax.softmax_cross_entropy_with_integer_labels
        return 0.5 * (ce(logits, labels).mean() + ce(logits.T, labels).mean())

    def step(carry, k):
        params, state = carry
        i = jax.random.randint(k, (batch,), 0, a.shape[0])
        loss, grad = jax.value_and_grad(loss_fn)(params, a[i], b[i], place[i])
        updates, state = opt.update(grad, state, params)
        return (optax.apply_updates(params, updates), state), loss

    (params, _), losses = jax.lax.scan(
        step, (params, opt.init(params)), jax.random.split(key, steps)
    )
    return params, losses


def train_projection(
    descriptors: np.ndarray,
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    scaling: str = "l2",
    dim: int = 32,
    hidden: int = 128,
    steps: int = 500,
    batch: int = 512,
    lr: float = 1e-3,
    tau: float = 0.1,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Fits :class:`Projection` on the match ``pairs`` (:func:`match_pairs`).

    Returns:
      the params as a flat dict of arrays (``"hidden/kernel"`` ...) and the (steps,) losses.
    """
    a, b, place = pairs
    if len(a) < 2:
        raise ValueError(
            f"anomaly.projection=learned: {len(a)} successive-frame matches in the map; "
            "the projection needs at least 2"
        )
    xa = jnp.asarray(scale_descriptors(np.asarray(descriptors[a]), scaling))
    xb = jnp.asarray(scale_descriptors(np.asarray(descriptors[b]), scaling))
    params, losses = _fit(jax.random.key(seed), xa, xb, jnp.asarray(place), dim=dim,
                          hidden=hidden, steps=steps, batch=min(batch, len(a)), lr=lr, tau=tau)  # fmt: skip
    return _flat(params), np.asarray(losses)


@jax.jit
def _apply(params, x):
    dim = params["params"]["out"]["kernel"].shape[1]
    hidden = params["params"]["hidden"]["kernel"].shape[1]
    return Projection(dim, hidden).apply(params, x)


def project(params: dict[str, Any], x) -> jax.Array:
    """Scaled descriptors (..., D) seen through the learned projection -> (..., dim) unit rows."""
    return _apply(_nested(params), jnp.asarray(x, jnp.float32))
