"""ops/svm.py against scikit-learn's liblinear and NumPy on random inputs."""

from __future__ import annotations

import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.svm import LinearSVC

from placechange_jax.ops import svm
from placechange_jax.runtime import spread

TIGHT = dict(tol=1e-5, gap_tol=1e-6, max_epochs=3000)


def _data(rng, p, n, d, sep, sizes=None):
    """Two Gaussian classes per place; sep = distance of the class means (large = separable)."""
    y = np.where(rng.random((p, n)) < 0.5, 1, -1)
    mu = rng.standard_normal((p, 1, d))
    mu *= sep / (2 * np.linalg.norm(mu, axis=-1, keepdims=True))
    x = (rng.standard_normal((p, n, d)) + y[..., None] * mu).astype(np.float32)
    if sizes is None:
        mask = rng.random((p, n)) < 0.85
    else:
        mask = np.arange(n)[None, :] < np.asarray(sizes)[:, None]
    y[:, 0], y[:, 1] = 1, -1  # every place has both classes among its first points
    mask[:, :2] = True
    return x, y, mask


def _liblinear(x, y, c, loss="hinge"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clf = LinearSVC(loss=loss, dual=True, C=c, tol=1e-6, max_iter=100000).fit(x, y)
    return svm.SVMParams(clf.coef_[0], clf.intercept_[0])


@pytest.mark.parametrize(
    "p,n,d,sep,loss",
    [
        (3, 80, 5, 6.0, "hinge"),  # separable
        pytest.param(4, 150, 12, 1.0, "hinge", marks=pytest.mark.slow),  # overlapping
        pytest.param(2, 64, 30, 2.0, "hinge", marks=pytest.mark.slow),
        pytest.param(3, 100, 8, 1.0, "squared_hinge", marks=pytest.mark.slow),
    ],
)
def test_dcd_matches_liblinear(p, n, d, sep, loss):
    rng = np.random.default_rng(p * 100 + n + d)
    x, y, mask = _data(rng, p, n, d, sep)
    c = 0.5
    params, info = svm.train_svm_bank(x, y, mask, c, loss=loss, return_info=True, **TIGHT)
    ours = np.asarray(svm.svm_objective(params, x, y, mask, c, loss=loss))
    scores = np.asarray(svm.svm_scores(params, x))
    assert np.all(np.asarray(params.trained))
    for i in range(p):
        xi, yi = x[i][mask[i]], y[i][mask[i]]
        ref = _liblinear(xi, yi, c, loss)
        ref_obj = float(svm.svm_objective(ref, xi, yi, None, c, loss=loss))
        assert ours[i] <= 1.01 * ref_obj, (i, ours[i], ref_obj)
        assert ours[i] >= 0.99 * ref_obj  # liblinear is not worse than us by much either
        ref_sign = np.sign(np.asarray(svm.svm_scores(ref, xi)))
        assert np.mean(np.sign(scores[i][mask[i]]) == ref_sign) >= 0.99
    assert np.all(np.asarray(info.rel_gap) <= 1e-4)


@pytest.mark.slow  # 8-10 s; .ci/run runs it
def test_places_of_very_different_sizes():
    rng = np.random.default_rng(1)
    sizes = [2, 3, 40, 250]
    x, y, mask = _data(rng, 4, 250, 6, 1.5, sizes=sizes)
    c = np.array([1.0, 0.3, 1.0, 0.1], np.float32)  # per-place C
    params = svm.train_svm_bank(x, y, mask, c, **TIGHT)
    ours = np.asarray(svm.svm_objective(params, x, y, mask, c))
    for i, k in enumerate(sizes):
        ref = _liblinear(x[i, :k], y[i, :k], float(c[i]))
        ref_obj = float(svm.svm_objective(ref, x[i, :k], y[i, :k], None, c[i]))
        assert ours[i] <= 1.01 * ref_obj + 1e-6, (k, ours[i], ref_obj)
    # padded rows never influence a place: garbage there changes nothing
    x2 = np.where(mask[..., None], x, 1e3).astype(np.float32)
    params2 = svm.train_svm_bank(x2, y, mask, c, **TIGHT)
    np.testing.assert_allclose(np.asarray(params2.w), np.asarray(params.w), atol=1e-5)


def test_untrainable_places_flagged_and_finite():
    rng = np.random.default_rng(2)
    x, y, mask = _data(rng, 4, 30, 4, 2.0)
    y[1] = 1  # one class (positive)
    y[2] = -1  # one class (negative)
    mask[3] = False  # empty
    params = svm.train_svm_bank(x, y, mask, 1.0)
    np.testing.assert_array_equal(np.asarray(params.trained), [True, False, False, False])
    w, b = np.asarray(params.w), np.asarray(params.b)
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(b))
    assert np.all(w[1:] == 0)
    np.testing.assert_array_equal(b[1:], [1.0, -1.0, 0.0])
    assert np.all(np.isfinite(np.asarray(svm.svm_objective(params, x, y, mask, 1.0))))


