"""Place-memory kernels vs plain references: k-NN distances (NumPy float64, scikit-learn) and
greedy k-centre (a plain NumPy loop), padding, dtypes, chunking, ties and compile-once."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest
from scipy.spatial.distance import cdist
from sklearn.neighbors import NearestNeighbors

from placechange_jax.ops import kcenter, kcenter_batch, knn_distances, memory

# ----------------------------------------------------------------------------- references


def _np_knn(q, q_mask, mem, rows, rows_mask, k) -> np.ndarray:
    """(Q, F) mean of the k smallest float64 distances over each query's valid rows."""
    out = np.zeros(q.shape[:2])
    for i in range(q.shape[0]):
        cand = np.asarray(mem, np.float64)[rows[i][rows_mask[i]]]
        if len(cand) == 0:
            out[i] = np.where(q_mask[i], np.inf, 0.0)
            continue
        d = np.sqrt(cdist(np.asarray(q[i], np.float64), cand, "sqeuclidean"))  # (F, M_i)
        mean = np.sort(d, axis=1)[:, :k].mean(1)
        out[i] = np.where(q_mask[i], mean, 0.0)
    return out


def _np_kcenter(x, mask, n_select) -> np.ndarray:
    """Greedy farthest-point selection in float64: argmax ties -> lowest index, chosen rows out."""
    x = np.asarray(x, np.float64)
    valid = np.flatnonzero(mask)
    mind = np.where(mask, np.inf, -np.inf)
    out = np.full(n_select, -1)
    for i in range(min(n_select, len(valid))):
        c = valid[0] if i == 0 else int(np.argmax(mind))
        out[i] = c
        mind = np.minimum(mind, ((x - x[c]) ** 2).sum(1))
        mind[c] = -np.inf
    return out


def _inputs(rng, n_q=4, f=37, d=16, r=300, m=90, dtype=np.float32, q_valid=0.8, r_valid=0.7):
    """Random queries, one shared memory, per-query row lists with padding masks."""
    if dtype == np.uint8:
        mem = rng.integers(0, 256, (r, d)).astype(np.uint8)
        q = rng.integers(0, 256, (n_q, f, d)).astype(np.float32)  # integer-valued: exact
    else:
        mem = rng.standard_normal((r, d)).astype(dtype)
        q = rng.standard_normal((n_q, f, d)).astype(np.float32)
    q_mask = rng.random((n_q, f)) < q_valid
    rows = rng.integers(0, r, (n_q, m)).astype(np.int32)
    rows_mask = rng.random((n_q, m)) < r_valid
    rows[~rows_mask] = -1  # padding may hold anything
    return q, q_mask, mem, rows, rows_mask


# ----------------------------------------------------------------------------- k-NN distances


@pytest.mark.parametrize("k", [1, 3])
@pytest.mark.parametrize("m_chunk", [1, 25, 1024])
def test_knn_distances_match_numpy(k, m_chunk):
    """Any chunking (25 does not divide M = 90, 1024 > M) gives the float64 reference."""
    q, q_mask, mem, rows, rows_mask = _inputs(np.random.default_rng(k * 100 + m_chunk))
    got = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, k=k, m_chunk=m_chunk))
    want = _np_knn(q, q_mask, mem, rows, rows_mask, k)
    assert got.dtype == np.float32 and got.shape == q.shape[:2]
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
    assert (got[~q_mask] == 0).all()


@pytest.mark.parametrize("dtype", [np.float16, np.uint8])
@pytest.mark.parametrize("k", [1, 3])
def test_knn_distances_memory_dtypes(dtype, k):
    """float16 and uint8 memories are cast per chunk; uint8 with integer queries is exact."""
    q, q_mask, mem, rows, rows_mask = _inputs(np.random.default_rng(7 + k), dtype=dtype)
    got = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, k=k, m_chunk=32))
    want = _np_knn(q, q_mask, mem, rows, rows_mask, k)
    np.testing.assert_allclose(got, want, rtol=1e-6 if dtype == np.uint8 else 2e-5, atol=2e-5)


def test_knn_distances_fewer_valid_rows_than_k():
    """2 valid rows and k = 3: the mean over those two; no valid row: +inf; padding: 0."""
    rng = np.random.default_rng(3)
    q, q_mask, mem, rows, rows_mask = _inputs(rng, n_q=3, m=10)
    rows_mask[0] = False
    rows_mask[0, [2, 7]] = True
    rows_mask[1] = False
    got = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, k=3, m_chunk=4))
    want = _np_knn(q, q_mask, mem, rows, rows_mask, 3)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
    assert np.isinf(got[1][q_mask[1]]).all() and (got[1][~q_mask[1]] == 0).all()
    two = np.sqrt(cdist(q[0], mem[rows[0, [2, 7]]].astype(np.float64), "sqeuclidean")).mean(1)
    np.testing.assert_allclose(got[0][q_mask[0]], two[q_mask[0]], rtol=2e-5)


