"""Hostile input: every case gives a correct result or one project error naming the culprit.

Generated CSVs (hypothesis) are checked against an independent oracle of what is valid; images,
masks, boxes and degenerate sequences go through the loaders and stage functions directly; a
few run ``pipeline.run`` on the tiny city. Nothing here may surface as a traceback from inside
JAX or as NaN in a summary.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from placechange_jax import pipeline
from placechange_jax.config import SiftConfig, UPDConfig
from placechange_jax.data.errors import DatasetError
from placechange_jax.data.folder import load_folder
from placechange_jax.data.readers import read_mask
from placechange_jax.errors import EXIT_STATUS, script_boundary
from placechange_jax.features.sift import sift_images
from placechange_jax.features.store import FeatureError, SiftFeatures, empty_sift

W, H = 24, 16
SETTINGS = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _png(path: Path, img: np.ndarray | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if img is None:
        img = (np.random.default_rng(len(path.name)).random((H, W, 3)) * 255).astype(np.uint8)
    assert cv2.imwrite(str(path), img)
    return path


# ----------------------------------------------------------------------------- sequence.csv

NUMBER_CELLS = ["0", "1.5", "-2", "1e3", "nan", "NaN", "inf", "-inf", "", " ", "abc", "1,5"]


def _is_number(cell: str) -> bool:
    try:
        return math.isfinite(float(cell))
    except ValueError:
        return False


@st.composite
def sequence_csvs(draw):
    """(bytes of a sequence.csv, the oracle's verdict: None = invalid, else the rows)."""
    required = ["image", "t", "x", "y"]
    # Half the cases are well-formed in unusual shapes (columns reordered, extra columns, split
    # in another case), so the "correct result" branch is exercised as often as the error one.
    clean = draw(st.booleans())
    columns = [c for c in required if clean or draw(st.booleans()) or draw(st.booleans())]
    columns += draw(st.lists(st.sampled_from(["split", "note", "z"]), max_size=2, unique=True))
    columns = draw(st.permutations(columns))
    n = draw(st.integers(0, 3 if clean else 5))
    rows, ok = [], all(c in columns for c in required)
    if clean:
        names = list(draw(st.permutations(["a.png", "b.png", "c.png"])))[:n]
    else:
        names = draw(st.lists(st.sampled_from(["a.png", "b.png", "c.png", "", "nope.png"]),
                              min_size=n, max_size=n))  # fmt: skip
    for i in range(n):
        cells = {c: draw(st.sampled_from(NUMBER_CELLS)) if not clean and draw(st.booleans())
                 else str(i) for c in ("t", "x", "y")}  # fmt: skip
        cells["image"] = names[i]
        splits = ["map", "query", "Map"] + ([] if clean else ["", "train"])
        cells["split"] = draw(st.sampled_from(splits))
        cells["note"], cells["z"] = "x", "1"
        rows.append(cells)
    ragged = not clean and n > 0 and draw(st.integers(0, 9)) == 0  # a row with a field missing
    bad_bytes = not clean and n > 0 and draw(st.integers(0, 9)) == 0  # a non-UTF-8 byte
    lines = [",".join(columns)] + [",".join(r[c] for c in columns) for r in rows]
    if ragged:
        lines[-1] = lines[-1].rsplit(",", 1)[0] if "," in lines[-1] else ""
    data = ("\n".join(lines) + "\n").encode()
    if bad_bytes:
        data = data.replace(b".png", b"\xff.png", 1)
    if ok:  # the oracle: every rule of docs/design.md §5 / data/folder.py, written out again
        seen = set()
        for r in rows:
            if not r["image"] or r["image"] in seen or r["image"] == "nope.png":
                ok = False
            seen.add(r["image"])
            ok &= all(_is_number(r[c]) for c in ("t", "x", "y"))
            if "split" in columns:
                ok &= r["split"].lower() in ("map", "query")
        ok &= n > 0 and not ragged and not bad_bytes
        if ok:
            t = [float(r["t"]) for r in rows]
            ok = bool(np.all(np.diff(t) >= 0))
    return data, (rows if ok else None)


@SETTINGS
@given(case=sequence_csvs())
def test_generated_sequence_csv(tmp_path_factory, case):
    data, rows = case
    root = tmp_path_factory.mktemp("seq")
    for name in ("a.png", "b.png", "c.png"):
        _png(root / name)
    (root / "sequence.csv").write_bytes(data)
    event("invalid" if rows is None else "valid")
    if rows is None:
        with pytest.raises(DatasetError) as e:
            load_folder(root)
        assert "sequence.csv" in str(e.value) or "nope.png" in str(e.value)
        return
    seq = load_folder(root)
    assert list(seq.images) == [r["image"] for r in rows]  # no frame dropped, order kept
    np.testing.assert_array_equal(seq.t, [float(r["t"]) for r in rows])
    np.testing.assert_array_equal(seq.xy[:, 0], [float(r["x"]) for r in rows])
    assert np.isfinite(seq.xy).all() and np.isfinite(seq.t).all()


# ----------------------------------------------------------------------------- changes.csv


@st.composite
def change_rows(draw):
    """(changes.csv text, whether every box is valid for the W×H frames a.png / b.png)."""
    n = draw(st.integers(0, 4))
    lines, ok = ["image,x0,y0,x1,y1"], True
    coord = st.one_of(st.integers(-5, W + 5).map(str), st.sampled_from(["nan", "inf", "", "q"]))
    for _ in range(n):
        image = draw(st.sampled_from(["a.png", "b.png", "a.png", "zzz.png"]))
        if draw(st.integers(0, 3)) > 0:  # a box inside the frame, possibly touching its edges
            x0, x1 = sorted(draw(st.lists(st.integers(0, W), min_size=2, max_size=2, unique=True)))
            y0, y1 = sorted(draw(st.lists(st.integers(0, H), min_size=2, max_size=2, unique=True)))
            x0, y0, x1, y1 = map(str, (x0, y0, x1, y1))
        else:  # anything: swapped, empty, outside, NaN, inf, blank, text
            x0, y0, x1, y1 = (draw(coord) for _ in range(4))
        lines.append(",".join([image, x0, y0, x1, y1]))
        if image == "zzz.png" or not all(_is_number(v) for v in (x0, y0, x1, y1)):
            ok = False
            continue
        a, b, c, d = map(float, (x0, y0, x1, y1))
        ok &= 0 <= a < c <= W and 0 <= b < d <= H
    return "\n".join(lines) + "\n", ok, n


@SETTINGS
@given(case=change_rows())
def test_generated_changes_csv(tmp_path_factory, case):
    text, ok, n = case
    root = tmp_path_factory.mktemp("chg")
    _png(root / "a.png")
    _png(root / "b.png")
    (root / "sequence.csv").write_text("image,t,x,y\na.png,0,0,0\nb.png,1,1,0\n")
    (root / "changes.csv").write_text(text)
    event("valid" if ok else "invalid")
    if not ok:
        with pytest.raises(DatasetError, match=r"changes\.csv: line \d+"):
            load_folder(root)
        return
    seq = load_folder(root)
    assert len(seq.boxes) == n  # every box kept, none clipped or dropped
    assert (seq.boxes[:, 2] > seq.boxes[:, 0]).all() if n else True


# ----------------------------------------------------------------------------- images


def _image_case(path: Path, kind: str) -> None:
    if kind == "zero_bytes":
        path.write_bytes(b"")
    elif kind == "not_an_image":
        path.write_bytes(b"hello, I am text" * 20)
    elif kind == "truncated_png":
        _png(path, (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8))
        path.write_bytes(path.read_bytes()[:120])
    elif kind == "one_pixel":
        _png(path, np.full((1, 1, 3), 200, np.uint8))
    elif kind == "gray":
        _png(path, (np.random.default_rng(1).random((H, W)) * 255).astype(np.uint8))
    elif kind == "sixteen_bit":
        _png(path, (np.random.default_rng(2).random((H, W, 3)) * 65535).astype(np.uint16))
    elif kind == "rgba":
        _png(path, (np.random.default_rng(3).random((H, W, 4)) * 255).astype(np.uint8))
    elif kind == "directory":
        path.mkdir()


UNREADABLE = ["zero_bytes", "not_an_image", "truncated_png", "directory"]
READABLE = ["one_pixel", "gray", "sixteen_bit", "rgba"]


@pytest.mark.parametrize("kind", UNREADABLE + READABLE)
def test_bad_images_load_or_name_the_line(tmp_path, kind):
    _png(tmp_path / "a.png")
    _image_case(tmp_path / "b.png", kind)
    (tmp_path / "sequence.csv").write_text("image,t,x,y\na.png,0,0,0\nb.png,1,1,0\n")
    if kind in UNREADABLE:
        with pytest.raises(DatasetError, match=r"sequence\.csv line 3: .*b\.png"):
            load_folder(tmp_path)
        return
    seq = load_folder(tmp_path)
    assert len(seq) == 2
    feats = sift_images([tmp_path / im for im in seq.images], SiftConfig())
    assert feats.n_frames == 2  # a frame with no features is kept, with a count of 0
    assert feats.descriptors.dtype == np.uint8 and feats.keypoints.shape[1] == 5
    if kind == "one_pixel":
        assert feats.counts()[1] == 0
        # ... and counted by name in summary.json, not dropped silently.
        empty = [im for im, c in zip(seq.images, feats.counts(), strict=True) if c == 0]
        assert "b.png" in empty
        assert pipeline._frames_without_features(seq, feats) == {"n": len(empty), "images": empty}


@pytest.mark.parametrize("kind", UNREADABLE)
def test_bad_images_at_extraction_name_the_frame(tmp_path, kind):
    """Without the load-time check (``check_images=False``) extraction names the frame."""
    _png(tmp_path / "a.png")
    _image_case(tmp_path / "b.png", kind)
    with pytest.raises(FeatureError, match=r"frame 1: .*b\.png"):
        sift_images([tmp_path / "a.png", tmp_path / "b.png"], SiftConfig())


# ----------------------------------------------------------------------------- masks


@pytest.mark.parametrize("kind", ["wrong_size", "not_an_image", "no_such_frame", "rgba", "bool"])
def test_bad_masks(tmp_path, kind):
    _png(tmp_path / "a.png")
    _png(tmp_path / "b.png")
    (tmp_path / "sequence.csv").write_text("image,t,x,y\na.png,0,0,0\nb.png,1,1,0\n")
    mask = tmp_path / "masks" / ("c.png.png" if kind == "no_such_frame" else "b.png.png")
    mask.parent.mkdir()
    if kind == "wrong_size":
        _png(mask, np.zeros((H + 1, W, 1), np.uint8))
    elif kind == "not_an_image":
        mask.write_bytes(b"mask?" * 30)
    elif kind == "rgba":
        img = np.zeros((H, W, 4), np.uint8)
        img[2:5, 3:7] = 255
        _png(mask, img)
    elif kind == "bool":
        img = np.zeros((H, W), np.uint8)
        img[2:5, 3:7] = 1  # "non-zero = changed", not only 255
        _png(mask, img)
    else:
        _png(mask, np.zeros((H, W), np.uint8))
    if kind in ("wrong_size", "not_an_image", "no_such_frame"):
        with pytest.raises(DatasetError, match=r"mask"):
            load_folder(tmp_path)
        return
    seq = load_folder(tmp_path)
    m = read_mask(seq.root / seq.masks[1])
    assert m.shape == (H, W) and m.sum() == 12  # 3 × 4 changed pixels, whatever the format


# ----------------------------------------------------------------------------- sequences


def _feats(counts) -> SiftFeatures:
    counts = np.asarray(counts)
    rng = np.random.default_rng(0)
    n = int(counts.sum())
    return SiftFeatures(
        rng.integers(0, 256, (n, 128)).astype(np.uint8),
        rng.random((n, 5)).astype(np.float32),
        np.concatenate([[0], np.cumsum(counts)]),
        "test",
    )


def test_one_frame_sequence_has_no_queries(tmp_path):
    from placechange_jax.data.queries import select_queries

    _png(tmp_path / "a.png")
    (tmp_path / "sequence.csv").write_text("image,t,x,y\na.png,0,0,0\n")
    (tmp_path / "changes.csv").write_text("image,x0,y0,x1,y1\na.png,1,1,5,5\n")
    seq = load_folder(tmp_path)
    assert len(seq) == 1
    with pytest.raises(DatasetError, match="min_travel_m|max_ref_dist_m|loop|query"):
        select_queries(seq)


@pytest.mark.parametrize("upd", ["time", "baseline"])
def test_all_frames_in_one_place(upd):
    from placechange_jax.places import make_places

    cfg = UPDConfig(name=upd, num_places=1) if upd == "time" else UPDConfig(name=upd)
    table, _ = make_places(cfg, 6, np.zeros((6, 2)))
    if upd == "baseline":
        assert table.n_places == 1  # 6 frames < one 10-frame chunk
    assert (table.place == 0).all() and table.n_places == 1
    pipeline.check_places(_feats([3, 0, 2, 0, 0, 1]), table.place.astype(np.int64), table)


def test_a_place_with_no_features_is_named():
    from placechange_jax.places import make_places

    table, _ = make_places(UPDConfig(name="time", num_places=2), 4, np.zeros((4, 2)))
    with pytest.raises(pipeline.PipelineError, match=r"place 1 \(frames 2\.\.3"):
        pipeline.check_places(_feats([4, 1, 0, 0]), table.place.astype(np.int64), table)


@pytest.mark.parametrize("positives", ["farthest_experience", "random_experience", "unmatched"])
def test_an_experience_with_no_features(positives):
    from placechange_jax.predictors import sets as S

    f = _feats([5, 4, 6, 3])
    matched = np.arange(len(f.descriptors)) % 2 == 0
    experience = empty_sift(5, "test").descriptors  # (0, 128): frames, but no features
    args = (f.descriptors, f.offsets, np.array([0, 0, 1, 1]), 2, matched, experience)
    kw = {"max_negatives": 8, "scaling": "l2", "positives": positives}
    if positives == "unmatched":  # needs no experience
        sets, pool = S.nuisance_sets(*args, **kw)
        assert sets.mask.sum(1).min() > 0 and len(pool) == len(f.descriptors)
        return
    with pytest.raises(FeatureError, match=rf"nuisance\.positives={positives}: .*experience"):
        S.nuisance_sets(*args, **kw)


# ----------------------------------------------------------------------------- console scripts

REPO = Path(__file__).resolve().parents[1]


def _script(name: str, module: str) -> list[str]:
    """The installed console script, else the same entry point through this interpreter."""
    exe = Path(sys.executable).parent / name
    return (
        [str(exe)] if exe.is_file() else [sys.executable, "-c", f"import {module} as m; m.main()"]
    )


def _run(cmd: list[str], home: Path, *, timeout: int = 300, **env) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env = {**base, "PLACECHANGE_HOME": str(home), "JAX_PLATFORMS": "cpu", **env}
    return subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _last_line(p: subprocess.CompletedProcess) -> str:
    return p.stderr.strip().splitlines()[-1]


def test_cli_bad_setting_is_one_line(tmp_path):
    cmd = _script("placechange", "placechange_jax.apps.main")
    p = _run(
        [*cmd, "dataset.size=tiny", "nuisance.tn=100", f"hydra.run.dir={tmp_path}/r"], tmp_path
    )
    assert p.returncode == EXIT_STATUS, p.stderr
    assert _last_line(p) == "placechange: error: nuisance.tn=100.0: Tn is a percentage in [0, 100)"
    assert "Traceback" not in p.stderr


@pytest.mark.slow
def test_cli_bad_setting_with_hydra_full_error_shows_the_traceback(tmp_path):
    cmd = _script("placechange", "placechange_jax.apps.main")
    full = _run([*cmd, "dataset.size=tiny", "nuisance.tn=100", f"hydra.run.dir={tmp_path}/f"],
                tmp_path, HYDRA_FULL_ERROR="1")  # fmt: skip
    assert full.returncode != 0 and "Traceback" in full.stderr and "ConfigError" in full.stderr


@pytest.mark.slow
def test_cli_bad_folder_csv_is_one_line_and_multirun_goes_on(tmp_path):
    root = tmp_path / "folder"
    _png(root / "a.png")
    _png(root / "b.png")
    (root / "sequence.csv").write_text("image,t,x,y\na.png,0,0,0\nb.png,nan,1,0\n")
    cmd = _script("placechange", "placechange_jax.apps.main")
    args = ["-m", "dataset=folder", f"dataset.root={root}", "nuisance.tn=10,100",
            f"hydra.sweep.dir={tmp_path}/sweep"]  # fmt: skip
    p = _run([*cmd, *args], tmp_path)
    assert p.returncode == EXIT_STATUS, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("placechange: error:")]
    assert len(lines) == 3 and "Traceback" not in p.stderr  # both jobs ran and said why
    assert lines[0].startswith("placechange: error: job 0 (")
    assert "sequence.csv: line 3, column 't': 'nan' is not finite" in lines[0]
    assert lines[1].startswith("placechange: error: job 1 (") and "nuisance.tn=100" in lines[1]
    assert _last_line(p) == "placechange: error: 2 of 2 jobs failed (job 0, job 1)"


