"""Classifier families through the generic bank trainer."""

from __future__ import annotations

import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.svm import LinearSVC

from placechange_jax.ops import svm
from placechange_jax.predictors import families, train


def _two_class(rng, p, n, d):
    y = np.where(rng.random((p, n)) < 0.5, 1, -1)
    x = (rng.standard_normal((p, n, d)) + 0.8 * y[..., None]).astype(np.float32)
    return x, y, rng.random((p, n)) < 0.9


def test_factories_are_cached_and_hashable():
    assert families.linear_svm() is families.linear_svm()
    assert families.mlp(16) is families.mlp(16)
    assert hash(families.mlp(16)) != hash(families.mlp(32))


@pytest.mark.slow
def test_linear_family_auto_uses_exact_solver():
    rng = np.random.default_rng(0)
    x, y, mask = _two_class(rng, 3, 90, 4)
    fam = families.linear_svm()
    fit = train.train_bank(fam, x, y, mask, 1.0, jax.random.PRNGKey(0), tol=1e-6)
    assert np.asarray(fit.params.w).shape == (3, 4)
    for i in range(3):
        xi, yi = x[i][mask[i]], y[i][mask[i]]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            clf = LinearSVC(loss="hinge", dual=True, C=1.0, tol=1e-6, max_iter=100000).fit(xi, yi)
        ref = float(
            svm.svm_objective(svm.SVMParams(clf.coef_[0], clf.intercept_[0]), xi, yi, None, 1.0)
        )
        assert float(fit.objective[i]) <= 1.01 * ref
    scores = train.score_bank(fam, fit.params, x)
    np.testing.assert_allclose(
        np.asarray(scores), np.asarray(svm.svm_scores(fit.params, x)), rtol=1e-5, atol=1e-5
    )


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_generic_optax_loop_on_linear_family():
    rng = np.random.default_rng(1)
    x, y, mask = _two_class(rng, 2, 80, 3)
    fam = families.linear_svm()
    # the reference: dual CD run until its duality gap certifies the optimum to 1e-6 (a tiny
    # degenerate place like this can need thousands of sweeps, more than the family's default)
    ref, info = svm.train_svm_bank(
        x,
        y,
        mask,
        1.0,
        jax.random.PRNGKey(0),
        tol=0.0,
        gap_tol=1e-6,
        max_epochs=50000,
        return_info=True,
    )
    assert np.all(np.asarray(info.rel_gap) <= 1e-6)
    optimum = np.asarray(svm.svm_objective(ref, x, y, mask, 1.0))
    adam = train.train_bank(
        fam, x, y, mask, 1.0, jax.random.PRNGKey(0), solver="optax", steps=600, learning_rate=3e-2
    )
    # Adam on the non-smooth hinge gets close to, never below, the certified optimum
    assert np.all(np.asarray(adam.objective) >= optimum * (1 - 1e-5))
    assert np.all(np.asarray(adam.objective) <= optimum * 1.05)
    # and the family's exact solver (at its default epoch cap) is no worse than Adam's 5 %
    exact = train.train_bank(fam, x, y, mask, 1.0, jax.random.PRNGKey(0), tol=1e-6)
    assert np.all(np.asarray(exact.objective) <= optimum * 1.001)


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_mlp_learns_xor_through_train_bank():
    rng = np.random.default_rng(2)
    p, n = 3, 400
    centers = np.array([[1, 1], [-1, -1], [1, -1], [-1, 1]], np.float32)
    lab = np.array([1, 1, -1, -1])
    k = rng.integers(0, 4, (p, n))
    x = (centers[k] + 0.25 * rng.standard_normal((p, n, 2))).astype(np.float32)
    y = lab[k]
    mask = np.ones((p, n), bool)
    mask[2, 200:] = False  # a smaller place in the same bank
    fam = families.mlp(hidden=32)
    fit = train.train_bank(
        fam, x, y, mask, 1.0, jax.random.PRNGKey(0), steps=400, learning_rate=1e-2
    )
    scores = np.asarray(train.score_bank(fam, fit.params, x))
    acc = [np.mean(np.sign(scores[i][mask[i]]) == y[i][mask[i]]) for i in range(p)]
    assert min(acc) > 0.95, acc
    assert np.all(np.asarray(fit.trained))
    # a linear SVM cannot do XOR: the MLP family is genuinely different
    lin = families.linear_svm()
    lfit = train.train_bank(lin, x, y, mask, 1.0, jax.random.PRNGKey(0))
    lacc = np.mean(np.sign(np.asarray(train.score_bank(lin, lfit.params, x))[0]) == y[0])
    assert lacc < 0.8


def test_untrainable_places_and_shared_scoring():
    rng = np.random.default_rng(3)
    x, y, mask = _two_class(rng, 3, 30, 5)
    y[1] = -1
    mask[2] = False
    fam = families.mlp(hidden=8)
    fit = train.train_bank(fam, x, y, mask, 1.0, jax.random.PRNGKey(1), steps=50)
    np.testing.assert_array_equal(np.asarray(fit.trained), [True, False, False])
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(fit.params))
    assert np.all(np.isfinite(np.asarray(fit.objective)))
    shared = train.score_bank(fam, fit.params, x[0])  # (N, D) scored by every place
    assert shared.shape == (3, 30)
    np.testing.assert_allclose(
        np.asarray(shared[0]), np.asarray(train.score_bank(fam, fit.params, x)[0]), rtol=1e-5
    )


