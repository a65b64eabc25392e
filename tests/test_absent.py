"""The head's absence (ranking/absent.py): against a plain NumPy loop, on a place where an
object was removed, and through the ranking's and the bank's paths."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.errors import ConfigError
from placechange_jax.predictors.memory import PlaceMemory
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking import Head, Predictors, Rule, Scorer, Scores, order, score
from placechange_jax.ranking.absent import (
    FRAMES,
    Absence,
    absence,
    neighbour_distances,
    place_neighbours,
)
from placechange_jax.ranking.head import absent_order

D = 128


def _reference(memory, x, mask, kp, place, ref, sigma, gate):
    """The module docstring's absence, one query and one row at a time (float64)."""
    q, f = mask.shape
    z, level = np.zeros((q, f)), np.full(q, np.nan)
    for i in range(q):
        lo, hi = memory.offsets[place[i]], memory.offsets[place[i] + 1]
        frame = memory.frame[lo:hi]
        others = sorted(
            (g for g in set(frame.tolist()) if g != ref[i]), key=lambda g: (abs(g - ref[i]), g)
        )[:4]
        mine = lo + np.flatnonzero(frame == ref[i])
        own = lo + np.flatnonzero(np.isin(frame, others))
        if len(mine) == 0 or not mask[i].any():  # no reference rows, or nothing to look for them
            continue
        xr = scale_descriptors(memory.rows[mine], "l2").astype(np.float64)
        xo = scale_descriptors(memory.rows[own], "l2").astype(np.float64)
        xq = x[i][mask[i]].astype(np.float64)
        e = np.array([np.linalg.norm(xq - r, axis=1).min() - (np.linalg.norm(xo - r, axis=1).min() if len(xo) else np.nan)
                      for r in xr])  # fmt: skip
        ok = np.isfinite(e)
        level[i] = np.median(e[ok]) if ok.any() else np.nan
        if not level[i] < gate:
            continue
        p = memory.keypoints[mine, :2][ok]
        u = np.zeros(f)
        for j in np.flatnonzero(mask[i]):
            w = np.exp(-((kp[i, j] - p) ** 2).sum(1) / (2 * sigma**2))
            u[j] = ((w * e[ok]).sum() + level[i]) / (w.sum() + 1)
        v = u[mask[i]]
        z[i, mask[i]] = (v - v.mean()) / max(v.std(), 1e-6)
    return z, level


def _random_case(seed: int):
    rng = np.random.default_rng(seed)
    sizes = [(7, 40), (5, 30)]  # (frames, rows per frame) of two places
    rows, frame, kp, offsets, start = [], [], [], [0], 0
    for n_frames, per in sizes:
        for g in range(start, start + n_frames):
            rows.append(rng.integers(0, 120, (per + int(rng.integers(0, 9)), D)))
            frame.append(np.full(len(rows[-1]), g))
            kp.append(np.c_[rng.uniform(0, 320, (len(rows[-1]), 2)), np.ones((len(rows[-1]), 3))])
        start += n_frames
        offsets.append(sum(len(r) for r in rows))
    memory = PlaceMemory(np.concatenate(rows).astype(np.uint8), np.asarray(offsets),
                         frame=np.concatenate(frame).astype(np.int32),
                         keypoints=np.concatenate(kp).astype(np.float32))  # fmt: skip
    q, f = 5, 64
    x = scale_descriptors(rng.integers(0, 120, (q, f, D)), "l2")
    mask = np.arange(f)[None] < np.array([64, 50, 33, 64, 0])[:, None]  # the last: no feature
    x = np.where(mask[..., None], x, 0).astype(np.float32)
    qkp = rng.uniform(0, 320, (q, f, 2)).astype(np.float32)
    place, ref = np.array([0, 0, 1, 1, 0]), np.array([3, 0, 11, -1, 2])  # -1: no reference
    return memory, x, mask, qkp, place, ref