@pytest.mark.parametrize(
    "case", [pytest.param("port taken", marks=pytest.mark.slow), "no address, no cluster"]
)
def test_a_coordinator_that_cannot_start_is_one_line(tmp_path, case):
    """compute.distributed=true whose coordinator cannot start: its port is taken (refused
    before JAX tries, whose service can crash the process then), or no address is given and no
    cluster is detected. One line, exit 2, no traceback, and never a wait for the other process:
    DistributedError is a PlacechangeError (it was a RuntimeError: a traceback)."""
    from placechange_jax.errors import PlacechangeError
    from placechange_jax.runtime.shard import DistributedError

    assert issubclass(DistributedError, PlacechangeError)
    cmd = [*_script("placechange", "placechange_jax.apps.main"), "dataset.size=tiny",
           "compute.distributed=true", "compute.num_processes=2", "compute.process_id=0",
           f"hydra.run.dir={tmp_path}/r"]  # fmt: skip
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        address = f"127.0.0.1:{taken.getsockname()[1]}"
        if case == "port taken":
            cmd.append(f"compute.coordinator_address={address}")
        p = _run(cmd, tmp_path, timeout=120)
    assert p.returncode == EXIT_STATUS and "Traceback" not in p.stderr, p.stderr
    line = _last_line(p)
    assert line.startswith("placechange: error: compute.distributed=true: "), line
    if case == "port taken":
        assert f"port {address.rpartition(':')[2]}" in line and "in use" in line, line
    else:
        assert "compute.coordinator_address=None" in line and "coordinator_address" in line


