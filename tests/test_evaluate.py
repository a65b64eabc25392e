"""Nuisance rules, rank metric and place selection against hand-made cases and plain loops."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from placechange_jax import evaluation
from placechange_jax.config import ConfigError
from placechange_jax.ranking import Rule, Scores, order
from placechange_jax.ranking import keep as K
from placechange_jax.ranking.rule import ranking_scores
from placechange_jax.ranking.select import reference_places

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
    keep = np.asarray(K.nuisance_keep(scores, 7, 30.0))  # drop ceil(2.1) = 3
    np.testing.assert_array_equal(keep, [1, 0, 1, 0, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(K.nuisance_keep(scores, 7, 0.0), [1] * 7 + [0] * 2)
    ties = np.ones(4)
    np.testing.assert_array_equal(K.nuisance_keep(ties, 4, 50.0), [1, 1, 0, 0])
    # ceil(tn/100 * n) without float noise: 0.3 * 10 = 3.0000000000000004 must drop 3, not 4.
    assert int(np.asarray(K.nuisance_keep(np.arange(10.0), 10, 30.0)).sum()) == 7
    assert int(np.asarray(K.nuisance_keep(np.arange(10.0), 10, 10.0)).sum()) == 9
    assert int(np.asarray(K.nuisance_keep(np.arange(10.0), 10, 99.0)).sum()) == 0
    assert int(np.asarray(K.nuisance_keep(np.arange(10.0), 0, 30.0)).sum()) == 0
    assert K.n_drop(7, 30.0) == 3 and K.n_drop(10, 30.0) == 3


def test_nuisance_drop_count_exact_for_integer_tn():
    counts = np.arange(61)
    scores = np.zeros((61, 60))  # counts 0..60; F = 60 (count 60 = all)
    for tn in range(100):
        kept = np.asarray(K.nuisance_keep(scores, counts, float(tn))).sum(1)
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
    np.testing.assert_array_equal(K.nuisance_keep(scores, counts, tn), want)
    np.testing.assert_array_equal(K.nuisance_keep(scores, valid, tn), want)
    # a scattered (non-leading) mask
    mask = rng.random((q, f)) > 0.4
    np.testing.assert_array_equal(
        K.nuisance_keep(scores, mask, tn), _keep_reference(scores, mask, tn)
    )
    # jit with a traced Tn (a sweep value) gives the same
    jitted = jax.jit(K.nuisance_keep)(jnp.asarray(scores), jnp.asarray(mask), tn)
    np.testing.assert_array_equal(jitted, _keep_reference(scores, mask, tn))


def test_nuisance_keep_bad_input():
    with pytest.raises(ConfigError, match="nuisance.tn"):
        K.nuisance_keep(np.zeros(3), 3, 100.0)
    with pytest.raises(ConfigError, match="nuisance.tn"):
        K.nuisance_keep(np.zeros(3), 3, -1.0)
    with pytest.raises(ValueError, match="mask"):
        K.nuisance_keep(np.zeros((2, 3)), np.ones((2, 4), bool), 10.0)
    with pytest.raises(ValueError, match="n_valid"):
        K.nuisance_keep(np.zeros((2, 3)), np.array([1, 2, 3]), 10.0)


# ------------------------------------------------------------------------------------ rank metric


def _rank_reference(scores, keep, xy, boxes, box_mask, valid):
    """Plain loop: sort survivors (score desc, index asc), first keypoint inside a valid box; a
    miss ranks every valid feature of the query + 1, the dropped ones included."""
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
        ranks.append(int(valid[q].sum()) + 1 if rank is None else rank)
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
    valid = np.ones((6, f), bool)
    # q1: nothing inside a box -> miss, rank n_features + 1 = 6.
    scores[1] = [0.1, 0.2, 0.3, 0.4, 0.5]
    # q2: a query with zero features -> miss, rank 1, n_kept 0.
    keep[2] = valid[2] = False
    # q3: the features inside boxes were all filtered; two survivors -> a miss costs all 5 + 1,
    # not the survivors + 1: dropping features never makes a miss cheaper.
    xy[3, :3] = [[10, 20], [105, 105], [12, 25]]
    keep[3, :3] = False
    # q4: the only box holding a feature is padding (box_mask False) -> miss.
    xy[4, 0] = [105, 100]
    box_mask[4, 1] = False
    # q5: ties: features 1 and 3 share the top score, 3 is inside (top-left corner) -> rank 2.
    scores[5] = [0.0, 1.0, 0.5, 1.0, 0.2]
    xy[5, 3] = [100, 100]
    rank, miss, n_kept = evaluation.query_ranks(scores, keep, xy, boxes, box_mask, valid)
    np.testing.assert_array_equal(rank, [2, 6, 1, 6, 6, 2])
    np.testing.assert_array_equal(miss, [0, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(n_kept, [5, 5, 0, 2, 5, 5])
    assert rank.dtype == jnp.int32
    xy[5, 1] = [100, 110]  # the lower-index tie is inside too -> rank 1
    rank, _, _ = evaluation.query_ranks(scores, keep, xy, boxes, box_mask, valid)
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
    got = evaluation.query_ranks(scores, keep, xy, boxes, box_mask, valid)
    want = _rank_reference(scores, keep, xy, boxes, box_mask, valid)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert want[1].any() and (~want[1]).any() and (want[0] > 1).any()  # a mixed case


def test_query_ranks_bad_shapes():
    with pytest.raises(ValueError, match="kp_xy"):
        evaluation.query_ranks(np.zeros((2, 3)), np.ones((2, 3), bool), np.zeros((2, 3)),
                               np.zeros((2, 1, 4)), np.ones((2, 1), bool), np.ones((2, 3), bool))  # fmt: skip
    with pytest.raises(ValueError, match="box_mask"):
        evaluation.query_ranks(np.zeros((2, 3)), np.ones((2, 3), bool), np.zeros((2, 3, 2)),
                               np.zeros((2, 1, 4)), np.ones((2, 2), bool), np.ones((2, 3), bool))  # fmt: skip


def test_rank_metrics_hand():
    m = evaluation.rank_metrics([1, 5, 11, 3], [False, False, True, False], [9, 9, 10, 2])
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
        evaluation.rank_metrics([], [], [])
    # with survivors: their mean share and the queries that kept none
    m = evaluation.rank_metrics([1, 5, 11], [False, False, True], [9, 9, 10], [9, 3, 0])
    assert m["mean_survivor_share"] == pytest.approx((1 + 1 / 3 + 0) / 3)
    assert m["no_survivors"] == 1


# ------------------------------------------------------------------------------- place selection


def test_select_places_pose():
    place = np.array([0, 0, 1, 1, 2])
    np.testing.assert_array_equal(reference_places([4, 0, 2], place, 3, "pose", 0), [2, 0, 1])
    with pytest.raises(IndexError, match="ref_frames"):
        reference_places([5], place, 3, "pose", 0)
    with pytest.raises(ConfigError, match="selection.name"):
        reference_places([0], place, 3, "nearest", 0)


def test_select_places_random():
    refs = np.zeros(200, np.int64)
    place = np.zeros(10, np.int64)
    a = reference_places(refs, place, 7, "random", 3)
    b = reference_places(refs, place, 7, "random", 3)
    c = reference_places(refs, place, 7, "random", 4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (200,) and a.min() >= 0 and a.max() < 7
    assert len(np.unique(a)) == 7  # uniform over all places (200 draws)
    assert reference_places([], place, 7, "random", 0).shape == (0,)


# ------------------------------------------------------------------ ground truth as "inside"


def _random_boxes(rng, q, f, b):
    xy = rng.integers(0, 50, size=(q, f, 2)).astype(np.float64)  # integer pixels: edge hits
    lo = rng.integers(0, 40, size=(q, b, 2))
    hi = lo + rng.integers(0, 12, size=(q, b, 2))
    boxes = np.concatenate([lo, hi], -1).astype(np.float64)
    box_mask = np.arange(b)[None] < rng.integers(0, b + 1, size=q)[:, None]
    return xy, boxes, box_mask


def test_ranks_from_inside_boxes_equal_query_ranks():
    rng = np.random.default_rng(1)
    q, f, b = 20, 33, 3
    scores = np.round(rng.normal(size=(q, f)), 1)
    valid = np.arange(f)[None] < rng.integers(0, f + 1, size=q)[:, None]
    keep = valid & (rng.random((q, f)) > 0.3)
    xy, boxes, box_mask = _random_boxes(rng, q, f, b)
    inside = np.asarray(evaluation.inside_boxes(xy, boxes, box_mask))
    want = evaluation.query_ranks(scores, keep, xy, boxes, box_mask, valid)
    got = evaluation.ranks_from_inside(scores, keep, inside, valid)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    loop = _rank_reference(scores, keep, xy, boxes, box_mask, valid)
    np.testing.assert_array_equal(want[0], loop[0])
    with pytest.raises(ValueError, match="inside"):
        evaluation.ranks_from_inside(scores, keep, inside[:, :-1], valid)
    with pytest.raises(ValueError, match="valid"):
        evaluation.ranks_from_inside(scores, keep, inside, valid[:, :-1])


def test_inside_mask_rounds_and_clips():
    mask = np.zeros((4, 6), bool)
    mask[1, 2] = True
    mask[3, 5] = True  # bottom-right corner
    xy = np.array([[2.4, 0.6], [1.6, 1.4], [2.5, 1.0], [99.0, 99.0], [-5.0, -5.0], [2.0, 1.0]])
    valid = np.array([1, 1, 1, 1, 1, 0], bool)
    # rint: (2.4,0.6)->(2,1) in; (1.6,1.4)->(2,1) in; (2.5,1)->(2,1) (half to even) in;
    # (99,99) clips to (5,3) in; (-5,-5) clips to (0,0) out; the last is padding.
    np.testing.assert_array_equal(evaluation.inside_mask(xy, valid, mask), [1, 1, 1, 1, 0, 0])
    with pytest.raises(ValueError, match="mask"):
        evaluation.inside_mask(xy, valid, np.zeros((2, 3, 4)))


# ---------------------------------------------------------------------------- AP and AUROC


def _ap_auroc_sklearn(scores, keep, valid, inside):
    from sklearn.metrics import average_precision_score, roc_auc_score

    ap, auroc = [], []
    for q in range(scores.shape[0]):
        v = valid[q]
        y = inside[q][v]
        s = np.where(keep[q], scores[q], scores.min() - 1e6)[v]  # dropped: last, tied
        ap.append(average_precision_score(y, s) if y.any() else np.nan)
        auroc.append(roc_auc_score(y, s) if y.any() and (~y).any() else np.nan)
    return np.array(ap), np.array(auroc)


def test_ap_auroc_vs_sklearn_with_ties_and_padding():
    rng = np.random.default_rng(2)
    q, f = 40, 29
    scores = np.round(rng.normal(size=(q, f)), 1)  # ties
    valid = np.arange(f)[None] < rng.integers(0, f + 1, size=q)[:, None]
    keep = valid & (rng.random((q, f)) > 0.3)
    inside = rng.random((q, f)) > 0.7
    inside[0] = False  # no positive
    inside[1] = valid[1]  # no negative
    valid[2], keep[2] = True, True
    ap, auroc = evaluation.ap_auroc(scores, keep, valid, inside)
    want_ap, want_auroc = _ap_auroc_sklearn(scores, keep, valid, inside)
    np.testing.assert_allclose(ap, want_ap, rtol=1e-5, equal_nan=True)
    np.testing.assert_allclose(auroc, want_auroc, rtol=1e-5, equal_nan=True)
    assert np.isnan(ap[0]) and np.isnan(auroc[1]) and np.isfinite(want_ap).sum() > 30
    # keep outside valid (padding marked kept by mistake) is ignored
    ap2, _ = evaluation.ap_auroc(scores, keep | ~valid, valid, inside)
    np.testing.assert_allclose(ap2, want_ap, rtol=1e-5, equal_nan=True)


def test_ap_auroc_hand():
    # survivors 0.9 (pos), 0.5 (neg), 0.5 (pos); dropped feature (pos) last; padding ignored.
    scores = np.array([[0.9, 0.5, 0.5, 7.0, 9.0]])
    keep = np.array([[1, 1, 1, 0, 0]], bool)
    valid = np.array([[1, 1, 1, 1, 0]], bool)
    inside = np.array([[1, 0, 1, 1, 1]], bool)
    ap, auroc = evaluation.ap_auroc(scores, keep, valid, inside)
    # AP: 1/3 * (1/1 + 2/3 + 3/4); AUROC: the one negative ties one positive, is above one.
    assert float(ap[0]) == pytest.approx((1 + 2 / 3 + 3 / 4) / 3, rel=1e-6)
    assert float(auroc[0]) == pytest.approx((1 + 0.5 + 0) / 3, rel=1e-6)


def test_anomaly_metrics_excludes_undefined():
    m = evaluation.anomaly_metrics([0.5, np.nan, 1.0, 0.2], [0.7, np.nan, np.nan, 0.3])
    assert m == {"mean_ap": pytest.approx(1.7 / 3), "mean_auroc": pytest.approx(0.5),
                 "n_no_positive": 1, "n_no_negative": 1}  # fmt: skip
    none = evaluation.anomaly_metrics([np.nan], [np.nan])
    assert none["mean_ap"] is None and none["mean_auroc"] is None
    json.dumps(none, allow_nan=False)


def test_nuisance_keep_decision():
    scores = np.array([[0.5, -0.1, 0.0, 2.0], [-1.0, 1e-6, -3.0, 4.0]])
    mask = np.array([[1, 1, 1, 0], [1, 1, 1, 1]], bool)
    keep = K.nuisance_keep_decision(scores, mask)
    np.testing.assert_array_equal(keep, [[0, 1, 1, 0], [1, 0, 1, 0]])
    np.testing.assert_array_equal(keep, mask & ~(scores > 0))
    with pytest.raises(ValueError, match="mask"):
        K.nuisance_keep_decision(scores, mask[:, :2])


def _decision_reference(scores, mask, max_drop):
    """Plain loop: drop score > 0, at most floor(max_drop * n) of them, highest score first
    (ties: the higher index goes first, the lower one is kept)."""
    keep = mask.copy()
    for q in range(scores.shape[0]):
        valid = np.flatnonzero(mask[q])
        cap = int(np.floor(max_drop * len(valid) + 1e-6))
        hits = [i for i in valid if scores[q, i] > 0]
        for i in sorted(hits, key=lambda i, q=q: (-scores[q, i], -i))[:cap]:
            keep[q, i] = False
    return keep


@pytest.mark.parametrize("max_drop", [1.0, 0.5, 0.3, 0.05])
def test_nuisance_keep_decision_cap_vs_loop(max_drop):
    rng = np.random.default_rng(3)
    q, f = 12, 37
    scores = np.round(rng.normal(0.4, 1.0, size=(q, f)), 1)  # ties, most positive
    mask = np.arange(f)[None] < rng.integers(0, f + 1, size=q)[:, None]
    got = np.asarray(K.nuisance_keep_decision(scores, mask, max_drop))
    np.testing.assert_array_equal(got, _decision_reference(scores, mask, max_drop))
    dropped = (mask & ~got).sum(1)
    assert (dropped <= np.floor(max_drop * mask.sum(1) + 1e-6)).all()
    if max_drop < 1:  # the cap bites somewhere: without it more would go
        assert (dropped < (mask & (scores > 0)).sum(1)).any()
    np.testing.assert_array_equal(  # one query (F,) gives the batch's row
        np.asarray(K.nuisance_keep_decision(scores[1], mask[1], max_drop)), got[1]
    )


def test_nuisance_keep_decision_cap_is_checked():
    with pytest.raises(ConfigError, match="nuisance.max_drop"):
        K.nuisance_keep_decision(np.zeros((1, 3)), np.ones((1, 3), bool), 0.0)


# ------------------------------------------------------------------ dense change map, pixel F1


def test_change_map_hand():
    xy = np.array([[1.0, 1.0], [3.0, 1.0], [0.0, 4.0], [4.0, 4.0]])
    sizes = np.array([2.0, 2.0, 4.0, 2.0])  # radii 1, 1, 2, 1
    scores = np.array([1.0, 3.0, 2.0, 100.0])  # -> 0, 1, 0.5 over survivors; last is dropped
    keep = np.array([1, 1, 1, 0], bool)
    got = evaluation.change_map(xy, sizes, scores, keep, (5, 5))
    n = -1.0  # no survivor
    want = np.array([
        [n, 0.0, n, 1.0, n],
        [0.0, 0.0, 1.0, 1.0, 1.0],  # (2, 1) is in both unit discs: the max, 1
        [0.5, 0.0, n, 1.0, n],
        [0.5, 0.5, n, n, n],
        [0.5, 0.5, 0.5, n, n],
    ])  # fmt: skip
    np.testing.assert_array_equal(got, want)
    assert (evaluation.change_map(xy, sizes, scores, np.zeros(4, bool), (5, 5)) == -1).all()
    # all survivors with equal scores -> 1
    flat = evaluation.change_map(xy[:1], sizes[:1], scores[:1], keep[:1], (3, 3))
    assert flat.max() == 1.0


def _change_map_loop(kp_xy, sizes, scores, keep, shape):
    """A plain per-feature reference: every pixel within r of each survivor, max of values."""
    h, w = shape
    out = np.full((h, w), -1.0, np.float32)
    if not keep.any():
        return out
    s = scores[keep]
    val = (s - s.min()) / (s.max() - s.min()) if s.max() > s.min() else np.ones_like(s)
    rr, cc = np.mgrid[0:h, 0:w]
    for (x, y), size, v in zip(kp_xy[keep], sizes[keep], val, strict=True):
        r2 = max((size / 2.0) ** 2, 0.25)
        disc = (cc - x) ** 2 + (rr - y) ** 2 <= r2
        out[disc] = np.maximum(out[disc], v)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_change_map_matches_a_plain_loop(seed):
    rng = np.random.default_rng(seed)
    n, shape = 200, (37, 61)
    xy = rng.uniform(-3, [64, 40], (n, 2))  # some keypoints off the image
    xy[:10] = np.round(xy[:10]) + 0.5  # half-pixel centres: ties of the rounding
    sizes = rng.choice([0.0, 0.7, 1.0, 2.0, 3.3, 9.0, 25.0], n)
    scores = rng.normal(size=n).round(1)  # ties
    keep = rng.random(n) < 0.8
    got = evaluation.change_map(xy, sizes, scores, keep, shape)
    np.testing.assert_allclose(got, _change_map_loop(xy, sizes, scores, keep, shape), atol=1e-6)


def test_pixel_f1_hand_and_brute_force():
    m1 = np.array([[0.2, 1.0], [-1.0, 0.5]], np.float32)
    g1 = np.array([[0, 1], [0, 1]], bool)
    m2 = np.array([[0.5, -1.0, 0.0]], np.float32)
    g2 = np.array([[1, 0, 0]], bool)
    out = evaluation.pixel_f1([m1, m2], [g1, g2])
    # pooled: t=0.5 predicts 3 pixels, all changed, of 3 changed -> F1 1.
    assert out["threshold"] == 0.5 and out["pixel_f1"] == pytest.approx(1.0)
    np.testing.assert_allclose(out["query_f1"], [1.0, 1.0])
    rng = np.random.default_rng(3)
    maps = [np.round(rng.random((4, 5)), 1) - 0.2 for _ in range(3)]
    masks = [rng.random((4, 5)) > 0.6 for _ in range(3)]
    out = evaluation.pixel_f1(maps, masks)
    best = -1.0
    allm, allg = (
        np.concatenate([m.ravel() for m in maps]),
        np.concatenate([g.ravel() for g in masks]),
    )
    for t in np.unique(allm[allm >= 0]):
        p = allm >= t
        best = max(best, 2 * (p & allg).sum() / (p.sum() + allg.sum()))
    assert out["pixel_f1"] == pytest.approx(best)
    with pytest.raises(ValueError, match="query 0"):
        evaluation.pixel_f1([m1], [g2])


def test_value_counts_equal_one_unique_over_every_pixel():
    """The uncovered pixels (-1) are counted apart from the sorted ones: the same values,
    counts and dtypes as one ``np.unique`` over the whole map, whatever share is uncovered."""
    from placechange_jax.evaluation.metrics import _value_counts

    rng = np.random.default_rng(5)
    levels = np.array([-2.0, -1.0, -0.5, 0.0, 0.25, 0.5, 1.0], np.float32)
    for case in range(60):
        m = rng.choice(levels, (7, 9), p=rng.dirichlet(np.ones(len(levels))))
        if case % 3 == 0:
            m[:] = -1.0  # nothing covered
        if case % 4 == 0:
            m[m == -1] = 0.5  # everything covered
        g = rng.random((7, 9)) < 0.3
        vals, inv = np.unique(m.reshape(-1), return_inverse=True)
        want = (vals, np.bincount(inv).astype(np.float64), np.bincount(inv, weights=g.reshape(-1)))
        for got, ref in zip(_value_counts(m, g), want, strict=True):
            np.testing.assert_array_equal(got, ref)
            assert got.dtype == ref.dtype


# ------------------------------------------------------------ the query stage on a stub sequence


class _StubSequence:
    """Three frames: frame 1 has a box, frame 2 a mask (and a box the mask overrides)."""

    images = ("a.png", "b.png", "c.png")

    def __init__(self):
        self.mask = np.zeros((20, 30), bool)
        self.mask[5:10, 5:10] = True

    def boxes_of(self, i):
        return np.array([[0, 0, 4, 4]], np.float32) if i in (1, 2) else np.zeros((0, 4))

    def mask_of(self, i):
        return self.mask if i == 2 else None


def _stub_batch(rng):
    from placechange_jax.data.queries import Queries
    from placechange_jax.evaluation import query_batch
    from placechange_jax.features import SiftFeatures

    counts = np.array([5, 6, 7])
    n = counts.sum()
    kp = np.zeros((n, 5), np.float32)
    kp[:, :2] = rng.integers(0, 12, size=(n, 2))
    kp[:, 2] = 3.0
    sift = SiftFeatures(
        rng.integers(0, 255, size=(n, 128)).astype(np.uint8), kp,
        np.concatenate([[0], np.cumsum(counts)]), "stub",
    )  # fmt: skip
    queries = Queries(np.array([1, 2]), np.array([0, 0]), np.zeros(2))
    return query_batch(_StubSequence(), sift, queries, np.array([0, 0]), "l2"), kp


def test_query_batch_inside_from_mask_or_boxes():
    batch, kp = _stub_batch(np.random.default_rng(4))
    xy1, xy2 = kp[5:11, :2], kp[11:18, :2]
    f = batch.mask.shape[1]
    want1 = (xy1 <= 4).all(1)  # frame 1: the box [0, 4]^2
    want2 = ((xy2 >= 5) & (xy2 <= 9)).all(1)  # frame 2: the mask [5, 9]^2, not the box
    np.testing.assert_array_equal(batch.inside[0, :6], want1)
    np.testing.assert_array_equal(batch.inside[1, :7], want2)
    assert not batch.inside[:, 7:].any() and f >= 7
    assert batch.gt_masks[0] is None and batch.gt_masks[1].shape == (20, 30)
    np.testing.assert_array_equal(batch.sizes[1, :7], 3.0)


def test_evaluate_queries_metrics_and_drop():
    from placechange_jax.evaluation import evaluate_queries

    rng = np.random.default_rng(5)
    batch, _ = _stub_batch(rng)
    q, f = batch.mask.shape
    anomaly = jnp.asarray(rng.normal(size=(q, f)), jnp.float32)
    nuisance = jnp.asarray(rng.normal(size=(q, f)), jnp.float32)
    res = evaluate_queries(
        batch, order(Scores(anomaly, nuisance), Rule("percent", 30.0, 1.0, 0.5), batch.mask)
    )
    np.testing.assert_array_equal(res["keep"], K.nuisance_keep(nuisance, batch.mask, 30.0))
    want = evaluation.ranks_from_inside(anomaly, res["keep"], batch.inside, batch.mask)
    np.testing.assert_array_equal(res["rank"], want[0])
    ap, auroc = evaluation.ap_auroc(anomaly, res["keep"], batch.mask, batch.inside)
    np.testing.assert_allclose(res["ap"], ap)
    m = res["metrics"]
    assert {"mean_rank", "mean_ap", "mean_auroc", "n_no_positive", "pixel_f1"} <= set(m)
    share = [batch.inside[i][batch.mask[i]].mean() for i in range(q) if batch.inside[i].any()]
    assert m["chance_ap"] == pytest.approx(np.mean(share))  # a random ranking's expected AP
    assert m["n_masked_queries"] == 1 and np.isnan(res["pixel_f1"][0])
    json.dumps(m, allow_nan=False)
    dec = evaluate_queries(
        batch, order(Scores(anomaly, nuisance), Rule("decision", 30.0, 1.0, 0.5), batch.mask)
    )
    np.testing.assert_array_equal(dec["keep"], batch.mask & ~(np.asarray(nuisance) > 0))
    with pytest.raises(ConfigError, match="nuisance.drop"):
        evaluate_queries(
            batch, order(Scores(anomaly, nuisance), Rule("top", 30.0, 1.0, 0.5), batch.mask)
        )


def _soft_reference(anomaly, nuisance, mask, weight):
    """Plain loop: per query, each score less its mean over the real features, over their
    (population) std, then change - weight * nuisance; 0 where padded."""
    out = np.zeros(anomaly.shape)
    for q in range(anomaly.shape[0]):
        idx = np.flatnonzero(mask[q])
        z = lambda s, idx=idx, q=q: (s[q, idx] - s[q, idx].mean()) / (s[q, idx].std() or 1.0)
        out[q, idx] = z(anomaly) - weight * z(nuisance)
    return out


@pytest.mark.parametrize("weight", [0.0, 0.5, 2.0])
def test_soft_rule_keeps_all_and_ranks_by_change_less_nuisance(weight):
    from placechange_jax.evaluation import evaluate_queries

    rng = np.random.default_rng(6)
    batch, _ = _stub_batch(rng)
    q, f = batch.mask.shape
    anomaly = rng.normal(size=(q, f)).astype(np.float32)
    nuisance = rng.normal(size=(q, f)).astype(np.float32)
    want = _soft_reference(anomaly, nuisance, batch.mask, weight)
    got = np.asarray(ranking_scores(Rule("soft", 30.0, 1.0, weight), anomaly, nuisance, batch.mask))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    res = evaluate_queries(
        batch, order(Scores(anomaly, nuisance), Rule("soft", 30.0, 1.0, weight), batch.mask)
    )
    np.testing.assert_array_equal(res["keep"], batch.mask)  # nothing is dropped
    ranks = evaluation.ranks_from_inside(want.astype(np.float32), batch.mask, batch.inside,
                                         batch.mask)  # fmt: skip
    np.testing.assert_array_equal(res["rank"], ranks[0])
    # the other rules rank by the change score itself; without a nuisance bank so does soft
    np.testing.assert_array_equal(
        ranking_scores(Rule("decision", 30.0, 1.0, 0.5), anomaly, nuisance, batch.mask), anomaly
    )
    np.testing.assert_array_equal(
        ranking_scores(Rule("soft", 30.0, 1.0, 0.5), anomaly, None, batch.mask), anomaly
    )


def test_soft_rule_moves_a_nuisance_down():
    # feature 0 is the most anomalous but also the most nuisance-like: soft ranks it below 1
    anomaly = np.array([[3.0, 2.9, 0.0, 0.1]], np.float32)
    nuisance = np.array([[5.0, 0.0, 0.0, 0.0]], np.float32)
    mask = np.ones((1, 4), bool)
    s = np.asarray(ranking_scores(Rule("soft", 30.0, 1.0, 0.5), anomaly, nuisance, mask))
    assert s[0, 1] > s[0, 0]
    assert (
        np.argmax(np.asarray(ranking_scores(Rule("soft", 30.0, 1.0, 0.0), anomaly, nuisance, mask)))
        == 0
    )


def test_a_query_with_nothing_to_find_is_not_a_miss():
    """A query with no feature inside a change still ranks by the miss rule (n + 1) but is
    counted apart (``n_no_positive``), not among the misses of the method."""
    rank, miss, n = np.array([3, 6, 9]), np.array([False, True, True]), np.array([5, 5, 8])
    positive = np.array([True, True, False])  # query 2 has nothing inside a change
    m = evaluation.rank_metrics(rank, miss, n, positive=positive)
    assert m["misses"] == 1 and m["mean_rank"] == 6.0
    assert evaluation.rank_metrics(rank, miss, n)["misses"] == 2  # without the ground truth


def test_kind_metrics_against_a_plain_loop():
    """recall@k of each kind's boxes (a box is found when a top-k survivor lies inside it) and
    the mean share of the top-k on known nuisances, against loops over boxes and features."""
    from placechange_jax.evaluation.kinds import kind_metrics, nuisance_shares

    rng = np.random.default_rng(11)
    q, f, k = 6, 40, 10
    xy = rng.uniform(0, 100, size=(q, f, 2)).astype(np.float32)
    rank = np.zeros((q, f), np.int64)
    for i in range(q):  # a random ranking of a random set of survivors
        keep = rng.random(f) < 0.7
        rank[i, keep] = rng.permutation(int(keep.sum())) + 1
    kinds = ("added", "moved", "moved_from", "removed")
    boxes = []
    for _ in range(q):
        per = []
        for _ in range(rng.integers(0, 4)):
            x0, y0 = rng.uniform(0, 80, 2)
            per.append(
                (kinds[rng.integers(0, 4)], np.array([x0, y0, x0 + 20, y0 + 20], np.float32))
            )
        boxes.append(per)
    on = rng.random((q, f)) < 0.3
    marked = np.array([True, True, False, True, False, True])
    got = kind_metrics(boxes, xy, rank, on, marked, k=k)
    hits: dict[str, list[bool]] = {}
    for i, per in enumerate(boxes):
        for kind, (x0, y0, x1, y1) in per:
            found = any(1 <= rank[i, j] <= k and x0 <= xy[i, j, 0] <= x1 and y0 <= xy[i, j, 1] <= y1
                        for j in range(f))  # fmt: skip
            hits.setdefault(kind, []).append(found)
    assert set(got["per_kind"]) == set(hits)
    for kind, v in hits.items():
        assert got["per_kind"][kind] == {"n_boxes": len(v), "recall@10": float(np.mean(v))}
    shares = [sum(on[i, j] for j in range(f) if 1 <= rank[i, j] <= k)
              / max(1, sum(1 <= rank[i, j] <= k for j in range(f))) for i in range(q) if marked[i]]  # fmt: skip
    assert got["top10_nuisance_share"] == pytest.approx(np.mean(shares))
    assert got["n_nuisance_queries"] == 4
    per_query = nuisance_shares(rank, on, marked, k)  # queries.csv's column: NaN where unmarked
    np.testing.assert_allclose(per_query[marked], shares)
    assert np.isnan(per_query[~marked]).all()
    none = kind_metrics(boxes, xy, rank)
    assert none["top10_nuisance_share"] is None and none["n_nuisance_queries"] == 0