def test_knn_distances_match_sklearn():
    """k = 3 against ``NearestNeighbors.kneighbors`` on each query's own memory."""
    rng = np.random.default_rng(5)
    q, q_mask, mem, rows, rows_mask = _inputs(rng, n_q=2, f=40, d=32, r=500, m=200, q_valid=1.0)
    rows_mask[:] = True
    rows[0], rows[1] = np.arange(200), np.arange(300, 500)  # two distinct places
    got = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, k=3, m_chunk=64))
    for i in range(2):
        nn = NearestNeighbors(n_neighbors=3, algorithm="brute").fit(mem[rows[i]].astype(np.float64))
        dist, _ = nn.kneighbors(q[i].astype(np.float64))
        np.testing.assert_allclose(got[i], dist.mean(1), rtol=2e-5, atol=2e-5)


def test_knn_distances_near_duplicates_clamped():
    """A query equal to a memory row gives 0 (clamped, never NaN) for k = 1."""
    rng = np.random.default_rng(6)
    mem = rng.random((20, 24)).astype(np.float32)
    q = mem[None, [3, 11, 19]]  # (1, 3, 24)
    got = np.asarray(
        knn_distances(q, np.ones((1, 3), bool), mem, np.arange(20)[None], np.ones((1, 20), bool))
    )
    assert np.isfinite(got).all() and (got < 1e-3).all()


def test_knn_distances_empty_and_batched():
    """No memory rows at all -> +inf on valid features; lax.map batch_size changes nothing."""
    q, q_mask, mem, rows, rows_mask = _inputs(np.random.default_rng(8), n_q=5)
    empty = np.asarray(knn_distances(q, q_mask, mem, rows[:, :0], rows_mask[:, :0]))
    assert np.isinf(empty[q_mask]).all() and (empty[~q_mask] == 0).all()
    one = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, m_chunk=16))
    three = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, m_chunk=16, batch_size=3))
    np.testing.assert_allclose(one, three, rtol=1e-6)


def test_knn_distances_compiles_once():
    f = jax.jit(
        chex.assert_max_traces(memory._knn_distances, n=1), static_argnames=("k", "m_chunk")
    )
    rng = np.random.default_rng(9)
    q, q_mask, mem, rows, rows_mask = _inputs(rng, n_q=2, f=9, r=40, m=12)
    a = np.asarray(f(q, q_mask, mem, rows, rows_mask, k=3, m_chunk=5))
    rows2, mask2 = rows[::-1].copy(), rows_mask[::-1].copy()
    b = np.asarray(f(q + 1.0, ~q_mask, mem, rows2, mask2, k=3, m_chunk=5))  # no retrace
    np.testing.assert_allclose(a, _np_knn(q, q_mask, mem, rows, rows_mask, 3), rtol=2e-5)
    np.testing.assert_allclose(b, _np_knn(q + 1.0, ~q_mask, mem, rows2, mask2, 3), rtol=2e-5)
    with pytest.raises(AssertionError):
        f(q[:, :5], q_mask[:, :5], mem, rows, rows_mask, k=3, m_chunk=5)


def test_knn_distances_bad_input():
    q, q_mask, mem, rows, rows_mask = _inputs(np.random.default_rng(10), n_q=2, m=6)
    with pytest.raises(ValueError, match="q must have 3 dims"):
        knn_distances(q[0], q_mask, mem, rows, rows_mask)
    with pytest.raises(ValueError, match="q_mask"):
        knn_distances(q, q_mask[:, :3], mem, rows, rows_mask)
    with pytest.raises(ValueError, match="feature dim"):
        knn_distances(q, q_mask, mem[:, :5], rows, rows_mask)
    with pytest.raises(ValueError, match="rows_mask"):
        knn_distances(q, q_mask, mem, rows, rows_mask[:, :2])
    with pytest.raises(ValueError, match="rows must be an integer"):
        knn_distances(q, q_mask, mem, rows.astype(np.float32), rows_mask)
    with pytest.raises(ValueError, match="k must be"):
        knn_distances(q, q_mask, mem, rows, rows_mask, k=0)
    with pytest.raises(ValueError, match="m_chunk"):
        knn_distances(q, q_mask, mem, rows, rows_mask, m_chunk=0)


