"""The place memory (predictors/memory.py) against plain NumPy: coresets, scopes, k, edits."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.predictors.memory import (
    PlaceMemory,
    build_memory,
    coreset_size,
    memory_scores,
    projection,
)
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking.rule import standardise
from placechange_jax.ranking.score import Scorer, anomaly_scores


def _map(rng, frames=12, per_place=3, dim=16):
    """A CSR map of uint8 descriptors: frame f has 5..14 rows, places of ``per_place`` frames."""
    counts = rng.integers(5, 15, size=frames)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    desc = rng.integers(0, 255, size=(offsets[-1], dim), dtype=np.uint8)
    place = np.arange(frames) // per_place
    place[-1] = -1  # a frame outside the map (a query frame)
    return desc, offsets, place, int(place.max()) + 1


def _place_rows(offsets, place, p):
    return np.concatenate(
        [np.arange(offsets[f], offsets[f + 1]) for f in np.flatnonzero(place == p)]
    )


def _kcenter_loop(x: np.ndarray, m: int) -> list[int]:
    """Greedy k-centre in float64: the first row, then the farthest from the chosen ones."""
    chosen = [0]
    d = ((x - x[0]) ** 2).sum(1)
    while len(chosen) < m:
        i = int(np.argmax(d))  # first maximum: ties to the lower index
        chosen.append(i)
        d = np.minimum(d, ((x - x[i]) ** 2).sum(1))
    return sorted(chosen)


def test_full_memory_is_each_places_own_rows():
    desc, offsets, place, n = _map(np.random.default_rng(0))
    mem = build_memory(desc, offsets, place, n)
    assert mem.n_places == n and mem.rows.dtype == np.uint8
    for p in range(n):
        rows = _place_rows(offsets, place, p)
        np.testing.assert_array_equal(mem.rows[mem.offsets[p] : mem.offsets[p + 1]], desc[rows])
    assert mem.nbytes() == mem.rows.nbytes + mem.offsets.nbytes


@pytest.mark.parametrize("coreset", [0.5, 0.25, 0.05])
def test_coreset_is_greedy_k_centre_per_place(coreset):
    desc, offsets, place, n = _map(np.random.default_rng(1))
    mem = build_memory(desc, offsets, place, n, coreset=coreset)
    for p in range(n):
        rows = _place_rows(offsets, place, p)
        m = coreset_size(len(rows), coreset)
        assert mem.sizes()[p] == m == max(1, int(np.ceil(coreset * len(rows))))
        x = (scale_descriptors(desc[rows], "l2") @ projection(desc.shape[1])).astype(np.float64)
        want = desc[rows[_kcenter_loop(x, m)]]
        np.testing.assert_array_equal(mem.rows[mem.offsets[p] : mem.offsets[p + 1]], want)


def test_coreset_threads_pick_the_rows_of_one_call(monkeypatch):
    """Each chunk's places go through the kernel in one slice per core, a thread each (the last
    slice overlapping its neighbour where the cores do not divide the places): the rows kept
    are those of one call, whatever the core count."""
    from placechange_jax.runtime import spread

    desc, offsets, place, n = _map(np.random.default_rng(5), frames=22, per_place=3)
    kept = {}
    for cores in (1, 2, 3):
        monkeypatch.setattr(spread.os, "cpu_count", lambda cores=cores: cores)
        kept[cores] = build_memory(desc, offsets, place, n, coreset=0.3)
    for cores in (2, 3):
        np.testing.assert_array_equal(kept[cores].rows, kept[1].rows)
        np.testing.assert_array_equal(kept[cores].offsets, kept[1].offsets)
    sizes = [coreset_size(len(_place_rows(offsets, place, p)), 0.3) for p in range(n)]
    assert n == 7 and kept[1].sizes().tolist() == sizes


def test_coreset_sharded_picks_the_rows_of_the_threads():
    """``compute.shard`` splits each chunk's places over the devices, as the banks are: the
    rows kept are the threads' (one device here; four forced devices in test_sharding)."""
    desc, offsets, place, n = _map(np.random.default_rng(6), frames=22, per_place=3)
    threads = build_memory(desc, offsets, place, n, coreset=0.3)
    sharded = build_memory(desc, offsets, place, n, coreset=0.3, shard=True)
    np.testing.assert_array_equal(sharded.rows, threads.rows)
    np.testing.assert_array_equal(sharded.offsets, threads.offsets)
    assert len(threads.rows) < offsets[np.flatnonzero(place >= 0)[-1] + 1]  # a real coreset


