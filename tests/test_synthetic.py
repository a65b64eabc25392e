"""The synthetic city: determinism, exact change boxes, vegetation nuisance, loop closure, caching."""

from __future__ import annotations

import csv
import hashlib
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from placechange_jax.data.folder import load_folder
from placechange_jax.data.sequence import DatasetError, travelled_distance
from placechange_jax.data.synthetic import (
    LABEL_FACADE,
    LABEL_VEGETATION,
    OBJECT_ID0,
    SIZES,
    change_boxes,
    ensure_city,
    frame_truth,
    plan_city,
    render_frame,
)

# sha256 of the tiny city of seed 0 as rendered at commit 15e4be6, before the truth export
# existed: every frame's image bytes, ids and change boxes (render_frame / change_boxes, in frame
# order), the image files ensure_city writes, and the loaded boxes (boxes then box_frame bytes).
TINY_S0 = {
    "render": "db7aeae783ba421ebbc34a54de8550622ea202c577d0617e3b79de220bd2a7a9",
    "ids": "19c9b343008809fae59df3436f196b7ebca45747db3afca0558df813bf025a97",
    "boxes": "bdfb374a899242caf3563af24e238501e4c5cf18b7026fc3360ab1fcc9a1250d",
    "image files": "a29972417a101125db9be4128819ec5d65d93de0c973a80f352c42678f726a73",
    "sequence.csv": "a4d85511ca957ad410b4e44aac618ba841a24c4975e0505462c493d862008fd3",
    "loaded boxes": "810bbc6e274b794ce9d95d61e633eb58179f87b7efc1c99598f298801e971a9c",
}


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _read(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tiny_city(tmp_path_factory) -> Path:
    return ensure_city(tmp_path_factory.mktemp("data"), "tiny", 0)


@pytest.mark.slow
def test_deterministic_and_seeded(tiny_city, tmp_path):
    again = ensure_city(tmp_path, "tiny", 0, workers=2)  # a process pool gives the same bytes
    assert again.name == tiny_city.name == "city-tiny-s0"
    h0, h1 = _hashes(tiny_city), _hashes(again)
    assert len([k for k in h0 if k.startswith("images/")]) == 2 * SIZES["tiny"].frames_per_lap
    assert h0 == h1
    # a different seed is a different city (same poses grid, other facades / objects)
    a, _ = render_frame(plan_city("tiny", 0), 3)
    b, _ = render_frame(plan_city("tiny", 5), 3)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 10


def test_changes_only_in_lap2_and_on_the_objects(tiny_city):
    plan = plan_city("tiny", 0)
    prm = SIZES["tiny"]
    L = prm.frames_per_lap
    seq = _read(tiny_city / "sequence.csv")
    assert list(seq[0]) == ["image", "t", "x", "y"]  # no split column: both laps are the map
    index = {r["image"]: i for i, r in enumerate(seq)}
    rows = [r for r in _read(tiny_city / "changes.csv") if r["kind"] != "removed"]
    frames = np.array([index[r["image"]] for r in rows])
    boxes = np.array([[float(r[k]) for k in ("x0", "y0", "x1", "y1")] for r in rows])
    assert len(rows) > 0 and (frames >= L).all()
    assert (boxes[:, 0] >= 0).all() and (boxes[:, 1] >= 0).all()
    assert (boxes[:, 2] <= prm.width).all() and (boxes[:, 3] <= prm.height).all()
    assert ((boxes[:, 2:] - boxes[:, :2]) >= prm.min_box_px).all()
    # enough queries: a change is visible in a good fraction of lap 2, a few per frame at most
    with_change = len(set(frames.tolist()))
    assert 0.2 * L <= with_change <= 0.8 * L
    assert np.bincount(frames).max() <= 5
    # each box covers drawn changed-object pixels; outside the boxes nothing changed
    for f in sorted(set(frames.tolist()))[:6]:
        img, ids = render_frame(plan, f)
        bare, _ = render_frame(plan, f, hide_changed=True)
        np.testing.assert_array_equal(change_boxes(plan, f, ids), boxes[frames == f])
        diff = np.abs(img.astype(int) - bare.astype(int)).max(-1) > 12
        inside = np.zeros(diff.shape, bool)
        for x0, y0, x1, y1 in boxes[frames == f].astype(int):
            assert diff[y0:y1, x0:x1].mean() > 0.3, (f, x0, y0, x1, y1)
            inside[y0:y1, x0:x1] = True
        assert diff[~inside].mean() < 0.005, f
    # lap 1 has no changed objects at all
    img, ids = render_frame(plan, 0)
    assert len(change_boxes(plan, 0, ids)) == 0


def _consistent_fraction(size="default", seed=0):
    """Per label, the fraction of frame-i SIFT keypoints with a RANSAC-consistent match in i+1."""
    plan = plan_city(size, seed)
    renders = [render_frame(plan, i) for i in range(6)]
    veg = [int((ids == LABEL_VEGETATION).sum()) for _, ids in renders[:-1]]
    i = int(np.argmax(veg))
    (a, ids_a), (b, _) = renders[i], renders[i + 1]
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_BGR2GRAY), None)
    matches = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(da, db)
    pa = np.float32([ka[m.queryIdx].pt for m in matches])
    pb = np.float32([kb[m.trainIdx].pt for m in matches])
    _, inl = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    good = np.zeros(len(ka), bool)
    good[[m.queryIdx for m, ok in zip(matches, inl.ravel(), strict=True) if ok]] = True
    pts = np.round([k.pt for k in ka]).astype(int)
    lab = ids_a[np.clip(pts[:, 1], 0, a.shape[0] - 1), np.clip(pts[:, 0], 0, a.shape[1] - 1)]
    out = {}
    for name, label in (("vegetation", LABEL_VEGETATION), ("facade", LABEL_FACADE)):
        sel = lab == label
        out[name] = (int(sel.sum()), float(good[sel].mean()) if sel.any() else 0.0)
    return len(ka), out


