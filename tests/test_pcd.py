"""dataset=pcd on a tiny fake PCD folder: crops, positions, split, queries, masks, cache, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from placechange_jax.apps.main import CONF_DIR
from placechange_jax.config import ConfigError, DatasetConfig, PathsConfig, register_configs
from placechange_jax.data import load_dataset
from placechange_jax.data.errors import DatasetError
from placechange_jax.data.pcd import PAIR_SPACING_M, crop_starts, load_pcd, parse_pairs
from placechange_jax.data.queries import select_queries

W, H, N = 256, 64, 3


def _texture(rng) -> np.ndarray:
    small = (rng.random((H // 4, W // 4, 3)) * 255).astype(np.uint8)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)


@pytest.fixture
def pcd(tmp_path):
    """3 pairs: t1 = t0 with a drawn rectangle; the mask marks it (255) plus faint noise (< 128)."""
    root = tmp_path / "pcd"
    for d in ("t0", "t1", "mask"):
        (root / d).mkdir(parents=True)
    rng = np.random.default_rng(0)
    masks = []
    for k in range(N):
        a = _texture(rng)
        b = a.copy()
        x0 = 40 + 60 * k
        cv2.rectangle(b, (x0, 10), (x0 + 30, 40), (0, 0, 255), -1)
        m = (rng.random((H, W)) * 100).astype(np.uint8)
        m[10:41, x0 : x0 + 31] = 255
        assert cv2.imwrite(str(root / f"t0/{k:08d}.jpg"), a)
        assert cv2.imwrite(str(root / f"t1/{k:08d}.jpg"), b)
        assert cv2.imwrite(str(root / f"mask/{k:08d}.png"), m)
        masks.append(m > 127)
    return root, masks


def test_crops_positions_split_and_masks(pcd, tmp_path):
    root, masks = pcd
    seq = load_pcd(root, tmp_path / "data", crops=4, crop_width=0.5)
    assert len(seq) == N * 5
    split = np.array(["map"] * 4 + ["query"])
    np.testing.assert_array_equal(seq.split, np.tile(split, N))
    w, starts = crop_starts(W, 4, 0.5)
    assert w == 128 and starts.tolist() == [0, 43, 85, 128]
    for k in range(N):
        t0 = cv2.imread(str(root / f"t0/{k:08d}.jpg"))
        for c in range(4):
            i = 5 * k + c
            crop = cv2.imread(str(seq.path(i)))
            np.testing.assert_array_equal(crop, t0[:, starts[c] : starts[c] + w])  # lossless
            assert tuple(seq.xy[i]) == (PAIR_SPACING_M * k + c, 0.0)
            assert seq.mask_of(i) is None
        q = 5 * k + 4
        assert (seq.path(q).read_bytes()) == (root / f"t1/{k:08d}.jpg").read_bytes()
        assert tuple(seq.xy[q]) == (PAIR_SPACING_M * k + 1, 0.0)  # the middle crop, (4-1)//2
        np.testing.assert_array_equal(seq.mask_of(q), masks[k])
    assert np.all(np.diff(seq.t) > 0)
    queries = select_queries(seq)
    np.testing.assert_array_equal(queries.frames, [4, 9, 14])
    np.testing.assert_array_equal(queries.refs, [1, 6, 11])  # pair k's own middle crop
    np.testing.assert_array_equal(queries.ref_dist, 0.0)


def test_cache_is_reused_and_keyed_by_settings(pcd, tmp_path):
    root, _ = pcd
    a = load_pcd(root, tmp_path / "data")
    stamp = a.path(0).stat().st_mtime_ns
    b = load_pcd(root, tmp_path / "data")
    assert b.root == a.root and b.name == a.name and b.path(0).stat().st_mtime_ns == stamp
    assert len(a) == N * 11  # default: 10 crops + the query
    c = load_pcd(root, tmp_path / "data", crops=3)
    assert c.root != a.root and len(c) == N * 4
    assert not list((tmp_path / "data").glob("*.tmp"))  # nothing half-written is left


def test_pairs_subset_keeps_positions(pcd, tmp_path):
    root, _ = pcd
    seq = load_pcd(root, tmp_path / "data", crops=2, pairs="1:3")
    assert len(seq) == 6
    np.testing.assert_array_equal(seq.xy[:, 0], [1000, 1001, 1000, 2000, 2001, 2000])
    only = load_pcd(root, tmp_path / "data", crops=2, pairs="2")
    assert only.images[0].startswith("images/00000002/")
    assert parse_pairs("0, 2") == [0, 2] and parse_pairs(":2") == slice(None, 2)
    with pytest.raises(ConfigError, match=r"dataset.pairs: \[5\] out of range; .* 3 pairs"):
        load_pcd(root, tmp_path / "data", pairs=[5])
    with pytest.raises(ConfigError, match="dataset.pairs='a:b'"):
        load_pcd(root, tmp_path / "data", pairs="a:b")
    with pytest.raises(ConfigError, match="selects no pair"):
        load_pcd(root, tmp_path / "data", pairs="3:")


def test_errors_name_the_file(pcd, tmp_path):
    root, _ = pcd
    with pytest.raises(ConfigError, match="dataset.crop_width=1.5"):
        load_pcd(root, tmp_path / "data", crop_width=1.5)
    with pytest.raises(ConfigError, match="dataset.crops=0"):
        load_pcd(root, tmp_path / "data", crops=0)
    assert cv2.imwrite(str(root / "mask/00000001.png"), np.zeros((H, W // 2), np.uint8))
    with pytest.raises(DatasetError, match=rf"00000001.png is {W // 2}x{H} but .* is {W}x{H}"):
        load_pcd(root, tmp_path / "data")
    (root / "t1/00000002.jpg").unlink()
    with pytest.raises(DatasetError, match=r"00000002.jpg has no t1 image"):
        load_pcd(root, tmp_path / "data")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no images in"):
        load_pcd(tmp_path / "empty", tmp_path / "data")
    with pytest.raises(DatasetError, match="does not exist"):
        load_pcd(tmp_path / "absent", tmp_path / "data")


def test_load_dataset_pcd_uses_the_synthetic_experience(pcd, tmp_path):
    root, _ = pcd
    cfg = DatasetConfig(name="pcd", root=str(root), size="tiny", crops=3, pairs="0:2")
    seq, exp = load_dataset(cfg, PathsConfig(root=str(tmp_path), data_dir=str(tmp_path / "d")))
    assert len(seq) == 8 and seq.split[-1] == "query"
    # experience_seed null: the experience city of city_seed (0) + 100, never the PCD set
    assert exp.root.name == "experience-tiny-s100" and str(root) not in str(exp.root)


def test_pcd_yaml_composes():
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        dcfg = compose(config_name="config", overrides=["dataset=pcd", "dataset.root=/x"])
        sub = compose(config_name="config", overrides=["dataset=pcd", "dataset.pairs=0:50"])
    cfg = OmegaConf.to_object(dcfg)
    assert cfg.dataset.name == "pcd" and cfg.dataset.crops == 10 and cfg.dataset.pairs is None
    assert cfg.dataset.crop_width == 0.3
    assert parse_pairs(sub.dataset.pairs) == slice(0, 50)  # the CLI spelling of a subset