def _brute(mem: PlaceMemory, x, mask, place, k, scope):
    out = np.zeros(mask.shape)
    for i, p in enumerate(place):
        near = [p] if scope == "place" else [q for q in (p - 1, p, p + 1) if 0 <= q < mem.n_places]
        rows = np.concatenate([mem.rows[mem.offsets[q] : mem.offsets[q + 1]] for q in near])
        m = scale_descriptors(rows, "l2").astype(np.float64)
        for j in np.flatnonzero(mask[i]):
            d = np.sqrt(((m - x[i, j]) ** 2).sum(1))
            out[i, j] = np.sort(d)[: min(k, len(d))].mean()
    return out


@pytest.mark.parametrize(
    "k, scope", [(1, "place"), (3, "place"), (1, "neighbours"), (3, "neighbours")]
)
def test_memory_scores_vs_brute_force(k, scope):
    rng = np.random.default_rng(2)
    desc, offsets, place, n = _map(rng)
    mem = build_memory(desc, offsets, place, n, coreset=0.5)
    q, f = 5, 9
    x = scale_descriptors(rng.integers(0, 255, size=(q, f, desc.shape[1])), "l2")
    mask = np.arange(f)[None] < rng.integers(1, f + 1, size=q)[:, None]
    x = x * mask[..., None]
    sel = np.array([0, 3, 1, n - 1, 0])
    got = memory_scores(mem, x, mask, sel, k=k, scope=scope, m_chunk=8)
    np.testing.assert_allclose(got, _brute(mem, x, mask, sel, k, scope), rtol=2e-4, atol=2e-5)
    assert (got[~mask] == 0).all()


def test_neighbours_stay_in_their_own_map():
    desc, offsets, place, n = _map(np.random.default_rng(3))
    mem = build_memory(desc, offsets, place, n)
    x = scale_descriptors(desc[:4][None], "l2")
    mask = np.ones((1, 4), bool)
    one_map = memory_scores(mem, x, mask, [1], scope="neighbours")
    # places 0 and 1 from one map, 2.. from another: place 1's neighbours are only place 0
    source = np.where(np.arange(n) < 2, 0, 1)
    cut = memory_scores(mem, x, mask, [1], scope="neighbours", source=source)
    two = PlaceMemory(*build_memory(desc, offsets, np.where(place < 2, place, -1), 2))
    np.testing.assert_allclose(cut, memory_scores(two, x, mask, [1], scope="neighbours"), rtol=1e-6)
    assert (cut >= one_map - 1e-6).all()  # fewer rows never bring a neighbour nearer


def test_take_and_concat_keep_each_places_rows():
    desc, offsets, place, n = _map(np.random.default_rng(4))
    mem = build_memory(desc, offsets, place, n, coreset=0.5)
    sub = mem.take([2, 0])
    np.testing.assert_array_equal(sub.sizes(), mem.sizes()[[2, 0]])
    np.testing.assert_array_equal(
        sub.rows[: sub.offsets[1]], mem.rows[mem.offsets[2] : mem.offsets[3]]
    )
    both = mem.take([0]).concat(mem.take(np.arange(1, n)))
    np.testing.assert_array_equal(both.rows, mem.rows)
    np.testing.assert_array_equal(both.offsets, mem.offsets)


