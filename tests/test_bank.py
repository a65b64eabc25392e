"""The orbax-checkpointed classifier bank: round trip, half-written refusal, add/remove places."""

from __future__ import annotations

import numpy as np
import pytest

from placechange_jax.bank import (
    Bank,
    BankError,
    ClassifierBank,
    PlaceIndex,
    Track,
    load_bank,
    remove_places,
    replace_places,
    save_bank,
    score_queries,
)
from placechange_jax.ops.svm import SVMParams
from placechange_jax.predictors.families import linear_svm, mlp

D = 8


def _bank(p=5, d=D):
    rng = np.random.default_rng(0)
    params = SVMParams(
        rng.standard_normal((p, d)).astype(np.float32), rng.standard_normal(p).astype(np.float32)
    )
    flags = np.array([True] * (p - 1) + [False])
    return ClassifierBank("linear_svm", params, flags, "l2", {"what": "anomaly"})


def test_round_trip(tmp_path):
    bank = _bank()
    save_bank(tmp_path / "bank", bank)
    back = load_bank(tmp_path / "bank", linear_svm(), D)
    assert back.family == "linear_svm" and back.scaling == "l2" and back.meta == {"what": "anomaly"}
    np.testing.assert_array_equal(back.trained, bank.trained)
    assert isinstance(back.params, SVMParams)
    np.testing.assert_array_equal(np.asarray(back.params.w), bank.params.w)
    np.testing.assert_array_equal(np.asarray(back.params.b), bank.params.b)
    assert back.nbytes() == 5 * 8 * 4 + 5 * 4
    # the loaded bank scores queries exactly like the one in memory
    x = np.random.default_rng(1).standard_normal((3, 4, D)).astype(np.float32)
    place = np.array([0, 4, 2])
    family = linear_svm()
    np.testing.assert_allclose(
        score_queries(family, back, x, place), score_queries(family, bank, x, place)
    )
    with pytest.raises(BankError, match="not mlp"):
        load_bank(tmp_path / "bank", mlp(), D)


def test_mlp_bank_round_trip(tmp_path):
    import jax

    family = mlp(hidden=4)
    keys = jax.random.split(jax.random.key(0), 3)
    params = jax.vmap(lambda k: family.init(k, D))(keys)
    bank = ClassifierBank("mlp", params, np.ones(3, bool), "l2", {})
    save_bank(tmp_path / "mlp", bank)
    back = load_bank(tmp_path / "mlp", family, D)
    x = np.random.default_rng(2).standard_normal((2, 5, D)).astype(np.float32)
    np.testing.assert_allclose(
        score_queries(family, back, x, np.array([2, 0])),
        score_queries(family, bank, x, np.array([2, 0])),
        rtol=1e-6,
    )


def test_half_written_checkpoint_is_refused(tmp_path):
    save_bank(tmp_path / "bank", _bank())
    (tmp_path / "bank" / "meta.json").unlink()  # as if the run died before the last write
    with pytest.raises(BankError, match="half-written"):
        load_bank(tmp_path / "bank", linear_svm(), D)


def test_remove_and_replace_places():
    bank = _bank()
    smaller = remove_places(bank, [1, 3])
    np.testing.assert_array_equal(np.asarray(smaller.params.w), bank.params.w[[0, 2, 4]])
    assert smaller.n_places == 3
    new = SVMParams(np.zeros((1, D), np.float32), np.ones(1, np.float32))
    upd = replace_places(bank, [4], new, [True])
    assert upd.trained.all() and float(np.asarray(upd.params.b)[4]) == 1.0
    np.testing.assert_array_equal(np.asarray(upd.params.w)[:4], bank.params.w[:4])


def test_a_bank_recorded_with_classifier_workers_still_retrains(tmp_path):
    # Banks trained while the worker-process pool existed record `classifier.workers`; the
    # option is gone, and `placechange-bank add/retrain` must still read their config.
    import dataclasses
    import json
    import types

    from placechange_jax.apps.bank import bank_config
    from placechange_jax.config import Config, DatasetConfig, PathsConfig

    recorded = json.loads(json.dumps(dataclasses.asdict(Config())))
    recorded["classifier"]["workers"] = "processes"
    old = types.SimpleNamespace(manifest={"config": recorded})
    paths = PathsConfig(root=str(tmp_path), data_dir=str(tmp_path), cache_dir=str(tmp_path))
    cfg = bank_config(old, DatasetConfig(), paths, None)
    assert cfg.classifier == Config().classifier


def _carried(k: int, seed: int, name: str = "city") -> Bank:
    """A carried bank of ``k`` places of source ``name`` (no training: seeded parameters)."""
    rng = np.random.default_rng(seed)
    params = SVMParams(rng.standard_normal((k, D)).astype(np.float32),
                       rng.standard_normal(k).astype(np.float32))  # fmt: skip
    anomaly = ClassifierBank("linear_svm", params, np.ones(k, bool), "l2", {})
    first = np.arange(k, dtype=np.int64) * 10
    places = PlaceIndex(rng.standard_normal((k, 2)), rng.standard_normal((k, 2)),
                        np.zeros((k, 4, 3), np.float16), np.stack([first, first + 5, first + 9], 1),
                        np.zeros(k, np.int32))  # fmt: skip
    track = Track(rng.standard_normal((3 * k, 2)), np.repeat(np.arange(k), 3).astype(np.int32))
    manifest = {"format": 1, "dim": D, "scaling": "l2", "sources": [{"name": name}],
                "classifier": {"family": "linear_svm", "loss": "hinge", "hidden": 64},
                "nuisance": {"family": "linear_svm"},
                "extractor": {"sift": {"identity": "s"}, "lcf": {"identity": "l"}}}  # fmt: skip
    return Bank(anomaly, None, places, track, manifest)


def test_retrain_takes_each_named_place_once():
    """placechange-bank retrain places=[1,1,2]: places 1 and 2 replaced, the bank as large as
    before (a place named twice was joined twice: one place more)."""
    from placechange_jax.apps.bank import retrain
    from placechange_jax.config import ConfigError

    bank, new = _carried(4, 0), _carried(4, 1)
    out = retrain(bank, new, places=[1, 1, 2])
    assert out.n_places == 4 and len(out.track.place) == 12
    w, old, fresh = (np.asarray(b.anomaly.params.w) for b in (out, bank, new))
    np.testing.assert_array_equal(w[[0, 3]], old[[0, 3]])
    np.testing.assert_array_equal(w[[1, 2]], fresh[[1, 2]])
    np.testing.assert_array_equal(np.asarray(retrain(bank, new).anomaly.params.w), fresh)
    with pytest.raises(ConfigError, match=r"places=\[7\]: not places of 'city'"):
        retrain(bank, new, places=[1, 7])