def test_vegetation_matches_worse_than_facades():
    n, frac = _consistent_fraction()
    (n_veg, veg), (n_fac, fac) = frac["vegetation"], frac["facade"]
    assert 300 <= n, n  # a street rich in SIFT structure at 640x480
    assert n_veg >= 15 and n_fac >= 100, frac
    assert fac > 0.15, frac
    assert veg < 0.5 * fac, frac


def test_second_lap_revisits(tiny_city):
    seq = _read(tiny_city / "sequence.csv")
    xy = np.array([[float(r["x"]), float(r["y"])] for r in seq])
    t = np.array([float(r["t"]) for r in seq])
    assert (np.diff(t) > 0).all()
    for size in ("tiny", "default"):
        if size == "default":
            xy = plan_city(size, 0).xy
        L = SIZES[size].frames_per_lap
        d = travelled_distance(xy)
        assert len(xy) == 2 * L
        for q in range(L, 2 * L):
            cand = np.nonzero(d[q] - d[: q + 1] >= 400.0)[0]
            assert len(cand), (size, q)
            dist = np.linalg.norm(xy[cand] - xy[q], axis=1)
            assert dist.min() <= 10.0, (size, q, dist.min())
            assert cand[np.argmin(dist)] == q - L  # the same spot of lap 1
        # lap 2 drives at another lateral offset (0.3-1 m)
        shift = np.linalg.norm(xy[L:] - xy[:L], axis=1)
        assert 0.2 < np.median(shift) < 1.3


