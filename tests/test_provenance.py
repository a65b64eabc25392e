"""provenance(): the commit, the versions and the machine recorded in every summary.json."""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from placechange_jax.outputs import provenance as P

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(cwd, *args: str) -> str:
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t",
           "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}  # fmt: skip
    done = subprocess.run(["git", *args], cwd=cwd, env=env, check=True, capture_output=True)
    return done.stdout.decode().strip()


@needs_git
def test_git_state_of_a_checkout_clean_then_dirty(tmp_path):
    _git(tmp_path, "init", "-q")
    (tmp_path / "__init__.py").write_text("x = 1\n")
    _git(tmp_path, "add", "__init__.py")
    _git(tmp_path, "commit", "-q", "-m", "first")
    head = _git(tmp_path, "rev-parse", "HEAD")
    assert P.git_state(tmp_path) == {"commit": head, "dirty": False}
    (tmp_path / "run.log").write_text("an untracked output\n")
    assert P.git_state(tmp_path)["dirty"] is False  # untracked files are not code changes
    (tmp_path / "__init__.py").write_text("x = 2\n")
    assert P.git_state(tmp_path) == {"commit": head, "dirty": True}


@needs_git
def test_not_a_checkout_says_so(tmp_path):
    state = P.git_state(tmp_path)
    assert state["commit"] is None and state["dirty"] is None
    assert "not a git checkout" in state["error"]
    # a copy of the package inside some other repository (a venv in a checkout) is not its code
    _git(tmp_path, "init", "-q")
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "__init__.py").write_text("")
    assert P.git_state(tmp_path / "site")["commit"] is None


def test_versions_are_the_installed_ones():
    import cv2

    v = P.versions()
    assert v["python"] == platform.python_version()
    assert v["numpy"] == metadata.version("numpy") and v["numpy"].startswith(np.__version__[:3])
    assert v["opencv"] == cv2.__version__
    for name in ("jax", "jaxlib", "flax", "optax"):
        assert v[name] == metadata.version(name), name


def test_devices_and_cpu():
    import jax

    devs = P.devices()
    assert sum(d["count"] for d in devs) == len(jax.devices())
    assert {d["platform"] for d in devs} == {d.platform for d in jax.devices()}
    assert P.cpu_model() and isinstance(P.cpu_model(), str)


def test_cpu_model_from_cpuinfo_and_fallback(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Test CPU @ 1GHz\n")
    assert P.cpu_model(info) == "Test CPU @ 1GHz"
    fallback = platform.processor() or platform.machine() or None
    assert P.cpu_model(tmp_path / "missing") == fallback
    # an ARM board names its model after the processors' blocks, past a blank line
    info.write_text("processor\t: 0\nBogoMIPS\t: 108.00\n\nHardware\t: BCM2835\nModel\t\t: Pi 4\n")
    assert P.cpu_model(info) == "BCM2835"


def test_cpu_text_names_what_is_known():
    cpu = {"model": "AMD EPYC", "cores": 2, "family": "26", "model_id": "2", "l2": "1024K"}
    assert P.cpu_text(cpu) == "AMD EPYC (family 26, model 2, L2 1024K), 2 cores"
    assert P.cpu_text({"model": "AMD EPYC", "cores": 2, "l2": None}) == "AMD EPYC, 2 cores"
    assert P.cpu_text({}) == "unknown CPU"  # no model name found: not "None" on the page


def test_cpu_id_reads_the_first_processor_and_its_l2(tmp_path):
    info = tmp_path / "cpuinfo"
    block = "processor\t: {i}\ncpu family\t: {f}\nmodel\t\t: {m}\nmodel name\t: AMD EPYC\n\n"
    info.write_text(block.format(i=0, f=26, m=2) + block.format(i=1, f=25, m=1))
    caches = tmp_path / "cache"
    levels = [("1", "48K"), ("1", "32K"), ("2", "1024K"), ("3", "32768K")]
    for i, (level, size) in enumerate(levels):
        (caches / f"index{i}").mkdir(parents=True)
        (caches / f"index{i}" / "level").write_text(level + "\n")
        (caches / f"index{i}" / "size").write_text(size + "\n")
    # "model name" is not "model"; the second processor's numbers are not read
    assert P.cpu_id(info, caches) == {"family": "26", "model_id": "2", "l2": "1024K"}
    assert P.cpu_id(tmp_path / "missing", tmp_path / "none") == {
        "family": None, "model_id": None, "l2": None}  # fmt: skip
    assert set(P.provenance()["cpu"]) >= {"model", "cores", "family", "model_id", "l2"}


def test_provenance_is_json_and_names_this_checkout():
    p = json.loads(json.dumps(P.provenance()))
    assert set(p) >= {"git", "versions", "devices", "cpu"}
    assert p["cpu"]["cores"] == os.cpu_count()
    git = p["git"]
    checkout = (Path(__file__).resolve().parents[1] / ".git").exists()  # a worktree: a file
    if checkout:  # the tests normally run from the checkout itself: it must be named
        assert git["commit"] is not None, git
    if git["commit"] is not None:
        assert len(git["commit"]) == 40 and isinstance(git["dirty"], bool)
    else:
        assert "error" in git
