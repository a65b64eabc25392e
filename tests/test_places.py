"""UPD (placechange_jax.places) against hand-computed labels and a plain keyframe loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from placechange_jax import places
from placechange_jax.config import ConfigError, UPDConfig

N, G, C = 40, 12, 16


def _walk_lcf(seed: int = 0, n: int = N) -> np.ndarray:
    """(n, G, C) LCF grids: a slow random walk with a few appearance jumps, so places form."""
    rng = np.random.default_rng(seed)
    grid = rng.normal(size=(G, C))
    out = []
    for i in range(n):
        if i and rng.random() < 0.15:  # a new street: a very different grid
            grid = rng.normal(size=(G, C)) * 1.5
        grid = grid + 0.15 * rng.normal(size=(G, C))  # slow drift
        out.append(grid.copy())
    return np.stack(out).astype(np.float32)


def _full_matrix(lcf, normalized=True, mask=None) -> np.ndarray:
    """(N, N) D[j, k] = sum/mean_{a in j} min_{b in k} |a - b|_1 with scipy cdist (float64)."""
    n = len(lcf)
    mask = np.ones(lcf.shape[:2], bool) if mask is None else mask
    x = lcf.astype(np.float64)
    d = np.zeros((n, n))
    for j in range(n):
        for k in range(n):
            a, b = x[j][mask[j]], x[k][mask[k]]
            if len(a) == 0 or len(b) == 0:
                continue
            mins = cdist(a, b, "cityblock").min(1)
            d[j, k] = mins.mean() if normalized else mins.sum()
    return d


def _reference_labels(d: np.ndarray, ts: float) -> np.ndarray:
    """The paper's rule, one frame at a time, over a precomputed matrix."""
    labels, k, cur = [0], 0, 0
    for j in range(1, len(d)):
        if d[j, k] > ts:
            k, cur = j, cur + 1
        labels.append(cur)
    return np.asarray(labels)


def _safe_thresholds(d: np.ndarray, count: int) -> list[float]:
    """Midpoints between distinct distances, far (relative 1e-4) from every distance value."""
    vals = np.unique(d[d > 0])
    mids = 0.5 * (vals[1:] + vals[:-1])
    gaps = vals[1:] - vals[:-1]
    mids = mids[gaps > 1e-4 * vals.max()]
    picks = np.quantile(np.arange(len(mids)), np.linspace(0.01, 0.3, count)).astype(int)
    return [float(mids[i]) for i in picks]


@pytest.fixture(scope="module")
def lcf():
    return _walk_lcf()


@pytest.fixture(scope="module")
def dmat(lcf):
    return _full_matrix(lcf)


# ---------------------------------------------------------------------------------- baseline/time


def test_baseline_labels_hand():
    np.testing.assert_array_equal(places.baseline_labels(25, 10), [0] * 10 + [1] * 10 + [2] * 5)
    np.testing.assert_array_equal(places.baseline_labels(3), [0, 0, 0])
    assert places.baseline_labels(30).dtype == np.int32


