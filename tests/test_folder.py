"""Folder dataset loader, image headers, visual experience and the dataset dispatcher."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from placechange_jax.config import DatasetConfig, PathsConfig
from placechange_jax.data import load_dataset, load_experience
from placechange_jax.data.folder import load_folder
from placechange_jax.data.readers import image_size, list_images
from placechange_jax.data.sequence import DatasetError, Sequence, write_folder

W, H = 64, 48


def _img(path, w=W, h=H, seed=0, flags=()):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)
    assert cv2.imwrite(str(path), img, list(flags))
    return path


def _dataset(root, n=5, split=None, changes=None, ext="png"):
    """A folder dataset of ``n`` random images; returns the image names."""
    names = [f"images/f{i:02d}.{ext}" for i in range(n)]
    for i, name in enumerate(names):
        _img(root / name, seed=i)
    lines = ["image,t,x,y" + (",split" if split else "")]
    for i, name in enumerate(names):
        lines.append(f"{name},{0.1 * i},{2.0 * i},{-1.0 * i}" + (f",{split[i]}" if split else ""))
    (root / "sequence.csv").write_text("\n".join(lines) + "\n")
    if changes is not None:
        (root / "changes.csv").write_text("image,x0,y0,x1,y1\n" + changes)
    return names


def _write_seq(root, body, header="image,t,x,y"):
    (root / "sequence.csv").write_text(header + "\n" + body)


# --------------------------------------------------------------------------- happy path


def test_load_folder_reads_everything(tmp_path):
    names = _dataset(
        tmp_path,
        n=4,
        split=["map", "Map", "query", "query "],
        changes=f"{'images/f02.png'},1,2,30,40\nimages/f02.png,0,0,{W},{H}\nimages/f00.png,5,6,7,8\n",
    )
    seq = load_folder(tmp_path)
    assert seq.images == tuple(names)
    np.testing.assert_allclose(seq.t, 0.1 * np.arange(4))
    np.testing.assert_allclose(seq.xy, np.stack([2.0 * np.arange(4), -1.0 * np.arange(4)], 1))
    assert list(seq.split) == ["map", "map", "query", "query"]
    np.testing.assert_array_equal(seq.map_mask, [True, True, False, False])
    np.testing.assert_array_equal(seq.box_frame, [2, 2, 0])
    assert seq.boxes.dtype == np.float32 and seq.box_frame.dtype == np.int64
    np.testing.assert_allclose(seq.boxes_of(2), [[1, 2, 30, 40], [0, 0, W, H]])
    assert seq.path(1) == tmp_path / names[1]


def test_write_folder_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    n = 7
    names = [f"im{i}.jpg" for i in range(n)]
    for i, nm in enumerate(names):
        _img(tmp_path / nm, seed=i)
    seq = Sequence(
        root=tmp_path,
        images=tuple(names),
        t=np.sort(rng.random(n)) * 100,
        xy=rng.normal(size=(n, 2)) * 50,
        split=np.array(["map"] * 4 + ["query"] * 3),
        box_frame=np.array([1, 5, 5], np.int64),
        boxes=np.array([[1, 1, 10, 10], [2.5, 3.25, 40, 30], [0, 0, W, H]], np.float32),
    )
    write_folder(seq)
    back = load_folder(tmp_path)
    assert back.images == seq.images
    np.testing.assert_array_equal(back.t, seq.t)
    np.testing.assert_array_equal(back.xy, seq.xy)
    np.testing.assert_array_equal(back.split, seq.split)
    np.testing.assert_array_equal(back.box_frame, seq.box_frame)
    np.testing.assert_allclose(back.boxes, seq.boxes, atol=0.005)


def test_image_size_matches_opencv(tmp_path):
    rng = np.random.default_rng(0)
    cases = []
    for k in range(12):
        w, h = int(rng.integers(1, 300)), int(rng.integers(1, 300))
        ext = ["png", "jpg", "jpeg", "bmp"][k % 4]
        flags = [cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if k % 8 == 1 else []
        cases.append(_img(tmp_path / f"i{k}.{ext}", w, h, seed=k, flags=flags))
    gray = tmp_path / "gray.png"
    cv2.imwrite(str(gray), np.zeros((17, 33), np.uint8))
    cases.append(gray)
    for p in cases:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert image_size(p) == (img.shape[1], img.shape[0]), p


def test_truncated_jpeg_that_opencv_decodes_warns(tmp_path):
    p = _img(tmp_path / "a.jpg")
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.warns(UserWarning, match="truncated"):
        assert image_size(p) == (W, H)


def test_name_identifies_the_dataset(tmp_path):
    a, c = tmp_path / "a", tmp_path / "c" / "a"
    for r in (a, c):
        _dataset(r, n=3)
    assert (a / "sequence.csv").read_bytes() == (c / "sequence.csv").read_bytes()
    assert load_folder(a).name == load_folder(a).name
    assert load_folder(a).name.startswith("a-")
    assert load_folder(a).name != load_folder(c).name  # same basename and csv, other folder
    assert load_folder(c, name="mine").name == "mine"


def test_name_changes_with_sequence_content(tmp_path):
    _dataset(tmp_path, n=3)
    before = load_folder(tmp_path).name
    text = (tmp_path / "sequence.csv").read_text().replace(",4.0,", ",4.5,")
    (tmp_path / "sequence.csv").write_text(text)
    assert load_folder(tmp_path).name != before


def test_check_images_false_skips_missing_images(tmp_path):
    _dataset(tmp_path, n=3, changes="images/f01.png,0,0,10,10\n")
    (tmp_path / "images/f00.png").unlink()
    with pytest.raises(DatasetError, match=r"f00\.png does not exist"):
        load_folder(tmp_path)
    seq = load_folder(tmp_path, check_images=False)
    assert len(seq) == 3 and len(seq.boxes) == 1
    # boxes are still checked against the images that exist
    (tmp_path / "changes.csv").write_text("image,x0,y0,x1,y1\nimages/f01.png,0,0,100,10\n")
    with pytest.raises(DatasetError, match="outside"):
        load_folder(tmp_path, check_images=False)


# --------------------------------------------------------------------------- bad input

ROWS = "a.png,0,0,0\nb.png,1,1,0\nc.png,2,2,0\n"


@pytest.mark.parametrize(
    ("header", "body", "pattern"),
    [
        (
            "image,t,x",
            ROWS.replace(",0\n", "\n").replace(",0\n", "\n"),
            r"missing column\(s\) 'y'.*found columns \['image', 't', 'x'\]",
        ),
        (
            "image,t,x,y",
            "a.png,0,0,0\nb.png,1,abc,0\n",
            r"line 3, column 'x': 'abc' is not a number",
        ),
        ("image,t,x,y", "a.png,0,0,0\nb.png,1,1,nan\n", r"line 3, column 'y': 'nan' is not finite"),
        ("image,t,x,y", "a.png,0,0,0\nb.png,inf,1,0\n", r"line 3, column 't': 'inf' is not finite"),
        (
            "image,t,x,y",
            "a.png,0,0,0\nb.png,1,1,0\na.png,2,2,0\n",
            r"line 4, column 'image': duplicate image 'a.png' \(first listed on line 2\)",
        ),
        (
            "image,t,x,y,split",
            "a.png,0,0,0,map\nb.png,1,1,0,train\n",
            r"line 3, column 'split': 'train' is not one of map \| query",
        ),
        (
            "image,t,x,y",
            "a.png,0,0,0\nb.png,2,1,0\nc.png,1,2,0\n",
            r"from 2\.0 on line 3 back to 1\.0 on line 4",
        ),
        ("image,t,x,y", "a.png,0,0,0\nb.png,1,1\n", r"line 3 has 3 fields but the header has 4"),
        ("image,t,x,y", "", r"no frames"),
        ("image,t,x,y", ",0,0,0\n", r"line 2, column 'image': empty image name"),
    ],
)
def test_sequence_csv_errors(tmp_path, header, body, pattern):
    for n in "abc":
        _img(tmp_path / f"{n}.png")
    _write_seq(tmp_path, body, header)
    with pytest.raises(DatasetError, match=pattern) as e:
        load_folder(tmp_path)
    assert "sequence.csv" in str(e.value)


def test_missing_sequence_csv(tmp_path):
    with pytest.raises(DatasetError, match=r"sequence\.csv not found"):
        load_folder(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        load_folder(tmp_path / "nope")


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        ("d.png,0,0,5,5\n", r"changes\.csv: line 2, column 'image': 'd\.png' is not a frame"),
        ("a.png,0,0,5,5\nb.png,5,0,5,5\n", r"changes\.csv: line 3: empty box, x1=5 <= x0=5"),
        ("a.png,0,9,5,3\n", r"line 2: empty box, y1=3 <= y0=9"),
        (f"a.png,0,0,{W + 1},5\n", rf"line 2: box .* outside image 'a\.png' of size {W}x{H}"),
        ("a.png,-1,0,5,5\n", r"line 2: box .* outside"),
        ("a.png,0,0,x,5\n", r"line 2, column 'x1': 'x' is not a number"),
    ],
)
def test_changes_csv_errors(tmp_path, changes, pattern):
    for n in "abc":
        _img(tmp_path / f"{n}.png")
    _write_seq(tmp_path, ROWS)
    (tmp_path / "changes.csv").write_text("image,x0,y0,x1,y1\n" + changes)
    with pytest.raises(DatasetError, match=pattern):
        load_folder(tmp_path)


def test_changes_csv_missing_column(tmp_path):
    for n in "abc":
        _img(tmp_path / f"{n}.png")
    _write_seq(tmp_path, ROWS)
    (tmp_path / "changes.csv").write_text("image,x0,y0,x1\na.png,0,0,5\n")
    with pytest.raises(DatasetError, match=r"changes\.csv: missing column\(s\) 'y1'"):
        load_folder(tmp_path)


@pytest.mark.parametrize("kind", ["missing", "garbage", "empty", "truncated_png", "directory"])
def test_bad_images(tmp_path, kind):
    for n in "abc":
        _img(tmp_path / f"{n}.png")
    _write_seq(tmp_path, ROWS)
    p = tmp_path / "b.png"
    if kind == "missing":
        p.unlink()
    elif kind == "garbage":
        p.write_bytes(b"this is not a png" * 10)
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "truncated_png":
        p.write_bytes(p.read_bytes()[:200])
    else:
        p.unlink()
        p.mkdir()
    assert kind == "missing" or kind == "directory" or cv2.imread(str(p)) is None
    with pytest.raises(DatasetError, match=r"sequence\.csv line 3: .*b\.png") as e:
        load_folder(tmp_path)
    msg = str(e.value)
    assert {"missing": "does not exist", "directory": "is a directory"}.get(
        kind, "unreadable"
    ) in msg


# --------------------------------------------------------------------------- experience


def test_plain_image_folder_experience(tmp_path):
    for rel in ["b/img10.png", "b/img2.PNG", "a/x.jpg", "img1.bmp", "c/d/z.jpeg"]:
        _img(tmp_path / rel, 20, 10)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "b" / "img3.gif").write_bytes(b"GIF89a")
    exp = load_experience(tmp_path)
    assert exp.images == ("a/x.jpg", "b/img2.PNG", "b/img10.png", "c/d/z.jpeg", "img1.bmp")
    assert exp.images == tuple(list_images(tmp_path))
    np.testing.assert_array_equal(exp.t, np.arange(5))
    np.testing.assert_array_equal(exp.xy, np.zeros((5, 2)))
    assert exp.split is None and len(exp.boxes) == 0
    assert all(p.is_file() for p in exp.paths())
    (tmp_path / "a" / "x.jpg").write_bytes(b"junk")
    with pytest.raises(DatasetError, match=r"x\.jpg is unreadable"):
        load_experience(tmp_path)


def test_experience_folder_dataset_and_errors(tmp_path):
    names = _dataset(tmp_path / "ds", n=3)
    assert load_experience(tmp_path / "ds").images == tuple(names)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no sequence.csv, no Malaga GPS file and no images"):
        load_experience(tmp_path / "empty")
    with pytest.raises(DatasetError, match="does not exist"):
        load_experience(tmp_path / "absent")


# --------------------------------------------------------------------------- dispatcher


def test_load_dataset_folder_branch(tmp_path, monkeypatch):
    names = _dataset(tmp_path / "map", n=4, changes="images/f01.png,0,0,5,5\n")
    for i in range(3):
        _img(tmp_path / "exp" / f"e{i}.jpg", seed=10 + i)
    monkeypatch.setenv("PCJ_TEST_DATA", str(tmp_path))
    cfg = DatasetConfig(name="folder", root="$PCJ_TEST_DATA/map", experience="${PCJ_TEST_DATA}/exp")
    seq, exp = load_dataset(cfg, PathsConfig())
    assert seq.images == tuple(names) and len(seq.boxes) == 1
    assert exp.images == ("e0.jpg", "e1.jpg", "e2.jpg")
    assert seq.name != exp.name

    monkeypatch.setenv("HOME", str(tmp_path))
    seq2, _ = load_dataset(
        DatasetConfig(name="folder", root="~/map", experience="~/exp"), PathsConfig()
    )
    assert seq2.images == seq.images

    with pytest.raises(DatasetError, match="dataset.experience"):
        load_dataset(DatasetConfig(name="folder", root=str(tmp_path / "map")), PathsConfig())
    # a run that never reads the experience (unmatched positives) needs none
    seq3, none = load_dataset(
        DatasetConfig(name="folder", root=str(tmp_path / "map")), PathsConfig(), experience=False
    )
    assert none is None and seq3.images == seq.images
    with pytest.raises(DatasetError, match="dataset.root"):
        load_dataset(DatasetConfig(name="folder", experience=str(tmp_path)), PathsConfig())
    monkeypatch.delenv("PCJ_UNSET_VAR", raising=False)
    with pytest.raises(DatasetError, match="unresolved variable"):
        load_dataset(
            DatasetConfig(name="folder", root="$PCJ_UNSET_VAR/map", experience="x"), PathsConfig()
        )


def test_load_dataset_folder_with_folder_experience(tmp_path):
    _dataset(tmp_path / "map", n=3)
    _dataset(tmp_path / "exp", n=2)
    cfg = DatasetConfig(name="folder", root=str(tmp_path / "map"), experience=str(tmp_path / "exp"))
    seq, exp = load_dataset(cfg, PathsConfig())
    assert (len(seq), len(exp)) == (3, 2)
    assert os.path.basename(str(exp.root)) == "exp"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_dataset(cfg, PathsConfig())


def test_load_dataset_synthetic_branch(tmp_path, monkeypatch):
    """The synthetic branch with a stand-in ``ensure_city`` (the real one is tested elsewhere):
    unresolved ``${...}`` paths of a PathsConfig built outside Hydra get resolved."""
    import sys
    import types

    calls = []

    def ensure_city(data_dir, size, seed, experience=False, workers=1):
        root = Path(data_dir) / f"city-{size}-{seed}-{experience}"
        if not root.exists():
            _dataset(root, n=3 if experience else 4)
        calls.append((Path(data_dir), size, seed, experience))
        return root

    fake = types.ModuleType("placechange_jax.data.synthetic")
    fake.ensure_city = ensure_city
    monkeypatch.setitem(sys.modules, "placechange_jax.data.synthetic", fake)
    monkeypatch.setenv("PLACECHANGE_HOME", str(tmp_path / "home"))
    cfg = DatasetConfig(name="synthetic", size="tiny", city_seed=3, experience_seed=4)
    seq, exp = load_dataset(cfg, PathsConfig())
    data_dir = tmp_path / "home" / "data"
    assert calls == [(data_dir, "tiny", 3, False), (data_dir, "tiny", 4, True)]
    assert (len(seq), len(exp)) == (4, 3) and seq.name != exp.name


# --------------------------------------------------------------------------- kinds and nuisances

KINDS = (
    "image,x0,y0,x1,y1,kind,from_x0,from_y0,from_x1,from_y1\n"
    "images/f02.png,1,2,30,40,Added,,,,\n"
    "images/f02.png,3,4,10,12,moved,20,21,30,31\n"
    "images/f03.png,0,0,5,5,,,,,\n"
    "images/f03.png,5,5,9,9,removed,,,,\n"
    "images/f01.png,2.4,1,4.6,3,nuisance,,,,\n"
    "images/f03.png,1,1,3,3,moved,,,,\n"
)


def test_kinds_old_positions_removed_and_nuisance_rows(tmp_path):
    _dataset(tmp_path, n=4, split=["map", "query", "query", "query"])
    (tmp_path / "changes.csv").write_text(KINDS)
    seq = load_folder(tmp_path)
    # removed / nuisance rows are not change truth: the boxes are the other four rows
    np.testing.assert_array_equal(seq.box_frame, [2, 2, 3, 3])
    np.testing.assert_array_equal(seq.boxes_of(3), [[0, 0, 5, 5], [1, 1, 3, 3]])
    assert seq.kinds_of(2) == ["added", "moved"] and seq.kinds_of(3) == ["unknown", "moved"]
    assert seq.kinds_of(0) == []
    old = seq.moved_from_of(2)
    assert np.isnan(old[0]).all() and old[1].tolist() == [20, 21, 30, 31]
    assert np.isnan(seq.moved_from_of(3)).all()
    np.testing.assert_array_equal(seq.removed_of(3), [[5, 5, 9, 9]])
    assert seq.removed_of(2).shape == (0, 4)
    # a nuisance box as a mask: pixel (col, row) is in when x0 <= col <= x1, y0 <= row <= y1
    m = seq.nuisance_of(1)
    ref = np.zeros((H, W), bool)
    for r in range(H):
        for c in range(W):
            ref[r, c] = 2.4 <= c <= 4.6 and 1 <= r <= 3
    np.testing.assert_array_equal(m, ref)
    assert seq.nuisance_of(0) is None
    # written back and read again: the same record
    out = tmp_path / "copy"
    for name in seq.images:
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes((tmp_path / name).read_bytes())
    again = load_folder(write_folder(seq, out))
    for i in range(4):
        np.testing.assert_array_equal(again.boxes_of(i), seq.boxes_of(i))
        assert again.kinds_of(i) == seq.kinds_of(i)
        np.testing.assert_array_equal(again.moved_from_of(i), seq.moved_from_of(i))
        np.testing.assert_array_equal(again.removed_of(i), seq.removed_of(i))
    np.testing.assert_array_equal(again.nuisance_boxes, seq.nuisance_boxes)


def test_without_kinds_everything_is_unknown(tmp_path):
    _dataset(tmp_path, n=3, changes="images/f01.png,1,2,30,40\nimages/f01.png,0,0,3,3\n")
    seq = load_folder(tmp_path)
    assert seq.box_kind is None and seq.kinds_of(1) == ["unknown", "unknown"]
    assert np.isnan(seq.moved_from_of(1)).all() and seq.moved_from_of(1).shape == (2, 4)
    assert seq.removed_of(1).shape == (0, 4) and seq.nuisance_of(1) is None
    # a sequence built in memory without the info says the same
    bare = Sequence(tmp_path, seq.images, seq.t, seq.xy, None, seq.box_frame, seq.boxes)
    assert bare.kinds_of(1) == ["unknown", "unknown"] and bare.nuisance_of(0) is None
    # writing it back keeps the plain five columns
    write_folder(bare)
    assert (tmp_path / "changes.csv").read_text().splitlines()[0] == "image,x0,y0,x1,y1"


HEAD = "image,x0,y0,x1,y1,kind,from_x0,from_y0,from_x1,from_y1\n"


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        (HEAD + "a.png,0,0,5,5,added,,,,\nb.png,0,0,5,5,gone,,,,\n",
         r"changes\.csv: line 3, column 'kind': 'gone' is not one of added \| moved"),
        (HEAD + "a.png,0,0,5,5,added,1,1,2,2\n",
         r"line 2: from_\* columns are set on a row of kind 'added'"),
        (HEAD + "a.png,0,0,5,5,moved,1,,2,2\n", r"line 2: column\(s\) \['from_y0'\] empty"),
        (HEAD + "a.png,0,0,5,5,moved,1,1,1,2\n", r"line 2: empty from_\* box, x1=1 <= x0=1"),
        (HEAD + f"a.png,0,0,5,5,moved,1,1,{W + 1},2\n", r"line 2: from_\* box .* outside"),
        (HEAD + "a.png,0,0,5,5,moved,1,1,x,2\n", r"line 2, column 'from_x1': 'x' is not a num"),
        (HEAD + "a.png,0,0,5,5,removed,,,\n", r"line 2 has 9 fields but the header has 10"),
        ("image,x0,y0,x1,y1,from_x0,from_y0\na.png,0,0,5,5,1,1\n",
         r"changes\.csv: has column\(s\) \['from_x0', 'from_y0'\] but not all"),
        ("image,x0,y0,x1,y1,kind\na.png,0,9,5,3,nuisance\n", r"line 2: empty box, y1=3 <= y0=9"),
    ],
)  # fmt: skip
def test_kind_and_from_errors_name_file_and_row(tmp_path, changes, pattern):
    for n in "abc":
        _img(tmp_path / f"{n}.png")
    _write_seq(tmp_path, ROWS)
    (tmp_path / "changes.csv").write_text(changes)
    with pytest.raises(DatasetError, match=pattern):
        load_folder(tmp_path)


def test_sequence_checks_its_kinds(tmp_path):
    kw = dict(root=tmp_path, images=("a", "b"), t=np.zeros(2), xy=np.zeros((2, 2)),
              box_frame=np.array([1]), boxes=np.zeros((1, 4), np.float32))  # fmt: skip
    with pytest.raises(DatasetError, match="2 box kinds for 1 boxes"):
        Sequence(**kw, box_kind=("added", "moved"))
    with pytest.raises(DatasetError, match=r"box kind\(s\) \['removed'\] are not change truth"):
        Sequence(**kw, box_kind=("removed",))
    with pytest.raises(DatasetError, match=r"box_from has shape \(2, 4\)"):
        Sequence(**kw, box_from=np.zeros((2, 4)))
    with pytest.raises(DatasetError, match="1 nuisance mask entries for 2 frames"):
        Sequence(**kw, nuisance=(None,))
