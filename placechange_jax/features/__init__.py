"""The feature store: SIFT (CSR) and LCF grids, extracted once into cached arrays.

``placechange_jax.features.vgg16`` (the flax trunk) is not imported here, so importing this
package (as the extraction workers do) does not import JAX.
"""

from placechange_jax.features.extract import (
    extract_lcf,
    extract_lcf_images,
    extract_sift,
    extract_sift_images,
    n_workers,
)
from placechange_jax.features.lcf import (
    dense_grid_keypoints,
    dense_grid_shape,
    dense_sift,
    lcf_grid_shape,
    lcf_identity,
)
from placechange_jax.features.sift import sift_identity, sift_image
from placechange_jax.features.store import (
    FORMAT_VERSION,
    FeatureError,
    LCFGrid,
    PaddedFrames,
    SiftFeatures,
    cache_key,
    concat_frames,
    entry_dir,
    is_complete,
    load_lcf,
    load_sift,
    pad_frames,
    read_meta,
)

__all__ = [
    "FORMAT_VERSION",
    "FeatureError",
    "LCFGrid",
    "PaddedFrames",
    "SiftFeatures",
    "cache_key",
    "concat_frames",
    "dense_grid_keypoints",
    "dense_grid_shape",
    "dense_sift",
    "entry_dir",
    "extract_lcf",
    "extract_lcf_images",
    "extract_sift",
    "extract_sift_images",
    "is_complete",
    "lcf_grid_shape",
    "lcf_identity",
    "load_lcf",
    "load_sift",
    "n_workers",
    "pad_frames",
    "read_meta",
    "sift_identity",
    "sift_image",
]
