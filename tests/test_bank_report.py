"""experiments/bank_report.py: its pure helpers on tiny fake inputs (no pipeline run)."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from experiments import bank_report as R
from placechange_jax.predictors.sets import TrainingSets


def test_recognition_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 6, 50)
    chosen = np.where(rng.random(50) < 0.5, truth, rng.integers(0, 6, 50))
    own = rng.integers(0, 6, 50)
    got = R.recognition(chosen, truth, own)
    hits = within = mine = 0
    for i in range(len(truth)):  # the plain loop
        hits += chosen[i] == truth[i]
        within += abs(int(chosen[i]) - int(truth[i])) <= 1
        mine += chosen[i] == own[i]
    assert got["accuracy"] == pytest.approx(hits / len(truth))
    assert got["within_one"] == pytest.approx(within / len(truth))
    assert got["own_place"] == pytest.approx(mine / len(truth))
    assert "own_place" not in R.recognition(chosen, truth)


def test_recognition_refuses_mismatched_or_empty():
    with pytest.raises(ValueError, match="equal, non-empty"):
        R.recognition(np.arange(3), np.arange(4))
    with pytest.raises(ValueError, match="equal, non-empty"):
        R.recognition(np.zeros(0), np.zeros(0))


def test_one_place_keeps_width_and_rows():
    rows = np.arange(12).reshape(3, 4)
    sets = TrainingSets(rows, np.sign(rows - 5.5).astype(np.float32), rows % 3 > 0)
    one = R.one_place(sets, 1)
    assert one.rows.shape == (1, 4)
    np.testing.assert_array_equal(one.rows[0], rows[1])
    np.testing.assert_array_equal(one.y[0], sets.y[1])
    np.testing.assert_array_equal(one.mask[0], sets.mask[1])


def test_stack_places_and_tree_comparisons():
    rng = np.random.default_rng(1)
    whole = {"w": rng.normal(size=(4, 3)).astype(np.float32), "b": rng.normal(size=(4,))}
    singles = [{"w": whole["w"][p : p + 1], "b": whole["b"][p : p + 1]} for p in range(4)]
    stacked = R.stack_places(singles)
    np.testing.assert_array_equal(stacked["w"], whole["w"])
    np.testing.assert_array_equal(stacked["b"], whole["b"])
    assert R.allclose_tree(stacked, whole) and R.max_abs_diff(stacked, whole) == 0.0
    moved = {"w": whole["w"], "b": whole["b"] + np.array([0, 0, 0.5, 0])}
    assert not R.allclose_tree(moved, whole)
    assert R.max_abs_diff(moved, whole) == pytest.approx(0.5)


def test_read_queries_csv(tmp_path):
    path = tmp_path / "queries.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "image", "reference", "place", "rank", "miss"])
        w.writerow([180, "images/000180.jpg", 0, 0, 256, 0])
        w.writerow([181, "images/000181.jpg", 1, 2, 26, 0])
    q = R.read_queries_csv(path)
    np.testing.assert_array_equal(q["frame"], [180, 181])
    np.testing.assert_array_equal(q["place"], [0, 2])
    np.testing.assert_array_equal(q["rank"], [256, 26])
    assert q["image"].tolist() == ["images/000180.jpg", "images/000181.jpg"]
    empty = tmp_path / "empty.csv"
    empty.write_text("frame,image,reference,place,rank\n")
    with pytest.raises(ValueError, match="no queries"):
        R.read_queries_csv(empty)


def test_dir_bytes_counts_every_file(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.bin").write_bytes(b"0" * 100)
    (tmp_path / "y.json").write_bytes(b"1" * 23)
    assert R.dir_bytes(tmp_path) == 123


def test_side_by_side_has_one_column_per_selection():
    rows = {"pose prior": {"accuracy": 1.0, "misses": 1},
            "random ref": {"accuracy": 0.0999, "misses": 0}}  # fmt: skip
    text = R.side_by_side(rows, ["accuracy", "misses", "absent"])
    lines = text.splitlines()
    assert "pose prior" in lines[0] and "random ref" in lines[0]
    assert lines[1].split() == ["accuracy", "1.000", "0.100"]
    assert lines[2].split() == ["misses", "1", "0"]
    assert lines[3].split() == ["absent", "-", "-"]


def test_near_matches_a_plain_loop():
    rng = np.random.default_rng(2)
    xy, place = rng.uniform(0, 50, (40, 2)), rng.integers(0, 5, 40)
    qxy, chosen = rng.uniform(0, 50, (12, 2)), rng.integers(0, 5, 12)
    got = R.near(chosen, qxy, xy, place, 8.0)
    want = [
        any(np.hypot(*(qxy[i] - xy[j])) <= 8.0 and place[j] == chosen[i] for j in range(40))
        for i in range(12)
    ]
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < 12  # the case is not trivial
