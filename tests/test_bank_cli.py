"""placechange-bank on the tiny city: add, remove, retrain and restore, each a new version."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from placechange_jax import bank as B
from placechange_jax import pipeline as P
from placechange_jax.apps.bank import BankAppConfig, bank_op
from placechange_jax.apps.hydra_app import paper_config
from placechange_jax.config import Config, ConfigError, DatasetConfig, PathsConfig

# Whole tiny-city trainings: run by .ci/run with the slow tests.
pytestmark = pytest.mark.slow


def _cfg(root, out, **changes) -> Config:
    base = {"dataset.size": "tiny", "paths.root": str(root), "paths.data_dir": str(root / "data"),
            "paths.cache_dir": str(root / "features"), "features.workers": 1,
            "features.progress": False, "upd.places_per_frame": 0.1, "nuisance.enabled": False,
            "experiment.figures": False, "output_dir": str(out)}  # fmt: skip
    return paper_config(**{**base, **changes})  # appearance places, as the bank was built


def _same(a: B.Bank, b: B.Bank) -> None:
    """Bit-identical predictors, place index and poses."""
    for x, y in zip(jax.tree_util.tree_leaves(a.anomaly.params),
                    jax.tree_util.tree_leaves(b.anomaly.params), strict=True):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(a.anomaly.trained, b.anomaly.trained)
    for x, y in zip(a.places, b.places, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a.track, b.track, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    home = tmp_path_factory.mktemp("bhome")
    P.run(_cfg(home, home / "city0"))
    P.run(_cfg(home, home / "city1", **{"dataset.city_seed": 1}))
    return home


def _app(home, op, **kw) -> BankAppConfig:
    paths = PathsConfig(str(home), str(home / "data"), str(home / "features"))
    return BankAppConfig(op=op, bank=str(home / "city0" / "bank"), paths=paths, **kw)


def test_add_remove_retrain_restore(home):
    city1 = DatasetConfig(size="tiny", city_seed=1)
    a = B.load(home / "city0" / "bank")
    fresh1 = B.load(home / "city1" / "bank")
    k = a.n_places
    # add: the existing places bit-identical, the new ones those of a run on the new sequence
    v2 = bank_op(_app(home, "add", dataset=city1))["version"]
    added = B.load(home / "city0" / "bank")
    assert v2 == 2 and added.n_places == k + fresh1.n_places
    _same(B.take(added, np.arange(k)), a)
    new = B.take(added, np.arange(k, added.n_places))
    _same(new._replace(places=new.places._replace(source=fresh1.places.source)), fresh1)
    assert [s["name"] for s in added.manifest["sources"]] == [
        a.manifest["sources"][0]["name"], fresh1.manifest["sources"][0]["name"]]  # fmt: skip
    with pytest.raises(B.BankError, match="already in the bank"):
        bank_op(_app(home, "add", dataset=city1))
    # remove then add back restores the bank
    bank_op(_app(home, "remove", places=list(range(k, added.n_places))))
    _same(B.load(home / "city0" / "bank"), a)
    bank_op(_app(home, "add", dataset=city1))
    _same(B.load(home / "city0" / "bank"), added)
    # versions restore in order
    assert [v["version"] for v in B.versions(home / "city0" / "bank")] == [1, 2, 3, 4]
    for old, want in ((1, a), (2, added)):
        bank_op(_app(home, "restore", version=old))
        _same(B.load(home / "city0" / "bank"), want)
    ops = [v["op"] for v in B.versions(home / "city0" / "bank")]
    assert ops[0] == "train" and ops[-2:] == ["restore 1", "restore 2"]


def test_retrain_all_equals_a_fresh_run(home):
    root = home / "city0" / "bank"
    bank_op(_app(home, "restore", version=1))
    fresh = P.run(_cfg(home, home / "c05", **{"classifier.c": 0.5}))
    assert fresh["n_places"] == B.load(root).n_places
    bank_op(_app(home, "retrain", dataset=DatasetConfig(size="tiny"), set=["classifier.c=0.5"]))
    got, want = B.load(root), B.load(home / "c05" / "bank")
    _same(got, want)
    assert got.manifest["classifier"]["c"] == 0.5
    # one place only: the others keep their (C from SVMlight's default) predictors
    bank_op(_app(home, "restore", version=1))
    bank_op(_app(home, "retrain", dataset=DatasetConfig(size="tiny"), places=[1],
                 set=["classifier.c=0.5"]))  # fmt: skip
    one, a = B.load(root), B.load(root, 1)
    _same(B.take(one, [1]), B.take(want, [1]))
    _same(B.take(one, [0, 2]), B.take(a, [0, 2]))


def test_add_and_retrain_need_the_dataset(home):
    with pytest.raises(ConfigError, match="needs the training data"):
        bank_op(_app(home, "add"))
    with pytest.raises(ConfigError, match="version=N"):
        bank_op(_app(home, "restore"))
    info = bank_op(_app(home, "info"))
    assert info["bytes_per_place"]["total"] > 0 and info["versions"][0]["op"] == "train"
