"""anomaly.normalise=local: the local self-novelty map against a plain NumPy loop, and the
memory scores that divide by it."""

import numpy as np
import pytest

from placechange_jax.errors import BankError, ConfigError
from placechange_jax.ops.novelty import far_nearest
from placechange_jax.ops.spatial import grid_shape, local_novelty
from placechange_jax.predictors.memory import (
    build_memory,
    full_self_novelty,
    measured_rows,
    memory_scores,
)
from placechange_jax.predictors.scaling import scale_descriptors


def reference(q_kp, mask, rows_kp, novelty, idx, valid, cell, shape, sigma, prior=1.0):
    """u(p) by the definition: a Gaussian over cell centres, one row at a time (``valid``: a
    mask, or the rows' weights)."""
    out = np.zeros(mask.shape, np.float64)
    for i in range(mask.shape[0]):
        weight = np.asarray(valid[i], np.float64)
        rows, w = idx[i][weight > 0], weight[weight > 0]
        mean = (w * novelty[rows]).sum() / w.sum() if len(rows) else 0.0

        def centre(p):
            cx = np.clip(np.floor(p[0] / cell), 0, shape[1] - 1)
            cy = np.clip(np.floor(p[1] / cell), 0, shape[0] - 1)
            return np.array([cx, cy]) * cell

        for f in np.flatnonzero(mask[i]):
            c = centre(q_kp[i, f])
            g = np.array([np.exp(-np.sum((c - centre(rows_kp[j])) ** 2) / (2 * sigma**2))
                          for j in rows])  # fmt: skip
            s = novelty[rows]
            out[i, f] = ((w * g * s).sum() + prior * mean) / ((w * g).sum() + prior)
    return out


def test_local_novelty_matches_the_definition():
    rng = np.random.default_rng(0)
    q, f, r, m = 3, 40, 120, 64
    q_kp = rng.uniform(0, 200, (q, f, 2)).astype(np.float32)
    rows_kp = rng.uniform(0, 200, (r, 2)).astype(np.float32)
    novelty = rng.uniform(0.1, 0.6, r).astype(np.float32)
    mask = rng.random((q, f)) < 0.8
    idx = np.stack([rng.permutation(r)[:m] for _ in range(q)]).astype(np.int32)
    valid = np.ones((q, m), bool)
    valid[1, 40:] = False
    valid[2] = False  # no row at all: u = 0 (the prior's mean is 0)
    weights = valid * rng.uniform(0.5, 3.0, (q, m)).astype(np.float32)  # a sample's weights
    cell, sigma = 8.0, 16.0
    shape = grid_shape(q_kp, rows_kp, cell=cell)
    assert shape[0] * cell > 200 and shape[1] * cell > 200
    got = np.asarray(local_novelty(q_kp, mask, rows_kp, novelty, idx, valid, cell=cell,
                                   shape=shape, sigma=sigma))  # fmt: skip
    want = reference(q_kp, mask, rows_kp, novelty, idx, valid, cell, shape, sigma)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)
    assert np.all(got[~mask] == 0)
    ones = np.asarray(local_novelty(q_kp, mask, rows_kp, novelty, idx, valid.astype(np.float32),
                                    cell=cell, shape=shape, sigma=sigma))  # fmt: skip
    np.testing.assert_array_equal(ones, got)  # weights of 1: the mask's bits
    weighted = np.asarray(local_novelty(q_kp, mask, rows_kp, novelty, idx, weights, cell=cell,
                                        shape=shape, sigma=sigma))  # fmt: skip
    want = reference(q_kp, mask, rows_kp, novelty, idx, weights, cell, shape, sigma)
    np.testing.assert_allclose(weighted, want, rtol=2e-5, atol=1e-6)
    assert not np.allclose(weighted[0], got[0])  # the weights are read


def test_local_scores_divide_the_distance_where_the_map_was_unstable():
    """Two frames of one place: the left half's rows are unstable (each frame's leaves differ),
    the right half's stable. A query feature equally far from the memory on either side scores
    higher on the stable side; the plain distance scores them alike."""
    rng = np.random.default_rng(1)
    d = 128
    stable = rng.integers(0, 120, (20, d))
    frames = []
    for _ in range(2):
        leaves = rng.integers(0, 255, (20, d))
        frames.append(np.concatenate([leaves, stable]))
    desc = np.concatenate(frames).astype(np.uint8)
    xy = np.concatenate([rng.uniform(0, 60, (20, 2)), rng.uniform(140, 200, (20, 2))])
    kps = np.zeros((80, 5), np.float32)
    kps[:, :2] = np.concatenate([xy, xy])
    offsets = np.array([0, 40, 80])
    memory = build_memory(desc, offsets, np.array([0, 0]), 1, keypoints=kps, gap=1)
    assert memory.novelty[:20].mean() > 2 * memory.novelty[20:40].mean()
    new = rng.integers(0, 255, (1, d)).astype(np.uint8)
    x = scale_descriptors(np.concatenate([new, new])[None], "l2").astype(np.float32)
    mask = np.ones((1, 2), bool)
    q_kp = np.array([[[30.0, 30.0], [170.0, 170.0]]], np.float32)
    plain = memory_scores(memory, x, mask, np.array([0]))
    assert plain[0, 0] == plain[0, 1]
    local = memory_scores(memory, x, mask, np.array([0]), normalise="local", kp=q_kp, sigma=16.0)
    assert local[0, 1] > 1.5 * local[0, 0]