def test_report_missing_folder_is_one_line(tmp_path):
    p = _run([*_script("placechange-report", "placechange_jax.apps.report"), str(tmp_path / "no")],
             tmp_path)  # fmt: skip
    assert p.returncode == EXIT_STATUS and "Traceback" not in p.stderr
    assert _last_line(p).startswith("placechange-report: error: ") and "no" in _last_line(p)


def test_unexpected_errors_keep_their_traceback(capsys):
    @script_boundary("prog")
    def crash():
        raise KeyError("a bug")

    @script_boundary("prog")
    def bad():
        raise DatasetError("x.csv: line 2\nhas  a problem")

    with pytest.raises(KeyError):
        crash()
    with pytest.raises(SystemExit) as e:
        bad()
    assert e.value.code == EXIT_STATUS
    assert capsys.readouterr().err == "prog: error: x.csv: line 2 has a problem\n"


# ----------------------------------------------------------------------------- foreign banks


def _hand_bank(root: Path, sift: dict | None = None, lcf: dict | None = None) -> Path:
    """A two-place bank written by hand (no training), its extractor parts overridden."""
    import jax

    from placechange_jax import bank as B
    from placechange_jax.config import ClassifierConfig, Config, LCFConfig
    from placechange_jax.features import lcf as L
    from placechange_jax.features.sift import sift_identity
    from placechange_jax.predictors.families import linear_svm

    k, size, lcf_cfg = 2, (W, H), LCFConfig(grid_step=8)
    grid_shape = L.lcf_grid_shape(lcf_cfg, size)
    one = linear_svm().init(jax.random.key(0), 128)
    params = jax.tree_util.tree_map(lambda x: np.stack([np.asarray(x)] * k), one)
    cb = B.ClassifierBank("linear_svm", params, np.ones(k, bool), "l2", {})
    places = B.PlaceIndex(np.zeros((k, 2)), np.zeros((k, 2)),
                          np.zeros((k, int(np.prod(grid_shape)), 128), np.float16),
                          np.zeros((k, 3), np.int64), np.zeros(k, np.int32))  # fmt: skip
    track = B.Track(np.zeros((k, 2)), np.arange(k, dtype=np.int32))
    sift_part = {
        "identity": sift_identity(SiftConfig()),
        "config": dataclasses.asdict(SiftConfig()),
    }
    lcf_part = {"identity": L.lcf_identity(lcf_cfg, size), "config": dataclasses.asdict(lcf_cfg),
                "image_size": list(size), "grid_shape": list(grid_shape), "dim": 128}  # fmt: skip
    extractor = {"sift": {**sift_part, **(sift or {})}, "lcf": {**lcf_part, **(lcf or {})}}
    manifest = {"format": B.BANK_DIR_FORMAT, "classifier": dataclasses.asdict(ClassifierConfig()),
                "dim": 128, "scaling": "l2", "extractor": extractor,
                "nuisance": {"tn": 0.0, "drop": "percent"}, "config": dataclasses.asdict(Config()),
                "sources": [{"name": "hand", "dataset": {}}]}  # fmt: skip
    B.save(root, B.Bank(cb, None, places, track, manifest), op="by hand")
    return root


