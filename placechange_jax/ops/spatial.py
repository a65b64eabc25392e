"""How novel a place shows itself *where* a query feature stands: a smoothed map over the image.

A memory row's self-novelty says how unstable its own descriptor was across the place's frames
(foliage, glare, people: high; walls, kerbs, signs: low). :func:`local_novelty` turns the rows a
query searches into a map over the image plane: the rows' self-novelty binned in cells of
``cell`` px, both the sums and the counts blurred with the same Gaussian (``sigma`` px, on the
cell centres), their ratio read at each query feature's cell, shrunk towards the rows' mean by a
prior of ``prior`` pseudo-rows (its docstring gives the formula, ``u(p)`` of docs/design.md §7,
Normalised score). The blur is separable, two small matrix products per query; no
(features × rows) array is formed. :func:`gaussian_sums` is the exact, point-to-point form the
query-time head reads (the absence's spread, the blend past the head), in tiles that skip padding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .memory import leading_blocks

__all__ = ["gaussian_sums", "grid_shape", "local_novelty"]

_F32 = jnp.float32
_TILE = 256  # points per side of gaussian_sums' weight tiles


def grid_shape(*keypoints, cell: float, multiple: int = 8) -> tuple[int, int]:
    """(rows, cols) of cells covering every keypoint (x, y first), rounded up to ``multiple``
    so that image sizes of one camera share a compiled shape."""
    top = [np.max(np.asarray(k)[..., :2].reshape(-1, 2), axis=0) for k in keypoints if np.size(k)]
    x_max, y_max = np.max(top, axis=0) if top else (0.0, 0.0)
    rounded = (-(-(int(v // cell) + 1) // multiple) * multiple for v in (y_max, x_max))
    return tuple(max(multiple, n) for n in rounded)  # type: ignore[return-value]


def gaussian_sums(q, p, values, sigma, q_valid=None, p_valid=None) -> jax.Array:
    """(F, K) ``Σ_j g(q_i − p_j) values_j`` with ``g(Δ) = exp(−|Δ|² / (2 sigma²))``, for points
    ``q`` (F, 2), points ``p`` (R, 2) and their ``values`` (R, K); traceable (jit, vmap, map).

    The weights are built ``_TILE × _TILE`` at a time by the matmul expansion (d² clipped at 0),
    row tiles up to the one that holds ``q``'s last ``q_valid`` point (the rows past it are 0)
    and column tiles up to ``p``'s last ``p_valid`` one (the values past it must be 0: they are
    not read), so a batch's padding costs nothing (None: every point). Centre ``q`` and ``p``
    on one point and put padded ones there too: less cancellation in the expansion."""
    f, r, k = q.shape[0], p.shape[0], values.shape[1]
    if f == 0 or r == 0:
        return jnp.zeros((f, k), values.dtype)
    tq, tp = min(_TILE, f), min(_TILE, r)
    q = jnp.pad(q, ((0, -(-f // tq) * tq - f), (0, 0)))
    p, values = (jnp.pad(v, ((0, -(-r // tp) * tp - r), (0, 0))) for v in (p, values))
    sq, sp = (q * q).sum(1), (p * p).sum(1)
    n_q = -(-f // tq) if q_valid is None else leading_blocks(q_valid, tq)
    n_p = -(-r // tp) if p_valid is None else leading_blocks(p_valid, tp)

    def rows(i, out):
        qi, si = (jax.lax.dynamic_slice_in_dim(v, i * tq, tq) for v in (q, sq))

        def cols(j, acc):
            pj, sj, vj = (jax.lax.dynamic_slice_in_dim(v, j * tp, tp) for v in (p, sp, values))
            d2 = si[:, None] + sj[None, :] - 2.0 * (qi @ pj.T)
            return acc + jnp.exp(-jnp.maximum(d2, 0.0) / (2.0 * sigma * sigma)) @ vj

        acc = jax.lax.fori_loop(0, n_p, cols, jnp.zeros((tq, k), values.dtype))
        return jax.lax.dynamic_update_slice_in_dim(out, acc, i * tq, 0)

    return jax.lax.fori_loop(0, n_q, rows, jnp.zeros((q.shape[0], k), values.dtype))[:f]


def _blur_matrix(n: int, sigma_cells: float) -> jax.Array:
    i = jnp.arange(n, dtype=_F32)
    return jnp.exp(-((i[:, None] - i[None, :]) ** 2) / (2 * sigma_cells**2))


def _cells(kp, cell: float, shape: tuple[int, int]):
    cx = jnp.clip(jnp.floor(kp[..., 0] / cell), 0, shape[1] - 1).astype(jnp.int32)
    cy = jnp.clip(jnp.floor(kp[..., 1] / cell), 0, shape[0] - 1).astype(jnp.int32)
    return cy * shape[1] + cx


@functools.partial(jax.jit, static_argnames=("cell", "shape", "sigma", "prior"))
def local_novelty(q_kp, mask, rows_kp, novelty, idx, valid, *, cell: float,
                  shape: tuple[int, int], sigma: float, prior: float = 1.0):  # fmt: skip
    """Each query feature's local self-novelty ``u(p)``:

        u(p) = (Σ_j w_j g(c(p) − c(j)) s_j + prior · s̄) / (Σ_j w_j g(c(p) − c(j)) + prior),
        g(Δ) = exp(−|Δ|² / (2 sigma²)),

    ``c(·)`` the centre of a point's cell, ``s_j`` a row's self-novelty, ``w_j`` its weight (1;
    or, where only a sample of the rows was measured, the inverse of its place's sampling rate,
    so that the sums estimate the full ones), ``s̄ = Σ_j w_j s_j / Σ_j w_j`` the mean
    self-novelty of the query's rows.

    Args:
      q_kp: (Q, F, 2) the query features' keypoints (x, y pixels).
      mask: (Q, F) bool real features.
      rows_kp: (R, 2) every memory row's keypoint (x, y pixels in its map frame).
      novelty: (R,) float32 the rows' self-novelty.
      idx: (Q, M) int32 the rows each query searches; valid: (Q, M) bool their mask, or float32
        their weights ``w_j`` (0: not read).
      cell: cell size in pixels (static).
      shape: (rows, cols) of the grid (static; :func:`grid_shape`).
      sigma: the Gaussian's standard deviation in pixels (static).
      prior: pseudo-rows of the query's mean self-novelty added to every cell (static, > 0).

    Returns:
      (Q, F) float32 ``u``; 0 where padded. A query with no valid row gets 0 everywhere.
    """
    b_h = _blur_matrix(shape[0], sigma / cell)
    b_w = _blur_matrix(shape[1], sigma / cell)
    where = _cells(rows_kp, cell, shape)  # (R,)

    def one(a):
        qkp, qm, r, v = a
        w = v.astype(_F32)  # a mask's 0 / 1, or the rows' weights
        s = jnp.where(w > 0, novelty[r] * w, 0.0)
        at = where[r]
        sums = jnp.zeros(shape[0] * shape[1], _F32).at[at].add(s).reshape(shape)
        counts = jnp.zeros(shape[0] * shape[1], _F32).at[at].add(w).reshape(shape)
        sums, counts = (b_h @ g @ b_w.T for g in (sums, counts))
        mean = s.sum() / jnp.maximum(w.sum(), 1.0)
        u = (sums.reshape(-1) + prior * mean) / (counts.reshape(-1) + prior)
        return jnp.where(qm, u[_cells(qkp, cell, shape)], 0.0)

    return jax.lax.map(one, (q_kp.astype(_F32), mask, idx, valid))
