"""The geometry-verified memory (ranking/geometry.py) against a NumPy / OpenCV reference.

A tiny scene: 80 points with their own descriptors, seen by two map frames of one place and by
three queries, each view a known homography of the first frame. Query 0 shows point 0 *moved*
next to point 5; query 1 shows the scene unchanged; query 2 shows unrelated features (no
model: it falls back). The reference matches each frame's rows to the query by a plain NumPy
mutual nearest neighbour, fits ``cv2.findHomography`` (RANSAC) to them and scores each feature
by a loop over the rows. All calls share one set of shapes (each model compiles once).
"""

from __future__ import annotations

import logging

import cv2
import jax
import numpy as np
import pytest

from placechange_jax.errors import BankError, ConfigError
from placechange_jax.predictors.memory import PlaceMemory, memory_scores
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking.geometry import geometric_memory_scores

N_POINTS, F, D, RADIUS, MOVED, NEXT_TO = 80, 128, 128, 24.0, 0, 5


def _homography(rng, strength):
    h = np.eye(3) + strength * rng.normal(size=(3, 3)) * np.array([[1, 1, 60], [1, 1, 60],
                                                                   [1e-3, 1e-3, 0]])  # fmt: skip
    return h / h[2, 2]


def _apply(h, p):
    q = np.c_[p, np.ones(len(p))] @ h.T
    return q[:, :2] / q[:, 2:]


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    pts = rng.uniform([60, 60], [580, 420], size=(N_POINTS, 2))
    desc = rng.integers(0, 120, size=(N_POINTS, D)).astype(np.uint8)
    h1 = _homography(rng, 0.03)  # frame 0 -> frame 1
    rows = np.concatenate([desc, desc])
    kp = np.zeros((2 * N_POINTS, 5), np.float32)
    kp[:N_POINTS, :2], kp[N_POINTS:, :2] = pts, _apply(h1, pts)
    frame = np.repeat(np.array([3, 4], np.int32), N_POINTS)  # map frames 3 and 4, place 0
    memory = PlaceMemory(rows, np.array([0, 2 * N_POINTS]), frame=frame, keypoints=kp)
    x = np.zeros((3, F, D), np.float32)
    qkp = np.zeros((3, F, 2), np.float32)
    mask = np.zeros((3, F), bool)
    hq = [_homography(rng, 0.03), _homography(rng, 0.03)]  # frame 0 -> query
    for q in range(2):
        noisy = np.clip(desc.astype(int) + rng.integers(-3, 4, size=desc.shape), 0, 255)
        xy = _apply(hq[q], pts)
        if q == 0:  # point 0 moved to 10 px right of point 5
            xy[MOVED] = xy[NEXT_TO] + [10.0, 0.0]
        x[q, :N_POINTS], qkp[q, :N_POINTS], mask[q, :N_POINTS] = (
            scale_descriptors(noisy.astype(np.uint8)), xy, True)  # fmt: skip
    other = rng.integers(0, 120, size=(60, D)).astype(np.uint8)  # query 2: nothing of the place
    x[2, :60], qkp[2, :60], mask[2, :60] = (
        scale_descriptors(other),
        rng.uniform(0, 600, (60, 2)),
        True,
    )
    return memory, x, qkp, mask


def _mutual_nn(a, b):
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    ab, ba = d.argmin(1), d.argmin(0)
    return np.where(ba[ab] == np.arange(len(a)), ab, -1)


def _reference(memory, x, qkp, mask, radius):
    """Scores by NumPy mutual NN, cv2.findHomography and a loop over rows; (Q, F), n_fallback."""
    rows = scale_descriptors(memory.rows)
    out = np.zeros(mask.shape, np.float32)
    fallback = 0
    for q in range(len(x)):
        real = np.flatnonzero(mask[q])
        models = {}
        for f in np.unique(memory.frame):
            r = np.flatnonzero(memory.frame == f)
            m = _mutual_nn(rows[r], x[q, real])
            ok = m >= 0
            if ok.sum() < 4:
                continue
            src = memory.keypoints[r[ok], :2].astype(np.float64)
            dst = qkp[q, real[m[ok]]].astype(np.float64)
            h, inl = cv2.findHomography(src, dst, cv2.RANSAC, 4.0, maxIters=2000, confidence=0.999)
            if h is not None and inl.sum() >= 15:
                models[int(f)] = h
        fallback += not models
        for i in real:
            d = np.sqrt(((rows - x[q, i]) ** 2).sum(1))
            placed = np.zeros(len(rows), bool)
            for f, h in models.items():
                r = memory.frame == f
                at = _apply(h, memory.keypoints[r, :2].astype(np.float64))
                placed[r] = ((at - qkp[q, i]) ** 2).sum(1) <= radius**2
            out[q, i] = d[placed].min() if placed.any() else d.min()
    return out, fallback


@pytest.fixture(scope="module")
def homography(scene):
    memory, x, qkp, mask = scene
    return geometric_memory_scores(memory, x, mask, qkp, np.zeros(3, int), kind="homography",
                                   radius=RADIUS)  # fmt: skip


