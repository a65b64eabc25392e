"""Mutual-NN matching vs ``cv2.BFMatcher(crossCheck=True)``; farthest points vs NumPy brute force."""

from __future__ import annotations

import chex
import cv2
import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from placechange_jax.ops import farthest_points, matching, mutual_nn, mutual_nn_batch
from placechange_jax.ops.matching import sq_l2_distances

# ----------------------------------------------------------------------------- references


def _bf_matches(a, b, a_mask=None, b_mask=None) -> set[tuple[int, int]]:
    """OpenCV brute-force cross-checked matches, mapped back to unmasked row indices."""
    ia = np.arange(len(a)) if a_mask is None else np.flatnonzero(a_mask)
    ib = np.arange(len(b)) if b_mask is None else np.flatnonzero(b_mask)
    if len(ia) == 0 or len(ib) == 0:
        return set()
    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    ms = bf.match(np.ascontiguousarray(a[ia], np.float32), np.ascontiguousarray(b[ib], np.float32))
    return {(int(ia[m.queryIdx]), int(ib[m.trainIdx])) for m in ms}


def _np_mutual(a, b, a_mask=None, b_mask=None, ratio=None, symmetric=False) -> np.ndarray:
    """NumPy float64 brute-force mutual NN (argmin ties -> lowest index), optional ratio test
    (a→b side, and b→a too with ``symmetric``)."""
    d = cdist(np.asarray(a, np.float64), np.asarray(b, np.float64), "sqeuclidean")
    if a_mask is not None:
        d[~a_mask] = np.inf
    if b_mask is not None:
        d[:, ~b_mask] = np.inf
    out = np.full(len(a), -1)
    if not np.isfinite(d).any():
        return out
    ab, ba = d.argmin(1), d.argmin(0)
    for i, j in enumerate(ab):
        if np.isfinite(d[i, j]) and ba[j] == i:
            if ratio is not None:
                second = np.partition(d[i], 1)[1] if d.shape[1] > 1 else np.inf
                if not d[i, j] < ratio**2 * second:
                    continue
            if symmetric:
                second = np.partition(d[:, j], 1)[1] if d.shape[0] > 1 else np.inf
                if not d[i, j] < ratio**2 * second:
                    continue
            out[i] = j
    return out


def _as_set(idx) -> set[tuple[int, int]]:
    return {(i, int(j)) for i, j in enumerate(np.asarray(idx)) if j >= 0}


def _np_farthest(q, s, q_mask=None, s_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """(indices, squared distances) of the farthest valid point, float64 brute force."""
    d = cdist(np.asarray(q, np.float64), np.asarray(s, np.float64), "sqeuclidean")
    if s_mask is not None:
        d[:, ~s_mask] = -np.inf
    idx = d.argmax(1)
    if s_mask is not None and not s_mask.any():
        idx[:] = -1
    if q_mask is not None:
        idx[~q_mask] = -1
    return idx, d


def _sq_dist(q, s, idx) -> np.ndarray:
    q, s = np.asarray(q, np.float64), np.asarray(s, np.float64)
    return ((q - s[idx]) ** 2).sum(1)


# ----------------------------------------------------------------------------- pairwise


def test_sq_l2_distances_matches_cdist():
    rng = np.random.default_rng(0)
    a, b = rng.random((13, 9)).astype(np.float32), rng.random((11, 9)).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(sq_l2_distances(a, b)), cdist(a, b, "sqeuclidean"), atol=1e-5
    )
    au = rng.integers(0, 256, (7, 128)).astype(np.uint8)
    bu = rng.integers(0, 256, (5, 128)).astype(np.uint8)
    exact = cdist(au.astype(np.float64), bu.astype(np.float64), "sqeuclidean")
    np.testing.assert_array_equal(np.asarray(sq_l2_distances(au, bu)), exact)  # uint8: exact


# ----------------------------------------------------------------------------- mutual NN


