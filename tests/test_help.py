"""The apps' command lines: each ``--help`` names its own arguments, and stdout carries results
only (every log line, JAX's backend probing included, goes to stderr)."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from placechange_jax.apps.bank import BankAppConfig
from placechange_jax.apps.hydra_app import CONF_DIR, register_schema
from placechange_jax.apps.query import QueryConfig


def _run(module: str, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", f"placechange_jax.apps.{module}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=cwd)


def _help(module: str) -> str:
    done = _run(module, "--help")
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.parametrize(
    ("module", "prog", "schema"),
    [("query", "placechange-query", QueryConfig), ("bank", "placechange-bank", BankAppConfig)],
)
def test_each_app_help_names_its_own_arguments(module, prog, schema):
    text = _help(module)
    assert text.startswith(f"{prog}:") and "powered by Hydra" not in text
    lines = text.splitlines()
    for f in dataclasses.fields(schema):  # every argument: a line of its own, with what it does
        line = next((ln for ln in lines if re.match(rf"\s*{f.name}[=.]", ln)), None)
        assert line is not None and len(line.split()) > 2, f.name
    for other in ("row ", "upd ", "experiment ", "selection "):  # the main app's groups
        assert not any(ln.lstrip().startswith(other) for ln in lines), other


@pytest.mark.slow
def test_query_help_lists_the_names_of_its_choices():
    text = _help("query")
    assert "frame | mean | keyframe" in text  # pose=, from names.POSE_MODES
    assert "percent | decision | soft" in text  # drop=, from names.DROP_RULES


@pytest.mark.slow
def test_bank_help_lists_its_operations_and_dataset_options():
    text = _help("bank")
    for op in ("info", "versions", "restore", "remove", "add", "retrain"):
        assert any(ln.startswith(op + " ") for ln in text.splitlines()), op
    assert "renumbered" in text
    assert "synthetic" in text and "folder" in text  # dataset= options, from conf/dataset/


def test_main_help_footer_and_group_blurbs():
    text = _help("main")
    assert "banks/" not in text and "bank/" in text and "report.html" in text
    blurb = {ln.split()[0]: ln for ln in text.splitlines() if ln.startswith("  ") and ln.strip()}
    assert "place memory" in blurb["anomaly"] and "soft" in blurb["nuisance"]


# Every app's config and the overrides it needs to compose. `placechange` (config) joins once
# conf/config.yaml selects `override hydra/job_logging: placechange` (and hydra_logging).
APP_CONFIGS = [("config", []), ("query", ["bank=b", "images=[a.png]"]), ("bank", ["bank=b"])]


@pytest.mark.parametrize(("config_name", "overrides"), APP_CONFIGS)
def test_every_log_handler_writes_to_stderr(config_name, overrides):
    from placechange_jax.config import register_configs

    register_configs()
    register_schema("query_schema", QueryConfig)
    register_schema("bank_schema", BankAppConfig)
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name=config_name, return_hydra_config=True, overrides=overrides)
    for which in ("job_logging", "hydra_logging"):
        handlers = cfg.hydra[which]["handlers"]
        streams = [h["stream"] for h in handlers.values() if "StreamHandler" in h["class"]]
        assert streams and set(streams) == {"ext://sys.stderr"}, which
    assert cfg.hydra.job_logging.loggers.jax.level == "WARNING"  # the backend probing


def test_query_stdout_has_no_log_line(tmp_path):
    """The query app's stdout is its per-image lines alone: JAX's "Unable to initialize backend"
    INFO line (logged while the bank loads) and the error go to stderr."""
    from test_bank_cli import _small_bank

    bank = _small_bank(tmp_path / "bank")
    done = _run("query", f"bank={bank}", "images=[missing.png]", f"output_dir={tmp_path / 'q'}",
                cwd=tmp_path)  # fmt: skip
    assert done.returncode == 2 and done.stdout == "", done.stdout
    assert done.stderr.strip().splitlines()[-1].startswith("placechange-query: error: images[0]")
    assert (tmp_path / "q" / "query.log").is_file()  # output_dir is the run folder


def test_query_output_dir_is_the_run_folder(tmp_path):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        register_schema("query_schema", QueryConfig)
        cfg = compose(config_name="query", return_hydra_config=True,
                      overrides=["bank=b", "images=[a.png]", f"output_dir={tmp_path}"])  # fmt: skip
    assert cfg.hydra.run.dir == str(tmp_path)