def test_matches_numpy_opencv_reference(scene, homography):
    memory, x, qkp, mask = scene
    ref, ref_fallback = _reference(memory, x, qkp, mask, RADIUS)
    # float32 distances by the matmul expansion: ~1e-5 absolute error on distances near 0.03
    np.testing.assert_allclose(homography.scores, ref, rtol=1e-4, atol=5e-5)
    assert homography.n_fallback == ref_fallback == 1
    assert homography.ok[:2].all() and not homography.ok[2].any()
    assert (homography.frames[:2] == [3, 4]).all()


def test_moved_feature_is_far_static_is_near(scene, homography):
    memory, x, qkp, mask = scene
    s = homography.scores
    plain = memory_scores(memory, x, mask, np.zeros(3, int), k=1)
    assert plain[0, MOVED] < 0.1  # the plain memory has seen it: its row is elsewhere
    assert s[0, MOVED] > 0.5 > 5 * plain[0, MOVED]  # placed at it: only point 5's rows
    static = np.r_[1:N_POINTS]
    assert s[0, static].max() < 0.1 and s[1, :N_POINTS].max() < 0.1
    assert np.argmax(np.where(mask[0], s[0], -1)) == MOVED
    # a query with no model scores by the plain nearest row (the memory's k = 1)
    np.testing.assert_allclose(s[2], plain[2], rtol=1e-5, atol=1e-6)
    assert (s[~mask] == 0).all()


def test_deterministic_and_batch_independent(scene, homography):
    memory, x, qkp, mask = scene
    again = geometric_memory_scores(memory, x, mask, qkp, np.zeros(3, int), kind="homography",
                                    radius=RADIUS)  # fmt: skip
    np.testing.assert_array_equal(again.scores, homography.scores)
    # the same query in another slot of the batch, keyed by its own index: the same scores
    perm = np.array([1, 0, 2])
    moved = geometric_memory_scores(memory, x[perm], mask[perm], qkp[perm], np.zeros(3, int),
                                    kind="homography", radius=RADIUS, index=perm)  # fmt: skip
    np.testing.assert_array_equal(moved.scores, homography.scores[perm])
    other = geometric_memory_scores(memory, x, mask, qkp, np.zeros(3, int), kind="homography",
                                    radius=RADIUS, key=jax.random.key(7))  # fmt: skip
    np.testing.assert_allclose(other.scores, homography.scores, rtol=1e-5)  # clean scene


def test_weight_blends_with_the_plain_distance(scene, homography):
    memory, x, qkp, mask = scene
    plain = memory_scores(memory, x, mask, np.zeros(3, int), k=1)
    for w in (0.0, 0.25):
        out = geometric_memory_scores(memory, x, mask, qkp, np.zeros(3, int), kind="homography",
                                      radius=RADIUS, weight=w)  # fmt: skip
        want = np.where(mask, plain + w * (homography.scores - plain), 0)
        np.testing.assert_allclose(out.scores, want, rtol=1e-5, atol=1e-6)
    assert out.scores[0, MOVED] > 2 * plain[0, MOVED]


def test_fallback_counted_and_logged(scene, caplog):
    memory, x, qkp, mask = scene
    with caplog.at_level(logging.INFO, logger="placechange_jax.ranking.geometry"):
        out = geometric_memory_scores(memory, x, mask, qkp, np.zeros(3, int),
                                      kind="homography", radius=RADIUS, min_inliers=10_000)  # fmt: skip
    assert out.n_fallback == 3 and not out.ok.any()
    plain = memory_scores(memory, x, mask, np.zeros(3, int), k=1)
    np.testing.assert_allclose(out.scores, plain, rtol=1e-5, atol=1e-6)
    lines = [r.getMessage() for r in caplog.records if "no ok model" in r.getMessage()]
    assert len(lines) == 1 and "3 of 3 queries" in lines[0]


def test_the_fallback_count_reaches_the_scores(scene, homography):
    """ranking.score carries how many queries fell back (what a run's summary.json records as
    ``geometry_fallbacks``); None when the geometry is off."""
    from placechange_jax.ranking import Predictors, score
    from placechange_jax.ranking.score import Scorer

    memory, x, qkp, mask = scene
    p = Predictors("l2", None, None, memory, None, None)
    fitted = score(Scorer("memory", geometry="homography", radius=RADIUS), p, x, mask,
                   np.zeros(3, int), kp=qkp)  # fmt: skip
    assert fitted.geometry_fallbacks == homography.n_fallback
    np.testing.assert_array_equal(np.asarray(fitted.anomaly), homography.scores)
    assert score(Scorer("memory"), p, x, mask, np.zeros(3, int), kp=qkp).geometry_fallbacks is None


