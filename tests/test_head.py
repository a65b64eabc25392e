"""The head's re-ordering by spatial support (ranking/head.py) against a plain NumPy loop, its
off switch, what a cluster does to an isolated top feature, and its settings; the blend past
the head against a plain loop, its order (the head first, untouched) and what it does to a
query whose change is a region."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.config import ConfigError, compose_config, validate
from placechange_jax.evaluation.metrics import ap_auroc
from placechange_jax.ranking import Head, Rule, Scores, order, survivor_ranks
from placechange_jax.ranking.head import below_head, head_order, rest_scores


def _loop(score, keep, xy, size, sigma, form="mean", prior=2.0):
    """The rule in plain NumPy, one query and one head feature at a time."""
    out = score.copy()
    for q in range(score.shape[0]):
        s = np.where(keep[q], score[q], -np.inf)
        head = [j for j in np.argsort(-s, kind="stable")[:size] if keep[q, j]]
        others = form == "neighbours"
        median = np.median(score[q][keep[q]]) if keep[q].any() else 0.0
        support = []
        for j in head:
            near = [i for i in range(score.shape[1]) if keep[q, i] and not (others and i == j)]
            w = [np.exp(-((xy[q, i] - xy[q, j]) ** 2).sum() / (2 * sigma**2)) for i in near]
            r = [score[q, i] for i in near]
            if others:
                support.append((np.dot(w, r) + prior * median) / (np.sum(w) + prior))
            else:
                support.append(np.dot(w, r) / np.sum(w))
        by_support = [head[t] for t in np.argsort(-np.array(support), kind="stable")]
        values = sorted((score[q, j] for j in head), reverse=True)
        for j, v in zip(by_support, values, strict=True):
            out[q, j] = v
    return out


@pytest.mark.parametrize("form", ["mean", "neighbours"])
@pytest.mark.parametrize("size", [1, 5, 12])
def test_the_head_is_reordered_as_a_plain_loop_does(size, form):
    rng = np.random.default_rng(size)
    q, f = 4, 30
    score = rng.normal(size=(q, f)).astype(np.float32)
    keep = rng.random((q, f)) < 0.8
    keep[3, 6:] = False  # fewer survivors than the head: only they move
    xy = rng.uniform(0, 200, (q, f, 2)).astype(np.float32)
    xy[~keep] = np.nan  # padded keypoints may hold anything
    got = head_order(Head(size, 40.0, form, 1.5), score, keep, xy)
    want = _loop(score, keep, np.nan_to_num(xy), size, 40.0, form, 1.5)
    np.testing.assert_allclose(got[keep], want[keep], rtol=0, atol=0)
    np.testing.assert_array_equal(got[~keep], score[~keep])
    ranks, before = survivor_ranks(got, keep), survivor_ranks(score, keep)
    outside = keep & (before > size)
    np.testing.assert_array_equal(ranks[outside], before[outside])  # only the head moves
    np.testing.assert_array_equal(ranks > 0, keep)


def test_off_is_the_rule_order_bit_for_bit():
    rng = np.random.default_rng(0)
    score = rng.normal(size=(2, 9)).astype(np.float32)
    keep = np.ones((2, 9), bool)
    np.testing.assert_array_equal(head_order(Head(0), score, keep, None), score)


def test_a_cluster_of_novel_features_outranks_a_lone_one():
    """The best score stands alone at (10, 10) among ordinary features (score 0); the next four
    sit together at (300, 200): the re-ordered head puts a cluster member first, and the lone
    feature stays in the head."""
    score = np.array([[5.0, 4.0, 3.9, 3.8, 3.7, 0.0, 0.0, 0.0]], np.float32)
    xy = np.array([[[10, 10], [300, 200], [305, 200], [300, 205], [295, 198],
                    [14, 10], [10, 16], [6, 8]]], np.float32)  # fmt: skip
    keep = np.ones(score.shape, bool)
    rank = survivor_ranks(head_order(Head(5, 32.0), score, keep, xy), keep)[0]
    assert rank[0] == 5 and set(rank[1:5]) == {1, 2, 3, 4}
    assert (rank[5:] == survivor_ranks(score, keep)[0][5:]).all()


def test_a_feature_with_no_neighbours_gets_the_median_not_its_own_score():
    """The best score stands far from every other survivor; three weaker ones stand together,
    ordinary features 80 px around them. Its own mean (itself included) is its own score, so the
    mean form keeps it first; the neighbours form gives it the median and puts a cluster member
    first."""
    score = np.array([[5.0, 3.0, 2.9, 2.8, 0.0, 0.0, 0.0, 0.0]], np.float32)
    xy = np.array([[[600, 20], [100, 300], [104, 300], [100, 304], [180, 300], [20, 300],
                    [100, 380], [100, 220]]], np.float32)  # fmt: skip
    keep = np.ones(score.shape, bool)
    mean = survivor_ranks(head_order(Head(4, 32.0, "mean"), score, keep, xy), keep)[0]
    others = survivor_ranks(head_order(Head(4, 32.0, "neighbours", 2.0), score, keep, xy),
                            keep)[0]  # fmt: skip
    assert mean[0] == 1
    assert others[0] == 4 and set(others[1:4]) == {1, 2, 3}


def test_settings_are_checked_and_an_older_bank_ranks_without_a_head():
    assert Head.of_manifest(None) == Head(0)  # a bank written before the head existed
    assert Head.of_manifest({"size": 10, "sigma": 32.0}, size=0) == Head(0, 32.0)
    # a bank written before the forms: the mean, itself included
    assert Head.of_manifest({"size": 10, "sigma": 32.0}) == Head(10, 32.0, "mean")
    cfg = compose_config([])
    assert Head.of_config(cfg.head) == Head(
        20, 32.0, "mean", 2.0, 0.25, 16.0, 1.5, 32.0, 0.06
    )  # the run's default
    # a bank written before the blend past the head ranks without it
    assert (
        Head.of_manifest({"size": 10, "sigma": 32.0, "form": "mean", "prior": 2.0}).rest_weight == 0
    )
    for bad, setting in (("head.rest_weight=1.5", "head.rest_weight"),
                         ("head.rest_weight=-0.1", "head.rest_weight"),
                         ("head.rest_sigma=0", "head.rest_sigma")):  # fmt: skip
        with pytest.raises(ConfigError, match=setting):
            validate(compose_config([bad]))
    with pytest.raises(ConfigError, match="head.form"):
        validate(compose_config(["head.form=median"]))
    with pytest.raises(ConfigError, match="head.prior"):
        Head(5, 32.0, "neighbours", -1.0).checked()
    with pytest.raises(ConfigError, match="head.size"):
        Head(-1).checked()
    with pytest.raises(ConfigError, match="head.sigma"):
        Head(5, 0.0).checked()
    with pytest.raises(ConfigError, match="head.sigma"):
        validate(compose_config(["head.sigma=-3"]))
    with pytest.raises(ConfigError, match="keypoints"):
        head_order(Head(3), np.zeros((1, 4), np.float32), np.ones((1, 4), bool), None)
    for pinned in ("paper", "memory_soft"):  # the pinned configurations rank by the rule alone
        h = compose_config([f"experiment={pinned}"]).head
        assert h.size == 0 and h.rest_weight == 0


def _blend_loop(a, valid, xy, sigma, weight):
    """The blend past the head in plain NumPy, one feature at a time."""
    out = a.astype(np.float64)
    for q in range(a.shape[0]):
        near = np.flatnonzero(valid[q])
        for j in near:
            w = np.exp(-((xy[q, near] - xy[q, j]) ** 2).sum(1) / (2 * sigma**2))
            out[q, j] = (1 - weight) * a[q, j] + weight * np.dot(w, a[q, near]) / w.sum()
    return out


@pytest.mark.parametrize("weight", [0.25, 1.0])
def test_the_blend_past_the_head_is_a_plain_loop(weight):
    rng = np.random.default_rng(7)
    a = rng.normal(size=(3, 40)).astype(np.float32)
    valid = rng.random((3, 40)) < 0.85
    xy = rng.uniform(0, 120, (3, 40, 2)).astype(np.float32)
    xy[~valid] = np.nan  # padded keypoints may hold anything
    got = rest_scores(Head(10, rest_weight=weight, rest_sigma=20.0), a, valid, xy)
    want = _blend_loop(a, valid, np.nan_to_num(xy), 20.0, weight)
    np.testing.assert_allclose(got[valid], want[valid], rtol=1e-5, atol=2e-5)  # d² expanded
    np.testing.assert_array_equal(got[~valid], a[~valid])
    np.testing.assert_array_equal(rest_scores(Head(10), a, valid, None), a)  # off: a itself
    with pytest.raises(ConfigError, match="keypoints"):
        rest_scores(Head(10, rest_weight=0.5), a, valid, None)


def test_the_blend_over_several_tiles_is_the_plain_loop_and_ignores_padding():
    """Past one weight tile (256 features): 700 features with holes, a query whose valid ones
    end early (its own trip counts), one with none; padding the batch to 1,200 changes only the
    rounding."""
    rng = np.random.default_rng(11)
    q, f = 4, 700
    a = rng.normal(size=(q, f)).astype(np.float32)
    valid = rng.random((q, f)) < 0.8
    valid[1, 300:] = False  # ends inside the second tile
    valid[2] = False  # nothing valid: a itself
    xy = rng.uniform(0, 200, (q, f, 2)).astype(np.float32)
    head = Head(10, rest_weight=0.5, rest_sigma=16.0)
    got = rest_scores(head, a, valid, xy)
    want = _blend_loop(a, valid, xy, 16.0, 0.5)
    np.testing.assert_allclose(got[valid], want[valid], rtol=1e-5, atol=2e-5)
    np.testing.assert_array_equal(got[~valid], a[~valid])
    wide = rest_scores(head, np.pad(a, ((0, 0), (0, 500))), np.pad(valid, ((0, 0), (0, 500))),
                       np.pad(xy, ((0, 0), (0, 500), (0, 0)), constant_values=np.nan))  # fmt: skip
    np.testing.assert_allclose(wide[:, :f], got, rtol=0, atol=2e-5)  # the centre's rounding


def test_the_head_stays_first_and_the_rest_follow_their_blend():
    rng = np.random.default_rng(3)
    score = rng.normal(size=(4, 25)).astype(np.float32)
    rest = (10 * rng.normal(size=(4, 25))).astype(np.float32)  # another scale altogether
    keep = rng.random((4, 25)) < 0.8
    keep[2, 3:] = False  # fewer survivors than the head
    keep[3] = False  # none at all
    got = below_head(score, rest, keep, 5)
    ranks, before = survivor_ranks(got, keep), survivor_ranks(score, keep)
    head = keep & (before >= 1) & (before <= 5)
    np.testing.assert_array_equal(got[head], score[head])  # the head keeps its values ...
    np.testing.assert_array_equal(ranks[head], before[head])  # ... and its order
    np.testing.assert_array_equal(got[~keep], score[~keep])
    for q in range(4):  # every other survivor after the head, in the blend's order
        others = np.flatnonzero(keep[q] & ~head[q])
        if len(others):
            want = others[np.argsort(-rest[q, others], kind="stable")]
            assert ranks[q, want].tolist() == list(range(head[q].sum() + 1, keep[q].sum() + 1))
    # no head: the whole ranking is the blend's
    np.testing.assert_array_equal(survivor_ranks(below_head(score, rest, keep, 0), keep),
                                  survivor_ranks(rest, keep))  # fmt: skip


def test_the_blend_lifts_a_changed_region_past_the_head():
    """A query whose changed features stand together in one corner with scores a little above
    the rest, and whose static features have the same spread: the blend pools each region's
    evidence, so the whole ranking separates the change better (AUROC), while the head of 5
    keeps its features and its order."""
    rng = np.random.default_rng(0)
    f = 400
    xy = rng.uniform(0, 400, (1, f, 2)).astype(np.float32)
    change = (xy[0, :, 0] < 120) & (xy[0, :, 1] < 120)
    a = (rng.normal(size=(1, f)) + 0.8 * change).astype(np.float32)
    mask = np.ones((1, f), bool)
    rule = Rule("soft", 0.0, 1.0, 0.5)  # no nuisance predictor: the change score alone
    plain = order(Scores(a, None), rule, mask, Head(5), xy)
    blended = order(Scores(a, None), rule, mask, Head(5, rest_weight=0.25, rest_sigma=32.0), xy)
    head = (plain.rank >= 1) & (plain.rank <= 5)
    np.testing.assert_array_equal(blended.rank[head], plain.rank[head])
    auc = [float(ap_auroc(r.score, r.keep, mask, change[None])[1][0]) for r in (plain, blended)]
    assert auc[1] - auc[0] > 0.03, auc  # 0.715 -> 0.762
