"""Training-set assembly of the nuisance and anomaly predictors against plain NumPy / OpenCV."""

from __future__ import annotations

import cv2
import numpy as np

from placechange_jax.predictors import sets as S
from placechange_jax.predictors.scaling import scale_descriptors


def _csr(counts, seed=0):
    rng = np.random.default_rng(seed)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    desc = rng.integers(0, 256, (offsets[-1], 128)).astype(np.uint8)
    return desc, offsets


def test_rows_by_place_groups_rows_of_each_place():
    desc, offsets = _csr([3, 0, 2, 4, 1])
    place_of_frame = np.array([0, 0, 1, -1, 1])
    rows = S.rows_by_place(offsets, place_of_frame, 2)
    np.testing.assert_array_equal(rows[0], [0, 1, 2])
    np.testing.assert_array_equal(rows[1], [3, 4, 9])


def test_revisit_frames_matches_brute_force():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 30, (40, 2))
    d = np.cumsum(rng.uniform(0, 20, 40))
    frames, cand = np.arange(5), np.arange(5, 40)
    got = S.revisit_frames(frames, xy, d, cand, max_ref_dist_m=8.0, min_travel_m=100.0)
    ref = [
        any(np.linalg.norm(xy[j] - xy[i]) <= 8.0 and abs(d[j] - d[i]) >= 100.0 for i in frames)
        for j in cand
    ]
    np.testing.assert_array_equal(got, ref)
    assert got.any() and not got.all()


def test_matched_rows_equal_opencv_cross_check():
    counts = [40, 0, 35, 50, 20]
    desc, offsets = _csr(counts, seed=2)
    # make frames share structure: frame k+1 = noisy copy of part of frame k
    rng = np.random.default_rng(3)
    for a, b in [(2, 3), (3, 4)]:
        n = min(counts[a], counts[b]) // 2
        src = desc[offsets[a] : offsets[a] + n].astype(int)
        desc[offsets[b] : offsets[b] + n] = np.clip(src + rng.integers(-3, 4, src.shape), 0, 255)
    frames = np.arange(5)
    got = S.matched_rows(desc, offsets, frames, batch=3, multiple=16)
    ref = np.zeros(len(desc), bool)
    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        da = desc[offsets[a] : offsets[a + 1]].astype(np.float32)
        db = desc[offsets[b] : offsets[b + 1]].astype(np.float32)
        if len(da) == 0 or len(db) == 0:
            continue
        for m in bf.match(da, db):
            ref[offsets[a] + m.queryIdx] = True
            ref[offsets[b] + m.trainIdx] = True
    np.testing.assert_array_equal(got, ref)


def test_nuisance_sets_negatives_are_matched_and_positives_farthest():
    desc, offsets = _csr([30, 30, 30, 30], seed=4)
    exp = np.random.default_rng(5).integers(0, 256, (200, 128)).astype(np.uint8)
    matched = np.zeros(len(desc), bool)
    matched[::3] = True
    place_of_frame = np.array([0, 0, 1, 1])
    sets, pool = S.nuisance_sets(
        desc, offsets, place_of_frame, 2, matched, exp, max_negatives=15, scaling="l2"
    )
    assert pool.shape == (len(desc) + len(exp), 128)
    for p in range(2):
        neg = sets.rows[p][sets.mask[p] & (sets.y[p] < 0)]
        pos = sets.rows[p][sets.mask[p] & (sets.y[p] > 0)]
        assert len(neg) == 15 == len(pos)
        assert (
            matched[neg].all()
            and (place_of_frame[np.searchsorted(offsets, neg, "right") - 1] == p).all()
        )
        q = scale_descriptors(desc[neg], "l2")
        s = scale_descriptors(exp, "l2")
        dist = ((q[:, None] - s[None]) ** 2).sum(-1)
        np.testing.assert_allclose(dist[np.arange(15), pos - len(desc)], dist.max(1), rtol=1e-5)


def test_anomaly_sets_leave_out_place_and_its_revisits():
    counts = [20] * 12
    desc, offsets = _csr(counts, seed=6)
    # a loop driven twice: frames 6..11 revisit frames 0..5 after 600 m of travel
    lap = np.stack([np.linspace(0, 50, 6), np.zeros(6)], 1)
    xy = np.concatenate([lap, lap + [0.5, 0.0]])
    travelled = np.concatenate([np.linspace(0, 50, 6), 600 + np.linspace(0, 50, 6)])
    place_of_frame = np.repeat(np.arange(6), 2)
    frame_of_row = np.repeat(np.arange(12), 20)
    sets, _ = S.anomaly_sets(
        desc, offsets, place_of_frame, 6, xy, travelled, max_points=64, ratio=1.0,
        mining="other_places", max_ref_dist_m=3.0, min_travel_m=400.0, scaling="l2",
    )  # fmt: skip
    for p in range(6):
        normals = sets.rows[p][sets.mask[p] & (sets.y[p] < 0)]
        anomalies = sets.rows[p][sets.mask[p] & (sets.y[p] > 0)]
        assert len(normals) == 32 and len(anomalies) == 32
        assert (place_of_frame[frame_of_row[normals]] == p).all()
        own = set(np.flatnonzero(place_of_frame == p))
        revisits = {
            f
            for f in range(12)
            if any(
                abs(xy[f, 0] - xy[i, 0]) <= 3 and abs(travelled[f] - travelled[i]) >= 400
                for i in own
            )
        }
        assert revisits, "the fixture must have revisits"
        assert not (set(frame_of_row[anomalies]) & (own | revisits))
        assert len(np.unique(anomalies)) == len(anomalies)


def test_farthest_anomaly_mining():
    desc, offsets = _csr([10] * 6, seed=7)
    xy = np.stack([np.arange(6) * 100.0, np.zeros(6)], 1)
    sets, _ = S.anomaly_sets(
        desc, offsets, np.array([0, 0, 1, 1, 2, 2]), 3, xy, np.arange(6) * 100.0, max_points=40,
        ratio=1.0, mining="farthest", max_ref_dist_m=1.0, min_travel_m=400.0, scaling="l2",
        farthest_pool=64,
    )  # fmt: skip
    normals = sets.rows[0][sets.mask[0] & (sets.y[0] < 0)]
    anomalies = sets.rows[0][sets.mask[0] & (sets.y[0] > 0)]
    q = scale_descriptors(desc[normals], "l2")
    s = scale_descriptors(desc[20:], "l2")
    dist = ((q[:, None] - s[None]) ** 2).sum(-1)
    got = ((q - scale_descriptors(desc[anomalies], "l2")) ** 2).sum(-1)
    np.testing.assert_allclose(got, dist.max(1), rtol=1e-5)