@pytest.mark.slow  # 7-8 s a case; .ci/run runs it
@pytest.mark.parametrize(
    "solver, grouping", [("dcd", "dcd_block"), ("optax", "place_chunk")]
)  # dcd groups places in blocks; place_chunk only chunks the optax solver
def test_chunking_does_not_change_results(solver, grouping):
    rng = np.random.default_rng(3)
    x, y, mask = _data(rng, 7, 50, 5, 1.0)
    full = svm.train_svm_bank(x, y, mask, 1.0, solver=solver, **{grouping: 256})
    chunked = svm.train_svm_bank(x, y, mask, 1.0, solver=solver, **{grouping: 3})  # 0-2, 3-5, 4-6
    np.testing.assert_allclose(np.asarray(chunked.w), np.asarray(full.w), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(chunked.b), np.asarray(full.b), rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # 8-10 s; .ci/run runs it
def test_a_place_trains_the_same_alone_as_in_a_bank():
    # The working-set sweeps run as long as the block's longest unsettled list; a place only
    # moves within its own, in an order that does not depend on the others' lengths.
    rng = np.random.default_rng(21)
    x, y, mask = _data(rng, 6, 400, 10, 1.0)
    x[3:] *= 3.0  # a few harder places (more unsettled points) in the same block
    bank, info = svm.train_svm_bank(x, y, mask, 1.0, return_info=True)
    assert len(set(np.asarray(info.epochs).tolist())) > 1  # the places did converge apart
    for i in range(6):
        one = svm.train_svm_bank(x[i : i + 1], y[i : i + 1], mask[i : i + 1], 1.0)
        np.testing.assert_allclose(
            np.asarray(one.w[0]), np.asarray(bank.w[i]), rtol=1e-5, atol=1e-6
        )
        np.testing.assert_allclose(float(one.b[0]), float(bank.b[i]), rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # 8-10 s; .ci/run runs it
def test_uint8_input_matches_float():
    rng = np.random.default_rng(4)
    x8 = rng.integers(0, 40, (3, 60, 16)).astype(np.uint8)
    y = np.where(x8[..., 0] + rng.integers(-8, 8, (3, 60)) > 20, 1, -1)
    c = svm.svmlight_c(x8)
    a = svm.train_svm_bank(x8, y, None, c, max_epochs=20)
    b = svm.train_svm_bank(x8.astype(np.float32), y, None, c, max_epochs=20)
    np.testing.assert_allclose(np.asarray(a.w), np.asarray(b.w), rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_optax_solver_matches_liblinear():
    rng = np.random.default_rng(5)
    x, y, mask = _data(rng, 2, 120, 6, 1.0)
    params = svm.train_svm_bank(x, y, mask, 1.0, solver="optax", steps=60, stages=3)
    ours = np.asarray(svm.svm_objective(params, x, y, mask, 1.0))
    for i in range(2):
        xi, yi = x[i][mask[i]], y[i][mask[i]]
        ref = float(svm.svm_objective(_liblinear(xi, yi, 1.0), xi, yi, None, 1.0))
        assert ours[i] <= 1.01 * ref


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_compiles_once_and_c_sweep_vmaps():
    rng = np.random.default_rng(6)
    x, y, mask = _data(rng, 3, 40, 4, 1.0)
    fn = jax.jit(chex.assert_max_traces(svm.train_svm_bank.__wrapped__, n=1))
    a = fn(x, y, mask, 1.0)
    fn(x + 1.0, -y, mask, 0.5)  # same shapes, new values: no retrace
    assert np.asarray(a.w).shape == (3, 4)
    cs = jnp.array([0.1, 1.0, 10.0])
    sweep_impl = chex.assert_max_traces(
        lambda c: svm.train_svm_bank.__wrapped__(x, y, mask, c), n=1
    )
    sweep = jax.jit(jax.vmap(sweep_impl))
    out = sweep(cs)
    sweep(cs * 2)
    assert np.asarray(out.w).shape == (3, 3, 4)
    for k, c in enumerate([0.1, 1.0, 10.0]):
        one = svm.train_svm_bank(x, y, mask, c)
        np.testing.assert_allclose(np.asarray(out.w[k]), np.asarray(one.w), rtol=1e-4, atol=1e-5)


@pytest.mark.slow  # 8-10 s; .ci/run runs it
def test_float64_matches_float32():
    rng = np.random.default_rng(7)
    x, y, mask = _data(rng, 2, 60, 5, 1.0)
    p32 = svm.train_svm_bank(x, y, mask, 1.0, **TIGHT)
    with jax.enable_x64(True):
        p64 = svm.train_svm_bank(x.astype(np.float64), y, mask, 1.0, dtype=jnp.float64, **TIGHT)
        assert p64.w.dtype == jnp.float64
        w64 = np.asarray(p64.w)
    rel = np.linalg.norm(np.asarray(p32.w) - w64) / np.linalg.norm(w64)
    assert rel < 1e-3


def test_scores_objective_and_c_against_numpy():
    rng = np.random.default_rng(8)
    w = rng.standard_normal((5, 7)).astype(np.float32)
    b = rng.standard_normal(5).astype(np.float32)
    x = rng.standard_normal((5, 11, 7)).astype(np.float32)
    y = np.where(rng.random((5, 11)) < 0.5, 1, -1)
    mask = rng.random((5, 11)) < 0.7
    params = svm.SVMParams(w, b)
    ref = np.einsum("pnd,pd->pn", x, w) + b[:, None]
    np.testing.assert_allclose(np.asarray(svm.svm_scores(params, x)), ref, rtol=1e-5, atol=1e-5)
    q = x[0]
    np.testing.assert_allclose(
        np.asarray(svm.svm_scores_matrix(params, q)), q @ w.T + b, rtol=1e-5, atol=1e-5
    )
    hinge = np.maximum(0, 1 - y * ref) * mask
    obj = 0.5 * (np.sum(w**2, 1) + b**2) + 0.7 * hinge.sum(1)
    np.testing.assert_allclose(
        np.asarray(svm.svm_objective(params, x, y, mask, 0.7)), obj, rtol=1e-5
    )
    obj_nb = obj - 0.5 * b**2
    got = svm.svm_objective(params, x, y, mask, 0.7, regularize_bias=False)
    np.testing.assert_allclose(np.asarray(got), obj_nb, rtol=1e-5)
    sq = np.sum(x**2, -1)
    np.testing.assert_allclose(float(svm.svmlight_c(x, mask)), 1 / sq[mask].mean(), rtol=1e-5)
    per = np.asarray(svm.svmlight_c(x, mask, per_place=True))
    ref_per = [1 / sq[i][mask[i]].mean() if mask[i].any() else 1.0 for i in range(5)]
    np.testing.assert_allclose(per, ref_per, rtol=1e-5)


def test_bad_shapes_raise():
    x = np.zeros((2, 5, 3), np.float32)
    with pytest.raises(ValueError, match="y must be"):
        svm.train_svm_bank(x, np.ones((2, 4)), None, 1.0)
    with pytest.raises(ValueError, match="c must be"):
        svm.train_svm_bank(x, np.ones((2, 5)), None, np.ones(3))
    with pytest.raises(ValueError, match="loss"):
        svm.train_svm_bank(x, np.ones((2, 5)), None, 1.0, loss="log")


def test_threaded_bank_equals_one_call():
    from placechange_jax.runtime.spread import slice_args, thread_place_slices

    rng = np.random.default_rng(11)
    p, n, d = 5, 40, 6  # 5 places over 2 threads: slices of 3, the second aligned to the end
    x = rng.standard_normal((p, n, d)).astype(np.float32)
    y = np.where(x[..., 0] + 0.3 * rng.standard_normal((p, n)) > 0, 1.0, -1.0).astype(np.float32)
    mask = rng.random((p, n)) < 0.9
    one = svm.train_svm_bank(x, y, mask, 1.0)
    two = thread_place_slices(svm.train_svm_bank, slice_args(x, y, mask, 1.0), p, threads=2)
    np.testing.assert_allclose(np.asarray(two.w), np.asarray(one.w), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(two.b), np.asarray(one.b), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("cores, places, slices", [(2, 1, 1), (2, 5, 2), (2, 1731, 2), (8, 5, 5)])
def test_default_slices(monkeypatch, cores, places, slices):
    monkeypatch.setattr(spread.os, "cpu_count", lambda: cores)
    assert spread.default_slices(places) == slices


def test_thread_place_slices_default_covers_every_place(monkeypatch):
    monkeypatch.setattr(spread.os, "cpu_count", lambda: 4)
    p = 600  # default_slices: 4 slices of 150
    seen = spread.thread_place_slices(
        lambda a: (a * 2, jnp.full(a.shape, a.shape[0])), (jnp.arange(p),), p
    )
    np.testing.assert_array_equal(np.asarray(seen[0]), 2 * np.arange(p))
    assert set(np.asarray(seen[1]).tolist()) == {150}


@pytest.mark.parametrize("k", [1, 7, 40, 299])
def test_smallest_selects_the_k_smallest(k):
    rng = np.random.default_rng(k)
    s = rng.standard_normal((6, 300)).astype(np.float32) * 10.0 ** rng.uniform(-3, 3, (6, 1))
    s[rng.random(s.shape) < 0.1] = np.inf  # never selected
    s[0, 3:8] = -np.inf  # always selected first
    s[1, :] = np.inf  # nothing to select
    s[2, 10:60] = 0.5  # exact ties
    # a cluster of near-ties (closer than the bisection resolution) below everything else: the
    # solver stalled on this when only the entries strictly below the band were taken
    s[3, :] = 5.0 + rng.random(300).astype(np.float32)
    s[3, 100:250] = -2.0 + 1e-7 * np.arange(150, dtype=np.float32)
    idx, filled = (np.asarray(a) for a in svm._smallest(jnp.asarray(s), k))
    assert idx.shape == filled.shape == (6, k)
    for r in range(6):
        got = idx[r][filled[r]]
        assert len(set(got.tolist())) == len(got)  # no index twice
        finite_or_neg = np.flatnonzero(s[r] < np.inf)
        # always filled when there are k candidates
        assert len(got) == min(k, len(finite_or_neg))
        if len(finite_or_neg) == 0:
            continue
        assert np.all(s[r][got] < np.inf)
        order = np.sort(s[r][finite_or_neg])
        kth = order[min(k, len(order)) - 1]
        fin = s[r][np.isfinite(s[r])]
        res = 2.0 * (fin.max() - fin.min()) * 2.0**-16 if fin.size else 0.0  # bisection resolution
        # the k smallest up to the resolution: everything clearly below the k-th is in, nothing
        # clearly above it
        assert set(np.flatnonzero(s[r] < kth - res).tolist()) <= set(got.tolist())
        assert np.all(s[r][got] <= kth + res)


@pytest.mark.slow  # 8-10 s; .ci/run runs it
def test_smallest_puts_the_lead_entries_first():
    rng = np.random.default_rng(5)
    s = rng.standard_normal((5, 300)).astype(np.float32)
    s[1, :] = np.inf  # nothing to select
    s[2, :] = -1.0 - rng.random(300)  # every entry leads, more than k
    k = 40
    lead = s < 0
    idx, filled = (np.asarray(a) for a in svm._smallest(jnp.asarray(s), k, lead=jnp.asarray(lead)))
    base_idx, base_filled = (np.asarray(a) for a in svm._smallest(jnp.asarray(s), k))
    for r in range(5):
        got = idx[r][filled[r]]
        # the same selection as without a lead mask, reordered: leads first, each group by index
        assert sorted(got.tolist()) == sorted(base_idx[r][base_filled[r]].tolist())
        first = lead[r][got]
        n_first = int(first.sum())
        assert np.all(first[:n_first]) and not np.any(first[n_first:])
        assert np.all(np.diff(got[:n_first]) > 0) and np.all(np.diff(got[n_first:]) > 0)


@pytest.mark.parametrize("shape", [(1, 1), (3, 63), (16, 64), (4, 410), (2, 3, 2048), (2, 5000)])
def test_prefix_count_matches_cumsum(shape):
    m = np.random.default_rng(shape[-1]).random(shape) < 0.4
    got = np.asarray(svm._prefix_count(jnp.asarray(m)))
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, np.cumsum(m, axis=-1))


def test_compact_below_keeps_each_orders_relative_order():
    m = 410
    orders = np.asarray(
        jax.vmap(lambda k: svm._sweep_order(k, m))(jax.random.split(jax.random.PRNGKey(3), 4))
    )
    for bound in (1, 37, 200, 409, 410):
        got = np.asarray(svm._compact_below(jnp.asarray(orders), jnp.int32(bound)))
        for o, g in zip(orders, got, strict=True):
            # the entries below the bound, in the order they had: a permutation of range(bound)
            np.testing.assert_array_equal(g[:bound], o[o < bound])


def test_uniform_values_are_distinct_and_in_range():
    u = np.asarray(svm._uniform(jax.random.PRNGKey(0), 5000, jnp.float32))
    assert u.shape == (5000,) and np.all((u >= 0) & (u < 1))
    assert len(np.unique(u)) == 5000
    assert abs(u.mean() - 0.5) < 0.02 and abs(np.median(u) - 0.5) < 0.03
    v = np.asarray(svm._uniform(jax.random.PRNGKey(1), 5000, jnp.float32))
    assert abs(np.corrcoef(u, v)[0, 1]) < 0.1  # another key, other values


@pytest.mark.parametrize(
    "margin", [0.0, *(pytest.param(m, marks=pytest.mark.slow) for m in (0.25, 10.0))]
)
def test_working_set_margin_reaches_the_same_optimum(margin):
    rng = np.random.default_rng(12)
    x, y, mask = _data(rng, 6, 400, 10, 1.0)
    kw = dict(tol=1e-6, gap_tol=1e-5, max_epochs=5000, return_info=True)
    full, _ = svm.train_svm_bank(x, y, mask, 1.0, working_set=1.0, **kw)
    ws, info = svm.train_svm_bank(x, y, mask, 1.0, ws_margin=margin, **kw)
    assert np.all(np.asarray(info.rel_gap) <= 1e-5)
    np.testing.assert_allclose(
        np.asarray(svm.svm_objective(ws, x, y, mask, 1.0)),
        np.asarray(svm.svm_objective(full, x, y, mask, 1.0)),
        rtol=2e-5,
    )


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf")])
def test_working_set_margin_out_of_range_raises(bad):
    x = np.zeros((2, 50, 3), np.float32)
    with pytest.raises(ValueError, match="ws_margin"):
        svm.train_svm_bank(x, np.ones((2, 50)), None, 1.0, ws_margin=bad)


@pytest.mark.slow
def test_working_set_phases_reach_the_full_sweep_optimum():
    rng = np.random.default_rng(12)
    x, y, mask = _data(rng, 6, 400, 10, 1.0)  # overlapping classes: many bounded α
    kw = dict(tol=1e-6, gap_tol=1e-5, max_epochs=5000, return_info=True)
    full, info_f = svm.train_svm_bank(x, y, mask, 1.0, working_set=1.0, **kw)
    ws, info_w = svm.train_svm_bank(x, y, mask, 1.0, working_set=0.1, ws_epochs=3, **kw)
    assert np.all(np.asarray(info_w.rel_gap) <= 1e-5) and np.all(np.asarray(info_f.rel_gap) <= 1e-5)
    of = np.asarray(svm.svm_objective(full, x, y, mask, 1.0))
    ow = np.asarray(svm.svm_objective(ws, x, y, mask, 1.0))
    np.testing.assert_allclose(ow, of, rtol=2e-5)
    # at the default certified gap both are within 0.1 % of the optimum
    d, info_d = svm.train_svm_bank(x, y, mask, 1.0, return_info=True)
    assert np.all(np.asarray(info_d.rel_gap) <= 1e-3)
    assert np.all(np.asarray(svm.svm_objective(d, x, y, mask, 1.0)) <= of * 1.001 + 1e-6)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5])
@pytest.mark.parametrize("loss", ["hinge", "squared_hinge"])
def test_working_set_out_of_range_raises(bad, loss):
    x = np.zeros((2, 50, 3), np.float32)
    with pytest.raises(ValueError, match="working_set"):
        svm.train_svm_bank(x, np.ones((2, 50)), None, 1.0, loss=loss, working_set=bad)


@pytest.mark.parametrize("n", [1, 5, 16, 31, 32, 100, 128, 129, 300])
def test_lane_sum_matches_sum(n):
    v = np.random.default_rng(n).standard_normal((3, 4, n)).astype(np.float32)
    got = np.asarray(svm._lane_sum(jnp.asarray(v)))
    np.testing.assert_allclose(got, v.astype(np.float64).sum(-1), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 12, 80, 410, 2048, 70001])
