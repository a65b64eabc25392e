"""Training-set assembly of the nuisance and anomaly predictors against plain NumPy / OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from placechange_jax.config import Config, ConfigError, replace, validate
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


# ----------------------------------------------------------------------------- nuisance options


def _np_links(desc, offsets, frames, ratio=None, symmetric=False) -> np.ndarray:
    """Plain loop over successive frame pairs, brute-force L2 distances -> (F,) successor rows."""
    nxt = np.full(len(desc), -1)
    for fa, fb in zip(frames[:-1], frames[1:], strict=True):
        a = desc[offsets[fa] : offsets[fa + 1]].astype(np.float64)
        b = desc[offsets[fb] : offsets[fb + 1]].astype(np.float64)
        if len(a) == 0 or len(b) == 0:
            continue
        d = ((a[:, None] - b[None]) ** 2).sum(-1)
        for i in range(len(a)):
            j = int(d[i].argmin())
            if int(d[:, j].argmin()) != i:
                continue
            row = np.sort(d[i])
            col = np.sort(d[:, j])
            if ratio is not None and len(row) > 1 and not d[i, j] < ratio**2 * row[1]:
                continue
            if symmetric and len(col) > 1 and not d[i, j] < ratio**2 * col[1]:
                continue
            nxt[offsets[fa] + i] = offsets[fb] + j
    return nxt


def _np_matched(nxt, matcher, min_track=3) -> np.ndarray:
    prev = np.full(len(nxt), -1)
    prev[nxt[nxt >= 0]] = np.flatnonzero(nxt >= 0)
    if matcher != "track":
        return (nxt >= 0) | (prev >= 0)
    length = np.zeros(len(nxt), int)
    for head in np.flatnonzero(prev < 0):
        chain = [head]
        while nxt[chain[-1]] >= 0:
            chain.append(nxt[chain[-1]])
        length[chain] = len(chain)
    return length >= min_track


def _track_city(seed=8):
    """Frames 0..7 (with a 0-feature and a 1-feature frame) where frame k+1 copies part of k."""
    counts = [30, 28, 0, 25, 1, 27, 30, 26]
    desc, offsets = _csr(counts, seed=seed)
    rng = np.random.default_rng(seed + 1)
    for a, b in [(0, 1), (3, 4), (4, 5), (5, 6), (6, 7)]:
        n = min(counts[a], counts[b]) * 2 // 3
        src = desc[offsets[a] : offsets[a] + n].astype(int)
        desc[offsets[b] : offsets[b] + n] = np.clip(src + rng.integers(-4, 5, src.shape), 0, 255)
    return desc, offsets


@pytest.mark.parametrize("matcher", ["mutual", "ratio", "track"])
def test_matched_rows_options_equal_numpy_loop(matcher):
    desc, offsets = _track_city()
    frames = np.arange(8)
    got = S.matched_rows(desc, offsets, frames, matcher=matcher, min_track=3, batch=3, multiple=8)
    ratio = 0.8 if matcher == "ratio" else None
    nxt = _np_links(desc, offsets, frames, ratio=ratio, symmetric=matcher == "ratio")
    links = S.match_links(desc, offsets, frames, ratio=ratio, symmetric=matcher == "ratio",
                          batch=3, multiple=8)  # fmt: skip
    np.testing.assert_array_equal(links, nxt)
    ref = _np_matched(nxt, matcher)
    np.testing.assert_array_equal(got, ref)
    assert ref.any() and not ref.all()


def test_matcher_options_are_nested():
    """ratio and track keep a subset of the mutual matches; longer tracks keep fewer rows."""
    desc, offsets = _track_city(seed=11)
    frames = np.arange(8)
    mutual = S.matched_rows(desc, offsets, frames, multiple=8)
    ratio = S.matched_rows(desc, offsets, frames, matcher="ratio", ratio=0.7, multiple=8)
    tracks = [S.matched_rows(desc, offsets, frames, matcher="track", min_track=t, multiple=8)
              for t in (2, 3, 4, 5)]  # fmt: skip
    np.testing.assert_array_equal(tracks[0], mutual)  # a track of 2 frames is one mutual match
    assert not (ratio & ~mutual).any() and ratio.sum() < mutual.sum()
    for longer, shorter in zip(tracks[1:], tracks[:-1], strict=True):
        assert not (longer & ~shorter).any()
    # frames 3 -> 4 (1 feature) -> 5 -> 6 -> 7 carry chains of up to 5 frames; 0 -> 1 only 2
    assert tracks[3].any() and not tracks[1][offsets[0] : offsets[2]].any()
    with pytest.raises(ValueError, match="matcher"):
        S.matched_rows(desc, offsets, frames, matcher="lowe")


def _nuisance_fixture(seed=12):
    desc, offsets = _csr([40, 40, 40, 40], seed=seed)
    exp = np.random.default_rng(seed + 1).integers(0, 256, (300, 128)).astype(np.uint8)
    matched = np.random.default_rng(seed + 2).random(len(desc)) < 0.6
    return desc, offsets, exp, matched, np.array([0, 0, 1, 1])


def _split(sets, p):
    neg = sets.rows[p][sets.mask[p] & (sets.y[p] < 0)]
    pos = sets.rows[p][sets.mask[p] & (sets.y[p] > 0)]
    return neg, pos


def test_unmatched_positives_are_the_place_s_own_unmatched_rows():
    desc, offsets, exp, matched, place_of_frame = _nuisance_fixture()
    sets, pool = S.nuisance_sets(
        desc, offsets, place_of_frame, 2, matched, None, max_negatives=30, scaling="l2",
        positives="unmatched",
    )  # fmt: skip
    assert pool.shape == desc.shape  # positives come from the map itself
    frame_of_row = np.repeat(np.arange(4), 40)
    for p in range(2):
        neg, pos = _split(sets, p)
        own = np.flatnonzero(place_of_frame[frame_of_row] == p)
        assert len(neg) == min(30, matched[own].sum())
        assert len(pos) == min(30, (~matched[own]).sum()) > 0
        assert set(neg) <= set(own[matched[own]]) and set(pos) <= set(own[~matched[own]])
    # under the cap, every unmatched row of the place is a positive
    sets, _ = S.nuisance_sets(
        desc, offsets, place_of_frame, 2, matched, None, max_negatives=80, scaling="l2",
        positives="unmatched",
    )  # fmt: skip
    own = np.flatnonzero(place_of_frame[frame_of_row] == 0)
    np.testing.assert_array_equal(_split(sets, 0)[1], own[~matched[own]])


def test_random_experience_positives():
    desc, offsets, exp, matched, place_of_frame = _nuisance_fixture()
    kw = dict(max_negatives=25, scaling="l2", positives="random_experience")
    a, pool = S.nuisance_sets(desc, offsets, place_of_frame, 2, matched, exp, **kw, seed=0)
    b, _ = S.nuisance_sets(desc, offsets, place_of_frame, 2, matched, exp, **kw, seed=1)
    assert pool.shape == (len(desc) + len(exp), 128)
    for p in range(2):
        neg, pos = _split(a, p)
        assert len(pos) == len(neg) == 25 and len(np.unique(pos)) == 25
        assert (pos >= len(desc)).all() and (pos < len(pool)).all()
    assert not np.array_equal(_split(a, 0)[1], _split(a, 1)[1])  # a sample per place
    assert not np.array_equal(_split(a, 0)[1], _split(b, 0)[1])  # ... keyed by the seed
    with pytest.raises(ValueError, match="experience"):
        S.nuisance_sets(desc, offsets, place_of_frame, 2, matched, exp[:0], **kw)
    with pytest.raises(ValueError, match="positives"):
        S.nuisance_sets(desc, offsets, place_of_frame, 2, matched, exp, max_negatives=5,
                        scaling="l2", positives="nearest")  # fmt: skip


def test_strided_rule():
    np.testing.assert_array_equal(S.strided(5, 10), np.arange(5))
    got = S.strided(100, 10)
    np.testing.assert_array_equal(got, np.arange(5, 100, 10))
    got = S.strided(1001, 7)
    assert len(np.unique(got)) == 7 and got.min() >= 0 and got.max() < 1001
    np.testing.assert_array_equal(np.diff(got) // 10, np.full(6, 14))  # evenly spaced (~143)
    np.testing.assert_array_equal(S.experience_rows(50, 100, sampling="strided"), np.arange(50))
    np.testing.assert_array_equal(
        S.experience_rows(1000, 10, seed=3),
        np.sort(np.random.default_rng([3, 3]).choice(np.arange(1000), 10, replace=False)),
    )
    with pytest.raises(ValueError, match="sampling"):
        S.experience_rows(10, 5, sampling="random")


@pytest.mark.parametrize("positives", ["farthest_experience", "unmatched", "random_experience"])
def test_strided_nuisance_sets_do_not_depend_on_the_seed(positives):
    desc, offsets, exp, matched, place_of_frame = _nuisance_fixture()
    kw = dict(max_negatives=20, scaling="l2", positives=positives)
    sets = {
        (sampling, seed): S.nuisance_sets(
            desc, offsets, place_of_frame, 2, matched, exp, **kw, seed=seed, sampling=sampling
        )[0]
        for sampling in ("seeded", "strided")
        for seed in (0, 1)
    }
    for field in ("rows", "y", "mask"):
        np.testing.assert_array_equal(
            getattr(sets["strided", 0], field), getattr(sets["strided", 1], field)
        )
    # the control: the paper's seeded sample moves with the seed
    assert not np.array_equal(sets["seeded", 0].rows, sets["seeded", 1].rows)
    neg, _ = _split(sets["strided", 0], 0)
    own_matched = np.flatnonzero(matched[:80])
    np.testing.assert_array_equal(neg, own_matched[S.strided(len(own_matched), 20)])


@pytest.mark.parametrize("mining", ["other_places", "farthest"])
def test_strided_anomaly_sets_do_not_depend_on_the_seed(mining):
    desc, offsets = _csr([30] * 8, seed=13)
    xy = np.stack([np.arange(8) * 100.0, np.zeros(8)], 1)
    kw = dict(
        max_points=40, ratio=1.0, mining=mining, max_ref_dist_m=1.0, min_travel_m=400.0,
        scaling="l2", farthest_pool=64,
    )  # fmt: skip
    place_of_frame = np.repeat(np.arange(4), 2)
    args = (desc, offsets, place_of_frame, 4, xy, np.arange(8) * 100.0)
    s0, _ = S.anomaly_sets(*args, **kw, seed=0, sampling="strided")
    s1, _ = S.anomaly_sets(*args, **kw, seed=1, sampling="strided")
    r0, _ = S.anomaly_sets(*args, **kw, seed=0)
    r1, _ = S.anomaly_sets(*args, **kw, seed=1)
    np.testing.assert_array_equal(s0.rows, s1.rows)
    np.testing.assert_array_equal(s0.y, s1.y)
    assert not np.array_equal(r0.rows, r1.rows)
    normals, anomalies = _split(s0, 0)
    np.testing.assert_array_equal(normals, np.arange(60)[S.strided(60, 20)])
    assert len(anomalies) == 20 and (anomalies >= 60).all()
    if mining == "other_places":  # evenly spread over the other places' 180 rows
        np.testing.assert_array_equal(anomalies, 60 + S.strided(180, 20))


@pytest.mark.parametrize(
    "key,value",
    [
        ("nuisance.positives", "nearest"),
        ("nuisance.matcher", "lowe"),
        ("nuisance.drop", "half"),
        ("nuisance.ratio", 1.5),
        ("nuisance.min_track", 1),
        ("nuisance.ratio_test", 0.0),
        ("nuisance.max_negatives", 0),
        ("classifier.sampling", "random"),
    ],
)
def test_nuisance_and_sampling_settings_are_validated(key, value):
    defaults = validate(Config())  # the validated defaults (experiment=paper pins the paper's)
    assert (defaults.nuisance.positives, defaults.nuisance.matcher, defaults.nuisance.drop) == (
        "unmatched", "ratio", "soft",
    )  # fmt: skip
    assert defaults.classifier.sampling == "strided"
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(replace(Config(), **{key: value}))
    with pytest.raises(ConfigError, match="nuisance.ratio_test"):
        validate(replace(Config(), **{"nuisance.matcher": "ratio", "nuisance.ratio_test": 0.7}))


def _anomaly_sets_scan(desc, offsets, place_of_frame, n_places, xy, travelled, *, max_points,
                       ratio, max_ref_dist_m, min_travel_m, seed, sampling):  # fmt: skip
    """The plain reference: every place scans every other map frame (the former O(P·N) code)."""
    per_place = S.rows_by_place(offsets, place_of_frame, n_places)
    map_frames = np.flatnonzero(place_of_frame >= 0)
    n_normal = max(1, int(max_points / (1.0 + ratio)))
    out = []
    for p, rows in enumerate(per_place):
        rng = np.random.default_rng([seed, 2, p])
        if len(rows) <= n_normal:
            normals = rows
        elif sampling == "strided":
            normals = rows[S.strided(len(rows), n_normal)]
        else:
            normals = np.sort(rng.choice(rows, size=n_normal, replace=False))
        frames_p = np.flatnonzero(place_of_frame == p)
        others = map_frames[place_of_frame[map_frames] != p]
        others = others[~S.revisit_frames(frames_p, xy, travelled, others,
                                          max_ref_dist_m=max_ref_dist_m, min_travel_m=min_travel_m)]  # fmt: skip
        allowed = np.concatenate([np.arange(offsets[f], offsets[f + 1]) for f in others])
        k = int(np.ceil(ratio * len(normals)))
        if sampling == "strided":
            pos = S.strided(len(allowed), k)
        else:
            pos = np.sort(rng.choice(len(allowed), size=min(k, len(allowed)), replace=False))
        out.append((normals, allowed[pos]))
    return out


@pytest.mark.parametrize("sampling", ["seeded", "strided"])
def test_anomaly_sets_equal_a_scan_of_every_other_frame(sampling):
    """The grid lookup of revisits and the position mapping past left-out frames give exactly
    the sets of scanning every frame, on a loop driven twice with empty frames and dense poses."""
    rng = np.random.default_rng(11)
    n = 120
    counts = rng.integers(0, 30, n)
    counts[[3, 50, 51, 90]] = 0
    desc, offsets = _csr(list(counts), seed=12)
    t = np.linspace(0, 2 * np.pi, n // 2, endpoint=False)
    lap = np.stack([60 * np.cos(t), 40 * np.sin(t)], 1)
    xy = np.concatenate([lap, lap + rng.normal(0, 2.0, lap.shape)])
    travelled = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    place_of_frame = np.repeat(np.arange(12), 10)
    place_of_frame[[0, 119]] = -1  # frames outside the map
    kw = dict(max_points=64, ratio=1.0, max_ref_dist_m=8.0, min_travel_m=150.0, seed=3,
              sampling=sampling)  # fmt: skip
    sets, _ = S.anomaly_sets(desc, offsets, place_of_frame, 12, xy, travelled,
                             mining="other_places", scaling="l2", **kw)  # fmt: skip
    ref = _anomaly_sets_scan(desc, offsets, place_of_frame, 12, xy, travelled, **kw)
    for p, (normals, anomalies) in enumerate(ref):
        neg, pos = _split(sets, p)
        np.testing.assert_array_equal(neg, normals)
        np.testing.assert_array_equal(pos, anomalies)
    # the fixture exercises the rule: second-lap frames are left out of first-lap places
    first = np.flatnonzero(place_of_frame == 1)
    second = np.arange(60, 119)
    assert S.revisit_frames(first, xy, travelled, second, max_ref_dist_m=8.0,
                            min_travel_m=150.0).any()  # fmt: skip


def test_rows_by_place_equals_a_scan_of_every_row():
    """Built from frame ranges (no per-row sort), the rows equal ``flatnonzero(place_of_row == p)``
    for any assignment of frames to places, empty frames and frames outside the map included."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        n = int(rng.integers(1, 40))
        counts = rng.integers(0, 6, n)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        n_places = int(rng.integers(1, 6))
        place_of_frame = rng.integers(-1, n_places, n)
        place_of_row = np.repeat(place_of_frame, counts)
        got = S.rows_by_place(offsets, place_of_frame, n_places)
        assert len(got) == n_places
        for p in range(n_places):
            np.testing.assert_array_equal(got[p], np.flatnonzero(place_of_row == p))