def test_place_neighbours_nearest_by_index_ties_to_the_lower():
    assert place_neighbours(np.array([5, 5, 6, 7, 8, 9, 3, 4]), 6).tolist() == [5, 7, 4, 8]
    assert place_neighbours(np.array([2, 2]), 2).tolist() == []


@pytest.mark.parametrize("gate", [np.inf, 0.0005])
def test_absence_against_a_plain_loop(gate):
    memory, x, mask, kp, place, ref = _random_case(0)
    got = absence(memory, x, mask, kp, place, ref, scaling="l2", sigma=40.0, gate=gate)
    want, level = _reference(memory, x, mask, kp, place, ref, 40.0, gate)
    np.testing.assert_allclose(got.level, level, rtol=1e-4, atol=1e-5)  # NaN where no reference
    assert np.isnan(got.level[3]) and not got.on[3] and not got.on[4]
    np.testing.assert_array_equal(got.on, level < gate)
    np.testing.assert_allclose(got.z, want, rtol=2e-3, atol=2e-3)
    assert np.isfinite(got.z).all() and (got.z[~mask] == 0).all()
    if gate == np.inf:
        assert got.on[:3].all()  # the gate closes only where a reference frame is barely found


def test_only_the_queries_that_take_it_are_spread_across_chunks(monkeypatch):
    """A gate between the queries' levels: those below it get the plain loop's z, the others 0,
    with the taken queries regrouped into chunks of 2 (not their batch's chunks)."""
    import placechange_jax.ranking.absent as A

    memory, *case = _random_case(0)
    x, mask, kp, place, ref = (a[::-1].copy() for a in case)  # the taken ones last: 3 and 4
    levels = absence(memory, x, mask, kp, place, ref, scaling="l2", sigma=40.0, gate=np.inf).level
    gate = float(np.sort(levels[np.isfinite(levels)])[1]) + 1e-6  # the two lowest take it
    monkeypatch.setattr(A, "_CHUNK", 2)
    got = absence(memory, x, mask, kp, place, ref, scaling="l2", sigma=40.0, gate=gate)
    want, level = _reference(memory, x, mask, kp, place, ref, 40.0, gate)
    assert got.on.tolist() == [False, False, False, True, True]
    np.testing.assert_array_equal(got.on, level < gate)
    np.testing.assert_allclose(got.z, want, rtol=2e-3, atol=2e-3)
    assert (got.z[~got.on] == 0).all() and (np.abs(got.z[got.on]) > 0).any()


def test_the_spread_over_several_tiles_is_a_plain_loop():
    """600 query features (past the 256 of one tile) with their valid ones ending at 450:
    the plain formula up to there, the median past the tile that holds it (from 512, as for a
    feature with no row near it); rows without an absence or a place never count."""
    from placechange_jax.ranking.absent import spread

    rng = np.random.default_rng(4)
    e = rng.normal(0.0, 0.1, 90).astype(np.float32)
    e[:5] = np.nan  # nothing measured
    p = rng.uniform(0, 300, (90, 2)).astype(np.float32)
    p[5:8] = np.nan  # nowhere in the query
    q = rng.uniform(0, 300, (600, 2)).astype(np.float32)
    valid = np.arange(600) < 450
    got = np.asarray(spread(e, p, q, 24.0, valid))
    ok = np.isfinite(e) & np.isfinite(p).all(1)
    prior = np.median(e[ok].astype(np.float64))
    w = np.exp(-((q[:450, None, :] - p[None, ok, :]) ** 2).sum(-1) / (2 * 24.0**2))
    want = (w @ e[ok] + prior) / (w.sum(1) + 1)
    np.testing.assert_allclose(got[:450], want, rtol=1e-4, atol=1e-6)
    assert (got[512:] == np.float32(prior)).all() and (got[450:512] != np.float32(prior)).all()
    np.testing.assert_allclose(np.asarray(spread(e, p, q, 24.0))[:450], got[:450], atol=1e-6)


