"""ops/ransac.py against OpenCV on the same synthetic matches (docs/notes/ransac.md, the rules).

Synthetic pairs: a known homography (or a known two-view geometry of projected 3-D points),
0.5 px Gaussian noise on every coordinate, 40 % of the matches replaced by uniform outliers.
One compiled call per model serves every default test (the shapes never change): the batch holds
6 such pairs, one with 3 (homography) / 7 (fundamental) valid matches and one of pure outliers.
"""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest

from placechange_jax.errors import ConfigError
from placechange_jax.ops.ransac import (
    _null_vector,
    _rank2,
    matched_points,
    ransac,
    transfer_errors,
)

P_GOOD, M, N_VALID = 6, 320, 300  # matches per pair: 300 valid, 20 masked slots
W, H = 640.0, 480.0
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
THRESHOLD = {"homography": 3.0, "fundamental": 2.0}
HYPOTHESES = 500


def _homography_pair(rng):
    """300 matches of a random perspective map of the image: (src, dst, true inlier, H)."""
    h = np.eye(3) + rng.normal(0, [[0.1, 0.1, 20], [0.1, 0.1, 20], [1e-4, 1e-4, 0]])
    src = rng.uniform([0, 0], [W, H], (N_VALID, 2))
    x = np.c_[src, np.ones(N_VALID)] @ h.T
    clean = x[:, :2] / x[:, 2:]
    return src, clean, h


def _fundamental_pair(rng, forward: bool = False):
    """300 projections of 3-D points into two cameras: (src, noise-free dst, F). ``forward``:
    the camera drives straight ahead, the epipole inside both images (``F[2, 2] ≈ 0`` once
    normalised: the case a solver that fixes the last entry of ``F`` to 1 gets wrong)."""
    pts = np.c_[
        rng.uniform(-4, 4, N_VALID), rng.uniform(-3, 3, N_VALID), rng.uniform(4, 12, N_VALID)
    ]
    rot, _ = cv2.Rodrigues(rng.normal(0, 0.1, 3))
    t = rng.normal(0, 1, 3)
    t[2] = 0.3 * abs(t[2])
    if forward:
        rot, t = np.eye(3), np.array([0.02, 0.01, -1.0])
    x1, x2 = pts @ K.T, (pts @ rot.T + t) @ K.T
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    ki = np.linalg.inv(K)
    f = ki.T @ tx @ rot @ ki
    return x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:], f / np.linalg.norm(f)


def _batch(kind: str, seed: int = 0):
    """(src, dst, mask, true inlier, clean src, clean dst, true model) for P_GOOD + 2 pairs."""
    rng = np.random.default_rng(seed)
    p = P_GOOD + 2
    src, dst = np.zeros((2, p, M, 2))
    clean_s, clean_d = np.zeros((2, p, M, 2))
    mask, true = np.zeros((2, p, M), bool)
    models = np.zeros((p, 3, 3))
    for i in range(P_GOOD):
        if kind == "homography":
            s, d, models[i] = _homography_pair(rng)
        else:
            s, d, models[i] = _fundamental_pair(rng, forward=i == P_GOOD - 1)
        clean_s[i, :N_VALID], clean_d[i, :N_VALID] = s, d
        out = rng.random(N_VALID) < 0.4
        src[i, :N_VALID] = s + rng.normal(0, 0.5, s.shape)
        dst[i, :N_VALID] = np.where(out[:, None], rng.uniform([0, 0], [W, H], s.shape),
                                    d + rng.normal(0, 0.5, d.shape))  # fmt: skip
        mask[i, :N_VALID], true[i, :N_VALID] = True, ~out
    src[P_GOOD:] = rng.uniform([0, 0], [W, H], (2, M, 2))  # pure outliers; the first: too few
    dst[P_GOOD:] = rng.uniform([0, 0], [W, H], (2, M, 2))
    mask[P_GOOD, : (3 if kind == "homography" else 7)] = True
    mask[P_GOOD + 1, :N_VALID] = True
    return src.astype(np.float32), dst.astype(np.float32), mask, true, clean_s, clean_d, models


def _fit(kind, src, dst, mask, seed=0, min_inliers=15):
    out = ransac(
        jax.random.key(seed),
        src,
        dst,
        mask,
        model=kind,
        threshold=THRESHOLD[kind],
        hypotheses=HYPOTHESES,
        min_inliers=min_inliers,  # traced: a new value compiles nothing
    )
    return jax.tree.map(np.asarray, out)


