"""``scale_descriptors``: uint8 rows take a one-pass path; it must give the float path's bits
(the memory's k-NN, the bank and the run's ``queries.csv`` read them), for every mode, on NumPy
and JAX inputs alike."""

import jax.numpy as jnp
import numpy as np
import pytest

from placechange_jax.predictors.scaling import scale_descriptors


def _reference(x: np.ndarray, mode: str) -> np.ndarray:
    """The float path, written out in NumPy."""
    x = x.astype(np.float32)
    if mode == "l2":
        return x / np.maximum(np.sqrt((x * x).sum(-1, keepdims=True)), 1e-12)
    if mode == "rootsift":
        return np.sqrt(x / np.maximum(np.abs(x).sum(-1, keepdims=True), 1e-12))
    return x / 512.0


@pytest.mark.parametrize("mode", ["l2", "rootsift", "none"])
def test_uint8_rows_give_the_float_paths_bits(mode):
    rng = np.random.default_rng(0)
    r = rng.integers(0, 256, (500, 3, 128)).astype(np.uint8)
    r[0, 0] = 0  # an all-zero row (padding) stays zero, never NaN
    r[1, 0] = 255  # the largest sum of squares, 128 x 255**2 < 2**24
    got = scale_descriptors(r, mode)
    assert got.dtype == np.float32 and got.shape == r.shape
    np.testing.assert_array_equal(got, _reference(r, mode))
    np.testing.assert_array_equal(got, scale_descriptors(r.astype(np.float32), mode))
    assert not np.isnan(got).any() and not got[0, 0].any()
    np.testing.assert_allclose(np.asarray(scale_descriptors(jnp.asarray(r), mode)), got,
                               rtol=1e-6, atol=1e-7)  # fmt: skip


def test_an_unknown_mode_names_the_setting():
    for x in (np.zeros((2, 128), np.uint8), np.zeros((2, 128), np.float32)):
        with pytest.raises(ValueError, match="classifier.scaling='l1'"):
            scale_descriptors(x, "l1")
