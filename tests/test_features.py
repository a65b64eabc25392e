"""Feature store: SIFT CSR vs OpenCV, padding, cache keys, resume, corrupt images, dense SIFT."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from placechange_jax.config import FeaturesConfig, LCFConfig, SiftConfig
from placechange_jax.data.sequence import Sequence
from placechange_jax.features import (
    FeatureError,
    SiftFeatures,
    cache_key,
    concat_frames,
    dense_grid_keypoints,
    dense_grid_shape,
    dense_sift,
    extract_lcf,
    extract_sift,
    extract_sift_images,
    pad_frames,
    store,
)
from placechange_jax.features import lcf as lcf_mod
from placechange_jax.features import sift as sift_mod

# ----------------------------------------------------------------------------------------------
# Helpers.


def _texture(rng: np.random.Generator, h: int = 96, w: int = 128) -> np.ndarray:
    """Blurred noise with a few rectangles and circles: plenty of SIFT keypoints."""
    img = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), 1.2)
    for _ in range(4):
        x0, y0 = int(rng.integers(0, w - 20)), int(rng.integers(0, h - 20))
        cv2.rectangle(
            img,
            (x0, y0),
            (x0 + int(rng.integers(8, 30)), y0 + int(rng.integers(8, 30))),
            int(rng.integers(0, 256)),
            -1,
        )
        cv2.circle(
            img,
            (int(rng.integers(0, w)), int(rng.integers(0, h))),
            int(rng.integers(4, 15)),
            int(rng.integers(0, 256)),
            -1,
        )
    return img


def _make_seq(
    root: Path, n: int, seed: int = 0, flat: tuple[int, ...] = (), name: str = "t"
) -> Sequence:
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n):
        img = np.full((96, 128), 128, np.uint8) if i in flat else _texture(rng)
        names.append(f"images/{i:04d}.png")
        cv2.imwrite(str(root / names[-1]), img)
    return Sequence(root, tuple(names), np.arange(n, dtype=float), np.zeros((n, 2)), name=name)


def _cfg(**kw) -> FeaturesConfig:
    return FeaturesConfig(**{"workers": 1, "chunk_size": 2, "progress": False, **kw})


def _reference_sift(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plain OpenCV: detectAndCompute, sorted by response (strongest first, stable)."""
    kps, desc = cv2.SIFT_create().detectAndCompute(gray, None)
    if not kps:
        return np.zeros((0, 128), np.float32), np.zeros((0, 5), np.float32)
    kp = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in kps], np.float32)
    order = np.argsort(-kp[:, 4], kind="stable")
    return desc[order], kp[order]


def _random_csr(rng: np.random.Generator, n: int) -> SiftFeatures:
    counts = rng.integers(0, 12, n)
    counts[1] = 0
    f = int(counts.sum())
    return SiftFeatures(
        rng.integers(0, 256, (f, 128)).astype(np.uint8),
        rng.random((f, 5)).astype(np.float32),
        np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "random",
    )


def _assert_same(a: SiftFeatures, b: SiftFeatures) -> None:
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    assert a.extractor == b.extractor


# ----------------------------------------------------------------------------------------------
# SIFT vs OpenCV.


def test_sift_csr_matches_opencv_per_frame(tmp_path):
    seq = _make_seq(tmp_path / "d", 5, flat=(2,))
    feats = extract_sift(seq, _cfg(), tmp_path / "cache")
    assert feats.n_frames == 5 and feats.descriptors.dtype == np.uint8
    assert feats.keypoints.dtype == np.float32 and feats.offsets.dtype == np.int64
    assert feats.extractor.startswith(f"opencv-sift(cv2={cv2.__version__}")
    counts = feats.counts()
    assert counts[2] == 0 and (np.delete(counts, 2) > 10).all()
    for i in range(5):
        desc, kp = feats.frame(i)
        ref_desc, ref_kp = _reference_sift(cv2.imread(str(seq.path(i)), cv2.IMREAD_GRAYSCALE))
        assert len(desc) == len(ref_desc) == counts[i]
        np.testing.assert_allclose(kp, ref_kp, rtol=0, atol=1e-5)
        assert np.abs(desc.astype(np.float32) - ref_desc).max(initial=0) <= 0.5
        assert (np.diff(kp[:, 4]) <= 0).all()  # strongest first
    # The empty frame pads to an all-False mask.
    padded = pad_frames(feats, [2])
    assert padded.mask.shape == (1, 1) and not padded.mask.any()
    assert not padded.descriptors.any()