@pytest.mark.parametrize("n,m,d", [(1, 1, 2), (5, 7, 4), (64, 50, 16), (300, 280, 128)])
@pytest.mark.parametrize("masked", [False, True])
def test_mutual_nn_matches_bfmatcher(n, m, d, masked):
    rng = np.random.default_rng(n + m + d)
    a = rng.random((n, d)).astype(np.float32)
    b = rng.random((m, d)).astype(np.float32)
    am = bm = None
    if masked:
        am, bm = rng.random(n) < 0.8, rng.random(m) < 0.7
        am[0] = bm[0] = True
    got = mutual_nn(a, b, am, bm)
    assert got.dtype == jnp.int32 and got.shape == (n,)
    assert _as_set(got) == _bf_matches(a, b, am, bm)


def test_mutual_nn_uint8_sift_like_frames():
    """Successive 'frames': b is a noisy permutation of a plus fresh rows; uint8 -> exact f32."""
    rng = np.random.default_rng(1)
    a = rng.integers(0, 120, (400, 128))
    b = np.clip(a[rng.permutation(400)] + rng.integers(-6, 7, (400, 128)), 0, 255)
    b[:100] = rng.integers(0, 120, (100, 128))
    a, b = a.astype(np.uint8), b.astype(np.uint8)
    got = mutual_nn(a, b)
    assert _as_set(got) == _bf_matches(a, b)
    np.testing.assert_array_equal(np.asarray(got), _np_mutual(a, b))
    assert (np.asarray(got) >= 0).sum() >= 250  # the permuted rows are found


@pytest.mark.parametrize("tile", [1, 3, 16, 1000])
def test_mutual_nn_tile_size_does_not_change_result(tile):
    rng = np.random.default_rng(2)
    a, b = rng.random((37, 8)).astype(np.float32), rng.random((29, 8)).astype(np.float32)
    am = rng.random(37) < 0.8
    np.testing.assert_array_equal(
        np.asarray(mutual_nn(a, b, am, None, tile=tile)), _np_mutual(a, b, am)
    )


def test_mutual_nn_ties_go_to_lowest_index():
    rng = np.random.default_rng(3)
    b = rng.integers(0, 200, (8, 16)).astype(np.uint8)
    b[5] = b[2]  # exactly duplicated rows of b: a[0]'s nn is b[2] (= b[5])
    a = np.stack([b[2], b[7], b[7]]).astype(np.uint8)  # a[1] == a[2]: b[7] picks a[1]
    a[0, 0] = min(int(a[0, 0]) + 1, 255)
    got = np.asarray(mutual_nn(a, b)).tolist()
    assert got == [2, 7, -1]
    assert got == _np_mutual(a, b).tolist()
    for tile in (1, 2):  # duplicates split over tiles: earlier tile keeps the tie
        assert np.asarray(mutual_nn(a, b, tile=tile)).tolist() == [2, 7, -1]


def test_mutual_nn_masked_rows_never_win_and_all_masked():
    rng = np.random.default_rng(4)
    a, b = rng.random((6, 5)).astype(np.float32), rng.random((7, 5)).astype(np.float32)
    b[3] = a[0]  # perfect match, but masked
    bm = np.ones(7, bool)
    bm[3] = False
    got = np.asarray(mutual_nn(a, b, None, bm))
    assert 3 not in got.tolist()
    np.testing.assert_array_equal(got, _np_mutual(a, b, None, bm))
    assert np.asarray(mutual_nn(a, b, np.zeros(6, bool), None)).tolist() == [-1] * 6
    assert np.asarray(mutual_nn(a, b, None, np.zeros(7, bool))).tolist() == [-1] * 6
    am = np.ones(6, bool)
    am[2] = False
    assert np.asarray(mutual_nn(a, b, am, None))[2] == -1


@pytest.mark.parametrize("ratio", [0.6, 0.8, 1.0])
def test_mutual_nn_ratio_test(ratio):
    rng = np.random.default_rng(5)
    a = rng.random((80, 12)).astype(np.float32)
    b = np.concatenate([a[:40] + 0.05 * rng.random((40, 12)), rng.random((50, 12))]).astype(
        np.float32
    )
    got = np.asarray(mutual_nn(a, b, ratio=ratio))
    np.testing.assert_array_equal(got, _np_mutual(a, b, ratio=ratio))
    plain = np.asarray(mutual_nn(a, b))
    assert set(_as_set(got)) <= set(_as_set(plain))
    if ratio < 1.0:
        assert len(_as_set(got)) < len(_as_set(plain))
    with pytest.raises(ValueError, match="ratio"):
        mutual_nn(a, b, ratio=1.5)