def test_fused_is_the_sum_of_standardised_scores():
    rng = np.random.default_rng(5)
    s = rng.normal(size=(3, 7))
    mask = np.arange(7)[None] < np.array([[7], [4], [1]])
    z = standardise(s, mask)
    for i in range(3):
        v = s[i, mask[i]]
        want = (v - v.mean()) / (v.std() if v.std() > 0 else 1.0)
        np.testing.assert_allclose(z[i, mask[i]], want, rtol=1e-5, atol=1e-6)
    assert (z[~mask] == 0).all()
    with pytest.raises(ValueError, match="anomaly.scorer"):
        anomaly_scores(Scorer("nearest"), None, mask, [0])


# ----------------------------------------------------------------------------- self-novelty


def _pairs_loop(q, q_mask, memory, rows, rows_mask, k):
    """knn_pairs in float64: per feature, the k nearest valid rows by a full sort."""
    nq, f = q_mask.shape
    dist, idx = np.full((nq, f, k), np.inf), np.full((nq, f, k), -1)
    for i in range(nq):
        cand = rows[i][rows_mask[i]]
        m = memory[cand].astype(np.float64)
        for j in np.flatnonzero(q_mask[i]):
            d = np.sqrt(((m - q[i, j]) ** 2).sum(1))
            order = np.argsort(d, kind="stable")[:k]
            dist[i, j, : len(order)], idx[i, j, : len(order)] = d[order], cand[order]
    return dist, idx


@pytest.mark.parametrize("k, m_chunk", [(1, 4), (3, 5), (4, 64)])
def test_knn_pairs_vs_brute_force(k, m_chunk):
    from placechange_jax.ops.novelty import knn_pairs

    rng = np.random.default_rng(10)
    memory = rng.standard_normal((40, 6)).astype(np.float32)
    q = rng.standard_normal((3, 7, 6)).astype(np.float32)
    q_mask = np.arange(7)[None] < np.array([[7], [3], [5]])
    rows = rng.integers(0, 40, size=(3, 12)).astype(np.int32)
    rows_mask = np.arange(12)[None] < np.array([[12], [9], [2]])  # query 2: fewer rows than k
    rows = np.stack([rng.permutation(40)[:12] for _ in range(3)]).astype(np.int32)
    got_d, got_i = (np.asarray(a) for a in knn_pairs(q, q_mask, memory, rows, rows_mask, k=k,
                                                     m_chunk=m_chunk))  # fmt: skip
    want_d, want_i = _pairs_loop(q, q_mask, memory, rows, rows_mask, k)
    np.testing.assert_array_equal(got_i, want_i)
    found = want_i >= 0
    np.testing.assert_allclose(got_d[found], want_d[found], rtol=1e-5, atol=1e-5)
    assert np.isinf(got_d[~found]).all() and (got_i[~q_mask] == -1).all()


def _novelty_loop(x, frame, offsets, k, gap):
    """Self-novelty and reach in float64, row by row; the documented median fallbacks."""
    r = len(x)
    s, nb, dd = np.full(r, np.nan), [None] * r, [None] * r
    for p in range(len(offsets) - 1):
        lo, hi = offsets[p], offsets[p + 1]
        for j in range(lo, hi):
            far = [o for o in range(lo, hi) if abs(frame[o] - frame[j]) >= gap]
            if not far:
                continue
            d = np.sqrt(((x[far].astype(np.float64) - x[j]) ** 2).sum(1))
            order = np.argsort(d, kind="stable")[:k]
            nb[j], dd[j] = np.asarray(far)[order], d[order]
            s[j] = d[order].mean()
    reach = np.array(
        [np.nan if nb[j] is None else np.maximum(s[nb[j]], dd[j]).mean() for j in range(r)]
    )
    for v in (s, reach):
        overall = np.nanmedian(v) if np.isfinite(v).any() else 0.0
        for p in range(len(offsets) - 1):
            part = v[offsets[p] : offsets[p + 1]]
            have = np.isfinite(part)
            part[~have] = np.median(part[have]) if have.any() else overall
    return s, reach