@pytest.fixture(scope="module", params=["homography", "fundamental"])
def case(request):
    kind = request.param
    data = _batch(kind)
    return kind, data, _fit(kind, *data[:3])


def _opencv(kind, src, dst, method):
    if kind == "homography":
        _, m = cv2.findHomography(src, dst, method, THRESHOLD[kind], maxIters=2000,
                                  confidence=0.999)  # fmt: skip
    else:
        _, m = cv2.findFundamentalMat(src, dst, method, THRESHOLD[kind], 0.999, 2000)
    return m.ravel().astype(bool)


@pytest.mark.parametrize("method", ["RANSAC", "USAC_DEFAULT"])
def test_inliers_agree_with_opencv(case, method):
    """Rules: ≥ 97 % of the valid matches classified alike; every clear true inlier found.

    FM_RANSAC scores the larger of the two epipolar distances, not Sampson's, and keeps its best
    7-point sample's inliers unrefitted: it finds fewer true inliers than the truth holds, so
    against it the rule is that ours holds ≥ 97 % of its inliers and ≥ as many true inliers.
    """
    kind, (src, dst, mask, true, *_), res = case
    flag = {"RANSAC": cv2.FM_RANSAC if kind == "fundamental" else cv2.RANSAC,
            "USAC_DEFAULT": cv2.USAC_DEFAULT}[method]  # fmt: skip
    for i in range(P_GOOD):
        v = mask[i]
        ours, theirs = res.inliers[i][v], _opencv(kind, src[i][v], dst[i][v], flag)
        assert res.ok[i] and res.count[i] == ours.sum()
        if kind == "fundamental" and method == "RANSAC":
            assert (ours & theirs).sum() >= 0.97 * theirs.sum(), i
            assert (ours & true[i][v]).sum() >= (theirs & true[i][v]).sum(), i
        else:
            assert (ours == theirs).mean() >= 0.97, (i, (ours == theirs).mean())


def test_true_inliers_found_and_model_near_truth(case):
    """Every true inlier whose error under the true model is < 0.8 t is an inlier; the model
    maps the noise-free true inliers within t of their true match (median < 0.5 px); for the
    fundamental matrix the distance is the Sampson distance of the noise-free pair."""
    kind, (src, dst, mask, true, clean_s, clean_d, models), res = case
    t = THRESHOLD[kind]
    e_true = np.asarray(transfer_errors(models[:P_GOOD], src[:P_GOOD], dst[:P_GOOD], kind))
    clear = true[:P_GOOD] & (e_true < (0.8 * t) ** 2)
    assert clear.sum() > 0.95 * true[:P_GOOD].sum()
    assert np.all(res.inliers[:P_GOOD][clear])
    cs, cd = clean_s[:P_GOOD], clean_d[:P_GOOD]
    if kind == "homography":
        x = np.c_[cs.reshape(-1, 2), np.ones(cs.shape[0] * M)].reshape(P_GOOD, M, 3)
        y = np.einsum("pij,pmj->pmi", res.model[:P_GOOD], x)
        gap = np.linalg.norm(y[..., :2] / y[..., 2:] - cd, axis=-1)  # (P, M)
    else:
        gap = np.sqrt(np.asarray(transfer_errors(res.model[:P_GOOD], cs, cd, kind)))
    gap = gap[true[:P_GOOD]]
    assert gap.max() < t and np.median(gap) < 0.5, (gap.max(), np.median(gap))


def test_too_few_matches_or_inliers_not_ok(case):
    """Fewer valid matches than the minimal sample: not ok, nothing found. Fewer inliers than
    ``min_inliers``: not ok (pure outliers give a fundamental matrix ~15 chance inliers, whose
    epipole sits among them, so its pair needs a higher floor than 15)."""
    kind, (src, dst, mask, *_), res = case
    few, noise = P_GOOD, P_GOOD + 1
    assert not res.ok[few] and res.count[few] == 0 and not res.inliers[few].any()
    assert np.all(res.model[few] == 0)
    np.testing.assert_array_equal(res.ok, res.count >= 15)
    assert res.ok[:P_GOOD].all() and res.count[noise] < 0.15 * res.count[:P_GOOD].min()
    strict = _fit(kind, src, dst, mask, min_inliers=int(res.count[0]) + 1)
    np.testing.assert_array_equal(strict.ok, res.count > res.count[0])
    np.testing.assert_array_equal(strict.inliers, res.inliers)