def test_a_bank_from_another_extractor_is_refused_naming_both(tmp_path):
    from placechange_jax import bank as B
    from placechange_jax.apps.query import QueryConfig, query
    from placechange_jax.features.sift import sift_identity

    img = str(_png(tmp_path / "q.png"))
    here = sift_identity(SiftConfig())
    old_cv2 = here.replace(f"cv2={cv2.__version__}", "cv2=3.4.2")  # another OpenCV's SIFT
    other = dataclasses.asdict(SiftConfig(contrast_threshold=0.02))
    newer = {**dataclasses.asdict(SiftConfig()), "upright": True}  # a setting unknown here
    cases = {
        "cv2": ({"identity": old_cv2}, None, [[0.0, 0.0]]),
        "setting": ({"config": other}, None, [[0.0, 0.0]]),  # its settings, not its identity
        "newer": ({"config": newer}, None, [[0.0, 0.0]]),
        "lcf": (None, {"identity": "vgg16-pool5(weights=sha256:0123abcd,size=24x16)"}, None),
    }
    for name, (sift, lcf, xy) in cases.items():
        root = _hand_bank(tmp_path / name, sift, lcf)
        B.load(root)  # a bank of its own: it loads; only a query with this machine's SIFT fails
        with pytest.raises(B.BankError) as e:
            query(QueryConfig(bank=str(root), images=[img], positions=xy, progress=False,
                              output_dir=str(tmp_path / f"out-{name}")))  # fmt: skip
        what = "lcf" if name == "lcf" else "sift"
        mine = B.load(root).manifest["extractor"][what]["identity"]
        msg = str(e.value)
        assert msg.startswith(f"{what} extractor mismatch: the bank was made with {mine!r}"), msg
        if name == "newer":  # no identity to compare with: the setting is named instead
            assert "settings ['upright'] this version's sift extractor does not have" in msg
            continue
        assert "this one is '" in msg and mine not in msg.split("this one is")[1], msg
        if name == "setting":
            assert "contrast=0.04" in mine and "contrast=0.02" in msg.split("this one is")[1]
    with pytest.raises(
        B.BankError, match=rf"made with {re.escape(repr(here))}, this one is .*3\.4\.2"
    ):
        B.append(B.load(tmp_path / "setting"), B.load(tmp_path / "cv2"))  # joining two banks
    p = _run([*_script("placechange-query", "placechange_jax.apps.query"), f"bank={tmp_path / 'cv2'}",
              f"images=[{img}]", "positions=[[0,0]]", f"hydra.run.dir={tmp_path}/cli"],
             tmp_path)  # fmt: skip
    assert p.returncode == EXIT_STATUS and "Traceback" not in p.stderr, p.stderr
    assert _last_line(p).startswith("placechange-query: error: sift extractor mismatch: ")
    assert "cv2=3.4.2" in _last_line(p) and f"cv2={cv2.__version__}" in _last_line(p)


