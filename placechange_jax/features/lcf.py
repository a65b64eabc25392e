"""LCF extractors: a (gh * gw, C) grid of local features per frame, for place discovery.

Two extractors (``LCFConfig.extractor``, docs/design.md §3.6); which one ran is recorded in
``LCFGrid.extractor`` (:func:`lcf_identity`). Every frame is resized to one size
(:func:`resolve_size`: a 0 takes that dimension from the sequence's first frame), so all frames
share one grid shape, its cells in row-major (y, x) order (:func:`dense_grid_keypoints`).

* ``dense_sift`` (default, training-free, needs no weights): SIFT descriptors at a regular grid
  of keypoints (:func:`dense_sift`, :func:`dense_grid_shape`), C = 128.
* ``vgg16``: the pool5 grid of a VGG16 trunk (:mod:`placechange_jax.features.vgg16`), weights
  from the local ``LCFConfig.weights`` .npz, run in batches of :data:`VGG_BATCH`.

This module imports JAX only when the vgg16 extractor runs, so SIFT workers stay light.
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from placechange_jax.config import LCFConfig
from placechange_jax.features.sift import read_image
from placechange_jax.features.store import FeatureError, LCFGrid

__all__ = [
    "VGG_BATCH",
    "dense_grid_keypoints",
    "dense_grid_shape",
    "dense_sift",
    "lcf_chunk",
    "lcf_grid_shape",
    "lcf_identity",
    "lcf_images",
    "frame_size",
    "resize_to",
    "resolve_size",
    "storage_dtype",
]

VGG_BATCH = 4  # frames per compiled VGG16 call
VGG_STRIDE = 32  # five 2x2 max-pools (== vgg16.STRIDE; kept here so this module needs no JAX)


def resize_to(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resizes to (height, width): ``INTER_AREA`` when shrinking, ``INTER_LINEAR`` otherwise."""
    h, w = img.shape[:2]
    if (w, h) == (width, height):
        return img
    interp = cv2.INTER_AREA if width * height < w * h else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def resolve_size(cfg: LCFConfig, image_shape: tuple[int, ...] | None = None) -> tuple[int, int]:
    """The frame size ``(W, H)`` frames are resized to.

    Args:
      cfg: LCF config; ``image_width`` / ``image_height`` of 0 mean "the frame's own".
      image_shape: ``(H, W, ...)`` of the reference (first) frame; needed only for a 0 setting.
    """
    w, h = cfg.image_width, cfg.image_height
    if w < 0 or h < 0:
        raise FeatureError(f"features.lcf.image_width/height={w}x{h}: must be >= 0 (0 = own size)")
    if (w == 0 or h == 0) and image_shape is None:
        raise FeatureError("features.lcf.image_width/height=0 needs a frame to take the size from")
    return (w or int(image_shape[1]), h or int(image_shape[0]))


def _size_of(cfg: LCFConfig, size: tuple[int, int] | None) -> tuple[int, int]:
    return size if size is not None else resolve_size(cfg)


def dense_grid_shape(cfg: LCFConfig, size: tuple[int, int] | None = None) -> tuple[int, int]:
    """``(gh, gw)`` of the dense SIFT grid: multiples of ``grid_step`` strictly inside the image.

    Args:
      cfg: LCF config.
      size: resolved ``(W, H)`` (default: the config's, which must then be non-zero).
    """
    w, h = _size_of(cfg, size)
    if cfg.grid_step < 1:
        raise FeatureError(f"features.lcf.grid_step={cfg.grid_step}: must be >= 1")
    gh, gw = (h - 1) // cfg.grid_step, (w - 1) // cfg.grid_step
    if gh < 1 or gw < 1:
        raise FeatureError(
            f"features.lcf: image {w}x{h} is too small for "
            f"grid_step={cfg.grid_step} (no grid point inside it)"
        )
    return gh, gw


def dense_grid_keypoints(cfg: LCFConfig, size: tuple[int, int] | None = None) -> list[cv2.KeyPoint]:
    """The ``gh * gw`` grid keypoints in row-major (y, x) order, each of size ``patch_size``.

    Centres are ``x = grid_step * (k + 1)`` for ``k = 0 .. gw - 1``, likewise ``y``; cell
    ``g = r * gw + c`` is grid row ``r``, column ``c``.
    """
    gh, gw = dense_grid_shape(cfg, size)
    s = cfg.grid_step
    return [
        cv2.KeyPoint(float(s * (c + 1)), float(s * (r + 1)), float(cfg.patch_size))
        for r in range(gh)
        for c in range(gw)
    ]