@pytest.mark.slow  # ~50 s at load 9: the fundamental matrix's own compile
def test_fundamental_places_static_rows(scene):
    memory, x, qkp, mask = scene
    out = geometric_memory_scores(memory, x, mask, qkp, np.zeros(3, int), kind="fundamental",
                                  radius=RADIUS, min_inliers=30)  # fmt: skip
    assert out.ok[:2].all() and out.n_fallback == 1
    plain = memory_scores(memory, x, mask, np.zeros(3, int), k=1)
    # every static feature's own row lies on its epipolar line: near = plain
    np.testing.assert_allclose(out.scores[1, :N_POINTS], plain[1, :N_POINTS], rtol=1e-5)
    np.testing.assert_allclose(out.scores[0, 1:N_POINTS], plain[0, 1:N_POINTS], rtol=1e-5)


def test_bad_settings(scene):
    memory, x, qkp, mask = scene
    args = (x, mask, qkp, np.zeros(3, int))
    with pytest.raises(BankError, match="anomaly.geometry=homography needs"):
        geometric_memory_scores(memory._replace(keypoints=None), *args, kind="homography",
                                radius=RADIUS)  # fmt: skip
    with pytest.raises(ConfigError, match="anomaly.k=3"):
        geometric_memory_scores(memory, *args, kind="homography", radius=RADIUS, k=3)
    with pytest.raises(ConfigError, match="anomaly.projection=learned"):
        geometric_memory_scores(memory._replace(projection={"w": np.eye(2)}), *args,
                                kind="homography", radius=RADIUS)  # fmt: skip
    with pytest.raises(ConfigError, match="anomaly.geometry='affine'"):
        geometric_memory_scores(memory, *args, kind="affine", radius=RADIUS)


def test_anomaly_scores_routes_geometry(scene, homography):
    from placechange_jax.ranking.score import Scorer, anomaly_scores

    memory, x, qkp, mask = scene
    scorer = Scorer("memory", geometry="homography", radius=RADIUS)
    out = anomaly_scores(scorer, x, mask, np.zeros(3, int), memory=memory, kp=qkp)
    np.testing.assert_array_equal(np.asarray(out), homography.scores)
    with pytest.raises(ConfigError, match="keypoints"):
        anomaly_scores(scorer, x, mask, np.zeros(3, int), memory=memory)
    plain = anomaly_scores(Scorer("memory"), x, mask, np.zeros(3, int), memory=memory, kp=qkp)
    np.testing.assert_array_equal(np.asarray(plain), memory_scores(memory, x, mask, [0, 0, 0]))


@pytest.mark.slow
def test_a_geometry_run_and_its_bank_rank_the_same(tmp_path):
    """anomaly.geometry end to end on the tiny city: the run scores through the fitted geometry,
    the bank carries its rows' keypoints and frames, and placechange-query's scoring from the
    bank alone reproduces the run's ranks of its queries (the one query-time method)."""
    import csv

    from placechange_jax import bank as B
    from placechange_jax import pipeline
    from placechange_jax.apps.query import score
    from placechange_jax.config import Config, PathsConfig, replace, resolve_paths
    from placechange_jax.data import load_dataset
    from placechange_jax.data.queries import Queries
    from placechange_jax.evaluation import evaluate_queries, query_batch
    from placechange_jax.features import extract_sift
    from placechange_jax.features.store import sift_from_frames
    from placechange_jax.ranking import Ranked, Rule

    cfg = replace(Config(paths=PathsConfig(root=str(tmp_path / "home")), output_dir=str(tmp_path / "run")),
                  **{"dataset.size": "tiny", "experiment.figures": False, "features.workers": 1,
                     "features.progress": False, "anomaly.geometry": "homography",
                     "anomaly.normalise": "none",  # the geometry scores the plain distance
                     "anomaly.geometry_weight": 0.25})  # fmt: skip
    s = pipeline.run(cfg)
    assert s["settings"]["anomaly"]["geometry"] == "homography" and np.isfinite(s["mean_rank"])
    assert 0 <= s["geometry_fallbacks"] <= s["n_queries"]  # counted, never dropped
    bank = B.load(tmp_path / "run" / "bank")
    assert B.scorer_entry(bank.manifest)["geometry_weight"] == 0.25
    assert bank.memory.keypoints is not None and bank.memory.frame is not None
    rows = list(csv.DictReader(open(tmp_path / "run" / "queries.csv")))
    cfg = resolve_paths(cfg)
    seq, _ = load_dataset(cfg.dataset, cfg.paths)
    feats = extract_sift(seq, cfg.features, cfg.paths.cache_dir)
    sub = sift_from_frames([feats.frame(int(r["frame"])) for r in rows], feats.extractor)
    refs = np.array([int(r["reference"]) for r in rows])  # what the head's absence reads
    out = score(bank, sub, np.array([int(r["place"]) for r in rows]), Rule.of_config(cfg.nuisance),
                ref=refs)  # fmt: skip
    # the run's rank of each query (its first hit among the ranked features), from the bank's
    queries = Queries(np.array([int(r["frame"]) for r in rows]), refs, np.zeros(len(rows)))
    batch = query_batch(seq, feats, queries, np.array([int(r["place"]) for r in rows]), "l2")
    ranked = Ranked(out["anomaly"], out["nuisance"], out["keep"], out["score"], out["rank"])
    got = evaluate_queries(batch, ranked)["rank"]
    assert got.tolist() == [int(r["rank"]) for r in rows]
