"""Multi-host for real: two ``jax.distributed`` processes on this machine train the tiny city.

Two ``placechange`` processes (coordinator on 127.0.0.1 at a free port, ``num_processes=2``,
CPU collectives over gloo) run ``compute.distributed=true compute.shard=on`` on the tiny city,
whose features a one-process run has cached in a shared temporary ``PLACECHANGE_HOME``: the
place mesh then holds one CPU device per process, each process trains its half of every bank's
places and gets the whole bank back. Checked: the banks equal the one-process run's bit for
bit, so do ``queries.csv`` and the metrics, and only process 0 wrote the run directory.

The one-process reference runs with ``classifier.threads=2``, so its threads cut the places as
the two-process mesh does (first half, second half): the dual solver's result then depends on
nothing else. (A one-device mesh trains all places in one call, whose compiled block differs
in the last bits; on the tiny city the nuisance bank's weights then move by up to ~2e-3.)

Never hangs: every subprocess has a timeout, and both are killed if anything fails.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from placechange_jax import bank as bank_dir

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
REFERENCE_TIMEOUT_S = 900  # generates the tiny city and extracts its features (cold cache)
RUN_TIMEOUT_S = 600  # each of the two processes, features cached
RUN_FILES = {"summary.json", "queries.csv", "bank"}  # what pipeline.run writes (no figures here)
HYDRA_FILES = {".hydra", "main.log"}  # Hydra's own, written by every process


def _env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one CPU device each
    env.update(
        PLACECHANGE_HOME=str(home),
        PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep),
        JAX_PLATFORMS="cpu",
        # CPU collectives between processes (gloo is the default of recent jax; older ones had none)
        JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo",
    )
    return env


def _command(out: Path, *overrides: str) -> list[str]:
    return [
        sys.executable, "-m", "placechange_jax.apps.main", "dataset.size=tiny",
        # both banks trained (the SVM scorer): what the sharded training must reproduce
        "anomaly=other_places",
        "experiment.figures=false", "features.progress=false", f"hydra.run.dir={out}",
        *overrides,
    ]  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tail(path: Path, n: int = 3000) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else "(no log)"


def _run_pair(tmp: Path, env: dict[str, str]) -> list[Path]:
    """Both processes of the distributed run, each into its own run directory."""
    address = f"127.0.0.1:{_free_port()}"
    outs, logs, procs = [tmp / f"p{i}" for i in (0, 1)], [tmp / f"p{i}.log" for i in (0, 1)], []
    try:
        for i in (0, 1):
            cmd = _command(
                outs[i], "compute.distributed=true", "compute.shard=on",
                f"compute.coordinator_address={address}", "compute.num_processes=2",
                f"compute.process_id={i}",
            )  # fmt: skip
            with open(logs[i], "w") as log:
                procs.append(
                    subprocess.Popen(cmd, cwd=tmp, env=env, stdout=log, stderr=subprocess.STDOUT)
                )
        # Both watched together: one that fails ends the test at once (the other, waiting in a
        # collective or at the shutdown barrier, is killed below), none outlives the deadline.
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while any(p.poll() is None for p in procs):
            for i, p in enumerate(procs):
                if p.poll() not in (None, 0):
                    pytest.fail(f"process {i} exited {p.returncode}:\n{_tail(logs[i])}")
            if time.monotonic() > deadline:
                pytest.fail(
                    f"still running after {RUN_TIMEOUT_S} s:\n{_tail(logs[0])}\n{_tail(logs[1])}"
                )
            time.sleep(1)
        for i, p in enumerate(procs):
            assert p.returncode == 0, f"process {i} exited {p.returncode}:\n{_tail(logs[i])}"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return outs


def test_two_processes_train_the_one_process_banks(tmp_path):
    env = _env(tmp_path / "home")
    ref = tmp_path / "ref"
    done = subprocess.run(
        _command(ref, "classifier.threads=2"), cwd=tmp_path, env=env, capture_output=True,
        text=True, timeout=REFERENCE_TIMEOUT_S,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]

    p0, p1 = _run_pair(tmp_path, env)

    # Only process 0 wrote the run: process 1's directory holds Hydra's files alone.
    assert RUN_FILES <= set(os.listdir(p0))
    assert set(os.listdir(p1)) <= HYDRA_FILES, sorted(os.listdir(p1))

    # The mesh spanned both processes (one CPU device each) ...
    summary, one = (json.loads((d / "summary.json").read_text()) for d in (p0, ref))
    assert summary["provenance"]["devices"] == [{"platform": "cpu", "kind": "cpu", "count": 2}]
    assert one["provenance"]["devices"][0]["count"] == 1
    # ... and trained the one-process banks, bit for bit.
    got, want = bank_dir.load(p0 / "bank"), bank_dir.load(ref / "bank")
    for which in ("anomaly", "nuisance"):
        a, b = getattr(got, which), getattr(want, which)
        assert a.n_places == b.n_places >= 2
        np.testing.assert_array_equal(a.trained, b.trained)
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
            np.testing.assert_array_equal(x, y, err_msg=which)
    assert (p0 / "queries.csv").read_text() == (ref / "queries.csv").read_text()
    for key in ("n_places", "n_queries", "mean_rank", "misses", "mean_ap", "mean_auroc"):
        assert summary[key] == one[key], key