@pytest.mark.parametrize("k, gap", [(1, 1), (1, 2), (2, 3), (3, 2)])
def test_self_novelty_vs_brute_force(k, gap):
    from placechange_jax.predictors.memory import self_novelty

    rng = np.random.default_rng(11)
    sizes = [17, 9, 3]  # place 2: one frame only (no far row: the fallback)
    frame = np.concatenate(
        [np.sort(rng.integers(0, 6, size=17)), np.sort(rng.integers(10, 14, size=9)), [20] * 3]
    )
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    x = rng.standard_normal((offsets[-1], 5)).astype(np.float32)
    novelty, reach = self_novelty(x, frame, offsets, k=k, gap=gap, m_chunk=8)
    want_s, want_r = _novelty_loop(x, frame, offsets, k, gap)
    np.testing.assert_allclose(novelty, want_s, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(reach, want_r, rtol=1e-5, atol=1e-5)
    assert novelty.dtype == reach.dtype == np.float32
    with pytest.raises(ValueError, match="anomaly.gap"):
        self_novelty(x, frame, offsets, gap=0)


@pytest.mark.parametrize("gap", [1, 3])
def test_far_nearest_equals_the_grouped_kernel_bit_for_bit(gap):
    """k = 1's whole-place blocks (ops.novelty.far_nearest) against the per-(place, frame)
    knn_pairs path it replaced: the same distances to the bit, the same rows, ties included
    (copied rows go to the lowest index), a one-row place and a one-frame place."""
    from placechange_jax.predictors.memory import _far_nearest_by_place, far_groups, pairs_by_group

    rng = np.random.default_rng(5)
    r = 1300
    x = rng.integers(0, 30, (r, 128)).astype(np.float32)
    x[1000], x[10] = x[900], x[12]  # exact copies within places: a third row's tie
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    offsets = np.array([0, 700, 701, 760, r])
    frame = np.sort(rng.integers(0, 25, r))
    frame[701:760] = 30  # one frame only: no far row
    want_d, want_i = pairs_by_group(x, *far_groups(frame, offsets, gap), 1)
    got_d, got_i = _far_nearest_by_place(x, frame.astype(np.int32), offsets, gap, chunk=128)
    np.testing.assert_array_equal(got_d, want_d)
    np.testing.assert_array_equal(got_i, want_i)
    assert np.isinf(got_d[701:760]).all() and (got_i[701:760] == -1).all()


@pytest.mark.parametrize("coreset", [1.0, 0.5])
def test_build_memory_carries_frames_keypoints_and_novelty(coreset):
    """Each kept row keeps its frame, keypoint and self-novelty against the place's full rows."""
    rng = np.random.default_rng(12)
    desc, offsets, place, n = _map(rng)
    keypoints = rng.random((len(desc), 5)).astype(np.float32)
    plain = build_memory(desc, offsets, place, n, coreset=coreset)
    mem = build_memory(desc, offsets, place, n, coreset=coreset, keypoints=keypoints, gap=2, k=2)
    np.testing.assert_array_equal(mem.rows, plain.rows)
    assert (mem.gap, mem.novelty_k) == (2, 2) and plain.novelty is None and plain.frame is None
    frame_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    full = [_place_rows(offsets, place, p) for p in range(n)]
    full_offsets = np.concatenate([[0], np.cumsum([len(r) for r in full])])
    rows = np.concatenate(full)  # the last place spans 2 frames: no far row, all-place median
    s, _ = _novelty_loop(scale_descriptors(desc[rows], "l2"), frame_of[rows], full_offsets, 2, 2)
    for p in range(n):
        got = slice(mem.offsets[p], mem.offsets[p + 1])
        kept = np.array(
            [int(np.flatnonzero((desc[full[p]] == r).all(1))[0]) for r in mem.rows[got]]
        )
        np.testing.assert_array_equal(mem.frame[got], frame_of[full[p]][kept])
        np.testing.assert_array_equal(mem.keypoints[got], keypoints[full[p]][kept])
        np.testing.assert_allclose(
            mem.novelty[got], s[full_offsets[p] + kept], rtol=1e-5, atol=1e-5
        )
    extra = mem.frame.nbytes + mem.keypoints.nbytes + mem.novelty.nbytes + mem.reach.nbytes
    assert mem.nbytes() == plain.nbytes() + extra
    # a working-set bound of one place at a time: the same figures, the fallback across places
    small = build_memory(desc, offsets, place, n, coreset=coreset, gap=2, k=2, max_bytes=64)
    np.testing.assert_array_equal(small.novelty, mem.novelty)
    np.testing.assert_array_equal(small.reach, mem.reach)
    with pytest.raises(ValueError, match="anomaly.gap=0"):
        build_memory(desc, offsets, place, n, gap=0)
    only_kp = build_memory(desc, offsets, place, n, keypoints=keypoints)
    assert only_kp.novelty is None and only_kp.frame is not None


def _normalised_loop(mem, x, mask, place, k, normalise, eps, alpha=1.0):
    """memory_scores(normalise=...) in float64 from a full sort (scope=place)."""
    out = np.zeros(mask.shape)
    for i, p in enumerate(place):
        lo, hi = mem.offsets[p], mem.offsets[p + 1]
        m = scale_descriptors(mem.rows[lo:hi], "l2").astype(np.float64)
        for j in np.flatnonzero(mask[i]):
            d = np.sqrt(((m - x[i, j]) ** 2).sum(1))
            o = np.argsort(d, kind="stable")[:k]
            d, s, r = d[o], mem.novelty[lo:hi][o], mem.reach[lo:hi][o]
            out[i, j] = {
                "ratio": d.mean() / (s.mean() + eps) ** alpha,
                "diff": d.mean() - s.mean(),
                "lof": np.maximum(s, d).mean() * (1.0 / (r + eps)).mean(),
            }[normalise]
    return out


@pytest.mark.parametrize("normalise", ["ratio", "diff", "lof"])
@pytest.mark.parametrize("k", [1, 3])
def test_normalised_scores_vs_numpy(normalise, k):
    rng = np.random.default_rng(13)
    desc, offsets, place, n = _map(rng)
    mem = build_memory(desc, offsets, place, n, gap=2, k=k)
    q, f = 4, 9
    x = scale_descriptors(rng.integers(0, 255, size=(q, f, desc.shape[1])), "l2")
    mask = np.arange(f)[None] < rng.integers(1, f + 1, size=q)[:, None]
    x = x * mask[..., None]
    sel = np.array([0, 2, 1, n - 1])
    got = memory_scores(mem, x, mask, sel, k=k, m_chunk=8, normalise=normalise, eps=0.05)
    want = _normalised_loop(mem, x, mask, sel, k, normalise, 0.05)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5)
    assert (got[~mask] == 0).all()
    if normalise == "ratio":  # the blend: d / (s* + eps) ** alpha
        got = memory_scores(mem, x, mask, sel, k=k, normalise="ratio", eps=0.1, alpha=0.5)
        want = _normalised_loop(mem, x, mask, sel, k, "ratio", 0.1, 0.5)
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5)