def test_time_labels_hand():
    np.testing.assert_array_equal(places.time_labels(10, 3), [0, 0, 0, 0, 1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(places.time_labels(5, 5), np.arange(5))
    np.testing.assert_array_equal(places.time_labels(4, 1), np.zeros(4))
    lab = places.time_labels(17, 5)
    sizes = np.bincount(lab)
    assert len(sizes) == 5 and sizes.max() - sizes.min() <= 1 and np.all(np.diff(lab) >= 0)


def test_time_labels_too_many_places():
    with pytest.raises(ConfigError, match=r"upd\.num_places=11.*n=10"):
        places.time_labels(10, 11)


# ------------------------------------------------------------------------------------- appearance


def test_band_distances_match_cdist(lcf, dmat):
    pairs = np.array([(j, k) for j in range(0, N, 3) for k in range(0, N, 5)])
    got = places.appearance_distances(lcf, pairs, batch=16)
    np.testing.assert_allclose(got, dmat[pairs[:, 0], pairs[:, 1]], rtol=1e-5)
    dist = places.AppearanceDistances(lcf, band=8)
    np.testing.assert_allclose(dist.block(5, 1)[:8], dmat[14:22, 5], rtol=1e-5)
    np.testing.assert_array_equal(dist.block(30, 1)[1:], 0.0)  # padding past the end (j=39 last)


@pytest.mark.parametrize("band", [1, 3, 64])
def test_appearance_matches_python_loop(lcf, dmat, band):
    thresholds = _safe_thresholds(dmat, 5)
    dist = places.AppearanceDistances(lcf, band=band)
    ks = set()
    for ts in thresholds:
        want = _reference_labels(dmat, ts)
        np.testing.assert_array_equal(places.appearance_labels(lcf, ts, band=band), want)
        np.testing.assert_array_equal(places.appearance_labels(dist, ts), want)  # cached path
        ks.add(want[-1] + 1)
    assert len(ks) >= 3  # the thresholds really give different segmentations


def test_appearance_sum_and_mask(lcf):
    rng = np.random.default_rng(3)
    mask = rng.random((N, G)) > 0.25
    mask[:, 0] = True  # every frame keeps a cell
    for normalized in (False, True):
        d = _full_matrix(lcf, normalized=normalized, mask=mask)
        for ts in _safe_thresholds(d, 3):
            got = places.appearance_labels(lcf, ts, normalized=normalized, band=5, mask=mask)
            np.testing.assert_array_equal(got, _reference_labels(d, ts))


def test_float16_lcf(lcf):
    lcf16 = lcf.astype(np.float16)
    d = _full_matrix(lcf16.astype(np.float32))
    ts = _safe_thresholds(d, 3)[1]
    got = places.appearance_labels(lcf16, ts, band=7)
    np.testing.assert_array_equal(got, _reference_labels(d, ts))


def _expected_calls(keyframes: np.ndarray, n: int, band: int) -> int:
    total = 0
    for p, k in enumerate(keyframes):
        if p + 1 < len(keyframes):
            total += (keyframes[p + 1] - k - 1) // band + 1
        else:
            total += math.ceil((n - 1 - k) / band)
    return int(total)


@pytest.mark.parametrize("band", [1, 3, 64])
def test_number_of_compiled_calls(lcf, dmat, band, monkeypatch):
    calls = []
    kernel = places._band_kernel
    monkeypatch.setattr(places, "_band_kernel", lambda *a, **k: calls.append(1) or kernel(*a, **k))
    ts = _safe_thresholds(dmat, 5)[2]
    dist = places.AppearanceDistances(lcf, band=band)
    keyframes = dist.segment(ts)
    k = len(keyframes)
    assert dist.n_calls == len(calls) == _expected_calls(keyframes, N, band)
    assert len(calls) <= k + math.ceil(N / band)
    dist.segment(ts)  # same threshold again: everything is cached
    assert len(calls) == dist.n_calls == _expected_calls(keyframes, N, band)


def test_band_kernel_compiles_once_per_band(lcf, dmat):
    dist = places.AppearanceDistances(lcf, band=6)
    dist.segment(_safe_thresholds(dmat, 3)[0])
    size = places._band_kernel._cache_size()
    for ts in _safe_thresholds(dmat, 6):
        places.appearance_labels(lcf, ts, band=6)
    assert places._band_kernel._cache_size() == size


def test_threshold_for_target(lcf, dmat):
    for ts in _safe_thresholds(dmat, 3):
        target = int(_reference_labels(dmat, ts)[-1]) + 1
        dist = places.AppearanceDistances(lcf, band=4)
        found = places.threshold_for_target(dist, target)
        calls = dist.n_calls
        assert found > 0
        assert places.appearance_labels(dist, found)[-1] + 1 == target
        assert dist.n_calls == calls  # the final segmentation was cached
        np.testing.assert_array_equal(
            places.appearance_labels(lcf, found, band=4), _reference_labels(dmat, found)
        )
    assert places.appearance_labels(lcf, places.threshold_for_target(lcf, 1))[-1] == 0
    with pytest.raises(ConfigError, match="upd.target_places"):
        places.threshold_for_target(lcf, N + 1)


def test_appearance_bad_input(lcf):
    with pytest.raises(ConfigError, match="upd.threshold"):
        places.appearance_labels(lcf, 0.0)
    with pytest.raises(ConfigError, match="upd.threshold"):
        places.appearance_labels(lcf, -1.0)
    with pytest.raises(ValueError, match="lcf"):
        places.appearance_labels(lcf[0], 1.0)
    with pytest.raises(ValueError, match="mask"):
        places.appearance_labels(lcf, 1.0, mask=np.ones((N, G + 1), bool))


# ------------------------------------------------------------------------------ table and dispatch


def test_place_table():
    rng = np.random.default_rng(1)
    labels = np.array([0, 0, 1, 1, 1, 2, 3, 3])
    xy = rng.normal(size=(8, 2))
    t = places.place_table(labels, xy)
    assert t.n_places == 4
    np.testing.assert_array_equal(t.first, [0, 2, 5, 6])
    np.testing.assert_array_equal(t.last, [1, 4, 5, 7])
    np.testing.assert_array_equal(t.keyframe, t.first)
    for p in range(4):
        np.testing.assert_allclose(t.mean_xy[p], xy[labels == p].mean(0))
    t2 = places.place_table(labels, xy, keyframes=[1, 3, 5, 6])
    np.testing.assert_array_equal(t2.keyframe, [1, 3, 5, 6])
    with pytest.raises(ValueError, match="frame 2"):
        places.place_table([0, 0, 2, 2], xy[:4])
    with pytest.raises(ValueError, match="frame 0"):
        places.place_table([1, 1], xy[:2])
    with pytest.raises(ValueError, match="keyframes"):
        places.place_table(labels, xy, keyframes=[0, 0, 5, 6])
    with pytest.raises(ValueError, match="xy"):
        places.place_table(labels, xy[:5])


def test_make_places_dispatch(lcf, dmat):
    xy = np.cumsum(np.ones((N, 2)), 0)
    t, info = places.make_places(UPDConfig(name="baseline"), N, xy)
    assert t.n_places == 4 and info["upd"] == "baseline" and info["n_places"] == 4
    t, info = places.make_places(UPDConfig(name="time", num_places=7), N, xy)
    np.testing.assert_array_equal(t.place, places.time_labels(N, 7))
    t, _ = places.make_places(UPDConfig(name="time", places_per_frame=0.1), N, xy)
    assert t.n_places == 4
    ts = _safe_thresholds(dmat, 3)[1]
    t, info = places.make_places(UPDConfig(name="appearance", threshold=ts, band=5), N, xy, lcf)
    want = _reference_labels(dmat, ts)
    np.testing.assert_array_equal(t.place, want)
    np.testing.assert_array_equal(t.keyframe, t.first)
    assert info["nbnn"] == "mean" and info["threshold"] == ts and info["n_places"] == want[-1] + 1
    assert 0 < info["n_nbnn_calls"] <= info["n_places"] + math.ceil(N / 5)
    target = int(want[-1]) + 1
    t, info = places.make_places(
        UPDConfig(name="appearance", target_places=target, normalized=False), N, xy, lcf
    )
    assert t.n_places == target and info["nbnn"] == "sum"
    t, info = places.make_places(
        UPDConfig(name="appearance", places_per_frame=target / N), N, xy, lcf
    )
    assert t.n_places == target and info["target_places"] == target
    # the most specific setting wins: a threshold overrides the group's default density
    t, info = places.make_places(
        UPDConfig(name="appearance", threshold=ts, places_per_frame=0.5), N, xy, lcf
    )
    np.testing.assert_array_equal(t.place, want)


def test_make_places_errors(lcf):
    xy = np.zeros((N, 2))
    with pytest.raises(ConfigError, match=r"upd\.threshold.*upd\.target_places"):
        places.make_places(UPDConfig(name="appearance", places_per_frame=None), N, xy, lcf)
    with pytest.raises(ConfigError, match="upd.num_places"):
        places.make_places(UPDConfig(name="time", places_per_frame=None), N, xy)
    with pytest.raises(ConfigError, match=r"upd\.num_places=41.*n=40"):
        places.make_places(UPDConfig(name="time", num_places=41), N, xy)
    with pytest.raises(ConfigError, match="upd.threshold"):
        places.make_places(UPDConfig(name="appearance", threshold=-2.0), N, xy, lcf)
    with pytest.raises(ConfigError, match="lcf"):
        places.make_places(UPDConfig(name="appearance", threshold=1.0), N, xy)
    with pytest.raises(ValueError, match=r"lcf: has 39 frames.*n_map=40"):
        places.make_places(UPDConfig(name="appearance", threshold=1.0), N, xy, lcf[:-1])
    with pytest.raises(ValueError, match="lcf"):
        places.make_places(UPDConfig(name="appearance", threshold=1.0), N, xy, lcf[..., 0])
    with pytest.raises(ValueError, match="xy"):
        places.make_places(UPDConfig(name="baseline"), N, xy[:3])
    with pytest.raises(ConfigError, match="upd.name"):
        places.make_places(UPDConfig(name="space"), N, xy)