@pytest.mark.parametrize("ratio,tile", [(0.6, 512), (0.8, 1), (0.8, 7), (0.8, 512), (1.0, 7)])
def test_mutual_nn_symmetric_ratio_test(ratio, tile):
    """Lowe's test on both sides: the b→a second-nearest is tracked across tiles."""
    rng = np.random.default_rng(15)
    a = rng.random((60, 10)).astype(np.float32)
    b = np.concatenate([a[:30] + 0.05 * rng.random((30, 10)), rng.random((40, 10))])
    # a[30+k] mirrors a[k] about b[k] at 1.1x the distance: b[k]'s two nearest rows of a are
    # a[k] and a[30+k] (ratio 0.91), while a[k]'s second-nearest b is far: only b→a rejects.
    a[30:40] = b[:10] + 1.1 * (b[:10] - a[:10])
    b = b.astype(np.float32)
    am = rng.random(60) < 0.9
    got = np.asarray(mutual_nn(a, b, am, None, ratio=ratio, symmetric=True, tile=tile))
    np.testing.assert_array_equal(got, _np_mutual(a, b, am, None, ratio=ratio, symmetric=True))
    one_sided = np.asarray(mutual_nn(a, b, am, None, ratio=ratio, tile=tile))
    assert _as_set(got) <= _as_set(one_sided)
    if ratio == 0.8:
        assert 0 < len(_as_set(got)) < len(_as_set(one_sided))
    with pytest.raises(ValueError, match="symmetric"):
        mutual_nn(a, b, symmetric=True)


@pytest.mark.parametrize("n,m", [(1, 1), (1, 5), (5, 1), (2, 2)])
def test_mutual_nn_symmetric_ratio_tiny_frames(n, m):
    """A frame with a single (valid) feature has no second neighbour: its side passes."""
    rng = np.random.default_rng(n * 10 + m)
    a = rng.integers(0, 256, (n, 128)).astype(np.uint8)
    b = rng.integers(0, 256, (m, 128)).astype(np.uint8)
    b[0] = a[0]
    for bm in (None, np.arange(m) == 0):
        got = np.asarray(mutual_nn(a, b, None, bm, ratio=0.8, symmetric=True))
        np.testing.assert_array_equal(got, _np_mutual(a, b, None, bm, ratio=0.8, symmetric=True))
    assert np.asarray(mutual_nn(a, b, None, np.arange(m) == 0, ratio=0.8, symmetric=True))[0] == 0


@pytest.mark.parametrize("bsz", [1, 2, 4])
def test_mutual_nn_batch_matches_loop(bsz):
    rng = np.random.default_rng(6)
    nb, n, m, d = 5, 20, 17, 8
    a = rng.random((nb, n, d)).astype(np.float32)
    b = rng.random((nb, m, d)).astype(np.float32)
    am, bm = rng.random((nb, n)) < 0.8, rng.random((nb, m)) < 0.8
    am[3] = False  # one pair with an empty first frame
    got = np.asarray(mutual_nn_batch(a, b, am, bm, batch_size=bsz))
    assert got.shape == (nb, n) and got.dtype == np.int32
    for i in range(nb):
        assert _as_set(got[i]) == _bf_matches(a[i], b[i], am[i], bm[i])
    assert (got[3] == -1).all()


def test_mutual_nn_float64_variant():
    rng = np.random.default_rng(7)
    a, b = rng.random((40, 6)), rng.random((35, 6))
    with jax.enable_x64(True):
        got = np.asarray(mutual_nn(jnp.asarray(a, jnp.float64), jnp.asarray(b, jnp.float64)))
    np.testing.assert_array_equal(got, _np_mutual(a, b))