@pytest.mark.parametrize(
    ("cmd", "prog"),
    [(["placechange_jax.apps.query", "bank=/nonexistent", "images=[x.png]"], "placechange-query"),
     (["placechange_jax.apps.bank", "info", "bank=/nonexistent"], "placechange-bank")],
)  # fmt: skip
def test_bank_apps_print_one_line(tmp_path, cmd, prog):
    p = _run([*_script(prog, cmd[0]), *cmd[1:], f"hydra.run.dir={tmp_path}/r"], tmp_path)
    assert p.returncode == EXIT_STATUS and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.strip().splitlines() == [f"{prog}: error: bank=/nonexistent: no such directory"]


# ----------------------------------------------------------------------------- damaged banks


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _corrupt(path: Path) -> None:
    """Bytes inside the checkpoint's data file overwritten (its b-tree node no longer decodes)."""
    data = next(p for p in sorted((path / "d").iterdir()) if p.is_file())
    b = bytearray(data.read_bytes())
    b[len(b) // 2 : len(b) // 2 + 8] = b"\xff" * 8
    data.write_bytes(bytes(b))


DAMAGE = {  # case: (the file of the current version, what is done to it)
    "truncated manifest": ("manifest.json", _cut),
    "empty place index": ("places.npz", lambda p: p.write_bytes(b"")),
    "truncated place index": ("places.npz", _cut),
    "corrupted checkpoint": ("anomaly/arrays", _corrupt),
    "truncated checkpoint meta": ("anomaly/meta.json", _cut),
}
THROUGH_THE_APPS = ("truncated manifest", "empty place index", "corrupted checkpoint")


@pytest.fixture(scope="module")
def two_versions(tmp_path_factory) -> Path:
    """A hand-made bank with versions 1 and 2 (current)."""
    from placechange_jax import bank as B

    root = _hand_bank(tmp_path_factory.mktemp("damaged") / "bank")
    B.save(root, B.load(root), op="again", parent=1)
    return root


def _damaged(two_versions: Path, tmp_path: Path, case: str) -> tuple[Path, Path]:
    import shutil

    root = tmp_path / "bank"
    shutil.copytree(two_versions, root)
    name, damage = DAMAGE[case]
    damage(root / "versions" / "0002" / name)
    return root, root / "versions" / "0002" / name


def _says_damaged(line: str, file: Path, root: Path) -> None:
    assert f"{file}: damaged (" in line, line
    assert f"version 2 of the bank {root} cannot be read" in line, line
    assert f"placechange-bank versions bank={root}" in line and "restore" in line, line


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_a_damaged_bank_is_one_bank_error(two_versions, tmp_path, case):
    """Every read of a damaged file of the current version: one BankDamaged (a BankError) that
    names the file and the version and how to go back; the versions stay listed (a damaged
    manifest says so) and an earlier one is restored, whatever is damaged."""
    from placechange_jax import bank as B

    root, file = _damaged(two_versions, tmp_path, case)
    with pytest.raises(B.BankError) as e:
        B.load(root)
    assert isinstance(e.value, B.BankDamaged) and "\n" not in str(e.value)
    _says_damaged(str(e.value), file, root)
    listed = B.versions(root)
    assert [v["version"] for v in listed] == [1, 2] and listed[1]["current"]
    assert ("damaged" in listed[1]) == (case == "truncated manifest")
    assert B.restore(root, 1) == 3 and B.load(root).n_places == B.load(root, 1).n_places


@pytest.mark.parametrize(  # the checkpoint by default (orbax's late reads), the rest slow
    "case", [c if c == "corrupted checkpoint" else pytest.param(c, marks=pytest.mark.slow)
             for c in THROUGH_THE_APPS],
)  # fmt: skip
def test_a_damaged_bank_is_one_line_in_the_apps(two_versions, tmp_path, case):
    root, file = _damaged(two_versions, tmp_path, case)
    img = _png(tmp_path / "q.png")
    runs = {
        "placechange-bank": [*_script("placechange-bank", "placechange_jax.apps.bank"), "info",
                             f"bank={root}"],
        "placechange-query": [*_script("placechange-query", "placechange_jax.apps.query"),
                              f"bank={root}", f"images=[{img}]", "positions=[[0,0]]"],
    }  # fmt: skip
    for prog, cmd in runs.items():
        p = _run([*cmd, f"hydra.run.dir={tmp_path}/{prog}"], tmp_path)
        assert p.returncode == EXIT_STATUS and "Traceback" not in p.stderr, p.stderr
        lines = [ln for ln in p.stderr.splitlines() if ln.startswith(f"{prog}: error: ")]
        assert len(lines) == 1 and lines[0] == _last_line(p), p.stderr
        _says_damaged(lines[0], file, root)


@pytest.mark.slow
def test_versions_and_restore_work_on_a_damaged_current_version(two_versions, tmp_path):
    import json

    root, _ = _damaged(two_versions, tmp_path, "truncated manifest")
    bank = _script("placechange-bank", "placechange_jax.apps.bank")
    p = _run([*bank, "versions", f"bank={root}", f"hydra.run.dir={tmp_path}/v"], tmp_path)
    assert p.returncode == 0, p.stderr
    listed = json.loads(p.stdout)["versions"]
    assert [v["version"] for v in listed] == [1, 2] and "damaged" in listed[1]
    p = _run([*bank, "restore", f"bank={root}", "version=1", f"hydra.run.dir={tmp_path}/r"],
             tmp_path)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["version"] == 3
    from placechange_jax import bank as B

    assert B.current_version(root) == 3 and B.load(root).n_places == B.load(root, 1).n_places


def test_late_orbax_reads_after_a_failed_restore_print_nothing(monkeypatch, capsys, caplog):
    """After a damaged checkpoint's restore fails, orbax's reads still in flight land in a
    closed event loop; their ``Event loop is closed`` reports — unraisable, or through
    ``sys.excepthook`` from a thread outside Python — are dropped, and nothing else is."""
    import asyncio

    from placechange_jax.bank import store

    monkeypatch.setattr(sys, "excepthook", sys.__excepthook__)
    monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)
    monkeypatch.setattr(logging.getLogger("asyncio"), "filters", [])
    store._quiet_late_reads()
    loop = asyncio.new_event_loop()
    loop.close()
    try:
        loop.call_soon_threadsafe(lambda: None)
    except RuntimeError as err:
        late = err
    tb = late.__traceback__.tb_next  # asyncio's frames only: as a callback from C sees them
    sys.excepthook(RuntimeError, late, tb)
    assert capsys.readouterr().err == ""
    other = ValueError("a real error")
    sys.excepthook(ValueError, other, None)
    assert "a real error" in capsys.readouterr().err
    sys.excepthook(RuntimeError, late, late.__traceback__)  # raised from our own code: shown
    assert "Event loop is closed" in capsys.readouterr().err
    # a read that failed on the damaged bytes: its task's exception is never retrieved, and
    # asyncio logs that when the task is collected — dropped; asyncio's other reports are not
    log = logging.getLogger("asyncio")
    failed = ValueError('Error opening "zarr" driver: Error reading "trained/.zarray"')
    with caplog.at_level(logging.ERROR, logger="asyncio"):
        log.error("Task exception was never retrieved\nfuture: <Task>", exc_info=failed)
        log.error("Future exception was never retrieved\nfuture: <Future>", exc_info=failed)
        assert caplog.records == []
        log.error("Exception in callback <Handle>", exc_info=failed)
        assert [r.getMessage() for r in caplog.records] == ["Exception in callback <Handle>"]