def test_sweep_order_is_a_random_permutation(n):
    key = jax.random.PRNGKey(n)
    orders = [np.asarray(svm._sweep_order(jax.random.fold_in(key, e), n)) for e in range(4)]
    for o in orders:
        assert o.dtype == np.int32
        np.testing.assert_array_equal(np.sort(o), np.arange(n))
    if n >= 12:
        assert len({o.tobytes() for o in orders}) == len(orders)  # a fresh order per sweep
    if n >= 80:
        # not a fixed-stride walk (what an affine order is): the steps between consecutive
        # visits take many values, and two sweeps' orders are uncorrelated
        steps = np.diff(orders[0]) % n
        assert len(np.unique(steps)) > n // 4
        assert abs(np.corrcoef(orders[0], orders[1])[0, 1]) < 0.3


def test_sweep_order_positions_are_uniform():
    n, trials = 7, 3500
    keys = jax.random.split(jax.random.PRNGKey(0), trials)
    orders = np.asarray(jax.vmap(lambda k: svm._sweep_order(k, n))(keys))  # (trials, n)
    counts = np.stack([(orders == i).sum(0) for i in range(n)])  # where each index lands
    # each index is equally likely in each slot: 500 expected, sd ~22; over 49 cells a uniform
    # draw stays within 4.5 sd (a 4-round network put one index in one slot at +6.3 sd)
    assert np.all(np.abs(counts - trials / n) < 4.5 * np.sqrt(trials / n))