def test_neighbour_distances_against_a_plain_loop():
    memory = _random_case(1)[0]
    got = neighbour_distances(memory, "l2")
    x = scale_descriptors(memory.rows, "l2").astype(np.float64)
    for p in range(memory.n_places):
        lo, hi = memory.offsets[p], memory.offsets[p + 1]
        frame = memory.frame[lo:hi]
        for j in range(lo, hi):
            others = sorted((g for g in set(frame.tolist()) if g != memory.frame[j]),
                            key=lambda g: (abs(g - memory.frame[j]), g))[:FRAMES]  # fmt: skip
            own = lo + np.flatnonzero(np.isin(frame, others))
            want = np.linalg.norm(x[own] - x[j], axis=1).min()
            np.testing.assert_allclose(got[j], want, rtol=1e-5, atol=1e-6)
    lone = memory._replace(frame=np.zeros_like(memory.frame))  # one frame per place: no other
    assert np.isnan(neighbour_distances(lone, "l2")).all()


def test_a_memory_that_stores_them_gives_the_same_absence_bits():
    """What the bank stores (``near``) is what the absence would measure, to the bit; one
    measured on another number of frames is not read."""
    memory, x, mask, kp, place, ref = _random_case(0)
    near = memory._replace(near=neighbour_distances(memory, "l2"), near_frames=FRAMES)
    args = (x, mask, kp, place, ref)
    kw = {"scaling": "l2", "sigma": 40.0, "gate": np.inf}
    measured, stored = absence(memory, *args, **kw), absence(near, *args, **kw)
    np.testing.assert_array_equal(stored.z, measured.z)
    np.testing.assert_array_equal(stored.level, measured.level)
    shifted = near._replace(near=near.near + np.float32(0.01))  # it reads the stored values
    np.testing.assert_allclose(absence(shifted, *args, **kw).level, measured.level - 0.01,
                               rtol=0, atol=1e-5)  # fmt: skip
    other = shifted._replace(near_frames=FRAMES + 1)  # not this module's measurement: ignored
    np.testing.assert_array_equal(absence(other, *args, **kw).z, measured.z)


def _removed_object_place():
    """Five map frames of one place: 60 static rows seen in every frame, an object's 8 rows in
    frames 11-13 around (300, 200), and 8 rows only frame 12 shows around (80, 80) (foliage).
    The query (reference frame 12) shows the static rows again and, at both spots, new
    content: the object is gone, the foliage is new as always."""
    rng = np.random.default_rng(3)
    static = rng.integers(0, 120, (60, D))
    static_xy = rng.uniform(20, 620, (60, 2))
    obj = rng.integers(0, 120, (8, D))
    obj_xy = np.array([300.0, 200.0]) + rng.normal(0, 6, (8, 2))
    rows, frame, xy = [], [], []
    for g in range(10, 15):
        parts = [static + rng.integers(-2, 3, static.shape)]
        where = [static_xy]
        if 11 <= g <= 13:
            parts.append(obj + rng.integers(-2, 3, obj.shape))
            where.append(obj_xy)
        if g == 12:
            parts.append(rng.integers(0, 120, (8, D)))
            where.append(np.array([80.0, 80.0]) + rng.normal(0, 6, (8, 2)))
        rows.append(np.concatenate(parts))
        frame.append(np.full(len(rows[-1]), g))
        xy.append(np.concatenate(where))
    xy = np.concatenate(xy)
    memory = PlaceMemory(np.clip(np.concatenate(rows), 0, 255).astype(np.uint8),
                         np.array([0, len(xy)]), frame=np.concatenate(frame).astype(np.int32),
                         keypoints=np.c_[xy, np.ones((len(xy), 3))].astype(np.float32))  # fmt: skip
    behind = np.array([300.0, 200.0]) + rng.normal(0, 6, (6, 2))  # what the object hid
    leaves = np.array([80.0, 80.0]) + rng.normal(0, 6, (6, 2))
    desc = np.concatenate([static + rng.integers(-2, 3, static.shape),
                           rng.integers(0, 120, (12, D))])  # fmt: skip
    x = scale_descriptors(np.clip(desc, 0, 255)[None], "l2").astype(np.float32)
    kp = np.concatenate([static_xy, behind, leaves])[None].astype(np.float32)
    return memory, x, np.ones((1, 72), bool), kp