def test_extract_sift_images_equals_cached_and_quantises(tmp_path):
    seq = _make_seq(tmp_path / "d", 3)
    direct = extract_sift_images(seq.paths(), SiftConfig())
    _assert_same(direct, extract_sift(seq, _cfg(), tmp_path / "cache"))
    floats = np.random.default_rng(0).random((7, 128)).astype(np.float32) * 300 - 20
    q = sift_mod.quantize_descriptors(floats)
    np.testing.assert_array_equal(q, np.clip(np.round(floats), 0, 255).astype(np.uint8))
    assert sift_mod.quantize_descriptors(None).shape == (0, 128)


def test_image_scale_reports_original_pixels(tmp_path):
    seq = _make_seq(tmp_path / "d", 1)
    gray = cv2.imread(str(seq.path(0)), cv2.IMREAD_GRAYSCALE)
    feats = extract_sift_images(seq.paths(), SiftConfig(image_scale=2.0))
    big = cv2.resize(gray, (256, 192), interpolation=cv2.INTER_LINEAR)
    ref_desc, ref_kp = _reference_sift(big)
    ref_kp[:, :2] = (ref_kp[:, :2] + 0.5) / 2.0 - 0.5
    ref_kp[:, 2] /= 2.0
    desc, kp = feats.frame(0)
    np.testing.assert_allclose(kp, ref_kp, atol=1e-5)
    np.testing.assert_array_equal(desc, np.clip(np.round(ref_desc), 0, 255).astype(np.uint8))
    assert kp[:, 0].max() < 128 and kp[:, 1].max() < 96 and kp[:, :2].min() > -0.5


# ----------------------------------------------------------------------------------------------
# Padding and concatenation.