def test_mutual_nn_bfloat16_by_relative_error():
    rng = np.random.default_rng(8)
    a = rng.random((60, 32)).astype(ml_dtypes.bfloat16)
    b = rng.random((70, 32)).astype(ml_dtypes.bfloat16)
    got = np.asarray(mutual_nn(jnp.asarray(a), jnp.asarray(b)))
    af, bf = a.astype(np.float64), b.astype(np.float64)
    d = cdist(af, bf, "sqeuclidean")
    hit = got >= 0
    assert hit.sum() > 5
    # every returned match is a nearest neighbour up to float32 rounding of the bf16 values
    rel = (d[hit, got[hit]] - d[hit].min(1)) / d[hit].min(1)
    assert rel.max() < 1e-5
    ref = _np_mutual(af, bf)
    assert (got == ref).mean() >= 0.95


def test_mutual_nn_compiles_once_per_shape():
    chex.clear_trace_counter()
    f = jax.jit(chex.assert_max_traces(matching._mutual_nn_batch, n=1), static_argnames=("ratio",))
    rng = np.random.default_rng(9)
    a, b = rng.random((2, 9, 4)).astype(np.float32), rng.random((2, 8, 4)).astype(np.float32)
    m1, m2 = np.ones((2, 9), bool), np.ones((2, 8), bool)
    r1 = np.asarray(f(a, b, m1, m2))
    r2 = np.asarray(f(a * 2.0, b, ~m1, m2))  # same shapes, new values: no retrace
    assert _as_set(r1[0]) == _bf_matches(a[0], b[0])
    assert (r2 == -1).all()
    with pytest.raises(AssertionError):
        f(a[:, :5], b, m1[:, :5], m2)


def test_mutual_nn_bad_input():
    with pytest.raises(ValueError, match="last dim"):
        mutual_nn(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="a_mask"):
        mutual_nn(np.zeros((3, 4)), np.zeros((3, 4)), np.ones(2, bool))
    with pytest.raises(ValueError, match="batch size"):
        mutual_nn_batch(np.zeros((2, 3, 4)), np.zeros((3, 3, 4)))


# ----------------------------------------------------------------------------- tracks


def _np_track_lengths(nxt: np.ndarray) -> np.ndarray:
    """Plain loop: follow each chain from its head, give every row its chain's length."""
    prev = np.full(len(nxt), -1)
    for r, q in enumerate(nxt):
        if q >= 0:
            prev[q] = r
    out = np.zeros(len(nxt), int)
    for head in np.flatnonzero(prev < 0):
        chain = [head]
        while nxt[chain[-1]] >= 0:
            chain.append(nxt[chain[-1]])
        out[chain] = len(chain)
    return out


def _random_chains(n_rows: int, n_chains: int, rng) -> np.ndarray:
    """One-to-one successor links: random disjoint chains over a permutation of the rows."""
    order = rng.permutation(n_rows)
    cuts = np.sort(rng.choice(np.arange(1, n_rows), n_chains - 1, replace=False))
    nxt = np.full(n_rows, -1)
    for chain in np.split(order, cuts):
        nxt[chain[:-1]] = chain[1:]
    return nxt


@pytest.mark.parametrize("cap", [1, 2, 3, 5, 40])
def test_track_lengths_match_loop(cap):
    rng = np.random.default_rng(cap)
    nxt = _random_chains(200, 60, rng)
    ref = _np_track_lengths(nxt)
    assert ref.max() > 5 and (ref == 1).any()  # the fixture has long chains and lone rows
    got = np.asarray(matching.track_lengths(jnp.asarray(nxt, jnp.int32), cap=cap))
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, np.minimum(ref, cap))


def test_track_lengths_edge_cases():
    empty = np.asarray(matching.track_lengths(jnp.zeros((0,), jnp.int32), cap=3))
    assert empty.shape == (0,)
    lone = np.asarray(matching.track_lengths(jnp.full((4,), -1, jnp.int32), cap=3))
    assert lone.tolist() == [1, 1, 1, 1]
    two = np.asarray(matching.track_lengths(jnp.asarray([1, -1, -1], jnp.int32), cap=3))
    assert two.tolist() == [2, 2, 1]
    with pytest.raises(ValueError, match="cap"):
        matching.track_lengths(jnp.zeros((3,), jnp.int32), cap=0)
    with pytest.raises(ValueError, match="1 dim"):
        matching.track_lengths(jnp.zeros((3, 2), jnp.int32), cap=3)


# ----------------------------------------------------------------------------- farthest points