# ----------------------------------------------------------------------------- k-centre


@pytest.mark.parametrize("kind", ["uint8", "float"])
def test_kcenter_matches_numpy_greedy(kind):
    """uint8-valued rows (exact distances) and float rows with padding vs the plain loop."""
    rng = np.random.default_rng(11)
    if kind == "uint8":
        x = rng.integers(0, 256, (257, 32)).astype(np.uint8)
    else:
        x = rng.standard_normal((257, 8)).astype(np.float32)
    mask = rng.random(257) < 0.85
    mask[:3] = False  # the first centre is the lowest *valid* index
    got = np.asarray(kcenter(x, mask, 40))
    np.testing.assert_array_equal(got, _np_kcenter(x, mask, 40))
    assert got[0] == 3 and got.dtype == np.int32


def test_kcenter_exact_ties_go_to_lowest_index():
    """Duplicated rows: the lowest copy wins, and a chosen row's copies come only at the end."""
    rng = np.random.default_rng(12)
    base = rng.standard_normal((12, 5)).astype(np.float32) * 3.0
    x = np.concatenate([base, base[::-1], base[[4]], base])  # every row duplicated, row 4 x4
    mask = np.ones(len(x), bool)
    got = np.asarray(kcenter(x, mask, len(x)))
    np.testing.assert_array_equal(got, _np_kcenter(x, mask, len(x)))
    assert sorted(got[:12]) == list(range(12))  # the 12 distinct rows first, by their lowest copy
    assert sorted(got) == list(range(len(x)))  # then every copy once, never a row twice
    # Integer data: two rows tied at the same distance from the first centre.
    y = np.array([[0, 0], [3, 4], [4, 3], [5, 0], [1, 1]], np.float32)
    np.testing.assert_array_equal(np.asarray(kcenter(y, np.ones(5, bool), 3)), [0, 1, 3])


def test_kcenter_minus_one_slots():
    x = np.random.default_rng(13).standard_normal((10, 4)).astype(np.float32)
    mask = np.zeros(10, bool)
    mask[[2, 5, 6, 9]] = True
    got = np.asarray(kcenter(x, mask, 7))
    assert (got[4:] == -1).all() and sorted(got[:4]) == [2, 5, 6, 9] and got[0] == 2
    assert (np.asarray(kcenter(x, np.zeros(10, bool), 3)) == -1).all()
    assert np.asarray(kcenter(x, mask, 0)).shape == (0,)


def test_kcenter_batch_counts_and_compiles_once():
    """Every place at once: each place its own count (−1 beyond it, or beyond its valid rows)."""
    rng = np.random.default_rng(14)
    x = rng.integers(0, 50, (4, 60, 6)).astype(np.float32)
    mask = rng.random((4, 60)) < 0.8
    mask[3, 5:] = False  # 5 valid rows, count 8: 3 slots −1
    counts = np.array([10, 3, 0, 8], np.int32)
    f = jax.jit(chex.assert_max_traces(memory._kcenter_batch, n=1), static_argnames=("n_select",))
    got = np.asarray(f(x, mask, counts, n_select=10))
    for p in range(4):
        want = _np_kcenter(x[p], mask[p], 10)
        want[counts[p] :] = -1
        np.testing.assert_array_equal(got[p], want)
    again = np.asarray(f(x[::-1], mask, counts, n_select=10))  # same shapes: no retrace
    assert again.shape == (4, 10)
    with pytest.raises(AssertionError):
        f(x[:, :30], mask[:, :30], counts, n_select=10)


@pytest.mark.parametrize("k", [1, pytest.param(3, marks=pytest.mark.slow)])
def test_knn_padding_is_skipped_without_changing_a_distance(k):
    """A batch padded far beyond its queries (features to 1,300, rows to 5,000 of which
    ~1,500 valid, holes inside both) gives each query what it gets alone on its own valid rows
    and features, and the float64 reference's distances: queries that end inside the first
    1,024-feature block, exactly at its end, and past it (a whole block, then tail blocks)."""
    rng = np.random.default_rng(310)
    n_q, f, m, d = 5, 1300, 5000, 16
    mem = rng.standard_normal((4000, d)).astype(np.float32)
    q = rng.standard_normal((n_q, f, d)).astype(np.float32)
    nf, nm = np.array([640, 1, 520, 1024, 1290]), np.array([1500, 2100, 700, 900, 1200])
    q_mask = (np.arange(f)[None] < nf[:, None]) & (rng.random((n_q, f)) < 0.9)
    q_mask[np.arange(n_q), nf - 1] = True  # each query's last feature where nf says
    rows = rng.integers(0, 4000, (n_q, m)).astype(np.int32)
    rows_mask = (np.arange(m)[None] < nm[:, None]) & (rng.random((n_q, m)) < 0.9)
    got = np.asarray(knn_distances(q, q_mask, mem, rows, rows_mask, k=k, m_chunk=256))
    np.testing.assert_allclose(
        got, _np_knn(q, q_mask, mem, rows, rows_mask, k), rtol=2e-5, atol=2e-5
    )
    for i in range(n_q):
        fi, mi = q_mask[i].nonzero()[0], rows_mask[i].nonzero()[0]
        alone = knn_distances(q[i : i + 1, fi], q_mask[i : i + 1, fi], mem, rows[i : i + 1, mi],
                              rows_mask[i : i + 1, mi], k=k, m_chunk=256)  # fmt: skip
        np.testing.assert_allclose(got[i, fi], np.asarray(alone)[0], rtol=1e-6)
        assert (got[i, ~q_mask[i]] == 0).all()


