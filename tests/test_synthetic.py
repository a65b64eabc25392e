"""The synthetic city: determinism, exact change boxes, vegetation nuisance, loop closure, caching."""

from __future__ import annotations

import csv
import hashlib
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from placechange_jax.data.sequence import DatasetError, travelled_distance
from placechange_jax.data.synthetic import (
    LABEL_FACADE,
    LABEL_VEGETATION,
    SIZES,
    change_boxes,
    ensure_city,
    plan_city,
    render_frame,
)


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
    rows = _read(tiny_city / "changes.csv")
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