@pytest.mark.parametrize("n,m,d", [(1, 1, 3), (9, 13, 5), (70, 300, 32), (130, 520, 128)])
@pytest.mark.parametrize("masked", [False, True])
def test_farthest_points_matches_numpy(n, m, d, masked):
    rng = np.random.default_rng(n + m)
    q, s = (
        rng.standard_normal((n, d)).astype(np.float32),
        rng.standard_normal((m, d)).astype(np.float32),
    )
    qm = sm = None
    if masked:
        qm, sm = rng.random(n) < 0.8, rng.random(m) < 0.7
        qm[0] = sm[0] = True
    got = np.asarray(farthest_points(q, s, qm, sm, q_chunk=16, s_chunk=32))
    want, _ = _np_farthest(q, s, qm, sm)
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, want)
    got_default = np.asarray(farthest_points(q, s, qm, sm))
    np.testing.assert_array_equal(got_default, want)


@pytest.mark.parametrize("q_chunk,s_chunk,refine", [(1, 1, 1), (3, 4, 2), (8, 7, 3), (64, 100, 64)])
def test_farthest_points_chunking_does_not_change_result(q_chunk, s_chunk, refine):
    rng = np.random.default_rng(10)
    q, s = rng.random((19, 6)).astype(np.float32), rng.random((45, 6)).astype(np.float32)
    sm = rng.random(45) < 0.6
    got = farthest_points(q, s, None, sm, q_chunk=q_chunk, s_chunk=s_chunk, refine_batch=refine)
    np.testing.assert_array_equal(np.asarray(got), _np_farthest(q, s, None, sm)[0])


def test_farthest_points_ties_go_to_lowest_index():
    q = np.zeros((2, 3), np.float32)
    s = np.array([[1, 0, 0], [0, 3, 0], [0, 0, 1], [3, 0, 0], [0, 3, 0]], np.float32)
    for s_chunk in (1, 2, 3, 5):  # ties within a chunk and across chunks
        assert np.asarray(farthest_points(q, s, s_chunk=s_chunk)).tolist() == [1, 1]
    sm = np.array([1, 0, 1, 1, 1], bool)  # masking the first tie hands the win to the next one
    assert np.asarray(farthest_points(q, s, None, sm, s_chunk=2)).tolist() == [3, 3]


def test_farthest_points_masks_and_all_masked():
    rng = np.random.default_rng(11)
    q, s = rng.random((5, 4)).astype(np.float32), rng.random((6, 4)).astype(np.float32)
    s[2] = 100.0  # farthest for everyone, but masked
    sm = np.ones(6, bool)
    sm[2] = False
    got = np.asarray(farthest_points(q, s, None, sm))
    assert 2 not in got.tolist() and (got >= 0).all()
    assert np.asarray(farthest_points(q, s)).tolist() == [2] * 5
    assert np.asarray(farthest_points(q, s, None, np.zeros(6, bool))).tolist() == [-1] * 5
    qm = np.array([1, 0, 1, 0, 1], bool)
    assert np.asarray(farthest_points(q, s, qm, None)).tolist() == [2, -1, 2, -1, 2]


def test_farthest_points_float64_and_bfloat16():
    rng = np.random.default_rng(12)
    q, s = rng.standard_normal((40, 16)), rng.standard_normal((90, 16))
    want, d = _np_farthest(q, s)
    with jax.enable_x64(True):
        got = np.asarray(farthest_points(jnp.asarray(q, jnp.float64), jnp.asarray(s, jnp.float64)))
    np.testing.assert_array_equal(got, want)
    qb, sb = q.astype(ml_dtypes.bfloat16), s.astype(ml_dtypes.bfloat16)
    got_b = np.asarray(farthest_points(jnp.asarray(qb), jnp.asarray(sb)))
    qf, sf = qb.astype(np.float64), sb.astype(np.float64)
    best = _np_farthest(qf, sf)[1].max(1)
    assert np.max(np.abs(_sq_dist(qf, sf, got_b) - best) / best) < 1e-5
    # against the unrounded data the chosen points are far up to bf16 rounding
    assert np.max(np.abs(_sq_dist(q, s, got_b) - d.max(1)) / d.max(1)) < 2e-2


