"""``ops.spatial.gaussian_sums``, the query-time head's Gaussian sums over image points, against
plain NumPy: one tile and several, padding past the last valid point on either side, no points."""

import jax
import numpy as np
import pytest

from placechange_jax.ops.spatial import gaussian_sums


def _reference(q, p, values, sigma):
    d2 = ((q[:, None, :].astype(np.float64) - p[None, :, :]) ** 2).sum(-1)
    return np.exp(-d2 / (2.0 * sigma**2)) @ values.astype(np.float64)


@pytest.mark.parametrize("f, r", [(40, 30), (600, 90), (300, 700), (1, 257)])
def test_gaussian_sums_are_the_plain_sums_over_every_tile(f, r):
    rng = np.random.default_rng(f + r)
    q = rng.uniform(-150, 150, (f, 2)).astype(np.float32)
    p = rng.uniform(-150, 150, (r, 2)).astype(np.float32)
    values = rng.normal(size=(r, 3)).astype(np.float32)
    got = np.asarray(jax.jit(gaussian_sums, static_argnums=3)(q, p, values, 30.0))
    np.testing.assert_allclose(got, _reference(q, p, values, 30.0), rtol=1e-4, atol=1e-4)


def test_tiles_stop_at_the_last_valid_point_on_each_side():
    """Rows past the tile holding the last valid query point are 0; columns past the last valid
    point are not read (their values are 0, as the caller must leave them)."""
    rng = np.random.default_rng(7)
    q = rng.uniform(-100, 100, (700, 2)).astype(np.float32)
    p = rng.uniform(-100, 100, (600, 2)).astype(np.float32)
    values = rng.normal(size=(600, 2)).astype(np.float32)
    q_valid, p_valid = np.arange(700) < 300, np.arange(600) < 200
    values[~p_valid] = 0.0
    got = np.asarray(gaussian_sums(q, p, values, 20.0, q_valid, p_valid))
    want = _reference(q, p[:200], values[:200], 20.0)
    np.testing.assert_allclose(got[:512], want[:512], rtol=1e-4, atol=1e-4)  # the tiles read
    assert (got[512:] == 0).all() and (np.abs(got[300:512]) > 0).any()
    # and batched: each query's own trip counts
    qs, vs = np.stack([q, q]), np.stack([q_valid, np.zeros(700, bool)])
    both = np.asarray(jax.vmap(lambda a, m: gaussian_sums(a, p, values, 20.0, m, p_valid))(qs, vs))
    np.testing.assert_allclose(both[0], got, rtol=1e-6, atol=1e-6)
    assert (both[1] == 0).all()  # no valid feature: no tile


def test_no_points_gives_zeros():
    v = np.ones((5, 2), np.float32)
    assert np.asarray(gaussian_sums(np.zeros((0, 2)), np.zeros((5, 2)), v, 10.0)).shape == (0, 2)
    got = gaussian_sums(np.zeros((4, 2)), np.zeros((0, 2)), np.zeros((0, 2), np.float32), 10.0)
    assert np.asarray(got).tolist() == [[0.0, 0.0]] * 4
