"""Nuisance filter, rank metric and place selection against hand-made cases and plain loops."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from placechange_jax import evaluate
from placechange_jax.config import ConfigError

# ------------------------------------------------------------------------------------ nuisance


def _keep_reference(scores: np.ndarray, valid: np.ndarray, tn: float) -> np.ndarray:
    """NumPy argsort reference: drop score-descending, higher index first among ties."""
    keep = np.zeros(scores.shape, bool)
    for q in range(scores.shape[0]):
        idx = np.flatnonzero(valid[q])
        n_drop = math.ceil(tn * len(idx) / 100)
        order = idx[np.lexsort((-idx, -scores[q, idx]))]  # most nuisance first
        keep[q, order[n_drop:]] = True
    return keep


def test_nuisance_keep_hand():
    scores = np.array([0.1, 0.9, 0.5, 0.9, 0.2, 0.3, 0.8, 5.0, 5.0])  # last two are padding
    keep = np.asarray(evaluate.nuisance_keep(scores, 7, 30.0))  # drop ceil(2.1) = 3
    np.testing.assert_array_equal(keep, [1, 0, 1, 0, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(evaluate.nuisance_keep(scores, 7, 0.0), [1] * 7 + [0] * 2)
    ties = np.ones(4)
    np.testing.assert_array_equal(evaluate.nuisance_keep(ties, 4, 50.0), [1, 1, 0, 0])
    # ceil(tn/100 * n) without float noise: 0.3 * 10 = 3.0000000000000004 must drop 3, not 4.
    assert int(np.asarray(evaluate.nuisance_keep(np.arange(10.0), 10, 30.0)).sum()) == 7
    assert int(np.asarray(evaluate.nuisance_keep(np.arange(10.0), 10, 10.0)).sum()) == 9
    assert int(np.asarray(evaluate.nuisance_keep(np.arange(10.0), 10, 99.0)).sum()) == 0
    assert int(np.asarray(evaluate.nuisance_keep(np.arange(10.0), 0, 30.0)).sum()) == 0
    assert evaluate.n_drop(7, 30.0) == 3 and evaluate.n_drop(10, 30.0) == 3


def test_nuisance_drop_count_exact_for_integer_tn():
    counts = np.arange(61)
    scores = np.zeros((61, 60))  # counts 0..60; F = 60 (count 60 = all)
    for tn in range(100):
        kept = np.asarray(evaluate.nuisance_keep(scores, counts, float(tn))).sum(1)
        n_drop = -(-tn * counts // 100)  # exact integer ceil(tn * n / 100)
        np.testing.assert_array_equal(kept, counts - n_drop, err_msg=f"tn={tn}")


@pytest.mark.parametrize("tn", [0.0, 10.0, 25.0, 30.0, 55.0, 99.0])
def test_nuisance_keep_batched_vs_reference(tn):
    rng = np.random.default_rng(int(tn))
    q, f = 7, 23
    scores = np.round(rng.normal(size=(q, f)), 1)  # rounding makes ties
    counts = rng.integers(0, f + 1, size=q)
    counts[0] = 0
    counts[1] = f
    valid = np.arange(f)[None] < counts[:, None]
    want = _keep_reference(scores, valid, tn)
    np.testing.assert_array_equal(evaluate.nuisance_keep(scores, counts, tn), want)
    np.testing.assert_array_equal(evaluate.nuisance_keep(scores, valid, tn), want)
    # a scattered (non-leading) mask
    mask = rng.random((q, f)) > 0.4
    np.testing.assert_array_equal(
        evaluate.nuisance_keep(scores, mask, tn), _keep_reference(scores, mask, tn)
    )
    # jit with a traced Tn (a sweep value) gives the same
    jitted = jax.jit(evaluate.nuisance_keep)(jnp.asarray(scores), jnp.asarray(mask), tn)
    np.testing.assert_array_equal(jitted, _keep_reference(scores, mask, tn))


def test_nuisance_keep_bad_input():
    with pytest.raises(ConfigError, match="nuisance.tn"):
        evaluate.nuisance_keep(np.zeros(3), 3, 100.0)
    with pytest.raises(ConfigError, match="nuisance.tn"):
        evaluate.nuisance_keep(np.zeros(3), 3, -1.0)
    with pytest.raises(ValueError, match="mask"):
        evaluate.nuisance_keep(np.zeros((2, 3)), np.ones((2, 4), bool), 10.0)
    with pytest.raises(ValueError, match="n_valid"):
        evaluate.nuisance_keep(np.zeros((2, 3)), np.array([1, 2, 3]), 10.0)


# ------------------------------------------------------------------------------------ rank metric


def _rank_reference(scores, keep, xy, boxes, box_mask):
    """Plain loop: sort survivors (score desc, index asc), first keypoint inside a valid box."""
    ranks, misses, kept = [], [], []
    for q in range(scores.shape[0]):
        idx = np.flatnonzero(keep[q])
        order = sorted(idx, key=lambda i, q=q: (-scores[q, i], i))
        rank = None
        for pos, i in enumerate(order):
            x, y = xy[q, i]
            if any(
                box_mask[q, b]
                and boxes[q, b, 0] <= x <= boxes[q, b, 2]
                and boxes[q, b, 1] <= y <= boxes[q, b, 3]
                for b in range(boxes.shape[1])
            ):
                rank = pos + 1
                break
        ranks.append(len(idx) + 1 if rank is None else rank)
        misses.append(rank is None)
        kept.append(len(idx))
    return np.array(ranks), np.array(misses), np.array(kept)


def test_query_ranks_hand():
    f, b = 5, 2
    scores = np.zeros((6, f))
    keep = np.ones((6, f), bool)
    xy = np.full((6, f, 2), 500.0)  # far outside every box
    boxes = np.zeros((6, b, 4))
    boxes[:, 0] = [10, 20, 30, 40]
    boxes[:, 1] = [100, 100, 110, 110]
    box_mask = np.ones((6, b), bool)
    # q0: feature 2 sits on the right/bottom edge of box 0; order 0, 2, 1, 4, 3 -> rank 2.
    scores[0] = [0.9, 0.5, 0.7, 0.1, 0.3]
    xy[0, 2] = [30, 40]
    # q1: nothing inside a box -> miss, rank n_kept + 1 = 6.
    scores[1] = [0.1, 0.2, 0.3, 0.4, 0.5]
    # q2: a query with zero features -> miss, rank 1, n_kept 0.
    keep[2] = False
    # q3: the features inside boxes were all filtered; one of two survivors -> miss, rank 3.
    xy[3, :3] = [[10, 20], [105, 105], [12, 25]]
    keep[3, :3] = False
    # q4: the only box holding a feature is padding (box_mask False) -> miss.
    xy[4, 0] = [105, 100]
    box_mask[4, 1] = False
    # q5: ties: features 1 and 3 share the top score, 3 is inside (top-left corner) -> rank 2.
    scores[5] = [0.0, 1.0, 0.5, 1.0, 0.2]
    xy[5, 3] = [100, 100]
    rank, miss, n_kept = evaluate.query_ranks(scores, keep, xy, boxes, box_mask)
    np.testing.assert_array_equal(rank, [2, 6, 1, 3, 6, 2])
    np.testing.assert_array_equal(miss, [0, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(n_kept, [5, 5, 0, 2, 5, 5])
    assert rank.dtype == jnp.int32
    xy[5, 1] = [100, 110]  # the lower-index tie is inside too -> rank 1
    rank, _, _ = evaluate.query_ranks(scores, keep, xy, boxes, box_mask)
    assert int(rank[5]) == 1


def test_query_ranks_vs_loop_random():
    rng = np.random.default_rng(0)
    q, f, b = 25, 40, 3
    scores = np.round(rng.normal(size=(q, f)), 1)  # ties
    n_feat = rng.integers(0, f + 1, size=q)
    valid = np.arange(f)[None] < n_feat[:, None]  # padded features
    keep = valid & (rng.random((q, f)) > 0.3)
    xy = rng.integers(0, 50, size=(q, f, 2)).astype(np.float64)  # integer pixels: edge hits
    lo = rng.integers(0, 40, size=(q, b, 2))
    hi = lo + rng.integers(0, 12, size=(q, b, 2))
    boxes = np.concatenate([lo, hi], -1).astype(np.float64)[..., [0, 1, 2, 3]]
    box_mask = np.arange(b)[None] < rng.integers(0, b + 1, size=q)[:, None]
    got = evaluate.query_ranks(scores, keep, xy, boxes, box_mask)
    want = _rank_reference(scores, keep, xy, boxes, box_mask)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert want[1].any() and (~want[1]).any() and (want[0] > 1).any()  # a mixed case


def test_query_ranks_bad_shapes():
    with pytest.raises(ValueError, match="kp_xy"):
        evaluate.query_ranks(np.zeros((2, 3)), np.ones((2, 3), bool), np.zeros((2, 3)),
                             np.zeros((2, 1, 4)), np.ones((2, 1), bool))  # fmt: skip
    with pytest.raises(ValueError, match="box_mask"):
        evaluate.query_ranks(np.zeros((2, 3)), np.ones((2, 3), bool), np.zeros((2, 3, 2)),
                             np.zeros((2, 1, 4)), np.ones((2, 2), bool))  # fmt: skip


def test_rank_metrics_hand():
    m = evaluate.rank_metrics([1, 5, 11, 3], [False, False, True, False], [9, 9, 10, 2])
    assert m == {
        "n_queries": 4,
        "mean_rank": 5.0,
        "median_rank": 4.0,
        "misses": 1,
        "mean_normalized_rank": pytest.approx((0.1 + 0.5 + 1.0 + 1.0) / 4),
        "recall@1": 0.25,
        "recall@10": 0.75,
        "recall@100": 0.75,
    }
    json.dumps(m)
    assert all(type(v) in (int, float) for v in m.values())
    with pytest.raises(ValueError, match="no queries"):
        evaluate.rank_metrics([], [], [])


# ------------------------------------------------------------------------------- place selection


def test_select_places_pose():
    place = np.array([0, 0, 1, 1, 2])
    np.testing.assert_array_equal(evaluate.select_places([4, 0, 2], place, 3, "pose", 0), [2, 0, 1])
    with pytest.raises(IndexError, match="ref_frames"):
        evaluate.select_places([5], place, 3, "pose", 0)
    with pytest.raises(ConfigError, match="selection.name"):
        evaluate.select_places([0], place, 3, "nearest", 0)


def test_select_places_random():
    refs = np.zeros(200, np.int64)
    place = np.zeros(10, np.int64)
    a = evaluate.select_places(refs, place, 7, "random", 3)
    b = evaluate.select_places(refs, place, 7, "random", 3)
    c = evaluate.select_places(refs, place, 7, "random", 4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (200,) and a.min() >= 0 and a.max() < 7
    assert len(np.unique(a)) == 7  # uniform over all places (200 draws)
    assert evaluate.select_places([], place, 7, "random", 0).shape == (0,)