@pytest.mark.parametrize("scope", ["place", "neighbours"])
def test_normalise_none_is_the_plain_distance_bit_for_bit(scope):
    rng = np.random.default_rng(14)
    desc, offsets, place, n = _map(rng)
    plain = build_memory(desc, offsets, place, n)
    mem = build_memory(desc, offsets, place, n, gap=2, keypoints=np.zeros((len(desc), 5)))
    x = scale_descriptors(rng.integers(0, 255, size=(3, 6, desc.shape[1])), "l2")
    mask = np.ones((3, 6), bool)
    want = memory_scores(plain, x, mask, [0, 1, 3], k=2, scope=scope)
    got = memory_scores(mem, x, mask, [0, 1, 3], k=2, scope=scope, normalise="none")
    np.testing.assert_array_equal(got, want)
    # neighbours scope: the nearest rows of three places, each with its own novelty
    near = memory_scores(mem, x[:1], mask[:1], [1], k=1, scope=scope, normalise="diff")
    d = memory_scores(mem, x[:1], mask[:1], [1], k=1, scope=scope)
    assert (near <= d + 1e-6).all() and (near < d).any()  # diff subtracts a positive novelty


def test_normalise_needs_the_self_novelty():
    from placechange_jax.errors import BankError

    desc, offsets, place, n = _map(np.random.default_rng(15))
    old = build_memory(desc, offsets, place, n)  # as an older bank's memory.npz loads
    x = scale_descriptors(desc[:3][None], "l2")
    with pytest.raises(BankError, match=r"memory.npz.*retrain / rebuild"):
        memory_scores(old, x, np.ones((1, 3), bool), [0], normalise="lof")
    with pytest.raises(ValueError, match="anomaly.normalise='z'"):
        memory_scores(old, x, np.ones((1, 3), bool), [0], normalise="z")


