"""OpenCV SIFT, one frame at a time (docs/design.md §3 "SIFT features").

The grayscale image is resized by ``SiftConfig.image_scale``, described by the ``cv2.SIFT`` of
:func:`make_detector`, and the keypoints are mapped back to original image pixels
(:func:`detect`, :func:`keypoints_to_array`); descriptors are stored as uint8
(:func:`quantize_descriptors`) and a frame's features sorted by response, strongest first. A
frame may have no features.

This module imports no JAX: it runs in the extraction worker processes.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from pathlib import Path

import cv2
import numpy as np

from placechange_jax.config import SiftConfig
from placechange_jax.features.store import FeatureError, SiftFeatures, sift_from_frames

__all__ = [
    "detect",
    "keypoints_to_array",
    "make_detector",
    "quantize_descriptors",
    "read_image",
    "sift_chunk",
    "sift_identity",
    "sift_image",
    "sift_images",
]


def sift_identity(cfg: SiftConfig) -> str:
    """The extractor identity recorded with every result, e.g. ``opencv-sift(cv2=5.1.0,...)``."""
    return (
        f"opencv-sift(cv2={cv2.__version__},nfeatures={cfg.nfeatures},"
        f"contrast={cfg.contrast_threshold:g},edge={cfg.edge_threshold:g},"
        f"sigma={cfg.sigma:g},scale={cfg.image_scale:g})"
    )


def make_detector(cfg: SiftConfig) -> cv2.SIFT:
    """``cv2.SIFT_create(nfeatures, nOctaveLayers=3, contrastThreshold, edgeThreshold, sigma)``
    with the values of ``cfg``."""
    return cv2.SIFT_create(
        nfeatures=cfg.nfeatures,
        nOctaveLayers=3,
        contrastThreshold=cfg.contrast_threshold,
        edgeThreshold=cfg.edge_threshold,
        sigma=cfg.sigma,
    )


def read_image(path: str | Path, frame: int, color: bool = False) -> np.ndarray:
    """Reads an image as uint8 gray (H, W) or, with ``color``, BGR (H, W, 3).

    Raises:
      FeatureError: naming the file and frame index when it is missing or cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise FeatureError(f"frame {frame}: image file {path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise FeatureError(
            f"frame {frame}: cannot read/decode image {path} (corrupt or unsupported)"
        )
    return img


def quantize_descriptors(desc: np.ndarray | None) -> np.ndarray:
    """OpenCV float32 descriptors (n, 128) in 0..255 -> uint8 (n, 128); None -> (0, 128).

    OpenCV's values are already in 0..255 (its internal ``512 *`` scaling, then saturation; in
    OpenCV >= 4.4 they are integers); they are stored as
    ``np.clip(np.round(d), 0, 255).astype(uint8)``.
    """
    if desc is None or desc.size == 0:
        return np.zeros((0, 128), np.uint8)
    return np.clip(np.round(desc), 0, 255).astype(np.uint8)


def keypoints_to_array(
    keypoints: Seq[cv2.KeyPoint], sx: float = 1.0, sy: float = 1.0
) -> np.ndarray:
    """cv2 keypoints detected on an image resized by ``(sx, sy)`` -> float32 (n, 5) in original pixels.

    Columns: x, y, size, angle, response. Positions are mapped back with the pixel-centre
    convention of ``cv2.resize`` (``x_orig = (x + 0.5) * W / W_resized - 0.5``, likewise ``y``);
    ``size`` is divided by the scale; ``angle`` and ``response`` are unchanged.
    """
    if not keypoints:
        return np.zeros((0, 5), np.float32)
    raw = np.array(
        [(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in keypoints], np.float64
    )  # (n, 5)
    raw[:, 0] = (raw[:, 0] + 0.5) / sx - 0.5
    raw[:, 1] = (raw[:, 1] + 0.5) / sy - 0.5
    raw[:, 2] /= np.sqrt(sx * sy)
    return raw.astype(np.float32)


def detect(
    gray: np.ndarray, cfg: SiftConfig, detector: cv2.SIFT | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """SIFT on one uint8 grayscale image (H, W).

    With ``cfg.image_scale != 1`` the image is resized first (``INTER_AREA`` when shrinking,
    ``INTER_LINEAR`` when enlarging). Features are sorted by response, strongest first, with a
    stable sort, so ties keep OpenCV's order.

    Returns:
      descriptors uint8 (n, 128) and keypoints float32 (n, 5) in original pixels, strongest first.
    """
    detector = detector if detector is not None else make_detector(cfg)
    h, w = gray.shape[:2]
    sx = sy = 1.0
    if cfg.image_scale != 1.0:
        dw, dh = max(1, round(w * cfg.image_scale)), max(1, round(h * cfg.image_scale))
        interp = cv2.INTER_AREA if cfg.image_scale < 1.0 else cv2.INTER_LINEAR
        gray = cv2.resize(gray, (dw, dh), interpolation=interp)
        sx, sy = dw / w, dh / h
    kps, desc = detector.detectAndCompute(gray, None)
    desc = quantize_descriptors(desc)
    kp = keypoints_to_array(kps, sx, sy)
    if len(kp) != len(desc):
        raise FeatureError(f"OpenCV returned {len(kp)} keypoints but {len(desc)} descriptors")
    order = np.argsort(-kp[:, 4], kind="stable")  # strongest first
    return desc[order], kp[order]


def sift_image(
    path: str | Path, frame: int, cfg: SiftConfig, detector: cv2.SIFT | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Reads and describes one frame (the per-frame unit of extraction)."""
    return detect(read_image(path, frame), cfg, detector)


def sift_chunk(paths: Seq[str | Path], start: int, cfg: SiftConfig) -> dict[str, np.ndarray]:
    """SIFT of frames ``start .. start + len(paths) - 1``, as the arrays of one chunk file.

    Returns:
      ``descriptors`` uint8 (f, 128), ``keypoints`` float32 (f, 5), ``counts`` int64 (n,).
    """
    detector = make_detector(cfg)
    per_frame = [sift_image(p, start + i, cfg, detector) for i, p in enumerate(paths)]
    feats = sift_from_frames(per_frame, "")
    return {
        "descriptors": feats.descriptors,
        "keypoints": feats.keypoints,
        "counts": feats.counts(),
    }


def sift_images(paths: Seq[str | Path], cfg: SiftConfig) -> SiftFeatures:
    """SIFT of a list of images, in-process and uncached (frame index = position in ``paths``)."""
    detector = make_detector(cfg)
    per_frame = [sift_image(p, i, cfg, detector) for i, p in enumerate(paths)]
    return sift_from_frames(per_frame, sift_identity(cfg))