def test_a_restore_is_quiet_from_before_it_starts(two_versions, tmp_path, monkeypatch):
    """The quieting is in place while orbax reads (a late read can land before the error leaves
    orbax, which is how a traceback once slipped through), is undone after a good restore, and
    stays after a failed one."""
    import orbax.checkpoint as ocp

    from placechange_jax import bank as B

    monkeypatch.setattr(sys, "excepthook", sys.__excepthook__)
    monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)
    monkeypatch.setattr(logging.getLogger("asyncio"), "filters", [])
    seen, restore = [], ocp.StandardCheckpointer.restore

    def spying(self, *args, **kwargs):
        seen.append(getattr(sys.unraisablehook, "quiets_late_reads", False))
        return restore(self, *args, **kwargs)

    monkeypatch.setattr(ocp.StandardCheckpointer, "restore", spying)
    assert B.load(two_versions).n_places > 0
    assert seen and all(seen)
    assert sys.excepthook is sys.__excepthook__ and sys.unraisablehook is sys.__unraisablehook__
    assert logging.getLogger("asyncio").filters == []
    root, _ = _damaged(two_versions, tmp_path, "corrupted checkpoint")
    with pytest.raises(B.BankDamaged):
        B.load(root)
    assert getattr(sys.unraisablehook, "quiets_late_reads", False)
    assert logging.getLogger("asyncio").filters != []
