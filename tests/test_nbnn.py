"""NBNN L1 image-to-class distance vs ``scipy.spatial.distance.cdist(..., "cityblock")``."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from placechange_jax.ops import nbnn, nbnn_distance, nbnn_distances


def _ref(q, k, q_mask=None, k_mask=None, normalized=False) -> float:
    """Plain NumPy/SciPy reference in float64."""
    q = np.asarray(q, np.float64)
    k = np.asarray(k, np.float64)
    qm = np.ones(len(q), bool) if q_mask is None else np.asarray(q_mask)
    km = np.ones(len(k), bool) if k_mask is None else np.asarray(k_mask)
    if not qm.any() or not km.any():
        return 0.0
    mins = cdist(q[qm], k[km], "cityblock").min(1)
    return float(mins.mean() if normalized else mins.sum())


def _grids(rng, m, k, c, dtype=np.float32):
    return rng.random((m, c)).astype(dtype), rng.random((k, c)).astype(dtype)


@pytest.mark.parametrize(
    "m,k,c", [(1, 1, 1), (7, 9, 5), (30, 50, 33), (64, 40, 128), (23, 31, 512)]
)
@pytest.mark.parametrize("masked", [False, True])
def test_matches_cdist(m, k, c, masked):
    rng = np.random.default_rng(m * 1000 + k + c)
    q, kk = _grids(rng, m, k, c)
    qm = km = None
    if masked:
        qm, km = rng.random(m) < 0.7, rng.random(k) < 0.6
        qm[0], km[-1] = True, True
    got = float(nbnn_distance(q, kk, qm, km))
    want = _ref(q, kk, qm, km)
    assert got == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("block_bytes,chunk_k", [(4 * 16, 4), (4 * 8 * 3, 3), (4 * 10**6, 7)])
def test_tiling_over_m_and_k_is_exact(block_bytes, chunk_k):
    """Tiny tiles force several query chunks and a running min over key chunks (with padding)."""
    rng = np.random.default_rng(1)
    q, k = _grids(rng, 19, 23, 20)
    qm, km = rng.random(19) < 0.8, rng.random(23) < 0.5
    got = float(nbnn_distance(q, k, qm, km, block_bytes=block_bytes, chunk_k=chunk_k))
    assert got == pytest.approx(_ref(q, k, qm, km), rel=1e-5)
    mins = np.asarray(nbnn.nbnn_min_distances(q, k, km, block_bytes=block_bytes, chunk_k=chunk_k))
    want = cdist(q.astype(float), k[km].astype(float), "cityblock").min(1)
    np.testing.assert_allclose(mins, want, rtol=1e-5)


@pytest.mark.parametrize("unroll", [1, 3, 16, 32])
def test_unroll_does_not_change_result(unroll):
    rng = np.random.default_rng(2)
    q, k = _grids(rng, 12, 15, 37)
    assert float(nbnn_distance(q, k, unroll=unroll)) == pytest.approx(_ref(q, k), rel=1e-5)


def test_normalized_is_mean_over_valid_queries():
    rng = np.random.default_rng(3)
    q, k = _grids(rng, 20, 25, 16)
    qm = rng.random(20) < 0.5
    got = float(nbnn_distance(q, k, qm, None, normalized=True))
    assert got == pytest.approx(_ref(q, k, qm, None, normalized=True), rel=1e-5)
    assert got == pytest.approx(float(nbnn_distance(q, k, qm)) / qm.sum(), rel=1e-6)


@pytest.mark.parametrize("normalized", [False, True])
def test_all_masked_gives_zero_without_nan(normalized):
    rng = np.random.default_rng(4)
    q, k = _grids(rng, 6, 8, 10)
    none_q, none_k = np.zeros(6, bool), np.zeros(8, bool)
    for qm, km in [(none_q, None), (None, none_k), (none_q, none_k)]:
        d = nbnn_distance(q, k, qm, km, normalized=normalized)
        assert np.isfinite(float(d)) and float(d) == 0.0
    b = nbnn_distances(q[None], k[None], none_q[None], None, normalized=normalized)
    assert np.asarray(b).tolist() == [0.0]


def test_masked_key_cells_never_win():
    """A masked key cell identical to every query cell must not be the minimum."""
    rng = np.random.default_rng(5)
    q, k = _grids(rng, 5, 6, 8)
    k[2] = q[0]  # distance 0 to q[0] ...
    km = np.ones(6, bool)
    km[2] = False  # ... but masked out
    got = float(nbnn_distance(q, k, None, km))
    assert got == pytest.approx(_ref(q, k, None, km), rel=1e-5)
    assert got > float(nbnn_distance(q, k)) + 1e-3


@pytest.mark.parametrize("b,m,k,c", [(1, 5, 7, 3), (4, 13, 11, 40), (3, 30, 20, 64)])
def test_batch_matches_loop(b, m, k, c):
    rng = np.random.default_rng(b + m)
    q = rng.random((b, m, c)).astype(np.float32)
    kk = rng.random((b, k, c)).astype(np.float32)
    qm, km = rng.random((b, m)) < 0.7, rng.random((b, k)) < 0.7
    got = np.asarray(nbnn_distances(q, kk, qm, km))
    want = [_ref(q[i], kk[i], qm[i], km[i]) for i in range(b)]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    got_n = np.asarray(nbnn_distances(q, kk, qm, km, normalized=True))
    want_n = [_ref(q[i], kk[i], qm[i], km[i], normalized=True) for i in range(b)]
    np.testing.assert_allclose(got_n, want_n, rtol=1e-5)


def test_uint8_and_float16_inputs_are_cast():
    rng = np.random.default_rng(6)
    q = rng.integers(0, 256, (17, 24)).astype(np.uint8)
    k = rng.integers(0, 256, (19, 24)).astype(np.uint8)
    assert float(nbnn_distance(q, k)) == pytest.approx(_ref(q, k), rel=1e-6)
    qh, kh = q.astype(np.float16) / 7, k.astype(np.float16) / 7
    assert float(nbnn_distance(qh, kh)) == pytest.approx(_ref(qh, kh), rel=1e-5)
    assert nbnn_distance(qh, kh).dtype == jnp.float32


def test_bfloat16_inputs_by_relative_error():
    rng = np.random.default_rng(7)
    q, k = _grids(rng, 25, 30, 64)
    qb, kb = q.astype(ml_dtypes.bfloat16), k.astype(ml_dtypes.bfloat16)
    got = float(nbnn_distance(jnp.asarray(qb), jnp.asarray(kb)))
    # exact on the rounded values, and within bf16 rounding of the float32 answer
    assert got == pytest.approx(_ref(qb.astype(np.float64), kb.astype(np.float64)), rel=1e-5)
    assert got == pytest.approx(_ref(q, k), rel=1e-2)


def test_float64_variant():
    rng = np.random.default_rng(8)
    q = rng.random((21, 40))
    k = rng.random((26, 40))
    qm = rng.random(21) < 0.8
    with jax.enable_x64(True):
        d = nbnn_distance(jnp.asarray(q, jnp.float64), jnp.asarray(k, jnp.float64), qm)
        assert d.dtype == jnp.float64
        got = float(d)
    want = _ref(q, k, qm)
    assert abs(got - want) / want < 1e-12
    assert (
        abs(float(nbnn_distance(q.astype(np.float32), k.astype(np.float32), qm)) - want) / want
        > 1e-12
    )


def test_compiles_once_per_shape():
    chex.clear_trace_counter()
    f = jax.jit(chex.assert_max_traces(nbnn._nbnn_distances, n=1), static_argnames=nbnn._STATIC)
    rng = np.random.default_rng(9)
    q = rng.random((2, 6, 8)).astype(np.float32)
    k = rng.random((2, 7, 8)).astype(np.float32)
    m1, m2 = np.ones((2, 6), bool), np.ones((2, 7), bool)
    a = f(q, k, m1, m2)
    b = f(q + 1.0, k, ~m1, m2)  # same shapes, new values: no retrace
    np.testing.assert_allclose(np.asarray(a), [_ref(q[i], k[i]) for i in range(2)], rtol=1e-5)
    assert np.asarray(b).tolist() == [0.0, 0.0]
    with pytest.raises(AssertionError):
        f(q[:, :5], k, m1[:, :5], m2)  # a new shape does retrace: the counter would catch it
    nbnn_distance(q[0], k[0])
    n0 = nbnn_distance._cache_size()
    nbnn_distance(q[1], k[1])
    assert nbnn_distance._cache_size() == n0


@pytest.mark.parametrize(
    "args,match",
    [
        ((np.zeros((3, 4)), np.zeros((5, 6))), "feature dim"),
        ((np.zeros((3,)), np.zeros((5, 6))), "q must have 2 dims"),
        ((np.zeros((3, 4)), np.zeros((5, 4)), np.ones(4, bool)), "q_mask"),
        ((np.zeros((3, 4)), np.zeros((5, 4)), None, np.ones(3, bool)), "k_mask"),
    ],
)
def test_bad_input_names_the_argument(args, match):
    with pytest.raises(ValueError, match=match):
        nbnn_distance(*args)


def test_batch_size_mismatch_is_an_error():
    with pytest.raises(ValueError, match="batch size"):
        nbnn_distances(np.zeros((2, 3, 4)), np.zeros((3, 3, 4)))
