"""The flax VGG16 trunk vs a plain NumPy conv/ReLU/max-pool reference on random torchvision weights."""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from placechange_jax.config import FeaturesConfig, LCFConfig
from placechange_jax.data.sequence import Sequence
from placechange_jax.features import FeatureError, extract_lcf, vgg16

NARROW = (4, 8, 8, 16, 16)  # reduced widths for speed; same layers, same npz keys as VGG16


def _random_torch_npz(path: Path, widths=NARROW, seed: int = 0) -> dict[str, np.ndarray]:
    """Random He-initialised weights in torchvision's ``vgg16().features`` state_dict layout."""
    rng = np.random.default_rng(seed)
    sd, in_ch = {}, 3
    blocks = [b for b, d in enumerate(vgg16.BLOCK_DEPTHS) for _ in range(d)]
    for idx, block in zip(vgg16.TORCH_CONV_INDICES, blocks, strict=True):
        out_ch = widths[block]
        std = np.sqrt(2.0 / (9 * in_ch))
        sd[f"features.{idx}.weight"] = (rng.standard_normal((out_ch, in_ch, 3, 3)) * std).astype(
            np.float32
        )
        sd[f"features.{idx}.bias"] = (rng.standard_normal(out_ch) * 0.1).astype(np.float32)
        in_ch = out_ch
    np.savez(path, **sd)
    return sd


def _np_conv3x3(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W, I) * OIHW (O, I, 3, 3), padding 1, via im2col + einsum -> (H, W, O)."""
    h, wd, _ = x.shape
    xp = np.pad(x, ((1, 1), (1, 1), (0, 0)))
    patches = np.stack(
        [np.stack([xp[ky : ky + h, kx : kx + wd] for kx in range(3)], -1) for ky in range(3)], -2
    )  # (H, W, I, 3, 3) indexed [.., c, ky, kx]
    return np.einsum("hwcyx,ocyx->hwo", patches, w, optimize=True) + b


def _np_maxpool(x: np.ndarray) -> np.ndarray:
    h, w, c = x.shape
    x = x[: h // 2 * 2, : w // 2 * 2]
    return x.reshape(h // 2, 2, w // 2, 2, c).max(axis=(1, 3))


def _np_vgg(rgb: np.ndarray, sd: dict[str, np.ndarray]) -> np.ndarray:
    """torchvision ``vgg16().features`` in NumPy (float64) on one uint8 RGB (H, W, 3) image."""
    x = (rgb.astype(np.float64) / 255.0 - np.array(vgg16.IMAGENET_MEAN)) / np.array(
        vgg16.IMAGENET_STD
    )
    layer = 0
    for depth in vgg16.BLOCK_DEPTHS:
        for _ in range(depth):
            idx = vgg16.TORCH_CONV_INDICES[layer]
            w, b = sd[f"features.{idx}.weight"], sd[f"features.{idx}.bias"]
            x = np.maximum(_np_conv3x3(x, w.astype(np.float64), b.astype(np.float64)), 0.0)
            layer += 1
        x = _np_maxpool(x)
    return x


def test_flax_trunk_matches_numpy_reference(tmp_path):
    sd = _random_torch_npz(tmp_path / "w.npz")
    params, widths = vgg16.load_vgg16_npz(tmp_path / "w.npz")
    assert widths == NARROW
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (2, 64, 96, 3)).astype(np.uint8)  # (B, H, W, 3)
    out = np.asarray(vgg16.vgg16_features(params, rgb, widths, jax.lax.Precision.HIGHEST))
    assert out.shape == (2, 2, 3, 16) and out.dtype == np.float32
    for i in range(2):
        ref = _np_vgg(rgb[i], sd)
        assert ref.max() > 0  # something survived the ReLUs
        rel = np.abs(out[i] - ref).max() / np.abs(ref).max()
        assert rel < 1e-4, rel


def test_real_vgg16_shapes_and_key_layout():
    # Shapes only (no compute): the default trunk is VGG16 and its params map 1:1 to the keys.
    x = jax.ShapeDtypeStruct((1, 768, 1024, 3), np.float32)
    variables = jax.eval_shape(vgg16.VGG16Trunk().init, jax.random.key(0), x)
    out = jax.eval_shape(vgg16.VGG16Trunk().apply, variables, x)
    assert out.shape == (1, 24, 32, 512)
    kernels = variables["params"]
    assert list(kernels) == vgg16.layer_names() and len(kernels) == 13
    assert kernels["conv1_1"]["kernel"].shape == (
        3,
        3,
        3,
        64,
    )  # HWIO of features.0.weight (64,3,3,3)
    assert kernels["conv5_3"]["kernel"].shape == (3, 3, 512, 512)  # features.28.weight


def test_weights_errors_name_setting_path_and_key(tmp_path):
    with pytest.raises(FeatureError, match=r"features\.lcf\.weights.*missing\.npz"):
        vgg16.load_vgg16_npz(tmp_path / "missing.npz")
    sd = _random_torch_npz(tmp_path / "w.npz")
    del sd["features.17.weight"]
    np.savez(tmp_path / "broken.npz", **sd)
    with pytest.raises(FeatureError, match=r"broken\.npz.*features\.17\.weight.*conv4_1"):
        vgg16.load_vgg16_npz(tmp_path / "broken.npz")
    sd = _random_torch_npz(tmp_path / "w.npz")
    sd["features.2.weight"] = sd["features.2.weight"][:, :2]
    np.savez(tmp_path / "shape.npz", **sd)
    with pytest.raises(FeatureError, match=r"features\.2\.weight.*conv1_2"):
        vgg16.load_vgg16_npz(tmp_path / "shape.npz")


def test_extract_lcf_vgg16_end_to_end(tmp_path):
    sd = _random_torch_npz(tmp_path / "w.npz")
    rng = np.random.default_rng(2)
    (tmp_path / "d").mkdir()
    names = []
    for i in range(5):  # 5 frames: a full batch of 4 and a padded one
        names.append(f"{i}.png")
        cv2.imwrite(
            str(tmp_path / "d" / names[-1]), rng.integers(0, 256, (60, 80, 3)).astype(np.uint8)
        )
    seq = Sequence(tmp_path / "d", tuple(names), np.arange(5.0), np.zeros((5, 2)), name="v")
    lcf_cfg = LCFConfig(
        extractor="vgg16", weights=str(tmp_path / "w.npz"), image_width=96, image_height=64
    )
    with jax.default_matmul_precision("highest"):  # float32 convs on GPUs too (no TF32)
        out = extract_lcf(
            seq, FeaturesConfig(lcf=lcf_cfg, chunk_size=3, progress=False), tmp_path / "c"
        )
    assert (
        out.grid_shape == (2, 3) and out.grid.shape == (5, 6, 16) and out.grid.dtype == np.float16
    )
    assert out.extractor.startswith("vgg16-pool5(weights=w.npz,sha256=")
    for i in range(5):
        bgr = cv2.resize(cv2.imread(str(seq.path(i))), (96, 64), interpolation=cv2.INTER_LINEAR)
        ref = _np_vgg(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), sd).reshape(6, 16)
        np.testing.assert_allclose(
            out.grid[i].astype(np.float32), ref, rtol=2e-3, atol=2e-3 * np.abs(ref).max()
        )
