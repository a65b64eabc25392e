"""The optax solver of the SVM bank: primal L-BFGS per place, ``vmap``-ped over a chunk.

``squared_hinge`` is smooth and solved directly; ``hinge`` is solved by continuation on a
Huber-smoothed hinge whose smoothing width shrinks geometrically (the smoothed loss is within
``μ/2`` of the hinge per point, so the last stage's optimum is within ``c·n·μ_last/2`` of the
true optimum). Deterministic (zero init); no dual iterate, so no duality-gap certificate.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from jax import lax

from placechange_jax.ops.chunks import map_place_chunks

from .objective import SVMInfo, _loss_terms


def _smooth_hinge(margin: jax.Array, mu: jax.Array) -> jax.Array:
    """Huber-smoothed hinge: 0 (z<=0), z²/(2μ) (0<z<μ), z − μ/2 (z>=μ) with z = 1 − margin."""
    z = 1.0 - margin
    return jnp.where(z <= 0, 0.0, jnp.where(z < mu, z * z / (2 * mu), z - mu / 2))


def _lbfgs_place(x, y, m, c, *, loss, steps, stages, mu0, s, dtype):
    """L-BFGS on one place. x (N, D), y/m (N,), c () -> (w (D,), b (), iters, grad norm)."""
    x = x.astype(dtype)
    yy = jnp.where(y > 0, 1.0, -1.0).astype(dtype)
    scale = jnp.maximum(jnp.sum(m), 1).astype(dtype)  # objective / n keeps L-BFGS well scaled

    def objective(theta, mu):
        w, wb = theta
        margin = yy * (x @ w + wb * s)
        if loss == "hinge":
            terms = _smooth_hinge(margin, mu)
        else:
            terms = _loss_terms(margin, loss)
        reg = 0.5 * (jnp.sum(w * w) + wb * wb)
        return (reg + c * jnp.sum(jnp.where(m, terms, 0.0))) / scale

    opt = optax.lbfgs()

    def stage(theta, mu):
        fn = functools.partial(objective, mu=mu)
        vg = optax.value_and_grad_from_state(fn)

        def it(carry, _):
            theta, state = carry
            value, grad = vg(theta, state=state)
            upd, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=fn)
            return (optax.apply_updates(theta, upd), state), None

        (theta, _), _ = lax.scan(it, (theta, opt.init(theta)), None, length=steps)
        return theta, optax.tree.norm(jax.grad(fn)(theta))

    theta = (jnp.zeros(x.shape[1], dtype), jnp.zeros((), dtype))
    mus = mu0 * (0.1 ** jnp.arange(stages, dtype=dtype))
    theta, gnorm = lax.scan(stage, theta, mus)
    return theta[0], theta[1] * s, jnp.int32(steps * stages), gnorm[-1]


def _optax_chunk(start, x, y, mask, c, key, *, loss, steps, stages, mu0, s, dtype):
    del start, key  # deterministic (zero init)
    fit = functools.partial(
        _lbfgs_place,
        loss=loss,
        steps=steps,
        stages=stages if loss == "hinge" else 1,
        mu0=mu0,
        s=s,
        dtype=dtype,
    )
    w, b, it, gn = jax.vmap(fit)(x, y, mask, c.astype(dtype))
    return w, b, SVMInfo(it, gn, jnp.full_like(b, -1.0))


def lbfgs_bank(x, y, mask, c, key, *, place_chunk: int, **solver) -> tuple:
    """:func:`_optax_chunk` over even chunks of at most ``place_chunk`` places (``lax.map``)."""
    chunk_fn = functools.partial(_optax_chunk, **solver)
    return map_place_chunks(
        lambda start, *a: chunk_fn(start, *a, key), (x, y, mask, c), x.shape[0], place_chunk
    )
