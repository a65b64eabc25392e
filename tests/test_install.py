"""A non-editable install (the built wheel) runs the apps from any folder: ``conf/`` ships inside
the package (``setup.py``); an install without it ends in one line saying what to do."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Builds a wheel (pip fetches the build backend, as `pip install -e .` does) and installs it.
pytestmark = pytest.mark.slow


def _pip(*args: str, cwd: Path) -> None:
    cmd = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args]
    subprocess.run(cmd, check=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The wheel of a copy of the checkout (a build writes build/ and *.egg-info where it
    runs), installed without its dependencies (the test's environment has them) into a folder."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    junk = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for name in ("placechange_jax", "conf"):
        shutil.copytree(REPO / name, src / name, ignore=junk)
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(REPO / name, src / name)
    _pip("wheel", "--no-deps", "-w", str(tmp / "dist"), str(src), cwd=tmp)
    (wheel,) = (tmp / "dist").glob("placechange_jax-*.whl")
    _pip("install", "--no-deps", "--target", str(tmp / "site"), str(wheel), cwd=tmp)
    return tmp / "site"


def _script(site: Path, name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(site)}  # the installed copy, not the checkout
    env.pop("HYDRA_FULL_ERROR", None)
    return subprocess.run([str(site / "bin" / name), *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=180)  # fmt: skip


def test_the_wheel_runs_placechange_from_another_folder(site, tmp_path):
    done = _script(site, "placechange", "--cfg", "job", "nuisance.weight=0.25", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "weight: 0.25" in done.stdout and "dataset:" in done.stdout
    where = subprocess.run(
        [sys.executable, "-c", "import placechange_jax.apps.hydra_app as h; print(h.CONF_DIR)"],
        capture_output=True, text=True, check=True, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(site)},
    )  # fmt: skip
    assert Path(where.stdout.strip()) == site / "placechange_jax" / "conf"
    helped = _script(site, "placechange-bank", "--help", cwd=tmp_path)  # the help files too
    assert helped.returncode == 0 and helped.stdout.startswith("placechange-bank:")


def test_an_install_without_conf_says_so_in_one_line(site, tmp_path):
    bare = tmp_path / "site"
    shutil.copytree(site, bare, ignore=shutil.ignore_patterns("conf"), symlinks=True)
    done = _script(bare, "placechange", "--cfg", "job", cwd=tmp_path)
    assert done.returncode == 2 and done.stdout == ""
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("placechange: error: no config.yaml in") and "pip install -e ." in line