def test_take_and_concat_keep_the_extras_aligned():
    rng = np.random.default_rng(16)
    desc, offsets, place, n = _map(rng)
    keypoints = rng.random((len(desc), 5)).astype(np.float32)
    mem = build_memory(desc, offsets, place, n, coreset=0.5, keypoints=keypoints, gap=2)
    sub = mem.take([2, 0])
    for f in ("frame", "keypoints", "novelty", "reach"):
        a, b = getattr(sub, f), getattr(mem, f)
        np.testing.assert_array_equal(a[: sub.offsets[1]], b[mem.offsets[2] : mem.offsets[3]])
        np.testing.assert_array_equal(a[sub.offsets[1] :], b[: mem.offsets[1]])
    both = mem.take([0]).concat(mem.take(np.arange(1, n)))
    for f in ("rows", "offsets", "frame", "keypoints", "novelty", "reach"):
        np.testing.assert_array_equal(getattr(both, f), getattr(mem, f))
    assert (both.gap, both.novelty_k) == (2, 1)
    # joined with an older memory (no extras) or one measured at another gap: the extras go
    old = mem.take([1])._replace(frame=None, keypoints=None, novelty=None, reach=None, gap=0,
                                 novelty_k=0)  # fmt: skip
    joined = mem.concat(old)
    assert (
        joined.novelty is None and joined.frame is None and (joined.gap, joined.novelty_k) == (0, 0)
    )
    other = mem.take([1])._replace(gap=5)
    joined = mem.concat(other)
    assert joined.novelty is None and joined.reach is None and joined.frame is not None
    assert len(joined.frame) == len(joined.rows)


def test_far_groups_bands_partition_the_far_rows():
    """Bands [1, 2), [2, 5), [5, inf) of frame distance split gap=1's far rows exactly."""
    from placechange_jax.predictors.memory import far_groups

    rng = np.random.default_rng(17)
    frame = np.concatenate([np.sort(rng.integers(0, 12, size=40)), np.sort(rng.integers(0, 4, 9))])
    offsets = np.array([0, 40, 49])
    q1, far1 = far_groups(frame, offsets, 1)
    bands = [far_groups(frame, offsets, lo, hi) for lo, hi in ((1, 2), (2, 5), (5, None))]
    for g, (rows, far) in enumerate(zip(q1, far1, strict=True)):
        f = frame[rows[0]]
        assert (frame[rows] == f).all()
        p = int(rows[0] >= 40)
        want = [o for o in range(offsets[p], offsets[p + 1]) if abs(frame[o] - f) >= 1]
        assert sorted(far.tolist()) == want
        joined = np.concatenate([b[1][g] for b in bands])
        assert sorted(joined.tolist()) == want
        for (lo, hi), b in zip(((1, 2), (2, 5), (5, 99)), bands, strict=True):
            d = np.abs(frame[b[1][g]] - f)
            assert ((d >= lo) & (d < hi)).all()