def test_pad_frames_matches_python_loop():
    rng = np.random.default_rng(1)
    feats = _random_csr(rng, 9)
    frames = np.array([3, 1, 0, 3, 8, 5])
    for fmax, multiple in [(None, 1), (None, 8), (4, 1), (0, 1)]:
        out = pad_frames(feats, frames, fmax=fmax, multiple=multiple)
        counts = feats.counts()[frames]
        width = fmax if fmax is not None else -(-max(counts.max(), 1) // multiple) * multiple
        assert out.descriptors.shape == (len(frames), width, 128)
        assert out.keypoints.shape == (len(frames), width, 5)
        assert out.mask.shape == (len(frames), width) and out.mask.dtype == bool
        for b, f in enumerate(frames):
            desc, kp = feats.frame(int(f))
            k = min(len(desc), width)
            np.testing.assert_array_equal(out.descriptors[b, :k], desc[:k])
            np.testing.assert_array_equal(out.keypoints[b, :k], kp[:k])
            assert out.mask[b, :k].all() and not out.mask[b, k:].any()
            assert not out.descriptors[b, k:].any() and not out.keypoints[b, k:].any()
    with pytest.raises(IndexError, match="frame 9"):
        pad_frames(feats, [9])


def test_concat_frames_matches_python_loop():
    rng = np.random.default_rng(2)
    feats = _random_csr(rng, 7)
    frames = np.array([6, 1, 2, 2, 0])
    desc, kp, frame_of = concat_frames(feats, frames)
    ref = [feats.frame(int(f)) for f in frames]
    np.testing.assert_array_equal(desc, np.concatenate([d for d, _ in ref]))
    np.testing.assert_array_equal(kp, np.concatenate([k for _, k in ref]))
    np.testing.assert_array_equal(
        frame_of, np.concatenate([[f] * len(d) for f, (d, _) in zip(frames, ref, strict=True)])
    )
    assert frame_of.dtype == np.int64
    empty = store.empty_sift(3, "none")
    d, k, fo = concat_frames(empty, [0, 2])
    assert d.shape == (0, 128) and k.shape == (0, 5) and fo.shape == (0,)
    assert pad_frames(empty, [0, 1], multiple=4).mask.shape == (2, 4)


# ----------------------------------------------------------------------------------------------
# Cache, resume, errors.


def _counting(monkeypatch, fail_after: int | None = None) -> list[int]:
    """Wraps the per-frame SIFT function: records frame indices, optionally raises after K calls."""
    calls: list[int] = []
    real = sift_mod.sift_image

    def wrapped(path, frame, cfg, detector=None):
        if fail_after is not None and len(calls) >= fail_after:
            raise RuntimeError("killed")
        calls.append(frame)
        return real(path, frame, cfg, detector)

    monkeypatch.setattr(sift_mod, "sift_image", wrapped)
    return calls


def test_resume_after_interrupted_extraction(tmp_path, monkeypatch):
    seq = _make_seq(tmp_path / "d", 6, flat=(4,))
    cache = tmp_path / "cache"
    cfg = _cfg()
    calls = _counting(monkeypatch, fail_after=3)  # chunk 0 (frames 0, 1) done, chunk 1 dies
    with pytest.raises(RuntimeError, match="killed"):
        extract_sift(seq, cfg, cache)
    entry = store.entry_dir(
        cache, "sift", cache_key(seq, "sift", cfg.sift, sift_mod.sift_identity(cfg.sift))
    )
    chunk0, chunk1 = store.chunk_path(entry, 0), store.chunk_path(entry, 1)
    assert chunk0.exists() and not chunk1.exists() and not store.is_complete(entry)
    mtime = chunk0.stat().st_mtime_ns
    (chunk1.parent / "chunk_000001.npz.123.tmp").write_bytes(b"half a file")  # a killed write
    assert calls == [0, 1, 2]

    monkeypatch.undo()
    calls = _counting(monkeypatch)
    seen_mtime = []
    real_merge = store.merge_sift_chunks
    monkeypatch.setattr(
        store,
        "merge_sift_chunks",
        lambda e, n: seen_mtime.append(chunk0.stat().st_mtime_ns) or real_merge(e, n),
    )
    resumed = extract_sift(seq, cfg, cache)
    assert calls == [2, 3, 4, 5]  # chunk 0 was loaded, not recomputed
    assert seen_mtime == [mtime]
    assert store.is_complete(entry) and not (entry / "chunks").exists()
    monkeypatch.undo()
    _assert_same(resumed, extract_sift(seq, cfg, tmp_path / "fresh"))


def test_resume_with_other_chunk_size_starts_over(tmp_path, monkeypatch):
    seq = _make_seq(tmp_path / "d", 4)
    _counting(monkeypatch, fail_after=2)
    with pytest.raises(RuntimeError):
        extract_sift(seq, _cfg(), tmp_path / "cache")
    monkeypatch.undo()
    calls = _counting(monkeypatch)
    feats = extract_sift(seq, _cfg(chunk_size=3), tmp_path / "cache")
    assert calls == [0, 1, 2, 3]
    _assert_same(feats, extract_sift_images(seq.paths(), SiftConfig()))


def test_complete_entry_is_never_extracted_twice(tmp_path, monkeypatch):
    seq = _make_seq(tmp_path / "d", 3)
    cache = tmp_path / "cache"
    first = extract_sift(seq, _cfg(), cache)
    calls = _counting(monkeypatch)
    monkeypatch.setattr(store, "prepare_chunks", lambda *a: pytest.fail("extraction restarted"))
    again = extract_sift(seq, _cfg(workers=4), cache, mmap_mode="r")
    assert calls == []
    _assert_same(first, again)
    assert isinstance(again.descriptors, np.memmap)
    meta = store.read_meta(next(cache.glob("sift-*")))
    assert meta["n_frames"] == 3 and meta["dataset"] == "t" and meta["extractor"] == first.extractor
    assert meta["n_features"] == first.n_features and meta["config"] == dataclasses.asdict(
        SiftConfig()
    )


def test_cache_key_changes_with_config_and_images(tmp_path):
    seq = _make_seq(tmp_path / "d", 3)
    cfg, other = _cfg(), _cfg(sift=SiftConfig(contrast_threshold=0.03))
    key = cache_key(seq, "sift", cfg.sift)
    assert key == cache_key(seq, "sift", SiftConfig())
    assert key != cache_key(seq, "sift", other.sift)
    assert key != cache_key(seq, "lcf", cfg.sift)
    assert key != cache_key(dataclasses.replace(seq, name="u"), "sift", cfg.sift)
    assert key != cache_key(dataclasses.replace(seq, images=seq.images[::-1]), "sift", cfg.sift)
    assert key != cache_key(seq, "sift", cfg.sift, identity="cv2=9")
    a = extract_sift(seq, cfg, tmp_path / "cache")
    b = extract_sift(seq, other, tmp_path / "cache")
    assert len(list((tmp_path / "cache").glob("sift-*"))) == 2
    assert b.extractor != a.extractor and "contrast=0.03" in b.extractor


def test_corrupt_image_names_file_and_keeps_earlier_chunks(tmp_path, monkeypatch):
    seq = _make_seq(tmp_path / "d", 6)
    good = seq.path(3).read_bytes()
    seq.path(3).write_bytes(b"\x89PNG not really")
    cache, cfg = tmp_path / "cache", _cfg()
    with pytest.raises(FeatureError, match=r"frame 3.*0003\.png"):
        extract_sift(seq, cfg, cache)
    entry = next(cache.glob("sift-*"))
    assert store.chunk_path(entry, 0).exists() and not store.is_complete(entry)
    seq.path(3).write_bytes(good)  # fix the image: the run resumes from chunk 1
    calls = _counting(monkeypatch)
    feats = extract_sift(seq, cfg, cache)
    assert calls == [2, 3, 4, 5]
    _assert_same(feats, extract_sift_images(seq.paths(), SiftConfig()))
    seq.path(5).unlink()
    with pytest.raises(FeatureError, match=r"frame 5.*does not exist"):
        extract_sift_images(seq.paths(), SiftConfig())


def test_empty_sequence_is_an_error(tmp_path):
    seq = Sequence(tmp_path, (), np.zeros(0), np.zeros((0, 2)), name="empty")
    with pytest.raises(FeatureError, match="no frames"):
        extract_sift(seq, _cfg(), tmp_path / "cache")


def test_parallel_workers_give_identical_arrays(tmp_path):
    seq = _make_seq(tmp_path / "d", 4, flat=(1,))
    serial = extract_sift(seq, _cfg(), tmp_path / "c1")
    parallel = extract_sift(seq, _cfg(workers=2), tmp_path / "c2")
    _assert_same(serial, parallel)


# ----------------------------------------------------------------------------------------------
# LCF: dense SIFT grid.


def test_dense_sift_grid_at_paper_resolution():
    cfg = LCFConfig(image_width=1024, image_height=768)
    assert dense_grid_shape(cfg) == (23, 31)
    kps = dense_grid_keypoints(cfg)
    xy = np.array([k.pt for k in kps])
    assert len(kps) == 23 * 31
    np.testing.assert_array_equal(xy[:31, 0], 32.0 * np.arange(1, 32))  # first row, row-major
    assert (xy[:31, 1] == 32.0).all() and xy[-1].tolist() == [992.0, 736.0]
    rng = np.random.default_rng(3)
    gray = _texture(rng, 384, 512)  # resized to 1024x768 inside
    grid = dense_sift(gray, cfg)
    big = cv2.resize(gray, (1024, 768), interpolation=cv2.INTER_LINEAR)
    _, ref = cv2.SIFT_create().compute(big, [cv2.KeyPoint(x, y, cfg.patch_size) for x, y in xy])
    assert grid.shape == (713, 128)
    np.testing.assert_array_equal(grid, ref)


def test_extract_lcf_dense_sift(tmp_path, monkeypatch):
    seq = _make_seq(tmp_path / "d", 3)
    lcf_cfg = LCFConfig(image_width=0, image_height=0, grid_step=32, patch_size=16.0)
    cfg = _cfg(lcf=lcf_cfg)
    out = extract_lcf(seq, cfg, tmp_path / "cache")  # 0 x 0: the frames' own 128x96
    assert out.grid_shape == (2, 3) and out.grid.shape == (3, 6, 128)
    assert out.grid.dtype == np.float16 and out.extractor.startswith("dense-sift(")
    assert "size=128x96" in out.extractor
    half = extract_lcf(
        seq,
        _cfg(lcf=dataclasses.replace(lcf_cfg, image_width=64, image_height=48, grid_step=16)),
        tmp_path / "cache",
    )
    assert half.grid_shape == (2, 3) and "size=64x48" in half.extractor
    assert not np.array_equal(half.grid, out.grid)
    for i in range(3):
        ref = dense_sift(cv2.imread(str(seq.path(i)), cv2.IMREAD_GRAYSCALE), lcf_cfg)
        np.testing.assert_array_equal(out.grid[i], ref.astype(np.float16))
    monkeypatch.setattr(lcf_mod, "lcf_chunk", lambda *a: pytest.fail("recomputed"))
    again = extract_lcf(seq, cfg, tmp_path / "cache")
    np.testing.assert_array_equal(again.grid, out.grid)
    assert again.grid_shape == out.grid_shape


def test_lcf_settings_errors(tmp_path):
    seq = _make_seq(tmp_path / "d", 1)
    missing = tmp_path / "nope.npz"
    with pytest.raises(FeatureError, match=r"features\.lcf\.weights.*nope\.npz"):
        extract_lcf(
            seq, _cfg(lcf=LCFConfig(extractor="vgg16", weights=str(missing))), tmp_path / "c"
        )
    with pytest.raises(FeatureError, match=r"features\.lcf\.weights"):
        extract_lcf(seq, _cfg(lcf=LCFConfig(extractor="vgg16")), tmp_path / "c")
    with pytest.raises(FeatureError, match=r"features\.lcf\.dtype"):
        extract_lcf(seq, _cfg(lcf=LCFConfig(dtype="int8")), tmp_path / "c")


def test_a_banks_keyframe_grids_are_cached_beside_the_features(tmp_path, monkeypatch):
    """A run without the appearance cue extracts its keyframes' LCF grids for the bank once and
    reads them from the feature cache after: the same grids as an uncached extraction; a
    damaged entry, or other keyframes, are extracted again."""
    from placechange_jax.bank import model
    from placechange_jax.config import compose_config, replace
    from placechange_jax.features import lcf as L

    seq = _make_seq(tmp_path / "seq", 5)
    cfg = replace(compose_config([]), **{"paths.cache_dir": str(tmp_path / "cache"),
                                         "upd.name": "baseline"})  # fmt: skip
    calls = []
    extract = model.lcf_images
    monkeypatch.setattr(model, "lcf_images", lambda *a: calls.append(1) or extract(*a))
    size = L.frame_size(cfg.features.lcf, seq.path(0))
    fixed = dataclasses.replace(cfg.features.lcf, image_width=size[0], image_height=size[1])
    want = np.asarray(L.lcf_images([seq.path(k) for k in (0, 2, 4)], fixed).grid)
    first, _ = model._keyframe_grids(cfg, seq, np.array([0, 2, 4]))
    again, _ = model._keyframe_grids(cfg, seq, np.array([0, 2, 4]))
    assert len(calls) == 1
    np.testing.assert_array_equal(first, want)
    np.testing.assert_array_equal(again, want)
    (entry,) = (tmp_path / "cache").glob("lcf-keyframes-*.npy")
    entry.write_bytes(b"\x93NUMPY cut")
    np.testing.assert_array_equal(model._keyframe_grids(cfg, seq, np.array([0, 2, 4]))[0], want)
    other, _ = model._keyframe_grids(cfg, seq, np.array([1, 3]))
    assert len(calls) == 3 and other.shape[0] == 2