def test_a_removed_object_stands_out_and_foliage_does_not():
    memory, x, mask, kp = _removed_object_place()
    a = absence(
        memory, x, mask, kp, np.array([0]), np.array([12]), scaling="l2", sigma=32.0, gate=0.06
    )
    assert a.on[0] and a.level[0] < 0.06  # the query shows its frame's static rows again
    z = a.z[0]
    assert z[60:66].min() > z[66:].max()  # where the object stood, not where leaves come and go
    assert z[60:66].min() > np.percentile(z[:60], 95)
    # the head: a leaf first by its score, the object's spot third and fourth; the absence puts
    # the object's spot first, and the head keeps its values
    s = np.linspace(1.0, 0.0, 72, dtype=np.float32)[None]
    s[0, [66, 60, 61]] = [5.0, 4.0, 3.5]
    keep = np.ones((1, 72), bool)
    out = absent_order(s, a.z, keep, size=10, weight=1.0)
    assert int(np.argmax(out[0])) in (60, 61)
    head = np.argsort(-s[0], kind="stable")[:10]
    np.testing.assert_array_equal(np.sort(out[0, head]), np.sort(s[0, head]))  # the same values
    rest = np.setdiff1d(np.arange(72), head)
    np.testing.assert_array_equal(out[0, rest], s[0, rest])  # nothing else moves
    np.testing.assert_array_equal(absent_order(s, a.z, keep, 10, 0.0), s)  # weight 0: off


def test_absent_order_against_a_plain_loop():
    rng = np.random.default_rng(5)
    s = rng.normal(size=(6, 40)).astype(np.float32)
    z = rng.normal(size=(6, 40)).astype(np.float32)
    keep = rng.random((6, 40)) < 0.7
    keep[5] = False
    keep[4, 3:] = False  # fewer survivors than the head
    got = absent_order(s, z, keep, 10, 0.7)
    want = s.copy()
    for i in range(6):
        head = np.argsort(-np.where(keep[i], s[i], -np.inf), kind="stable")[
            : min(10, keep[i].sum())
        ]
        perm = np.argsort(-(s[i, head] + 0.7 * z[i, head]), kind="stable")
        want[i, head[perm]] = s[i, head]
    np.testing.assert_array_equal(got, want)


def test_the_ranking_path_reads_it_and_says_when_it_cannot():
    memory, x, mask, kp = _removed_object_place()
    p = Predictors("l2", memory=memory)
    head = Head(10, absent_weight=1.0)
    scores = score(
        Scorer("memory"), p, x, mask, np.array([0]), kp=kp, head=head, ref=np.array([12])
    )
    assert scores.absent is not None and scores.absent.on[0]
    ranked = order(scores, Rule("percent", 0.0, 1.0, 0.5), mask, head, kp)
    plain = order(
        scores, Rule("percent", 0.0, 1.0, 0.5), mask, head._replace(absent_weight=0.0), kp
    )
    top = plain.rank[0] <= 10
    assert (ranked.rank[0][top] <= 10).all() and (ranked.rank[0][~top] == plain.rank[0][~top]).all()
    # the order is the blend's, re-ordered in the head by this query's own absence
    want = absent_order(plain.score, scores.absent.z, plain.keep, 10, 1.0)
    np.testing.assert_array_equal(ranked.score, want)
    assert (ranked.rank[0] != plain.rank[0]).any()  # here it moves the head
    with pytest.raises(ConfigError, match="head.absent_weight=1"):
        score(Scorer("memory"), p, x, mask, np.array([0]), kp=kp, head=head)  # no reference
    with pytest.raises(ConfigError, match="carry no absence"):
        order(Scores(scores.anomaly, None), Rule("percent", 0.0, 1.0, 0.5), mask, head, kp)
    with pytest.raises(ConfigError, match="frames and keypoints"):
        score(Scorer("memory"), Predictors("l2", memory=memory._replace(keypoints=None)), x,
              mask, np.array([0]), kp=kp, head=head, ref=np.array([12]))  # fmt: skip
    off = score(Scorer("memory"), p, x, mask, np.array([0]), kp=kp)  # the head off: none read
    assert off.absent is None