def _vmapped_full_loop(x, mask, counts, n_select):
    """The batch as it was before issue 31: ``vmap`` over places of a ``fori_loop`` that always
    runs ``n_select`` steps (the selection the faster kernel must reproduce bit for bit)."""
    from placechange_jax.ops.matching import _first_copies, _first_extreme

    def one(xp, mp, cp):
        n = xp.shape[0]
        nx = (xp * xp).sum(1)
        first = _first_copies(xp, mp)
        iota = jax.numpy.arange(n, dtype=np.int32)
        start = jax.numpy.minimum(jax.numpy.min(jax.numpy.where(mp, iota, n)), n - 1)

        def add(c, mind):
            d = nx + nx[c] - 2.0 * (xp @ xp[c])
            d = jax.numpy.where(first == first[c], 0.0, jax.numpy.maximum(d, 0.0))
            return jax.numpy.minimum(mind, d).at[c].set(-np.inf)

        def body(i, carry):
            mind, idx = carry
            best, w = _first_extreme(mind, 0, "max")
            w = jax.numpy.where(best > 0, first[w], w).astype(np.int32)
            return add(w, mind), idx.at[i].set(w)

        mind0 = jax.numpy.where(mp, np.inf, -np.inf).astype(np.float32)
        idx0 = jax.numpy.zeros((n_select,), np.int32).at[0].set(start)
        _, idx = jax.lax.fori_loop(1, n_select, body, (add(start, mind0), idx0))
        limit = jax.numpy.minimum(mp.sum(), cp)
        return jax.numpy.where(jax.numpy.arange(n_select) < limit, idx, -1)

    return np.asarray(jax.jit(jax.vmap(one))(x, mask, counts))


def test_kcenter_batch_selects_what_the_full_vmapped_loop_selected():
    """Float rows (rounding inside the matmul matters) with copies, padding and uneven counts:
    the per-place loop that stops at each place's count picks the full loop's rows exactly."""
    rng = np.random.default_rng(31)
    base = rng.integers(0, 120, (16, 128))
    u8 = np.clip(base[rng.integers(0, 16, (5, 700))] + rng.integers(-20, 21, (5, 700, 128)), 0, 255)
    u8[:, 7] = u8[:, 2]  # exact copies of a row
    x = u8.astype(np.float32) / np.linalg.norm(u8, axis=-1, keepdims=True).astype(np.float32)
    x = x @ (rng.standard_normal((128, 32)) / np.sqrt(32)).astype(np.float32)
    mask = np.arange(700)[None, :] < np.array([700, 650, 300, 10, 0])[:, None]
    counts = np.array([128, 65, 30, 128, 5], np.int32)
    got = np.asarray(kcenter_batch(x, mask, counts, 128))
    np.testing.assert_array_equal(got, _vmapped_full_loop(x, mask, counts, 128))
    assert (got[3, 10:] == -1).all() and (got[4] == -1).all() and (got[2, 30:] == -1).all()


def test_kcenter_bad_input():
    x, mask = np.zeros((5, 3), np.float32), np.ones(5, bool)
    with pytest.raises(ValueError, match="x must have 2 dims"):
        kcenter(x[0], mask, 2)
    with pytest.raises(ValueError, match="mask"):
        kcenter(x, mask[:3], 2)
    with pytest.raises(ValueError, match="n_select"):
        kcenter(x, mask, -1)
    with pytest.raises(ValueError, match="counts"):
        kcenter_batch(x[None], mask[None], np.array([1.0]), 2)
    with pytest.raises(ValueError, match="counts"):
        kcenter_batch(x[None], mask[None], np.array([1, 2]), 2)