@pytest.mark.parametrize("learned", [False, True])
def test_with_self_novelty_measures_the_kept_rows_in_the_scored_space(learned):
    """anomaly.projection=learned: the self-novelty in the space the queries are scored in."""
    from placechange_jax.predictors.memory import with_self_novelty
    from placechange_jax.predictors.projection import project, train_projection

    rng = np.random.default_rng(18)
    desc, offsets, place, n = _map(rng)
    mem = build_memory(desc, offsets, place, n, coreset=0.5, keypoints=np.zeros((len(desc), 5)))
    if learned:
        pairs = (np.arange(20), np.arange(20) + 20, np.zeros(20, np.int32))
        params, _ = train_projection(desc, pairs, dim=4, hidden=8, steps=5, batch=16)
        mem = mem._replace(projection=params)
    got = with_self_novelty(mem, gap=1, k=2)
    x = scale_descriptors(mem.rows, "l2")
    x = np.asarray(project(mem.projection, x)) if learned else x
    s, r = _novelty_loop(x, mem.frame, mem.offsets, 2, 1)
    np.testing.assert_allclose(got.novelty, s, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got.reach, r, rtol=1e-5, atol=1e-5)
    assert (got.gap, got.novelty_k) == (1, 2)
    with pytest.raises(ValueError, match="no frame ids"):
        with_self_novelty(build_memory(desc, offsets, place, n), gap=1)


@pytest.mark.parametrize("k", [1, 2])
def test_knn_pairs_ties_keep_the_row_met_first(k):
    """Exact copies (integer-valued rows: exact float32 arithmetic) across and within chunks."""
    from placechange_jax.ops.novelty import knn_pairs

    rng = np.random.default_rng(19)
    base = rng.integers(0, 16, size=(6, 4)).astype(np.float32)
    memory = np.concatenate([base, base, base])  # row i == row i + 6 == row i + 12
    q = base[None, :3] + 0.0
    rows = rng.permutation(18)[None].astype(np.int32)
    got_d, got_i = (np.asarray(a) for a in knn_pairs(q, np.ones((1, 3), bool), memory, rows,
                                                     np.ones((1, 18), bool), k=k, m_chunk=4))  # fmt: skip
    want_d, want_i = _pairs_loop(q, np.ones((1, 3), bool), memory, rows, np.ones((1, 18), bool), k)
    np.testing.assert_array_equal(got_i, want_i)
    np.testing.assert_array_equal(got_d[..., 0], 0.0)


def test_k_above_every_scored_memory_is_refused_in_one_line():
    """anomaly.k=100000 was accepted (the query stage took 155 s instead of 5 s): k above the
    largest memory among the scored places is one ConfigError; above a smaller one, a warning."""
    from placechange_jax.errors import ConfigError
    from placechange_jax.ranking.score import check_k

    memory = PlaceMemory(np.zeros((7, 128), np.uint8), np.array([0, 2, 7]))
    check_k(Scorer("memory", k=5), memory, [1])  # place 1 keeps 5 rows: fine
    with pytest.raises(ConfigError, match=r"anomaly\.k=6.*5 rows"):
        check_k(Scorer("memory", k=6), memory, [1, 1])
    with pytest.raises(ConfigError, match=r"anomaly\.k=100000"):
        anomaly_scores(Scorer("memory", k=100000), np.zeros((1, 4, 128), np.float32), np.ones((1, 4), bool),
                       [0], memory=memory)  # fmt: skip