def test_malaga_size_plans_without_rendering_everything():
    plan = plan_city("malaga", 0)
    assert len(plan) == 2 * SIZES["malaga"].frames_per_lap == 17310
    assert plan.perimeter > 400
    step = np.linalg.norm(np.diff(plan.xy, axis=0), axis=1)
    assert step.max() < 1.5
    img, ids = render_frame(plan, 20000 // 3)
    assert img.shape == (768, 1024, 3) and (ids == LABEL_FACADE).mean() > 0.1


@pytest.mark.slow
def test_ensure_city_idempotent_resumable_and_experience(tiny_city, tmp_path):
    mtimes = {p: p.stat().st_mtime_ns for p in tiny_city.rglob("*") if p.is_file()}
    assert ensure_city(tiny_city.parent, "tiny", 0) == tiny_city
    assert {p: p.stat().st_mtime_ns for p in tiny_city.rglob("*") if p.is_file()} == mtimes
    # an interrupted run (no marker, a chunk not done) resumes to the same bytes
    root = tmp_path / tiny_city.name
    shutil.copytree(tiny_city, root)
    before = _hashes(root)
    (root / "COMPLETE.json").unlink()
    (root / ".progress" / "chunk_00001.json").unlink()
    (root / "images" / "000040.png").unlink()
    (root / "changes.csv").unlink()
    kept = (root / "images" / "000001.png").stat().st_mtime_ns
    ensure_city(tmp_path, "tiny", 0)
    assert _hashes(root) == before
    assert (root / "images" / "000001.png").stat().st_mtime_ns == kept  # chunk 0 not redone
    # the visual experience: another city, one lap, no changes
    exp = ensure_city(tmp_path, "tiny", 1, experience=True)
    assert exp.name == "experience-tiny-s1" and exp != tiny_city
    rows = _read(exp / "sequence.csv")
    assert len(rows) == SIZES["tiny"].frames_per_lap and not (exp / "changes.csv").exists()
    a = cv2.imread(str(exp / rows[0]["image"])).astype(int)
    b = cv2.imread(str(tiny_city / "images" / "000000.png")).astype(int)
    assert np.abs(a - b).mean() > 10


def test_bad_settings():
    with pytest.raises(DatasetError, match="size='huge'"):
        ensure_city("/nonexistent", "huge")
    with pytest.raises(DatasetError, match="workers"):
        ensure_city("/nonexistent", "tiny", workers=0)


# --------------------------------------------------------------------------- exported truth


@pytest.mark.slow
def test_rendering_and_boxes_unchanged_by_the_truth_export(tiny_city):
    plan = plan_city("tiny", 0)
    h = {k: hashlib.sha256() for k in ("render", "ids", "boxes")}
    for i in range(len(plan)):
        img, ids = render_frame(plan, i)
        h["render"].update(img.tobytes())
        h["ids"].update(ids.tobytes())
        h["boxes"].update(change_boxes(plan, i, ids).tobytes())
    files = hashlib.sha256()
    for p in sorted((tiny_city / "images").iterdir()):
        files.update(p.read_bytes())
    seq = load_folder(tiny_city)
    got = {k: v.hexdigest() for k, v in h.items()}
    got["image files"] = files.hexdigest()
    got["sequence.csv"] = hashlib.sha256((tiny_city / "sequence.csv").read_bytes()).hexdigest()
    got["loaded boxes"] = hashlib.sha256(seq.boxes.tobytes() + seq.box_frame.tobytes()).hexdigest()
    assert got == TINY_S0
    assert seq.masks is None


def _lap1_box(plan, frame: int, obj: int) -> np.ndarray | None:
    """The box of object ``obj`` in lap-1 frame ``frame`` straight from its ids (a reference)."""
    k = [j for j, p in enumerate(plan.placements[0]) if p.obj == obj][0]
    _, ids = render_frame(plan, frame)
    ys, xs = np.nonzero(ids == OBJECT_ID0 + k)
    if not len(xs):
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)


def _iou(a, b) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1])
    return inter / (area - inter)


