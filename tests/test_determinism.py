"""Same config and seed, same machine: bit-identical ``summary.json`` and bank parameters.

Two runs of the tiny city, each extracting its own features into its own cache, must agree on
everything except the stage timings, the output folder and the provenance (time, host).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from placechange_jax import bank as B
from placechange_jax import pipeline
from placechange_jax.apps.hydra_app import paper_config
from placechange_jax.config import Config

VARIABLE = (
    "seconds",
    "peak_rss_mib",
    "output_dir",
    "provenance",
)  # what may differ between two equal runs


def _cfg(root: Path, run: str) -> Config:
    return paper_config(  # the paper's configuration: every stage, LCF and experience included
        **{
            "dataset.size": "tiny",
            "paths.root": str(root),
            "paths.data_dir": str(root / "data"),  # the generated city is shared
            "paths.cache_dir": str(root / run / "features"),  # features extracted twice
            "features.workers": 1,
            "features.progress": False,
            "upd.places_per_frame": 0.1,
            "experiment.figures": False,
            "output_dir": str(root / run / "out"),
        },
    )


def _leaves_with_nan(x, path="") -> list[str]:
    if isinstance(x, dict):
        return [p for k, v in x.items() for p in _leaves_with_nan(v, f"{path}.{k}")]
    if isinstance(x, list):
        return [p for i, v in enumerate(x) for p in _leaves_with_nan(v, f"{path}[{i}]")]
    return [path] if isinstance(x, float) and not math.isfinite(x) else []


def _bank_arrays(out: Path) -> dict[str, np.ndarray]:
    bank = B.load(out / "bank")
    arrays = {}
    for name, cb in (("anomaly", bank.anomaly), ("nuisance", bank.nuisance)):
        leaves = jax.tree_util.tree_leaves_with_path(cb.params)
        arrays |= {f"{name}{jax.tree_util.keystr(k)}": np.asarray(v) for k, v in leaves}
        arrays[f"{name}.trained"] = np.asarray(cb.trained)
    return arrays


@pytest.mark.slow
def test_two_runs_are_bit_identical(tmp_path):
    summaries = [pipeline.run(_cfg(tmp_path, run)) for run in ("a", "b")]
    on_disk = [json.loads((tmp_path / r / "out" / "summary.json").read_text()) for r in "ab"]
    assert on_disk[0]["mean_rank"] == summaries[0]["mean_rank"]
    assert not _leaves_with_nan(on_disk[0]), "NaN / inf in summary.json"
    a, b = ({k: v for k, v in s.items() if k not in VARIABLE} for s in on_disk)
    assert a == b  # floats compared exactly: json round-trips them bit for bit
    ba, bb = _bank_arrays(tmp_path / "a" / "out"), _bank_arrays(tmp_path / "b" / "out")
    assert ba.keys() == bb.keys() and len(ba) > 2
    for k in ba:
        assert ba[k].dtype == bb[k].dtype and ba[k].tobytes() == bb[k].tobytes(), k
