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