def test_train_bank_compiles_once():
    rng = np.random.default_rng(4)
    x, y, mask = _two_class(rng, 2, 20, 3)
    fam = families.mlp(hidden=4)
    fn = jax.jit(
        chex.assert_max_traces(train.train_bank.__wrapped__, n=1),
        static_argnames=("family", "steps"),
    )
    fn(fam, x, y, mask, 1.0, jax.random.PRNGKey(0), steps=5)
    out = fn(fam, x * 2, y, mask, 0.5, jax.random.PRNGKey(1), steps=5)
    assert out.objective.shape == (2,)
    cs = jnp.array([0.5, 2.0])
    sweep = jax.jit(
        jax.vmap(
            lambda c: train.train_bank.__wrapped__(
                fam, x, y, mask, c, jax.random.PRNGKey(0), steps=5
            )
        )
    )
    assert sweep(cs).objective.shape == (2, 2)


def test_train_bank_threaded_equals_train_bank():
    from placechange_jax.predictors.train import train_bank_threaded

    rng = np.random.default_rng(12)
    x = rng.standard_normal((4, 30, 5)).astype(np.float32)
    y = np.where(x[..., 1] > 0, 1.0, -1.0).astype(np.float32)
    y[3] = 1.0  # a one-class place keeps its flag through the slicing
    mask = np.ones((4, 30), bool)
    key = jax.random.key(0)
    one = train.train_bank(families.linear_svm(), x, y, mask, 1.0, key)
    two = train_bank_threaded(families.linear_svm(), x, y, mask, 1.0, key, threads=3)
    np.testing.assert_array_equal(np.asarray(two.trained), np.asarray(one.trained))
    np.testing.assert_allclose(np.asarray(two.objective), np.asarray(one.objective), rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(two.params.w), np.asarray(one.params.w), rtol=1e-5, atol=1e-6
    )


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_mlp_bank_does_not_depend_on_its_slicing():
    # Each place's init key follows its index in the whole bank, so three threaded slices (the
    # last aligned to the end, overlapping) give the places what one call gives them.
    from placechange_jax.predictors.train import train_bank_threaded

    rng = np.random.default_rng(13)
    x = rng.standard_normal((5, 24, 4)).astype(np.float32)
    y = np.where(x[..., 0] + 0.3 * x[..., 2] > 0, 1.0, -1.0).astype(np.float32)
    mask = np.ones((5, 24), bool)
    key = jax.random.key(4)
    net = families.mlp(hidden=3)
    one = train.train_bank(net, x, y, mask, 1.0, key, steps=20)
    three = train_bank_threaded(net, x, y, mask, 1.0, key, threads=3, steps=20)
    for a, b in zip(jax.tree.leaves(three.params), jax.tree.leaves(one.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # The keys are the bank indices: place 3 trained alone under its index gets the net one
    # call gave it; under index 0 (the default for a one-place bank) a different one.
    fit = lambda **kw: train.train_bank(net, x[3:4], y[3:4], mask[3:4], 1.0, key, steps=20, **kw)
    alone, moved = fit(place_index=np.array([3])), fit()
    first = lambda f, p: np.asarray(jax.tree.leaves(f.params)[0])[p]
    np.testing.assert_allclose(first(alone, 0), first(one, 3), rtol=1e-5, atol=1e-6)
    assert not np.allclose(first(moved, 0), first(alone, 0))


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_squared_hinge_reaches_the_mlp():
    """classifier.loss=squared_hinge with family=mlp: the pipeline's family and a bank's manifest
    (bank.family_of) give the squared-hinge MLP, and it trains another bank than hinge (the loss
    was silently dropped: both built mlp(hidden) with the default hinge)."""
    import dataclasses

    from placechange_jax.bank import family_of
    from placechange_jax.config import ClassifierConfig
    from placechange_jax.pipeline import make_family
    from placechange_jax.predictors.sets import TrainingSets

    rng = np.random.default_rng(0)
    pool = rng.integers(0, 255, (300, 16)).astype(np.uint8)
    rows = np.stack([rng.choice(300, 64, replace=False) for _ in range(2)])
    y = np.where(rng.random((2, 64)) < 0.5, 1.0, -1.0).astype(np.float32)
    sets = TrainingSets(rows, y, np.ones((2, 64), bool))
    x = jnp.asarray(rng.standard_normal((64, 16)), jnp.float32)
    banks, objective = {}, {}
    for loss in ("hinge", "squared_hinge"):
        cfg = ClassifierConfig(family="mlp", loss=loss, hidden=8, steps=40, threads=1)
        fam = make_family(cfg)
        manifest = {"classifier": dataclasses.asdict(cfg), "nuisance": {"family": None}}
        for which in ("anomaly", "nuisance"):
            assert family_of(manifest, which) == fam  # the bank reads back the family it ran
        params = fam.init(jax.random.key(1), 16)
        objective[loss] = float(fam.loss(params, 3 * x, jnp.asarray(y[0]), jnp.ones(64, bool), 1.0))
        banks[loss] = train.train_sets(fam, pool, sets, cfg, jax.random.key(0), "anomaly")
    assert objective["hinge"] != pytest.approx(objective["squared_hinge"])
    leaves = [jax.tree_util.tree_leaves(b.params) for b in banks.values()]
    assert any(not np.allclose(a, b) for a, b in zip(*leaves, strict=True))