def test_local_needs_keypoints():
    desc = np.zeros((4, 128), np.uint8)
    memory = build_memory(desc, np.array([0, 2, 4]), np.array([0, 0]), 1, gap=1)
    x = np.zeros((1, 1, 128), np.float32)
    with pytest.raises(BankError, match="normalise=local needs each memory row's keypoint"):
        memory_scores(memory, x, np.ones((1, 1), bool), np.array([0]), normalise="local",
                      kp=np.zeros((1, 1, 2), np.float32))  # fmt: skip
    with_kp = build_memory(desc, np.array([0, 2, 4]), np.array([0, 0]), 1, gap=1,
                           keypoints=np.zeros((4, 5), np.float32))  # fmt: skip
    with pytest.raises(ConfigError, match="normalise=both needs the query features' keypoints"):
        memory_scores(with_kp, x, np.ones((1, 1), bool), np.array([0]), normalise="both")


def test_both_is_the_geometric_mean_of_the_two_self_novelties():
    """``both`` against a NumPy loop: nearest row by brute force, its self-novelty, u(p) by the
    definition."""
    rng = np.random.default_rng(2)
    n_frames, per_frame, d = 6, 30, 128
    desc = rng.integers(0, 255, (n_frames * per_frame, d)).astype(np.uint8)
    kps = np.zeros((len(desc), 5), np.float32)
    kps[:, :2] = rng.uniform(0, 120, (len(desc), 2))
    offsets = np.arange(0, len(desc) + 1, per_frame)
    place_of_frame = np.array([0, 0, 0, 1, 1, 1])
    memory = build_memory(desc, offsets, place_of_frame, 2, keypoints=kps, gap=1)
    q = rng.integers(0, 255, (2, 25, d)).astype(np.uint8)
    x = scale_descriptors(q.reshape(-1, d), "l2").reshape(q.shape).astype(np.float32)
    mask = np.ones((2, 25), bool)
    mask[1, 20:] = False
    x[~mask] = 0
    q_kp = rng.uniform(0, 120, (2, 25, 2)).astype(np.float32)
    place = np.array([0, 1])
    eps, alpha, sigma = 0.05, 0.8, 24.0
    got = memory_scores(memory, x, mask, place, normalise="both", kp=q_kp, sigma=sigma,
                        eps=eps, alpha=alpha)  # fmt: skip
    rows = scale_descriptors(memory.rows, "l2").astype(np.float64)
    cell = sigma / 2
    shape = grid_shape(q_kp, memory.keypoints, cell=cell)
    for i, p in enumerate(place):
        lo, hi = memory.offsets[p], memory.offsets[p + 1]
        idx = np.arange(lo, hi)[None]
        u = reference(q_kp[i : i + 1], mask[i : i + 1], memory.keypoints[:, :2], memory.novelty,
                      idx, np.ones_like(idx, bool), cell, shape, sigma)[0]  # fmt: skip
        for f in np.flatnonzero(mask[i]):
            dist = np.linalg.norm(rows[lo:hi] - x[i, f], axis=1)
            j = lo + int(np.argmin(dist))
            want = dist.min() / ((memory.novelty[j] + eps) * (u[f] + eps)) ** (alpha / 2)
            np.testing.assert_allclose(got[i, f], want, rtol=1e-4)
    assert np.all(got[~mask] == 0)


# --------------------------------------------------------------------------- anomaly.novelty_rows


def _map(seed=3, n_frames=8, per_frame=40, d=128):
    rng = np.random.default_rng(seed)
    desc = rng.integers(0, 255, (n_frames * per_frame, d)).astype(np.uint8)
    kps = np.zeros((len(desc), 5), np.float32)
    kps[:, :2] = rng.uniform(0, 160, (len(desc), 2))
    offsets = np.arange(0, len(desc) + 1, per_frame)
    place_of_frame = np.array([0, 0, 0, 0, 0, 1, 1, 1])  # 200 rows and 120 rows
    return rng, desc, kps, offsets, place_of_frame