def test_a_query_that_takes_the_absence_reorders_a_longer_head():
    """``head.absent_size``: each query that takes the absence is ranked as a head of that length
    ranks it, every other query as ``head.size`` does; 0 or ``size`` itself change nothing."""
    rng = np.random.default_rng(9)
    q, f = 4, 60
    a = rng.normal(size=(q, f)).astype(np.float32)
    mask = np.ones((q, f), bool)
    mask[3, 50:] = False
    kp = (rng.random((q, f, 2)) * 200).astype(np.float32)
    on = np.array([True, False, True, False])
    z = np.where(on[:, None], rng.normal(size=(q, f)), 0.0).astype(np.float32)
    scores = Scores(a, None, absent=Absence(z, np.zeros(q), on))
    rule = Rule("percent", 0.0, 1.0, 0.5)
    head = Head(10, 32.0, rest_weight=0.25, absent_weight=1.5)
    longer = order(scores, rule, mask, head._replace(absent_size=25), kp)
    as_25 = order(scores, rule, mask, head._replace(size=25), kp)
    as_10 = order(scores, rule, mask, head, kp)
    np.testing.assert_array_equal(longer.score[on], as_25.score[on])
    np.testing.assert_array_equal(longer.score[~on], as_10.score[~on])
    np.testing.assert_array_equal(longer.rank[~on], as_10.rank[~on])
    assert (longer.rank[on] != as_10.rank[on]).any()  # the longer head moves these queries
    same = order(scores, rule, mask, head._replace(absent_size=10), kp)
    np.testing.assert_array_equal(same.score, as_10.score)
    assert head._replace(absent_size=25, absent_weight=0.0).absent_length == 25
    # without the absence in the order (weight 0) nothing reads it: the plain head of 10
    off = order(scores, rule, mask, head._replace(absent_size=25, absent_weight=0.0), kp)
    plain = order(scores, rule, mask, head._replace(absent_weight=0.0), kp)
    np.testing.assert_array_equal(off.score, plain.score)


def test_settings_are_checked():
    from placechange_jax.config import compose_config, validate

    for bad in (
        "head.absent_weight=-1",
        "head.absent_sigma=0",
        "head.absent_gate=0",
        "head.absent_size=-1",
    ):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            validate(compose_config([bad]))
    assert Head.of_manifest({"size": 10}).absent_weight == 0  # a bank from before: off
    assert Head.of_manifest({"size": 10}).absent_length == 10  # and its head of its own size
    assert not Head(0, absent_weight=1.0).reads_absence  # no head, nothing to re-order


def test_the_settings_line_names_the_absence_where_it_is_read():
    from placechange_jax.outputs.writers import head_text

    on = {"head": {"size": 20, "sigma": 32.0, "absent_weight": 1.0, "absent_sigma": 32.0,
                   "absent_gate": 0.06}}  # fmt: skip
    assert "no longer shows (1 at 32 px, gate 0.06)" in head_text(on)
    assert "the best 40 where it reads it" in head_text({"head": {**on["head"], "absent_size": 40}})
    assert "where it reads it" not in head_text(on)
    assert "no longer shows" not in head_text({"head": {"size": 10, "sigma": 32.0}})  # before
