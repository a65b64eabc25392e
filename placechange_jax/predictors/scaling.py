"""Descriptor scaling before a classifier sees SIFT features (``classifier.scaling``)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["scale_descriptors"]


def scale_descriptors(desc, mode: str = "l2"):
    """uint8/float (..., 128) SIFT descriptors -> float32 features.

    ``l2``: unit L2 norm; ``rootsift``: sqrt of the L1-normalised descriptor (Arandjelovic &
    Zisserman 2012; unit L2 norm as well); ``none``: raw values / 512 (OpenCV's SIFT norm), so
    SVMlight's default C stays of order one. All-zero rows (padding) stay zero, never NaN.
    Works on NumPy and JAX arrays alike (returns the same kind).
    """
    xp = jnp if isinstance(desc, jnp.ndarray) and not isinstance(desc, np.ndarray) else np
    if xp is np and np.asarray(desc).dtype == np.uint8:
        return _scale_uint8(np.asarray(desc), mode)
    x = xp.asarray(desc).astype(xp.float32)
    if mode == "l2":
        n = xp.sqrt((x * x).sum(-1, keepdims=True))
        return x / xp.maximum(n, 1e-12)
    if mode == "rootsift":
        n = xp.abs(x).sum(-1, keepdims=True)
        return xp.sqrt(x / xp.maximum(n, 1e-12))
    if mode == "none":
        return x / 512.0
    raise ValueError(f"classifier.scaling={mode!r}: expected l2 | rootsift | none")


def _scale_uint8(r: np.ndarray, mode: str) -> np.ndarray:
    """:func:`scale_descriptors` of uint8 rows in one pass over the output, bit-identical to the
    float path: a row's sum of squares (or of values) is an integer below 2**24, exact in
    float32 whatever the order, and the cast inside ``np.divide`` is exact."""
    if mode == "l2":
        n2 = np.einsum("...i,...i->...", r, r, dtype=np.int32)
        n = np.maximum(np.sqrt(n2.astype(np.float32)), np.float32(1e-12))
        return np.divide(r, n[..., None], dtype=np.float32)
    if mode == "rootsift":
        n = np.maximum(r.sum(-1, dtype=np.int32).astype(np.float32), np.float32(1e-12))
        return np.sqrt(np.divide(r, n[..., None], dtype=np.float32))
    if mode == "none":
        return np.divide(r, np.float32(512.0), dtype=np.float32)
    raise ValueError(f"classifier.scaling={mode!r}: expected l2 | rootsift | none")