@pytest.mark.parametrize(
    "p,chunk,multiple,size",
    [
        (866, 256, 16, 224),
        (1731, 256, 16, 256),
        (128, 256, 16, 128),
        (100, 16, 1, 15),
        (5, 3, 1, 3),
    ],
)
def test_place_chunks_are_balanced_and_cover_every_place(p, chunk, multiple, size):
    assert svm._balanced_chunk(p, chunk, multiple) == size
    n_chunks = -(-p // size)
    assert n_chunks == -(-p // min(p, chunk))  # no more chunks than the plain split
    # places computed twice (the end-aligned last chunk) stay below one inner block per chunk;
    # the plain split of 866 into 256s repeated 158
    assert n_chunks * size - p < n_chunks * multiple
    out = svm.map_place_chunks(
        lambda start, a: a * 2 + start * 0, (jnp.arange(p, dtype=jnp.float32),), p, chunk, multiple
    )
    np.testing.assert_array_equal(np.asarray(out), 2 * np.arange(p))
    # inside jit too, as every bank trainer calls it (the chunk starts must stay host values)
    jitted = jax.jit(lambda a: svm.map_place_chunks(lambda s, b: b * 2, (a,), p, chunk, multiple))
    np.testing.assert_array_equal(np.asarray(jitted(jnp.arange(p, dtype=jnp.float32))),
                                  2 * np.arange(p))  # fmt: skip


@pytest.mark.slow
def test_working_set_converges_when_free_points_outnumber_it():
    # Low-dimensional, heavily overlapping places: after the first sweeps most α are free, many
    # more than the working set holds. Choosing the free ones by |g| then picked one class's
    # points whenever w passed near 0, and these places crawled at a ~50 % gap to max_epochs.
    rng = np.random.default_rng(12)
    _data(rng, 64, 400, 10, 1.0)  # (advances rng to the draw that showed it)
    x, y, mask = _data(rng, 64, 2000, 16, 1.0)
    pick = [13, 15, 19, 32, 47]
    x, y, mask = x[pick], y[pick], mask[pick]
    params, info = svm.train_svm_bank(x, y, mask, 1.0, return_info=True)
    assert np.all(np.asarray(info.rel_gap) <= 1e-3)
    assert np.all(np.asarray(info.epochs) < 1000)
    full, _ = svm.train_svm_bank(x, y, mask, 1.0, working_set=1.0, return_info=True)
    ratio = np.asarray(svm.svm_objective(params, x, y, mask, 1.0)) / np.asarray(
        svm.svm_objective(full, x, y, mask, 1.0)
    )
    assert np.all(np.abs(ratio - 1.0) <= 2e-3)