def test_farthest_points_uint8_descriptors():
    rng = np.random.default_rng(13)
    q = rng.integers(0, 256, (30, 128)).astype(np.uint8)
    s = rng.integers(0, 256, (200, 128)).astype(np.uint8)
    got = np.asarray(farthest_points(q, s, s_chunk=64))
    want, d = _np_farthest(q, s)
    np.testing.assert_array_equal(_sq_dist(q, s, got), d.max(1))  # exact in float32
    np.testing.assert_array_equal(got, want)


def test_farthest_points_compiles_once_per_shape():
    chex.clear_trace_counter()
    f = jax.jit(
        chex.assert_max_traces(matching._farthest_points, n=1), static_argnames=("s_chunk",)
    )
    rng = np.random.default_rng(14)
    q, s = rng.random((7, 3)).astype(np.float32), rng.random((11, 3)).astype(np.float32)
    qm, sm = np.ones(7, bool), np.ones(11, bool)
    a = np.asarray(f(q, s, qm, sm, s_chunk=4))
    b = np.asarray(f(q + 5.0, s, qm, ~sm, s_chunk=4))  # same shapes: no retrace
    np.testing.assert_array_equal(a, _np_farthest(q, s)[0])
    assert (b == -1).all()
    with pytest.raises(AssertionError):
        f(q[:4], s, qm[:4], sm, s_chunk=4)


def test_farthest_points_bad_input():
    with pytest.raises(ValueError, match="last dim"):
        farthest_points(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="s_mask"):
        farthest_points(np.zeros((3, 4)), np.zeros((5, 4)), None, np.ones(4, bool))


def _duplicated_candidates(seed: int, m: int = 2000, n: int = 600, d: int = 128):
    """RootSIFT-like unit rows where a few far rows are copied to many later positions."""
    rng = np.random.default_rng(seed)
    s = np.sqrt(rng.integers(0, 60, (m, d)).astype(np.float32))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    q = np.sqrt(rng.integers(0, 60, (n, d)).astype(np.float32))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    far = rng.choice(m, 20, replace=False)
    s[far] *= -3.0  # far from every query: most queries' farthest point is one of these
    for a in far:
        s[rng.choice(m, 15, replace=False)] = s[a]  # copies land before and after, any chunk
    return q, s


@pytest.mark.parametrize(  # (50, 13, 8) gave the later copy before the first-copy map
    "q_chunk,s_chunk,refine,masked",
    [(4096, 256, 128, False), (50, 13, 8, False), (50, 13, 8, True), (16, 7, 3, True)],
)
def test_farthest_points_duplicated_rows_go_to_the_first_copy(q_chunk, s_chunk, refine, masked):
    q, s = _duplicated_candidates(seed=1)
    sm = None
    if masked:  # masking a first copy hands the win to the next valid copy
        sm = np.random.default_rng(1).random(len(s)) < 0.8
    got = np.asarray(
        farthest_points(q, s, None, sm, q_chunk=q_chunk, s_chunk=s_chunk, refine_batch=refine)
    )
    want, d = _np_farthest(q, s, None, sm)  # float64 brute force: exact ties -> lowest index
    np.testing.assert_allclose(_sq_dist(q, s, got), d.max(1), rtol=1e-6)
    np.testing.assert_array_equal(got, want)


def test_first_copies_matches_numpy_unique():
    rng = np.random.default_rng(15)
    s = rng.integers(0, 3, (300, 4)).astype(np.float32)  # many duplicated rows
    s[5] = -0.0 * s[5]  # -0.0 and +0.0 rows are the same point
    s[7] = 0.0
    valid = rng.random(300) < 0.7
    got = np.asarray(matching._first_copies(jnp.asarray(s), jnp.asarray(valid)))
    want = np.array([np.flatnonzero((s == row).all(1) & valid)[0] for row in s[valid]])
    np.testing.assert_array_equal(got[valid], want)  # plain loop: lowest valid equal row
    with jax.enable_x64(True):
        got64 = matching._first_copies(jnp.asarray(s, jnp.float64), jnp.asarray(valid))
    np.testing.assert_array_equal(np.asarray(got64)[valid], want)