def test_kinds_old_positions_and_removed_boxes(tiny_city):
    plan = plan_city("tiny", 0)
    L = SIZES["tiny"].frames_per_lap
    seq = load_folder(tiny_city)
    lap1 = {p.obj for p in plan.placements[0]}
    lap2 = {p.obj for p in plan.placements[1]}
    kinds = [k for i in range(len(seq)) for k in seq.kinds_of(i)]
    assert len(kinds) == len(seq.boxes) and {"added", "moved"} <= set(kinds) <= {"added", "moved"}
    assert len(seq.removed_boxes) > 0 and (seq.removed_frame >= L).all()
    checked = {"moved": 0, "removed": 0}
    for i in range(L, 2 * L):
        got = frame_truth(plan, i, render_frame(plan, i)[1])
        np.testing.assert_array_equal(got.boxes, seq.boxes_of(i))
        assert list(got.kinds) == seq.kinds_of(i)
        np.testing.assert_array_equal(got.moved_from, seq.moved_from_of(i))
        np.testing.assert_array_equal(got.removed, seq.removed_of(i))
        changed = [p for p in plan.placements[1] if p.changed]
        # kinds from the plan: a changed object of lap 2 that lap 1 had is moved, else added
        for kind, old in zip(seq.kinds_of(i), seq.moved_from_of(i), strict=True):
            assert kind in ("added", "moved")
            assert np.isfinite(old).all() <= (kind == "moved")
        assert all((p.obj in lap1) == (p.obj in lap1 & lap2) for p in changed)
        # an old position / a removed object in frame i is where lap 1 saw the object from the
        # same spot (frame i - L, 0.3-1 m to the side): the boxes overlap (a few px off at 160x120)
        for old in seq.moved_from_of(i):
            if not np.isfinite(old).all() or checked["moved"] >= 3:
                continue
            k = [j for j, p in enumerate(plan.placements[1]) if p.changed]
            objs = [plan.placements[1][j].obj for j in k]
            refs = [_lap1_box(plan, i - L, o) for o in objs if o in lap1]
            assert max(_iou(old, r) for r in refs if r is not None) > 0.2, (i, old)
            checked["moved"] += 1
        for old in seq.removed_of(i)[: max(0, 3 - checked["removed"])]:
            refs = [_lap1_box(plan, i - L, o) for o in lap1 - lap2]
            assert max(_iou(old, r) for r in refs if r is not None) > 0.2, (i, old)
            checked["removed"] += 1
    assert checked["moved"] > 0 and checked["removed"] > 0, checked
    assert len(seq.removed_of(0)) == 0 and seq.kinds_of(0) == []


def test_nuisance_masks_are_the_vegetation(tiny_city):
    plan = plan_city("tiny", 0)
    seq = load_folder(tiny_city)
    assert seq.nuisance is not None and all(m is not None for m in seq.nuisance)
    veg = 0
    for i in (0, 7, 33, 45):
        _, ids = render_frame(plan, i)
        m = seq.nuisance_of(i)
        assert m.shape == ids.shape and m.dtype == bool
        np.testing.assert_array_equal(m, ids == LABEL_VEGETATION)
        veg += int(m.sum())
    assert veg > 0


@pytest.mark.slow
def test_a_city_written_before_the_truth_gets_it_without_new_images(tiny_city, tmp_path):
    root = tmp_path / tiny_city.name
    shutil.copytree(tiny_city, root)
    before = _hashes(root)
    # what the generator of commit 15e4be6 left: no truth marker, files or nuisance masks, and
    # a changes.csv of plain boxes
    (root / "TRUTH.json").unlink()
    for p in (root / ".progress").glob("truth_*.json"):
        p.unlink()
    shutil.rmtree(root / "nuisance")
    rows = [r for r in _read(root / "changes.csv") if r["kind"] != "removed"]
    (root / "changes.csv").write_text(
        "image,x0,y0,x1,y1\n"
        + "".join(f"{r['image']},{r['x0']},{r['y0']},{r['x1']},{r['y1']}\n" for r in rows)
    )
    old = load_folder(root)
    assert old.kinds_of(int(old.box_frame[0]))[0] == "unknown" and old.nuisance_of(0) is None
    kept = {p: p.stat().st_mtime_ns for p in (root / "images").iterdir()}
    kept[root / "COMPLETE.json"] = (root / "COMPLETE.json").stat().st_mtime_ns
    ensure_city(tmp_path, "tiny", 0)
    assert _hashes(root) == before
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