def test_a_sample_measures_those_rows_exactly_and_leaves_the_rest_unmeasured():
    """``sample`` rows per place (a seeded draw): each measured row's self-novelty is the full
    pass's, bit for bit (the same blocks' arithmetic); the others are NaN, and so is every reach
    of a sampled place; a place no larger than the sample is measured whole."""
    _, desc, _, offsets, pof = _map()
    full = full_self_novelty(desc, offsets, pof, 2, gap=1)
    nov, reach = full_self_novelty(desc, offsets, pof, 2, gap=1, sample=150, seed=7)
    measured = np.isfinite(nov)
    assert measured[:200].sum() == 150 and measured[200:].all()  # place 1 has only 120 rows
    picked = measured_rows(200, 150, place=0, seed=7)
    np.testing.assert_array_equal(measured[:200], np.isin(np.arange(200), picked))
    np.testing.assert_array_equal(nov[measured], full[0][measured])
    # a reach reads its neighbours' self-novelty: unmeasured in a sampled place, the full
    # pass's in a place measured whole
    assert np.isnan(reach[:200]).all()
    np.testing.assert_array_equal(reach[200:], full[1][200:])
    again = full_self_novelty(desc, offsets, pof, 2, gap=1, sample=150, seed=7)[0]
    other = full_self_novelty(desc, offsets, pof, 2, gap=1, sample=150, seed=8)[0]
    np.testing.assert_array_equal(np.isfinite(again), measured)
    assert not np.array_equal(np.isfinite(other), measured)


def test_far_nearest_of_picked_rows_equals_the_whole_place_pass():
    rng = np.random.default_rng(4)
    x = scale_descriptors(rng.integers(0, 255, (1024, 128)).astype(np.uint8), "l2")
    x = x.astype(np.float32)
    frame = np.repeat(np.arange(8), 128).astype(np.int32)
    valid = np.arange(1024) < 1000
    d, j = (np.asarray(v) for v in far_nearest(x, frame, valid, gap=2, chunk=512))
    at = np.sort(rng.choice(1000, 300, replace=False))
    q = np.zeros((512, 128), np.float32)
    qf = np.zeros(512, np.int32)
    q[:300], qf[:300] = x[at], frame[at]
    dq, jq = (np.asarray(v)[:300] for v in far_nearest(x, frame, valid, gap=2, chunk=512, q=q,
                                                       q_frame=qf, q_valid=np.arange(512) < 300))  # fmt: skip
    np.testing.assert_array_equal(dq, d[at])
    np.testing.assert_array_equal(jq, j[at])
    # and the brute-force definition: the nearest valid row two or more frames away
    full = np.linalg.norm(x[at, None].astype(np.float64) - x[None, :1000], axis=2)
    full[np.abs(frame[at, None] - frame[None, :1000]) < 2] = np.inf
    np.testing.assert_array_equal(jq, full.argmin(1))
    np.testing.assert_allclose(dq, full.min(1), rtol=1e-5)


def test_local_scores_of_a_sampled_memory_read_only_the_measured_rows():
    """``normalise=local`` on a sampled memory: u(p) by the definition over the measured rows
    alone, each weighted by its place's rows over its measured rows (the NumPy loop above); the
    forms that read every neighbour's own novelty refuse it."""
    rng, desc, kps, offsets, pof = _map(5)
    memory = build_memory(desc, offsets, pof, 2, keypoints=kps, gap=1, sample=90, seed=1)
    assert np.isfinite(memory.novelty).sum() == 180
    q = rng.integers(0, 255, (2, 30, 128)).astype(np.uint8)
    x = scale_descriptors(q.reshape(-1, 128), "l2").reshape(q.shape).astype(np.float32)
    mask = np.ones((2, 30), bool)
    q_kp = rng.uniform(0, 160, (2, 30, 2)).astype(np.float32)
    place, eps, alpha, sigma = np.array([0, 1]), 0.05, 0.5, 32.0
    got = memory_scores(memory, x, mask, place, normalise="local", kp=q_kp, sigma=sigma,
                        eps=eps, alpha=alpha)  # fmt: skip
    rows = scale_descriptors(memory.rows, "l2").astype(np.float64)
    shape = grid_shape(q_kp, memory.keypoints, cell=sigma / 2)
    for i, p in enumerate(place):
        lo, hi = memory.offsets[p], memory.offsets[p + 1]
        idx = np.arange(lo, hi)[None]
        weight = np.isfinite(memory.novelty[idx]) * (hi - lo) / 90  # 90 of 200, 90 of 120
        u = reference(q_kp[i : i + 1], mask[i : i + 1], memory.keypoints[:, :2], memory.novelty,
                      idx, weight, sigma / 2, shape, sigma)[0]  # fmt: skip
        d = np.linalg.norm(rows[lo:hi][None] - x[i][:, None], axis=2).min(1)
        np.testing.assert_allclose(got[i], d / (u + eps) ** alpha, rtol=1e-4)
    with pytest.raises(BankError, match=r"normalise=ratio .*anomaly.novelty_rows=null"):
        memory_scores(memory, x, mask, place, normalise="ratio")


def test_bank_info_reports_the_share_of_rows_measured():
    from placechange_jax.bank.info import _measured

    _, desc, kps, offsets, pof = _map(6)
    sampled = build_memory(desc, offsets, pof, 2, keypoints=kps, gap=1, sample=90)
    assert _measured(sampled) == pytest.approx(180 / 320)
    assert _measured(build_memory(desc, offsets, pof, 2, keypoints=kps, gap=1)) == 1.0
    assert _measured(build_memory(desc, offsets, pof, 2)) is None  # no self-novelty at all
