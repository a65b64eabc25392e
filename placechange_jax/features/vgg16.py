"""VGG16 convolutional trunk in flax, with weights from a local torchvision-layout ``.npz``.

No weights are ever downloaded. Convert torchvision's ImageNet weights once, on a machine with
torch installed (two lines)::

    import torch, torchvision, numpy as np; sd = torchvision.models.vgg16(weights="IMAGENET1K_V1").state_dict()
    np.savez("vgg16_features.npz", **{k: v.numpy() for k, v in sd.items() if k.startswith("features.")})

and point ``features.lcf.weights`` at the file (its keys: :func:`load_vgg16_npz`). The network
is exactly torchvision's ``vgg16().features`` up to pool5 (:class:`VGG16Trunk`), fed
ImageNet-normalised RGB (:func:`preprocess`): an (H, W) frame gives an
``(H // 32, W // 32, 512)`` grid (docs/design.md §3.6).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.features.store import FeatureError

__all__ = [
    "BLOCK_DEPTHS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "TORCH_CONV_INDICES",
    "VGG16_WIDTHS",
    "VGG16Trunk",
    "layer_names",
    "load_vgg16_npz",
    "preprocess",
    "vgg16_features",
]

BLOCK_DEPTHS = (2, 2, 3, 3, 3)  # conv layers per block
VGG16_WIDTHS = (64, 128, 256, 512, 512)  # output channels per block
# Index of each conv layer in torchvision's ``vgg16().features`` (ReLU and MaxPool fill the gaps).
TORCH_CONV_INDICES = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STRIDE = 32  # five 2x2 pools


def layer_names() -> list[str]:
    """``["conv1_1", "conv1_2", "conv2_1", ..., "conv5_3"]`` in network order."""
    return [f"conv{b + 1}_{i + 1}" for b, depth in enumerate(BLOCK_DEPTHS) for i in range(depth)]


class VGG16Trunk(nn.Module):
    """VGG16 ``features`` up to pool5: ``apply({"params": p}, x)`` maps (B, H, W, 3) to
    (B, H // 32, W // 32, C).

    Exactly torchvision's ``vgg16().features``: five blocks of 2, 2, 3, 3, 3 conv3x3 (padding 1)
    + ReLU layers, each block followed by a 2x2 stride-2 max-pool (floor); the output is pool5,
    i.e. conv5_3 after its ReLU, max-pooled once more. 1024x768 gives a 24x32 (gh x gw) grid of
    512-d vectors = 768 cells. The paper reports 31x23; the one-cell difference per axis comes
    from how its toolbox handled borders (e.g. unpadded pooling / cropping in MatConvNet-era
    VGG), which is not imitated: this is torchvision's exact pool5 grid.
    """

    widths: tuple[int, ...] = VGG16_WIDTHS
    precision: Any = None  # e.g. jax.lax.Precision.HIGHEST for float32-exact convs on GPU

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for b, (depth, width) in enumerate(zip(BLOCK_DEPTHS, self.widths, strict=True)):
            for i in range(depth):
                conv = nn.Conv(
                    width,
                    (3, 3),
                    padding=((1, 1), (1, 1)),
                    precision=self.precision,
                    name=f"conv{b + 1}_{i + 1}",
                )
                x = nn.relu(conv(x))
            x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")
        return x


def preprocess(rgb: jax.Array) -> jax.Array:
    """uint8 RGB (B, H, W, 3) -> float32 ImageNet-normalised (B, H, W, 3).

    torchvision's ImageNet convention: ``/ 255``, minus the mean (0.485, 0.456, 0.406), divided
    by the std (0.229, 0.224, 0.225).
    """
    x = rgb.astype(jnp.float32) / 255.0
    return (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)


@functools.partial(jax.jit, static_argnames=("widths", "precision"))
def vgg16_features(
    params: Any, rgb: jax.Array, widths: tuple[int, ...] = VGG16_WIDTHS, precision: Any = None
) -> jax.Array:
    """Pool5 grid of a batch of frames (compiled once per batch shape).

    Args:
      params: flax params from :func:`load_vgg16_npz`.
      rgb: uint8 (B, H, W, 3) RGB frames.
      widths: block widths (from :func:`load_vgg16_npz`).
      precision: conv precision (None = backend default).

    Returns:
      float32 (B, H // 32, W // 32, widths[-1]).
    """
    return VGG16Trunk(widths, precision).apply({"params": params}, preprocess(rgb))


def load_vgg16_npz(path: str | Path | None) -> tuple[dict[str, Any], tuple[int, ...]]:
    """Reads torchvision-layout VGG16 ``features.*`` weights into flax params.

    The ``.npz`` holds ``features.<i>.weight`` (O, I, 3, 3) OIHW and ``features.<i>.bias`` (O,)
    for the 13 convolutions of ``torchvision.models.vgg16().features`` (indices
    :data:`TORCH_CONV_INDICES`: 0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28); the ReLUs and
    max-pools have no weights. The block widths are read from the file (64, 128, 256, 512, 512
    for the real VGG16), so tests can use a narrow network through the very same code path and
    key layout.

    Args:
      path: the ``.npz`` (``features.lcf.weights``).

    Returns:
      ``(params, widths)``: params ``{"conv1_1": {"kernel": (3, 3, I, O) HWIO, "bias": (O,)}, ...}``
      as float32 jax arrays, and the five block widths.

    Raises:
      FeatureError: naming ``features.lcf.weights`` and the path when the file is missing or
        unreadable, or the key and the path when a layer is missing or has the wrong shape.
    """
    if not path:
        raise FeatureError(
            "features.lcf.weights is not set: the vgg16 extractor needs a local .npz of "
            "torchvision VGG16 weights (see placechange_jax/features/vgg16.py); none is downloaded"
        )
    path = Path(path)
    if not path.is_file():
        raise FeatureError(
            f"features.lcf.weights={str(path)!r}: VGG16 weights file not found "
            "(convert torchvision's weights as described in placechange_jax/features/vgg16.py)"
        )
    try:
        npz = dict(np.load(path))
    except (OSError, ValueError) as e:
        raise FeatureError(f"features.lcf.weights={str(path)!r}: cannot read .npz: {e}") from e

    params: dict[str, Any] = {}
    widths: list[int] = []
    in_ch = 3
    names = layer_names()
    depth_of = [b for b, d in enumerate(BLOCK_DEPTHS) for _ in range(d)]
    for name, idx, block in zip(names, TORCH_CONV_INDICES, depth_of, strict=True):
        wk, bk = f"features.{idx}.weight", f"features.{idx}.bias"
        for k in (wk, bk):
            if k not in npz:
                raise FeatureError(f"{path}: missing key {k!r} ({name}) in VGG16 weights")
        w, b = np.asarray(npz[wk], np.float32), np.asarray(npz[bk], np.float32)
        if w.ndim != 4 or w.shape[1:] != (in_ch, 3, 3) or b.shape != (w.shape[0],):
            raise FeatureError(
                f"{path}: {wk!r} ({name}) has shape {w.shape} / bias {b.shape}; expected "
                f"(O, {in_ch}, 3, 3) OIHW and (O,)"
            )
        out_ch = w.shape[0]
        if len(widths) == block:
            widths.append(out_ch)
        elif widths[block] != out_ch:
            raise FeatureError(
                f"{path}: {wk!r} ({name}) has {out_ch} filters, block has {widths[block]}"
            )
        # torch OIHW cross-correlation == flax HWIO cross-correlation after a transpose.
        params[name] = {"kernel": jnp.asarray(w.transpose(2, 3, 1, 0)), "bias": jnp.asarray(b)}
        in_ch = out_ch
    return params, tuple(widths)
