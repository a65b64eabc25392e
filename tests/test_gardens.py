"""A real walk as a change set (data/gardens.py, experiments/make_gardenspoint.py), on small
generated images: cut-outs, pastes against plain references, the folder dataset it writes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from placechange_jax.data.errors import DatasetError
from placechange_jax.data.folder import load_folder
from placechange_jax.data.gardens import (
    Cutout,
    Paste,
    PasteConfig,
    component_cutouts,
    convert_walk,
    cutouts,
    paste,
    plan_frame,
    read_log,
)
from placechange_jax.data.queries import select_queries

W, H = 96, 64


def _texture(rng, h, w) -> np.ndarray:
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


def _walk(root: Path, name: str, n: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    d = root / name
    d.mkdir(parents=True)
    for i in range(n):
        assert cv2.imwrite(str(d / f"Image{i:03d}.jpg"), _texture(rng, H, W))
    return d


def _tsunami(root: Path, n: int = 2) -> Path:
    """A TSUNAMI-layout folder: each pair has one textured object in t1 on flat t0 ground."""
    rng = np.random.default_rng(7)
    for side in ("t0", "t1", "mask"):
        (root / side).mkdir(parents=True)
    for k in range(n):
        t0 = np.full((80, 400, 3), 120, np.uint8)
        t1 = t0.copy()
        m = np.zeros((80, 400), np.uint8)
        x0 = 30 + (20 * k) % 250
        m[20:70, x0 : x0 + 60] = 255
        t1[m > 0] = _texture(rng, 80, 400)[m > 0]
        cv2.imwrite(str(root / "t0" / f"{k:08d}.jpg"), t0)
        cv2.imwrite(str(root / "t1" / f"{k:08d}.jpg"), t1)
        cv2.imwrite(str(root / "mask" / f"{k:08d}.png"), m)
    return root


def test_component_cutouts_keep_textured_objects_from_the_side_that_shows_them():
    rng = np.random.default_rng(0)
    flat = np.full((100, 400, 3), 90, np.uint8)
    textured = flat.copy()
    m = np.zeros((100, 400), bool)
    m[10:80, 10:70] = True  # an object: textured in the second image
    m[10:80, 100:160] = True  # flat in both: sky or road, dropped
    m[90:99, 200:380] = True  # a strip, too flat and too thin, dropped
    m[10:15, 300:305] = True  # too small, dropped
    textured[10:80, 10:70] = _texture(rng, 70, 60)
    got = component_cutouts([flat, textured], m, "pair")
    assert len(got) == 1
    c = got[0]
    assert c.source.startswith("pair[1]#")  # cut from the textured image
    assert c.bgr.shape == (70, 60, 3) and c.alpha.shape == (70, 60)
    np.testing.assert_array_equal(c.bgr, textured[10:80, 10:70])
    assert c.alpha.max() == 1.0 and (c.alpha > 0.5).all()
    # the same object textured in the first image is cut from the first
    got = component_cutouts([textured, flat], m, "pair")
    assert [c.source.split("#")[0] for c in got] == ["pair[0]"]


def test_paste_matches_a_plain_per_pixel_blend():
    rng = np.random.default_rng(1)
    img = _texture(rng, H, W)
    bgr = _texture(rng, 20, 10)
    alpha = np.ones((20, 10), np.float32)
    alpha[:, :3] = 0.0  # the left three columns are transparent
    piece = Cutout(bgr, alpha, "x")
    p = Paste(0, cx=30.0, foot=50.0, height=20, flip=False)  # no resize: 20 px tall
    out, mask = paste(img, piece, p)
    x0, y0 = int(round(30 - 5)), 50 - 20
    inside = np.zeros((H, W), bool)
    inside[y0:50, x0 + 3 : x0 + 10] = True
    np.testing.assert_array_equal(mask, inside)
    bg = img[y0:50, x0 : x0 + 10].astype(np.float64)
    gain = np.clip(bg.mean() / bgr[:, 3:].astype(np.float64).mean(), 0.6, 1.6)
    ref = img.copy()
    for r in range(20):
        for c in range(10):
            a = float(alpha[r, c])
            v = a * bgr[r, c] * gain + (1 - a) * img[y0 + r, x0 + c]
            ref[y0 + r, x0 + c] = np.clip(v + 0.5, 0, 255).astype(np.uint8)
    np.testing.assert_allclose(out.astype(int), ref.astype(int), atol=1)
    np.testing.assert_array_equal(out[~inside], img[~inside])  # nothing else is touched
    # half outside the frame: clipped, the mask stays inside the frame
    out, mask = paste(img, piece, p._replace(cx=W - 2.0, flip=True))
    assert mask.shape == (H, W) and mask[:, W - 7 :].any() and not mask[:, : W - 12].any()


def test_plan_frame_is_seeded_per_frame_and_stays_on_the_ground():
    pieces = [Cutout(np.zeros((40, 30, 3), np.uint8), np.ones((40, 30), np.float32), "a")]
    cfg = PasteConfig(seed=3)
    plans = [plan_frame(i, (540, 960), pieces, cfg) for i in range(400)]
    assert plans[17] == plan_frame(17, (540, 960), pieces, cfg)  # nothing but i matters
    assert plans != [plan_frame(i, (540, 960), pieces, PasteConfig(seed=4)) for i in range(400)]
    share = np.mean([len(p) > 0 for p in plans])
    assert 0.4 < share < 0.6
    flat = [p for ps in plans for p in ps]
    assert all(1 <= len(ps) <= cfg.max_objects for ps in plans if ps)
    feet = np.array([p.foot for p in flat]) / 540
    assert feet.min() >= cfg.foot[0] and feet.max() <= cfg.foot[1]
    heights = np.array([p.height for p in flat])
    assert heights.max() <= cfg.max_upscale * 40
    # lower feet (nearer) are taller on average
    assert heights[feet > 0.85].mean() > heights[feet < 0.72].mean()


def test_convert_walk_writes_an_exact_folder_dataset(tmp_path):
    a, b = _walk(tmp_path, "left", 8, 0), _walk(tmp_path, "right", 8, 1)
    pieces = cutouts(_tsunami(tmp_path / "tsunami"))
    assert len(pieces) == 2
    cfg = PasteConfig(seed=0, share=0.6, max_upscale=1.0)
    root = convert_walk(a, b, pieces, tmp_path / "out", cfg=cfg)
    seq = load_folder(root)
    assert len(seq) == 16 and list(seq.split) == ["map"] * 8 + ["query"] * 8
    assert (np.diff(seq.t) >= 0).all()
    np.testing.assert_array_equal(seq.xy[:8], seq.xy[8:])  # frame i of both at one place
    for i in range(8):  # the map is copied byte for byte
        assert seq.path(i).read_bytes() == (a / f"Image{i:03d}.jpg").read_bytes()
    log = read_log(root)["pastes"]
    pasted = sorted({p["frame"] for p in log})
    assert 0 < len(pasted) < 8
    for i in range(8):
        q = 8 + i
        m = seq.mask_of(q)
        orig = cv2.imread(str(b / f"Image{i:03d}.jpg"))
        got = cv2.imread(str(seq.path(q)))
        # every revisit frame goes through the same JPEG re-encode
        ok, enc = cv2.imencode(".jpg", orig if m is None else got, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if m is None:
            assert i not in pasted and len(seq.boxes_of(q)) == 0
            np.testing.assert_array_equal(got, cv2.imdecode(enc, cv2.IMREAD_COLOR))
            continue
        assert i in pasted and m.any()
        assert seq.kinds_of(q) == ["added"] * len(seq.boxes_of(q))
        # boxes are the bounding boxes of the pasted pixels; the mask is their union
        ys, xs = np.nonzero(m)
        boxes = seq.boxes_of(q)
        assert boxes[:, 0].min() == xs.min() and boxes[:, 2].max() == xs.max() + 1
        assert boxes[:, 1].min() == ys.min() and boxes[:, 3].max() == ys.max() + 1
        # the pixels outside the mask are the original's (up to the JPEG round trip)
        diff = np.abs(got.astype(int) - orig.astype(int)).max(-1)
        assert diff[m].mean() > diff[~m].mean() + 10
    # the queries are the pasted frames, each referenced to the map frame of its index
    q = select_queries(seq)
    np.testing.assert_array_equal(q.frames, [8 + i for i in pasted])
    np.testing.assert_array_equal(q.refs, pasted)
    # a sub-range converts the same frames the same way (the pastes are seeded per frame)
    part = load_folder(convert_walk(a, b, pieces, tmp_path / "part", frames=range(4, 8), cfg=cfg))
    for j, i in enumerate(range(4, 8)):
        np.testing.assert_array_equal(part.boxes_of(4 + j), seq.boxes_of(8 + i))


def test_bad_walks_give_one_clear_error(tmp_path):
    a, b = _walk(tmp_path, "left", 4, 0), _walk(tmp_path, "right", 3, 1)
    piece = [Cutout(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32), "x")]
    with pytest.raises(DatasetError, match=r"\(4 frames\) and .*right \(3 frames\) differ"):
        convert_walk(a, b, piece, tmp_path / "out")
    with pytest.raises(DatasetError, match="outside the traversals' 0..3"):
        convert_walk(a, a, piece, tmp_path / "out", frames=range(2, 6))
    with pytest.raises(DatasetError, match="does not exist"):
        convert_walk(tmp_path / "nope", a, piece, tmp_path / "out")
    with pytest.raises(DatasetError, match=r"no mask/\*\.png"):
        cutouts(tmp_path)
    assert not (tmp_path / "out").exists()


def test_make_gardenspoint_writes_both_halves_and_a_sheet(tmp_path, capsys):
    from experiments.make_gardenspoint import main

    gp = tmp_path / "gp"
    _walk(gp, "day_left", 8, 0), _walk(gp, "day_right", 8, 1)
    ts = _tsunami(tmp_path / "tsunami", n=60)  # pairs 0-49 and 50-99 both have objects
    sheet = tmp_path / "sheet.jpg"
    main(["--gardenspoint", str(gp), "--tsunami", str(ts), "--out", str(tmp_path / "o"),
          "--split", "4", "--sheet", str(sheet)])  # fmt: skip
    val, rep = load_folder(tmp_path / "o" / "val"), load_folder(tmp_path / "o" / "report")
    assert len(val) == len(rep) == 8 and len(val.boxes) > 0
    assert read_log(tmp_path / "o" / "report")["frames"] == [4, 8]
    assert cv2.imread(str(sheet)) is not None
    assert "pasted objects" in capsys.readouterr().out


def test_dataset_gardenspoint_reads_a_converted_walk(tmp_path):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from placechange_jax.apps.main import CONF_DIR
    from placechange_jax.config import register_configs
    from placechange_jax.data import load_dataset

    register_configs()
    a, b = _walk(tmp_path, "left", 6, 0), _walk(tmp_path, "right", 6, 1)
    root = convert_walk(a, b, cutouts(_tsunami(tmp_path / "ts")), tmp_path / "out",
                        cfg=PasteConfig(share=0.7))  # fmt: skip
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        dcfg = compose(
            config_name="config", overrides=["dataset=gardenspoint", f"dataset.root={root}"]
        )
    cfg = OmegaConf.to_object(dcfg)
    assert cfg.dataset.name == "folder" and cfg.dataset.root == str(root)
    seq, exp = load_dataset(cfg.dataset, cfg.paths, experience=False)
    assert exp is None and len(seq) == 12 and seq.images == load_folder(root).images