def test_deterministic_and_mask_rule(case):
    """The same key gives the same arrays; pair 0's matches scattered among masked junk slots
    (same order, same shape, so the same draws) give the same inliers and model."""
    kind, (src, dst, mask, *_), res = case
    again = _fit(kind, src, dst, mask)
    for a, b in zip(res, again, strict=True):
        np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(1)
    slots = np.sort(rng.choice(M, N_VALID, replace=False))
    s2, d2, m2 = src.copy(), dst.copy(), mask.copy()
    s2[0], d2[0] = rng.uniform(-1e4, 1e4, (2, M, 2))  # junk wherever masked
    s2[0, slots], d2[0, slots] = src[0, :N_VALID], dst[0, :N_VALID]
    m2[0] = False
    m2[0, slots] = True
    moved = _fit(kind, s2, d2, m2)
    np.testing.assert_array_equal(moved.inliers[0, slots], res.inliers[0, :N_VALID])
    assert not moved.inliers[0][~m2[0]].any()
    np.testing.assert_allclose(moved.model[0], res.model[0], rtol=1e-3, atol=1e-6)
    np.testing.assert_array_equal(moved.inliers[1:], res.inliers[1:])


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["homography", "fundamental"])
def test_padding_to_more_matches_and_pairs(kind):
    """Padded to more matches (M + 80) and more pairs (+3 empty ones), every pair keeps its result."""
    src, dst, mask, *_ = _batch(kind)
    base = _fit(kind, src, dst, mask)
    pad = ((0, 3), (0, 80), (0, 0))
    big = _fit(kind, np.pad(src, pad), np.pad(dst, pad), np.pad(mask, pad[:2]))
    p = src.shape[0]
    np.testing.assert_array_equal(big.inliers[:p, :M], base.inliers)
    np.testing.assert_array_equal(big.ok[:p], base.ok)
    np.testing.assert_allclose(big.model[:p], base.model, rtol=1e-3, atol=1e-6)
    assert not big.ok[p:].any()


