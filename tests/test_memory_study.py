"""``experiments.memory_study``'s rows against the pipeline: a row is what ``placechange`` gives
with the overrides it writes beside itself (a rule that spreads the absence otherwise included)."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from omegaconf import OmegaConf

from placechange_jax import pipeline
from placechange_jax.config import compose_config, replace
from placechange_jax.outputs.writers import QUERY_COLUMNS, TEXT_COLUMNS, read_queries_csv

SCORER = "memory_local_s64_a50_r1024"  # the default's scorer
ROWS = ["default", "asig16"]  # the absence's Gaussian at 16 px: its own absence maps


@pytest.fixture(scope="module")
def study(tmp_path_factory, monkeypatch_module):
    from experiments import memory_study

    home = tmp_path_factory.mktemp("home")
    tiny = ["dataset.size=tiny", f"paths.root={home}", f"paths.data_dir={home / 'data'}",
            f"paths.cache_dir={home / 'features'}", "features.workers=1",
            "features.progress=false", "head.absent_gate=inf"]  # fmt: skip
    scorers = {SCORER: (memory_study.SCORERS[SCORER][0], ROWS)}
    monkeypatch_module.setattr(memory_study, "SCORERS", scorers)
    out = home / "study"
    monkeypatch_module.setattr(sys, "argv", ["memory_study", "--cities", "0", "--out", str(out),
                                             "--only", SCORER, "--", *tiny])  # fmt: skip
    memory_study.main()
    return home, out, tiny


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def _columns(path) -> dict[str, np.ndarray]:
    read = read_queries_csv(path)
    return {c: read[c] for c in QUERY_COLUMNS if c not in TEXT_COLUMNS}


@pytest.mark.parametrize("row", ROWS)
def test_a_study_row_is_the_pipeline_run_of_its_overrides(study, row):
    home, out, tiny = study
    (run,) = (out / f"{SCORER}_{row}").iterdir()
    overrides = list(OmegaConf.load(run / ".hydra" / "overrides.yaml"))
    assert set(tiny) <= set(overrides)  # the city's settings travel with the row
    cfg = compose_config([*overrides, "experiment.figures=false"])
    pipeline.run(replace(cfg, output_dir=str(home / "runs" / row)))
    got, want = _columns(run / "queries.csv"), _columns(home / "runs" / row / "queries.csv")
    for c in want:
        np.testing.assert_allclose(got[c], want[c], rtol=1e-6, equal_nan=True, err_msg=c)


def test_the_absence_spread_row_moves_the_ranking(study):
    """Without its own absence maps the 16 px row would repeat the default's ranks."""
    _, out, _ = study
    ranks = [_columns(next((out / f"{SCORER}_{r}").iterdir()) / "queries.csv")["rank"]
             for r in ROWS]  # fmt: skip
    assert not np.array_equal(*ranks)
