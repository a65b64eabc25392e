"""The learned metric of the place memory (predictors/projection.py): pairs, training, scoring."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.predictors.memory import build_memory, memory_scores
from placechange_jax.predictors.projection import match_pairs, project, train_projection
from placechange_jax.predictors.scaling import scale_descriptors


def test_match_pairs_vs_a_plain_loop():
    offsets = np.array([0, 3, 7, 10, 12])
    place = np.array([0, 0, -1, 1])  # frame 2 is outside the map
    links = np.full(12, -1)
    links[[0, 2, 4, 8, 9]] = [3, 5, 8, 10, 11]
    a, b, p = match_pairs(links, offsets, place, max_pairs=100)
    want = [(r, links[r], place[np.searchsorted(offsets, r, "right") - 1])
            for r in range(12) if links[r] >= 0
            and place[np.searchsorted(offsets, r, "right") - 1] >= 0]  # fmt: skip
    assert list(zip(a, b, p, strict=True)) == want
    a2, b2, _ = match_pairs(links, offsets, place, max_pairs=2, seed=1)
    assert len(a2) == 2 and set(a2) <= set(a) and (np.diff(a2) > 0).all()
    np.testing.assert_array_equal(b2, links[a2])


def _views(rng, n_points=256, dim=24, noise=4.0):
    """Two views of each point: a shared pattern with small per-view noise, plus a large offset
    in the first 4 channels that differs between the views (a nuisance the metric should learn
    to ignore: in the raw distance it swamps what tells the points apart)."""
    base = 120 + rng.normal(0, 12, size=(n_points, dim))
    va = base + rng.normal(0, noise, base.shape)
    vb = base + rng.normal(0, noise, base.shape)
    va[:, :4] += rng.normal(0, 50, size=(n_points, 4))
    vb[:, :4] += rng.normal(0, 50, size=(n_points, 4))
    return np.clip(np.concatenate([va, vb]), 0, 255).astype(np.uint8)


@pytest.mark.slow
def test_training_brings_each_points_views_together():
    rng = np.random.default_rng(0)
    n = 256
    desc = _views(rng, n)
    pairs = (np.arange(n), np.arange(n) + n, (np.arange(n) // 32).astype(np.int32))
    params, losses = train_projection(desc, pairs, dim=8, hidden=32, steps=300, batch=128, seed=0)
    assert losses[-20:].mean() < 0.6 * losses[:20].mean()  # it learns
    x = scale_descriptors(desc, "l2")
    z = np.asarray(project(params, x))
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)

    def nn_accuracy(f):  # how often a point's nearest other-view row is its own other view
        d = ((f[:n, None] - f[None, n:]) ** 2).sum(-1)
        return float(np.mean(d.argmin(1) == np.arange(n)))

    assert nn_accuracy(z) > nn_accuracy(x) + 0.1
    again, _ = train_projection(desc, pairs, dim=8, hidden=32, steps=300, batch=128, seed=0)
    for k in params:  # deterministic for a seed
        np.testing.assert_array_equal(params[k], again[k])


def test_memory_scores_through_the_projection_vs_brute_force():
    rng = np.random.default_rng(1)
    desc = _views(rng, 120, dim=16)
    offsets = np.arange(0, 241, 20)  # 12 frames of 20 rows
    place = np.repeat(np.arange(4), 3)
    pairs = (np.arange(100), np.arange(100) + 120, np.zeros(100, np.int32))
    params, _ = train_projection(desc, pairs, dim=6, hidden=16, steps=50, batch=64)
    mem = build_memory(desc, offsets, place, 4)._replace(projection=params)
    q, f = 3, 7
    x = scale_descriptors(rng.integers(0, 255, size=(q, f, 16)), "l2")
    mask = np.arange(f)[None] < np.array([[7], [3], [5]])
    x = x * mask[..., None]
    sel = np.array([2, 0, 3])
    got = memory_scores(mem, x, mask, sel, k=2, m_chunk=8)
    want = np.zeros((q, f))
    for i, p in enumerate(sel):
        rows = mem.rows[mem.offsets[p] : mem.offsets[p + 1]]
        m = np.asarray(project(params, scale_descriptors(rows, "l2")), np.float64)
        zq = np.asarray(project(params, x[i]), np.float64)
        for j in np.flatnonzero(mask[i]):
            want[i, j] = np.sort(np.sqrt(((m - zq[j]) ** 2).sum(1)))[:2].mean()
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5)
    assert (got[~mask] == 0).all()
    plain = memory_scores(mem._replace(projection=None), x, mask, sel, k=2, m_chunk=8)
    assert not np.allclose(plain, got)  # the projection changed the metric
    # it travels with the memory's edits
    assert mem.take([1, 0]).projection is params
    assert mem.concat(mem.take([0])).projection is params
    assert mem.nbytes() == mem.rows.nbytes + mem.offsets.nbytes + sum(
        v.nbytes for v in params.values()
    )


def test_too_few_matches_is_one_clear_error():
    desc = np.zeros((4, 8), np.uint8)
    with pytest.raises(ValueError, match=r"anomaly\.projection=learned: 1 successive-frame"):
        train_projection(desc, (np.array([0]), np.array([1]), np.array([0], np.int32)))
