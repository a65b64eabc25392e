"""placechange-bank on the tiny city: add, remove, retrain and restore, each a new version;
the command line itself (JSON on stdout, renumbering said, errors in one line) on a small bank."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from placechange_jax import bank as B
from placechange_jax import pipeline as P
from placechange_jax.apps.bank import BankAppConfig, bank_op, place_ids, renumbering
from placechange_jax.apps.hydra_app import paper_config
from placechange_jax.config import Config, ConfigError, DatasetConfig, PathsConfig
from placechange_jax.ops.svm import SVMParams

# The tiny-city tests (the `home` fixture) are whole trainings: marked slow, run by .ci/run.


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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_add_and_retrain_need_the_dataset(home):
    with pytest.raises(ConfigError, match="needs the training data"):
        bank_op(_app(home, "add"))
    with pytest.raises(ConfigError, match="version=N"):
        bank_op(_app(home, "restore"))
    info = bank_op(_app(home, "info"))
    assert info["bytes_per_place"]["total"] > 0 and info["versions"][0]["op"] == "train"


# ----------------------------------------------------------------------------- the command line


def _small_bank(root: Path, k: int = 4, dim: int = 8) -> Path:
    """A bank directory of ``k`` places as a run writes one, with seeded (untrained) SVMs."""
    rng = np.random.default_rng(0)
    params = SVMParams(rng.standard_normal((k, dim)).astype(np.float32),
                       rng.standard_normal(k).astype(np.float32))  # fmt: skip
    anomaly = B.ClassifierBank("linear_svm", params, np.ones(k, bool), "l2", {})
    first = np.arange(k, dtype=np.int64) * 10
    places = B.PlaceIndex(rng.standard_normal((k, 2)), rng.standard_normal((k, 2)),
                          np.zeros((k, 4, 3), np.float16),
                          np.stack([first, first + 5, first + 9], 1), np.zeros(k, np.int32))  # fmt: skip
    track = B.Track(rng.standard_normal((3 * k, 2)), np.repeat(np.arange(k), 3).astype(np.int32))
    manifest = {"dim": dim, "scaling": "l2", "sources": [{"name": "city"}],
                "classifier": {"family": "linear_svm", "loss": "hinge", "hidden": 64},
                "nuisance": {"family": "linear_svm"}, "anomaly": {"scorer": "svm"},
                "extractor": {"sift": {"identity": "s"},
                              "lcf": {"identity": "l", "grid_shape": [2, 2], "dim": 3}},
                "config": dataclasses.asdict(Config())}  # fmt: skip
    B.save(root, B.Bank(anomaly, None, places, track, manifest), op="train")
    return root


def _bank_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "placechange_jax.apps.bank", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=cwd)


def test_info_prints_json_alone_on_stdout(tmp_path):
    """`placechange-bank info bank=DIR | python -m json.tool` works: JAX's backend probing
    ("Unable to initialize backend 'tpu'") and every log line go to stderr."""
    root = _small_bank(tmp_path / "bank")
    done = _bank_cli("info", f"bank={root}", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert info["n_places"] == 4 and info["version"] == 1


@pytest.mark.slow
def test_remove_says_which_places_were_renumbered(tmp_path):
    root = _small_bank(tmp_path / "bank", k=6)
    before = B.load(root)
    done = _bank_cli("remove", f"bank={root}", "places=[1,3]", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["renumbered"] == "2 -> 1, 4..5 -> 2..3" and result["n_places"] == 4
    after = B.load(root)
    for pair in result["renumbered"].split(", "):  # the line says what the bank did
        old, new = ([int(i) for i in side.split("..")] for side in pair.split(" -> "))
        np.testing.assert_array_equal(after.places.mean_xy[new[0] : new[-1] + 1],
                                      before.places.mean_xy[old[0] : old[-1] + 1])  # fmt: skip


@pytest.mark.parametrize("seed", range(5))
def test_renumbering_matches_a_plain_loop(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 30))
    removed = rng.choice(n, int(rng.integers(0, n + 1)), replace=False).tolist()
    kept = [i for i in range(n) if i not in removed]
    want = {old: new for new, old in enumerate(kept) if old != new}
    line, got = renumbering(n, removed), {}
    for pair in [] if line == "none" else line.split(", "):
        old, new = ([int(i) for i in side.split("..")] for side in pair.split(" -> "))
        old_ids, new_ids = range(old[0], old[-1] + 1), range(new[0], new[-1] + 1)
        assert len(old_ids) == len(new_ids), line
        got.update(zip(old_ids, new_ids, strict=True))
    assert got == want, line


def test_a_bank_error_is_one_line_and_changes_nothing(tmp_path):
    root = _small_bank(tmp_path / "bank")
    done = _bank_cli("remove", f"bank={root}", "places=[7]", cwd=tmp_path)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip().splitlines() == [
        "placechange-bank: error: places=[7]: the bank has places 0..3"]  # fmt: skip
    assert B.current_version(root) == 1


def test_removing_every_place_is_one_line_and_changes_nothing(tmp_path):
    """Was a 57-line traceback from orbax ("Cannot save arrays with zero size")."""
    root = _small_bank(tmp_path / "bank")
    done = _bank_cli("remove", f"bank={root}", "places=[0,1,2,3]", cwd=tmp_path)
    assert done.returncode == 2 and done.stdout == ""
    (line,) = done.stderr.strip().splitlines()
    assert (
        line.startswith("placechange-bank: error: places=[0, 1, 2, 3]") and "at least one" in line
    )
    assert B.current_version(root) == 1 and B.load(root).n_places == 4


def test_places_is_a_list_of_ids_or_one_line():
    """``places=3`` was ``list(3)``: a TypeError traceback."""
    assert place_ids(3) == [3] and place_ids([0, 2]) == [0, 2] and place_ids(None) == []
    for bad in (["a"], 1.5, [True], "x"):
        with pytest.raises(ConfigError, match="places=.*expected place ids"):
            place_ids(bad)