def test_solvers_against_numpy_svd():
    """The Gauss–Jordan null vector and the rank-2 projection equal their SVD definitions."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 8, 9)).astype(np.float32)
    a[:10, :, 8] = 0.0  # a null vector with only its last entry non-zero
    n = rng.normal(size=(10, 9))
    n[:, 8] = 0.0  # ... and null vectors whose last entry is 0 (F[2, 2] = 0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    a[10:20] -= np.einsum("pij,pj,pk->pik", a[10:20], n, n).astype(np.float32)
    x = np.asarray(_null_vector(a))
    ref = np.linalg.svd(a.astype(np.float64))[2][:, -1]
    np.testing.assert_allclose(np.abs((x * ref).sum(-1)), 1.0, atol=1e-4)
    f = rng.normal(size=(50, 3, 3))
    u, s, vt = np.linalg.svd(f)
    s[:, 2] *= 0.3  # σ₃ well below σ₂, as for a near-rank-2 estimate
    f = np.einsum("pij,pj,pjk->pik", u, s, vt)
    expect = np.einsum("pij,pj,pjk->pik", u, s * [1, 1, 0], vt)
    np.testing.assert_allclose(np.asarray(_rank2(f.astype(np.float32))), expect, atol=1e-4)


def test_bad_settings_name_them():
    src = np.zeros((1, 10, 2), np.float32)
    key = jax.random.key(0)
    for kwargs, name in (({"model": "affine"}, "model"), ({"threshold": -1.0}, "threshold"),
                         ({"hypotheses": 0}, "hypotheses"), ({"refine": -1}, "refine")):  # fmt: skip
        with pytest.raises(ConfigError, match=name):
            ransac(key, src, src, **kwargs)
    with pytest.raises(ValueError, match="mask"):
        ransac(key, src, src, np.ones((1, 9), bool))
    empty = ransac(key, np.zeros((2, 0, 2)), np.zeros((2, 0, 2)))
    assert empty.inliers.shape == (2, 0) and not np.asarray(empty.ok).any()


# ----------------------------------------------------------------------------- geometry kernel


def _geometry_inputs(kind: str, seed: int = 0):
    """Random queries, memory rows with keypoints and frames, and per-query models."""
    rng = np.random.default_rng(seed)
    nq, f, d, r, m, k = 3, 24, 8, 70, 50, 2
    q = rng.normal(size=(nq, f, d)).astype(np.float32)
    q_kp = rng.uniform(0, 100, (nq, f, 2)).astype(np.float32)
    q_mask = rng.random((nq, f)) < 0.9
    memory = rng.normal(size=(r, d)).astype(np.float32)
    memory_kp = rng.uniform(0, 100, (r, 2)).astype(np.float32)
    memory_frame = rng.integers(0, 4, r)
    rows = rng.integers(0, r, (nq, m))
    rows_mask = rng.random((nq, m)) < 0.8
    if kind == "homography":
        models = np.eye(3) + rng.normal(0, [[0.05, 0.05, 5], [0.05, 0.05, 5], [1e-4, 1e-4, 0]],
                                        (nq, k, 3, 3))  # fmt: skip
    else:
        t = rng.normal(size=(nq, k, 3))
        models = np.cross(t[..., None, :], np.eye(3) * -1.0)  # [t]_x: epipole t, lines through it
        models = models + rng.normal(0, 0.01, models.shape)
    model_frame = rng.integers(0, 4, (nq, k))
    model_mask = np.array([[True, True], [True, False], [False, False]])
    return (q, q_kp, q_mask, memory, memory_kp, memory_frame, rows, rows_mask,
            models.astype(np.float32), model_frame, model_mask)  # fmt: skip


def _geometry_loop(args, kind, radius):
    """The plain loop: every feature, every valid row, the first ok model of its frame."""
    q, q_kp, q_mask, memory, memory_kp, memory_frame, rows, rows_mask, models, mf, mm = args
    near, plain = np.zeros(q_mask.shape), np.zeros(q_mask.shape)
    for i, j in np.ndindex(*q_mask.shape):
        if not q_mask[i, j]:
            continue
        best_near = best_plain = np.inf
        for r in rows[i][rows_mask[i]]:
            dist = float(np.linalg.norm(q[i, j].astype(np.float64) - memory[r]))
            best_plain = min(best_plain, dist)
            ks = [kk for kk in range(mf.shape[1]) if mm[i, kk] and mf[i, kk] == memory_frame[r]]
            if not ks:
                continue
            p = models[i, ks[0]].astype(np.float64) @ np.r_[memory_kp[r], 1.0]
            x, y = q_kp[i, j]
            if kind == "homography":
                gap = np.hypot(x - p[0] / p[2], y - p[1] / p[2])
            else:
                gap = abs(p[0] * x + p[1] * y + p[2]) / np.hypot(p[0], p[1])
            if gap <= radius:
                best_near = min(best_near, dist)
        near[i, j], plain[i, j] = best_near, best_plain
    return near, plain


@pytest.mark.parametrize("kind", ["homography", "fundamental"])
def test_geometric_distances_match_a_loop(kind):
    from placechange_jax.ops.geometry import geometric_distances

    args = _geometry_inputs(kind)
    radius = 20.0 if kind == "homography" else 4.0
    out = geometric_distances(*args, kind=kind, radius=radius, m_chunk=16, batch_size=2)
    near, plain = _geometry_loop(args, kind, radius)
    np.testing.assert_allclose(np.asarray(out.plain), plain, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.near), near, rtol=1e-4, atol=1e-4)
    valid = args[2]
    assert np.isinf(near[valid]).any() and np.isfinite(near[valid]).any()  # both cases occur
    assert np.all(np.isinf(np.asarray(out.near)[2][valid[2]]))  # query 2: no ok model
    assert np.all(np.asarray(out.near) >= np.asarray(out.plain) - 1e-5)


def test_geometric_distances_bad_input():
    from placechange_jax.ops.geometry import geometric_distances

    args = _geometry_inputs("homography")
    with pytest.raises(ConfigError, match="kind"):
        geometric_distances(*args, kind="affine", radius=5.0)
    with pytest.raises(ConfigError, match="radius"):
        geometric_distances(*args, kind="homography", radius=0.0)
    with pytest.raises(ValueError, match="model_frame"):
        geometric_distances(*args[:9], args[9][:, :1], args[10], kind="homography", radius=5.0)


def test_matched_points_gathers_the_matches():
    rng = np.random.default_rng(5)
    kp_a, kp_b = rng.uniform(0, 100, (2, 6, 2)), rng.uniform(0, 100, (2, 9, 2))
    match = rng.integers(-1, 9, (2, 6))
    src, dst, mask = (np.asarray(x) for x in matched_points(kp_a, kp_b, match))
    np.testing.assert_array_equal(mask, match >= 0)
    for p, i in zip(*np.nonzero(match >= 0), strict=True):
        np.testing.assert_allclose(dst[p, i], kp_b[p, match[p, i]], rtol=1e-6)
    np.testing.assert_allclose(src, kp_a, rtol=1e-6)
