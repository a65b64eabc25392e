"""Loop-closing references and query selection, against hand-checked and brute-force answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from placechange_jax.config import ConfigError
from placechange_jax.data import queries as Q
from placechange_jax.data.queries import (
    Queries,
    loop_closing_refs,
    nearest_map_refs,
    select_queries,
)
from placechange_jax.data.sequence import DatasetError, Sequence, travelled_distance


def square_loop(laps=1.5, side=100.0, step=10.0, offset=(0.0, 0.0)):
    """A square driven ``laps`` times, one frame every ``step`` m; laps after the first shifted
    by ``offset`` m. Without an offset frame k is at travelled distance ``step * k``."""
    per_side = int(side / step)
    corners = np.array([[0, 0], [side, 0], [side, side], [0, side]], float)
    n = int(round(laps * 4 * per_side)) + 1
    xy = np.empty((n, 2))
    for k in range(n):
        s, j = divmod(k % (4 * per_side), per_side)
        a, b = corners[s], corners[(s + 1) % 4]
        xy[k] = a + (b - a) * j / per_side
        if k >= 4 * per_side:
            xy[k] += np.asarray(offset)
    return xy


def _seq(xy, box_frames=(), split=None):
    box_frames = np.asarray(box_frames, np.int64)
    return Sequence(
        root=Path("."),
        images=tuple(f"{i}.png" for i in range(len(xy))),
        t=np.arange(len(xy), dtype=float),
        xy=np.asarray(xy, float),
        split=None if split is None else np.asarray(split),
        box_frame=box_frames,
        boxes=np.tile(np.array([[0, 0, 1, 1]], np.float32), (len(box_frames), 1)),
        name="test",
    )


def brute_force(xy, min_travel, max_dist, mask=None):
    n = len(xy)
    d = travelled_distance(xy)
    mask = np.ones(n, bool) if mask is None else mask
    ref = np.full(n, -1)
    dist = np.full(n, np.inf)
    for q in range(n):
        for r in range(n):
            if mask[r] and d[q] - d[r] >= min_travel:
                e = np.linalg.norm(xy[q] - xy[r])
                if e < dist[q]:
                    ref[q], dist[q] = r, e
    return dist <= max_dist, ref, dist


def test_square_loop_hand_checked():
    xy = square_loop()  # 61 frames, 600 m; the loop closes after 400 m = 40 frames
    assert len(xy) == 61
    np.testing.assert_allclose(travelled_distance(xy), 10.0 * np.arange(61))
    valid, ref, dist = loop_closing_refs(xy, 400.0, 10.0)
    q = np.arange(61)
    np.testing.assert_array_equal(valid, q >= 40)
    np.testing.assert_array_equal(ref, np.where(q >= 40, q - 40, -1))
    np.testing.assert_allclose(dist[40:], 0.0, atol=1e-9)
    assert np.all(np.isinf(dist[:40]))
    assert ref.dtype == np.int64 and dist.dtype == np.float64


def test_square_loop_with_lateral_offset():
    # second lap 3 m outside the bottom side: the jump from frame 39 (0, 10) to frame 40 (0, -3)
    # is 13 m, so d_q - d_r >= 400 still allows exactly r <= q - 40
    xy = square_loop(offset=(0.0, -3.0))
    valid, ref, dist = loop_closing_refs(xy, 400.0, 10.0)
    np.testing.assert_array_equal(np.flatnonzero(valid), np.arange(40, 61))
    np.testing.assert_array_equal(ref[40:], np.arange(21))
    np.testing.assert_allclose(dist[40:], 3.0)
    assert not loop_closing_refs(xy, 400.0, 2.9)[0].any()
    # min_travel 450 m: frame 40 has no candidate; frame 50 = (100, -3) may only use frames
    # 0..5 (up to (50, 0)), the nearest being frame 5
    valid450, ref450, dist450 = loop_closing_refs(xy, 450.0, 10.0)
    assert ref450[40] == -1 and ref450[50] == 5 and not valid450[50]
    assert dist450[50] == pytest.approx(np.hypot(50, 3))


def test_map_mask_restricts_references():
    xy = square_loop()
    mask = np.ones(len(xy), bool)
    mask[5] = False
    valid, ref, dist = loop_closing_refs(xy, 400.0, 10.0, map_mask=mask)
    assert valid[45] and ref[45] == 4 and dist[45] == pytest.approx(10.0)  # 6 is too recent
    valid, ref, dist = loop_closing_refs(xy, 400.0, 9.9, map_mask=mask)
    assert not valid[45] and valid[44] and valid[46]


@pytest.mark.parametrize("chunk", [1 << 22, 37])
def test_matches_brute_force_on_random_walk(monkeypatch, chunk):
    monkeypatch.setattr(Q, "_CHUNK_ELEMS", chunk)
    rng = np.random.default_rng(0)
    n = 160
    # a random walk that wanders back: steps ~ 4 m, drift towards the origin
    xy = np.cumsum(rng.normal(size=(n, 2)) * 4.0, axis=0)
    xy -= np.linspace(0, 1, n)[:, None] * xy[-1]
    xy = np.round(xy)  # integer grid: exact ties happen and must break the same way
    mask = rng.random(n) < 0.8
    for min_travel, max_dist, m in [(50.0, 8.0, None), (120.0, 15.0, mask), (1e9, 5.0, None)]:
        got = loop_closing_refs(xy, min_travel, max_dist, m)
        want = brute_force(xy, min_travel, max_dist, m)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
    assert loop_closing_refs(xy, 50.0, 8.0)[0].any()  # the case is not vacuous


def test_nearest_map_refs_matches_brute_force():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, size=(90, 2))
    mask = rng.random(90) < 0.5
    valid, ref, dist = nearest_map_refs(xy, mask, 3.0)
    for q in range(90):
        e = np.where(mask, np.linalg.norm(xy - xy[q], axis=1), np.inf)
        assert ref[q] == np.argmin(e) and dist[q] == pytest.approx(e.min())
    np.testing.assert_array_equal(valid, dist <= 3.0)


def test_select_queries_loop_closing():
    xy = square_loop()
    boxes = [3, 10, 41, 41, 45, 50, 55, 60]  # 3 and 10 are not valid queries (first lap)
    qs = select_queries(_seq(xy, boxes), n_queries=109)
    assert isinstance(qs, Queries)
    np.testing.assert_array_equal(qs.frames, [41, 45, 50, 55, 60])
    np.testing.assert_array_equal(qs.refs, [1, 5, 10, 15, 20])
    np.testing.assert_allclose(qs.ref_dist, 0.0, atol=1e-9)
    assert qs.frames.dtype == np.int64 and qs.refs.dtype == np.int64

    a = select_queries(_seq(xy, boxes), n_queries=3, seed=0)
    b = select_queries(_seq(xy, boxes), n_queries=3, seed=0)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert len(a.frames) == 3 and np.all(np.diff(a.frames) > 0)
    assert set(a.frames) <= {41, 45, 50, 55, 60}
    draws = {tuple(select_queries(_seq(xy, boxes), n_queries=3, seed=s).frames) for s in range(10)}
    assert len(draws) > 1  # the seed matters


def test_select_queries_with_split():
    rng = np.random.default_rng(2)
    map_xy = np.stack([np.arange(20) * 5.0, np.zeros(20)], 1)
    query_xy = np.array([[12.0, 1.0], [50.0, -2.0], [300.0, 0.0], [7.0, 0.0]])
    xy = np.concatenate([map_xy, query_xy])
    split = ["map"] * 20 + ["query"] * 4
    seq = _seq(xy, box_frames=[20, 21, 22, 5], split=split)  # frame 5 is a map frame: ignored
    with pytest.warns(UserWarning, match="1 query frames with ground truth are farther"):
        qs = select_queries(seq, max_ref_dist_m=10.0, seed=int(rng.integers(100)))
    np.testing.assert_array_equal(qs.frames, [20, 21])  # 22 is 300 m away; 23 has no box
    np.testing.assert_array_equal(qs.refs, [2, 10])
    np.testing.assert_allclose(qs.ref_dist, [np.hypot(2, 1), 2.0])


def test_errors_say_how_far_from_a_loop():
    short = np.stack([np.linspace(0, 312.0, 40), np.zeros(40)], 1)
    with pytest.raises(DatasetError, match=r"travelled 312\.0 m in all \(min_travel_m=400\)"):
        select_queries(_seq(short, [5]))

    # an out-and-back path far from itself: a U of width 57.3 m
    leg = np.linspace(0, 300, 31)
    u = np.concatenate(
        [np.stack([leg, np.zeros(31)], 1), np.stack([leg[::-1], np.full(31, 57.3)], 1)]
    )
    with pytest.raises(DatasetError) as e:
        select_queries(_seq(u, [60]))
    msg = str(e.value)
    assert "no loop closure" in msg and "657.3 m in all" in msg
    assert "closest approach to an earlier frame >= 400 m back was 57.3 m" in msg
    assert "max_ref_dist_m=10" in msg

    with pytest.raises(
        DatasetError, match=r"21 frames are valid loop-closing queries but none .* change box"
    ):
        select_queries(_seq(square_loop(), [3, 10]))


def test_split_errors_and_settings():
    xy = np.zeros((4, 2))
    with pytest.raises(DatasetError, match="names no 'query' frame"):
        select_queries(_seq(xy, [1], split=["map"] * 4))
    with pytest.raises(DatasetError, match="names no 'map' frame"):
        select_queries(_seq(xy, [1], split=["query"] * 4))
    with pytest.raises(DatasetError, match="2 query frames but none has a change box"):
        select_queries(_seq(xy, [0], split=["map", "map", "query", "query"]))
    far = np.array([[0, 0], [0, 1], [50, 0], [60, 0]], float)
    with pytest.raises(DatasetError, match=r"closest: frame 2, 50\.0 m from map frame 0"):
        select_queries(_seq(far, [2, 3], split=["map", "map", "query", "query"]))
    for kw in ({"min_travel_m": 0.0}, {"max_ref_dist_m": -1.0}, {"n_queries": 0}):
        with pytest.raises(ConfigError, match=f"dataset.{next(iter(kw))}"):
            select_queries(_seq(square_loop(), [45]), **kw)


@pytest.mark.slow
def test_malaga_scale_runs_in_bounded_memory():
    n = 17_310
    xy = square_loop(laps=n / 40.0, side=100.0, step=10.0, offset=(0.0, -3.0))[:n]
    valid, ref, dist = loop_closing_refs(xy, 400.0, 10.0)
    assert valid[40:].all() and not valid[:40].any()