def dense_sift(
    gray: np.ndarray,
    cfg: LCFConfig,
    detector: cv2.SIFT | None = None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Dense SIFT grid of one uint8 gray image (any size) -> float32 (gh * gw, 128).

    The image is resized to ``size`` and ``cv2.SIFT.compute`` describes the grid keypoints
    (:func:`dense_grid_keypoints`); the values are OpenCV's raw ones (0..255), cast to
    ``LCFConfig.dtype`` only when stored (:func:`lcf_chunk`). At 1024x768 with step 32 the grid
    is 31x23 (gw x gh), like the paper's VGG grid.

    Args:
      gray: (h, w) uint8.
      cfg: LCF config.
      detector: a reusable ``cv2.SIFT`` (created when None).
      size: ``(W, H)`` to resize to (default: :func:`resolve_size` with this image).
    """
    detector = detector if detector is not None else cv2.SIFT_create()
    size = size if size is not None else resolve_size(cfg, gray.shape)
    gray = resize_to(gray, *size)
    kps = dense_grid_keypoints(cfg, size)
    out_kps, desc = detector.compute(gray, kps)
    if desc is None or len(out_kps) != len(kps):
        raise FeatureError(
            f"dense SIFT returned {0 if desc is None else len(out_kps)} of {len(kps)} grid points"
        )
    return desc.astype(np.float32)


def lcf_grid_shape(cfg: LCFConfig, size: tuple[int, int] | None = None) -> tuple[int, int]:
    """``(gh, gw)`` the configured extractor gives at frame size ``size`` = ``(W, H)``."""
    if cfg.extractor == "dense_sift":
        return dense_grid_shape(cfg, size)
    if cfg.extractor == "vgg16":
        w, h = _size_of(cfg, size)
        gh, gw = h // VGG_STRIDE, w // VGG_STRIDE
        if gh < 1 or gw < 1:
            raise FeatureError(
                f"features.lcf: image {w}x{h} is smaller than the VGG16 stride {VGG_STRIDE}"
            )
        return gh, gw
    raise FeatureError(f"features.lcf.extractor={cfg.extractor!r}: expected dense_sift | vgg16")


@functools.lru_cache(maxsize=8)
def _file_sha(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _weights_path(cfg: LCFConfig) -> Path:
    if not cfg.weights:
        raise FeatureError(
            "features.lcf.weights is not set: the vgg16 extractor needs a local .npz of "
            "torchvision VGG16 weights (see placechange_jax/features/vgg16.py); none is downloaded"
        )
    path = Path(cfg.weights).expanduser()
    if not path.is_file():
        raise FeatureError(
            f"features.lcf.weights={cfg.weights!r}: VGG16 weights file {path} not found "
            "(convert torchvision's weights as described in placechange_jax/features/vgg16.py)"
        )
    return path


def lcf_identity(cfg: LCFConfig, size: tuple[int, int] | None = None) -> str:
    """The extractor identity recorded with every result (vgg16: includes the weights' sha256).

    Args:
      cfg: LCF config.
      size: the resolved frame size ``(W, H)``; None shows the config's (0 as ``own``).
    """
    w, h = size if size is not None else (cfg.image_width or "own", cfg.image_height or "own")
    size = f"size={w}x{h}"
    if cfg.extractor == "dense_sift":
        return (
            f"dense-sift(cv2={cv2.__version__},{size},step={cfg.grid_step},"
            f"patch={cfg.patch_size:g},dtype={cfg.dtype})"
        )
    if cfg.extractor == "vgg16":
        path = _weights_path(cfg)
        st = os.stat(path)
        sha = _file_sha(str(path), st.st_size, st.st_mtime_ns)[:12]
        return f"vgg16-pool5(weights={path.name},sha256={sha},{size},dtype={cfg.dtype})"
    raise FeatureError(f"features.lcf.extractor={cfg.extractor!r}: expected dense_sift | vgg16")


def _dense_chunk(
    paths: Seq[str | Path], start: int, cfg: LCFConfig, size: tuple[int, int]
) -> np.ndarray:
    detector = cv2.SIFT_create()
    grids = [dense_sift(read_image(p, start + i), cfg, detector, size) for i, p in enumerate(paths)]
    return np.stack(grids)  # (n, G, 128)


@functools.lru_cache(maxsize=2)
def _vgg_params(path: str, size: int, mtime_ns: int) -> tuple[Any, tuple[int, ...]]:
    from placechange_jax.features.vgg16 import load_vgg16_npz

    return load_vgg16_npz(path)


def _vgg_chunk(
    paths: Seq[str | Path], start: int, cfg: LCFConfig, size: tuple[int, int]
) -> np.ndarray:
    """VGG16 pool5 grids of a chunk -> (n, G, C): RGB frames resized to ``size`` run through
    the compiled trunk in batches of :data:`VGG_BATCH`; the last batch is padded with black
    frames, so there is one compile per image size."""
    from placechange_jax.features.vgg16 import vgg16_features

    path = _weights_path(cfg)
    st = os.stat(path)
    params, widths = _vgg_params(str(path), st.st_size, st.st_mtime_ns)
    out = []
    for b0 in range(0, len(paths), VGG_BATCH):
        batch = [
            cv2.cvtColor(
                resize_to(read_image(p, start + b0 + i, color=True), *size),
                cv2.COLOR_BGR2RGB,
            )
            for i, p in enumerate(paths[b0 : b0 + VGG_BATCH])
        ]
        n = len(batch)
        rgb = np.stack(batch + [np.zeros_like(batch[0])] * (VGG_BATCH - n))  # (VGG_BATCH, H, W, 3)
        feats = np.asarray(vgg16_features(params, rgb, widths))[:n]  # (n, gh, gw, C)
        out.append(feats.reshape(n, -1, feats.shape[-1]))
    return np.concatenate(out)  # (n, G, C)


def lcf_chunk(
    paths: Seq[str | Path], start: int, cfg: LCFConfig, size: tuple[int, int]
) -> dict[str, np.ndarray]:
    """LCF of frames ``start .. start + len(paths) - 1`` as one chunk.

    Args:
      paths: the chunk's image paths.
      start: frame index of ``paths[0]`` (for error messages).
      cfg: LCF config.
      size: resolved frame size ``(W, H)`` (:func:`resolve_size`).

    Returns:
      ``{"grid": (n, G, C)}`` in the storage dtype.
    """
    if cfg.extractor == "dense_sift":
        grid = _dense_chunk(paths, start, cfg, size)
    elif cfg.extractor == "vgg16":
        grid = _vgg_chunk(paths, start, cfg, size)
    else:
        raise FeatureError(f"features.lcf.extractor={cfg.extractor!r}: expected dense_sift | vgg16")
    return {"grid": grid.astype(storage_dtype(cfg))}


def storage_dtype(cfg: LCFConfig) -> np.dtype:
    """``LCFConfig.dtype`` as a NumPy float dtype (FeatureError naming the setting otherwise)."""
    try:
        dtype = np.dtype(cfg.dtype)
    except TypeError as e:
        raise FeatureError(f"features.lcf.dtype={cfg.dtype!r}: not a NumPy dtype") from e
    if dtype.kind != "f":
        raise FeatureError(f"features.lcf.dtype={cfg.dtype!r}: expected a float dtype")
    return dtype


def lcf_images(paths: Seq[str | Path], cfg: LCFConfig) -> LCFGrid:
    """LCF of a list of images, in-process and uncached (frame index = position in ``paths``)."""
    if not paths:
        raise FeatureError("lcf_images: no images given")
    size = frame_size(cfg, paths[0])
    grid = lcf_chunk(list(paths), 0, cfg, size)["grid"]
    return LCFGrid(grid, lcf_grid_shape(cfg, size), lcf_identity(cfg, size))


def frame_size(cfg: LCFConfig, first_image: str | Path) -> tuple[int, int]:
    """:func:`resolve_size`, reading ``first_image`` (frame 0) only when a dimension is 0."""
    if cfg.image_width > 0 and cfg.image_height > 0:
        return resolve_size(cfg)
    return resolve_size(cfg, read_image(first_image, 0).shape)
