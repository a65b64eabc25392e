"""``paths.*`` resolved once at the config boundary: a run from Python with a plain ``Config()``
(outside Hydra, the interpolation templates still in it) writes every file where it should."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from placechange_jax import pipeline
from placechange_jax.config import Config, PathsConfig, replace, resolve_paths


def test_resolve_paths_resolves_templates_env_and_home(monkeypatch, tmp_path):
    monkeypatch.setenv("PLACECHANGE_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("HOME", str(tmp_path / "user"))
    p = resolve_paths(Config()).paths
    assert (p.root, p.data_dir, p.cache_dir) == (
        str(tmp_path / "home"), str(tmp_path / "home" / "data"), str(tmp_path / "home" / "features"))  # fmt: skip
    monkeypatch.delenv("PLACECHANGE_HOME")
    assert resolve_paths(Config()).paths.root == str(
        tmp_path / "user" / ".cache" / "placechange_jax"
    )
    given = dataclasses.replace(Config(), paths=PathsConfig(root="~/x", cache_dir="$HOME/c"))
    p = resolve_paths(given).paths
    assert (p.root, p.data_dir, p.cache_dir) == (
        str(tmp_path / "user" / "x"), str(tmp_path / "user" / "x" / "data"), str(tmp_path / "user" / "c"))  # fmt: skip


@pytest.mark.slow
def test_a_python_run_writes_data_and_features_under_the_root(monkeypatch, tmp_path):
    """Before the fix, ``Config(paths=PathsConfig(root=X))`` put the city under ``X/data`` but the
    features in a literal ``./${.root}/features`` folder of the working directory."""
    cwd, root, out = tmp_path / "cwd", tmp_path / "root", tmp_path / "run"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    cfg = dataclasses.replace(Config(), paths=PathsConfig(root=str(root)), output_dir=str(out))
    cfg = replace(cfg, **{"dataset.size": "tiny", "experiment.figures": False,
                          "features.workers": 1, "features.progress": False})  # fmt: skip
    pipeline.run(cfg)
    assert list(cwd.iterdir()) == []  # nothing in the working directory
    # and JAX's compiled programs under root/jax (where this process had not compiled into
    # another test's root already: the cache is process-wide)
    assert {p.name for p in root.iterdir()} - {"jax"} == {"data", "features"}
    assert resolve_paths(cfg).paths.compile_cache == str(root / "jax")
    assert any(Path(root, "features").iterdir()) and any(Path(root, "data").iterdir())
    assert (out / "summary.json").is_file() and (out / "queries.csv").is_file()
    assert (out / "bank" / "CURRENT").exists()
