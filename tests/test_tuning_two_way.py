"""The two-way novelty pilot's kernels (``experiments/tuning/two_way.py``) against NumPy loops."""

from __future__ import annotations

import numpy as np
import pytest


def test_nearest_matches_a_numpy_loop_and_marks_what_has_no_partner():
    from experiments.tuning.two_way import _nearest

    rng = np.random.default_rng(0)
    a, b = rng.random((2, 7, 5)).astype(np.float32), rng.random((2, 9, 5)).astype(np.float32)
    am, bm = np.ones((2, 7), bool), np.ones((2, 9), bool)
    am[0, 6], bm[0, [1, 4]], bm[1] = False, False, False  # query 1 has no valid partner
    got = np.asarray(_nearest(a, am, b, bm))
    for i, j in np.ndindex(2, 7):
        if not am[i, j] or not bm[i].any():
            assert np.isnan(got[i, j])
        else:
            want = np.sqrt(((b[i][bm[i]] - a[i, j]) ** 2).sum(1)).min()
            assert got[i, j] == pytest.approx(want, abs=1e-5)


def test_spread_is_a_shrunk_gaussian_mean_and_ignores_unplaced_evidence():
    from experiments.tuning.two_way import _spread

    rng = np.random.default_rng(1)
    e = rng.random((1, 6)).astype(np.float32)
    p = (rng.random((1, 6, 2)) * 50).astype(np.float32)
    e[0, 2] = np.nan  # no evidence
    p[0, 4] = np.nan  # evidence with no place in the query (a failed fit)
    q = (rng.random((1, 4, 2)) * 50).astype(np.float32)
    got = np.asarray(_spread(e, p, q, 16.0))[0]
    ok = np.isfinite(e[0]) & np.isfinite(p[0]).all(1)
    prior = np.median(e[0][ok])
    for j in range(4):
        w = np.exp(-((q[0, j] - p[0][ok]) ** 2).sum(1) / (2 * 16.0**2))
        assert got[j] == pytest.approx(((w * e[0][ok]).sum() + prior) / (w.sum() + 1.0), rel=1e-5)
    # far from every placed map keypoint, a query feature gets the query's median
    far = np.asarray(_spread(e, p, np.full((1, 1, 2), 1e4, np.float32), 16.0))[0, 0]
    assert far == pytest.approx(prior, rel=1e-6)


def test_place_frames_stay_in_the_reference_frames_place():
    from experiments.tuning.two_way import place_frames

    of_frame = np.array([0, 0, 0, 1, 1, 1, 1, -1])
    got = place_frames(np.array([1, 3]), of_frame, 3)
    assert got.tolist() == [[1, 0, 2], [3, 4, 5]]
    assert place_frames(np.array([0]), of_frame, 5).tolist() == [[0, 1, 2, -1, -1]]
