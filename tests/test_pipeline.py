"""End to end on the tiny synthetic city: run(cfg), the `placechange` command, a multirun, bad settings."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from placechange_jax import pipeline
from placechange_jax.apps.hydra_app import paper_config
from placechange_jax.config import Config, ConfigError, replace

REPO = Path(__file__).resolve().parents[1]


def _cfg(root: Path, out: Path, **changes) -> Config:
    """The paper's configuration on the tiny city (appearance places, LCF grids, experience
    positives, top Tn %: the most stages), with ``changes``."""
    base = {
        "dataset.size": "tiny",
        "paths.root": str(root),
        "paths.data_dir": str(root / "data"),
        "paths.cache_dir": str(root / "features"),
        "features.workers": 1,
        "features.progress": False,
        "upd.places_per_frame": 0.1,  # ~6 places on the 60-frame city
        "output_dir": str(out),
    }
    return paper_config(**{**base, **changes})


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("home")


@pytest.fixture(scope="module")
def tiny_summary(home) -> dict:
    return pipeline.run(_cfg(home, home / "run0", **{"experiment.tn_sweep": (10.0, 50.0)}))


def test_run_writes_summary_and_queries(tiny_summary, home):
    s = tiny_summary
    out = home / "run0"
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["mean_rank"] == pytest.approx(s["mean_rank"])
    for key in (
        "n_places",
        "n_queries",
        "mean_rank",
        "median_rank",
        "misses",
        "mean_normalized_rank",
        "recall@1",
        "recall@10",
        "recall@100",
        "bank_bytes",
        "seconds",
        "extractor",
    ):
        assert key in s, key
    assert s["n_queries"] >= 1 and s["n_places"] >= 2
    assert s["frames_without_features"] == {"n": 0, "images": []}
    assert s["geometry_fallbacks"] is None  # anomaly.geometry is off by default
    assert s["absent_queries"] is None  # the paper ranks without a head: nothing reads it
    assert 1 <= s["mean_rank"] and 0 <= s["recall@1"] <= s["recall@10"] <= s["recall@100"] <= 1
    assert s["extractor"]["sift"].startswith("opencv-sift") and s["extractor"]["lcf"]
    assert set(s["tn_sweep"]) == {"10", "50"}
    with open(out / "queries.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == s["n_queries"]
    for r in rows:
        n, kept, rank = int(r["n_features"]), int(r["n_survivors"]), int(r["rank"])
        miss = r["miss"] == "1"
        assert kept <= n and 1 <= rank and (rank == n + 1 if miss else rank <= kept)
    # each query's top-10 share on known nuisances; the summary's is their mean
    shares = [float(r["top10_nuisance_share"]) for r in rows if r["top10_nuisance_share"]]
    assert len(shares) == s["n_nuisance_queries"] > 0
    assert np.mean(shares) == pytest.approx(s["top10_nuisance_share"], abs=1e-5)
    # the method still finds changes: features survive the filter and some query ranks a hit
    assert s["mean_survivor_share"] > 0.3 and s["no_survivors"] == 0
    assert s["misses"] < s["n_queries"] and sum(r["miss"] == "0" for r in rows) >= 1
    assert (out / "bank" / "CURRENT").is_file()  # the versioned, self-contained bank
    assert all((out / f).is_file() for f in s["figures"])
    # every stage is timed under its name, and the summary says what produced it
    assert set(s["seconds"]) == {"dataset", "features", "places", "nuisance", "anomaly", "query",
                                 "outputs", "page"}  # fmt: skip
    assert s["page"] == "report.html" and (out / "report.html").is_file()
    # ... with the peak RSS reached by the end of each stage: a high-water mark, never falling
    peaks = [s["peak_rss_mib"][k]["self"] for k in s["seconds"]]
    assert set(s["peak_rss_mib"]) == set(s["seconds"]) and peaks == sorted(peaks) and peaks[0] > 0
    prov = on_disk["provenance"]
    assert prov["versions"]["jax"] and prov["devices"][0]["count"] >= 1
    assert prov["cpu"]["cores"] >= 1 and "commit" in prov["git"]


def test_tn_only_changes_the_query_stage(tiny_summary, home):
    # the same banks evaluated at Tn=50 by the sweep and by a run with nuisance.tn=50
    s50 = pipeline.run(
        _cfg(home, home / "run50", **{"nuisance.tn": 50.0, "experiment.figures": False})
    )
    assert s50["mean_rank"] == pytest.approx(tiny_summary["tn_sweep"]["50"]["mean_rank"])
    assert s50["n_places"] == tiny_summary["n_places"]
    # the successive-frame matches are cached beside the features and reused by the second run
    assert len(list((home / "features").glob("links-*.npy"))) == 1


def test_bad_settings_fail_clearly(home):
    with pytest.raises(ConfigError, match="nuisance.tn"):
        pipeline.run(_cfg(home, home / "bad", **{"nuisance.tn": 100.0}))
    with pytest.raises(ConfigError, match="upd.threshold"):
        pipeline.run(_cfg(home, home / "bad", **{"upd.threshold": -1.0}))
    with pytest.raises(ConfigError, match="upd.num_places"):
        pipeline.run(_cfg(home, home / "bad", **{"upd.name": "time", "upd.num_places": 10_000}))


def test_no_valid_queries_fails_clearly(home):
    from placechange_jax.data.sequence import DatasetError

    with pytest.raises(DatasetError, match="max_ref_dist_m|min_travel_m|loop"):
        pipeline.run(_cfg(home, home / "bad", **{"dataset.min_travel_m": 1e6}))


def _env(home: Path) -> dict:
    return {**os.environ, "PLACECHANGE_HOME": str(home), "JAX_PLATFORMS": "cpu"}


def test_placechange_command(home, tmp_path):
    run_dir = tmp_path / "cli"
    cmd = [sys.executable, "-m", "placechange_jax.apps.main", "dataset.size=tiny", "upd=time", "upd.num_places=3",
           "nuisance=off", "features.workers=1", "features.progress=false", "experiment.figures=false",
           f"hydra.run.dir={run_dir}"]  # fmt: skip
    subprocess.run(cmd, check=True, env=_env(home), cwd=REPO, timeout=600)
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["n_places"] == 3 and not s["settings"]["nuisance"]["enabled"]
    assert (run_dir / "queries.csv").is_file()


@pytest.mark.slow  # 8-10 s: the default suite stays near 10 min
def test_multirun_smoke(home, tmp_path):
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "placechange_jax.apps.main", "-m", "dataset.size=tiny", "upd=baseline",
           "selection=pose,random", "nuisance=off", "features.workers=1", "features.progress=false",
           "experiment.figures=false", f"hydra.sweep.dir={sweep}"]  # fmt: skip
    subprocess.run(cmd, check=True, env=_env(home), cwd=REPO, timeout=600)
    summaries = sorted(sweep.glob("*/summary.json"))
    assert len(summaries) == 2
    modes = {json.loads(p.read_text())["settings"]["selection"]["name"] for p in summaries}
    assert modes == {"pose", "random"}


def test_a_place_without_features_is_named():
    import numpy as np

    from placechange_jax.config import UPDConfig
    from placechange_jax.features import SiftFeatures
    from placechange_jax.places import make_places

    counts = np.array([5, 3, 0, 0, 4, 2])  # frames 2-3 (place 1 of the time cue) have no SIFT
    sift = SiftFeatures(
        np.zeros((counts.sum(), 128), np.uint8),
        np.zeros((counts.sum(), 5), np.float32),
        np.concatenate([[0], np.cumsum(counts)]),
        "test",
    )
    table, _ = make_places(UPDConfig(name="time", num_places=3), 6, np.zeros((6, 2)))
    with pytest.raises(pipeline.PipelineError, match=r"place 1 \(frames 2\.\.3"):
        pipeline.check_places(sift, table.place.astype(np.int64), table)


@pytest.mark.slow
def test_mlp_family_runs_end_to_end(home):
    s = pipeline.run(
        _cfg(home, home / "mlp", **{"classifier.family": "mlp", "classifier.hidden": 8,
                                    "classifier.steps": 30, "experiment.figures": False})
    )  # fmt: skip
    assert s["settings"]["classifier"]["family"] == "mlp"
    assert 1 <= s["mean_rank"] and s["n_queries"] >= 1
    # its bank reads back (the manifest's dim is the descriptors', not the hidden width)
    from placechange_jax.bank import load

    bank = load(home / "mlp" / "bank")
    assert bank.manifest["dim"] == 128 and bank.anomaly.family == "mlp"
    assert bank.nuisance is not None and bank.anomaly.trained.shape == (s["n_places"],)


# ----------------------------------------------------------------------------- each option
# changes what it should: the trained banks and the survivors, not the summary's copy of it


class _Stages(NamedTuple):
    cfg: Config  # the defaults (Config(): what `placechange` runs) on the tiny city
    inputs: pipeline.Inputs  # with the visual experience, for the options that read it
    feats: pipeline.Features
    places: pipeline.Places
    banks: pipeline.Banks  # both banks under the defaults


def _train(stages: _Stages, what: str, **changes):
    """One bank trained by the pipeline's own stage under ``changes`` (same key each time)."""
    import jax

    cfg = replace(stages.cfg, **changes)
    args = (stages.inputs, stages.feats, stages.places, jax.random.key(7))
    if what == "nuisance":
        family = pipeline.make_family(cfg.classifier, cfg.nuisance.family)
        return pipeline.train_nuisance_bank(cfg, family, *args)
    return pipeline.train_anomaly_bank(cfg, pipeline.make_family(cfg.classifier), *args)


def _params(bank):
    import jax
    import numpy as np

    return np.concatenate([np.asarray(x).ravel() for x in jax.tree_util.tree_leaves(bank.params)])


@pytest.fixture(scope="module")
def stages(home) -> _Stages:
    cfg = replace(Config(), **{
        "dataset.size": "tiny", "paths.root": str(home), "paths.data_dir": str(home / "data"),
        "paths.cache_dir": str(home / "features"), "features.workers": 1,
        "features.progress": False, "experiment.figures": False,
        "output_dir": str(home / "defaults")})  # fmt: skip
    assert (cfg.upd.name, cfg.nuisance.positives, cfg.nuisance.drop) == (
        "baseline", "unmatched", "soft")  # fmt: skip
    with_experience = replace(cfg, **{"nuisance.positives": "farthest_experience"})
    inputs = pipeline.load_inputs(with_experience)
    feats = pipeline.extract_features(with_experience, inputs)
    places = pipeline.discover_places(cfg, inputs, feats)
    staged = _Stages(cfg, inputs, feats, places, None)
    memory = pipeline.build_place_memory(cfg, inputs, feats, places)
    banks = pipeline.Banks(_train(staged, "anomaly"), _train(staged, "nuisance"), memory)
    return staged._replace(banks=banks)


@pytest.mark.parametrize(
    "change",
    [pytest.param({"nuisance.positives": "farthest_experience"}, marks=pytest.mark.slow),
     {"nuisance.positives": "random_experience"},
     pytest.param({"nuisance.matcher": "mutual"}, marks=pytest.mark.slow),
     {"nuisance.matcher": "track"},
     pytest.param({"nuisance.max_negatives": 16}, marks=pytest.mark.slow),
     pytest.param({"nuisance.family": "mlp", "classifier.steps": 20}, marks=pytest.mark.slow)],
)  # fmt: skip
def test_each_nuisance_option_changes_the_nuisance_bank(stages, change):
    """Every nuisance-training option trains another nuisance bank than the default's; a
    matcher also matches other rows and fewer negatives make smaller sets."""
    base, other = stages.banks.nuisance, _train(stages, "nuisance", **change)
    if "nuisance.family" in change:
        assert (base.family, other.family) == ("linear_svm", "mlp")
        return
    assert not np.array_equal(_params(other), _params(base)), change
    if "nuisance.matcher" in change:
        assert other.meta["matched_fraction"] != base.meta["matched_fraction"]
    if "nuisance.max_negatives" in change:
        assert max(other.meta["sizes"]) < max(base.meta["sizes"])


@pytest.mark.parametrize(
    "change",
    [{"anomaly.mining": "farthest"}, {"anomaly.ratio": 0.5}, {"classifier.c": 10.0},
     {"classifier.loss": "squared_hinge"}, {"classifier.scaling": "rootsift"},
     {"classifier.max_points": 64}],
)  # fmt: skip
def test_each_anomaly_and_classifier_option_changes_the_anomaly_bank(stages, change):
    base, other = stages.banks.anomaly, _train(stages, "anomaly", **change)
    assert not np.array_equal(_params(other), _params(base)), change
    if "classifier.max_points" in change or "anomaly.ratio" in change:
        assert sum(other.meta["sizes"]) < sum(base.meta["sizes"])


def test_sampling_seeded_follows_the_seed_and_strided_does_not(stages):
    """Beyond the caps, classifier.sampling=seeded draws another set per anomaly.seed, while
    strided takes the same rows whatever the seed (a retrained bank gives the same answer)."""
    capped = {"classifier.max_points": 64}
    seeded = [
        _params(
            _train(
                stages, "anomaly", **capped, **{"classifier.sampling": "seeded", "anomaly.seed": k}
            )
        )
        for k in (0, 1)
    ]
    strided = [
        _params(
            _train(
                stages, "anomaly", **capped, **{"classifier.sampling": "strided", "anomaly.seed": k}
            )
        )
        for k in (0, 1)
    ]
    assert not np.array_equal(*seeded)
    assert strided[0].tobytes() == strided[1].tobytes()


def _survivors(stages, banks=None, **changes):
    cfg = replace(stages.cfg, **changes)
    family = pipeline.make_family(cfg.classifier)
    stage = pipeline.run_queries(cfg, family, stages.inputs, stages.feats, stages.places,
                                 banks or stages.banks)  # fmt: skip
    return np.asarray(stage.batch.mask).sum(1), np.asarray(stage.result["n_kept"]), stage


def test_each_query_option_changes_the_survivors(stages):
    """The query stage's options on one pair of banks: the nuisance rule, Tn, the decision
    rule's cap and the stage off change which features survive (the soft rule, the default,
    how they rank); the selection the place."""
    n, decision, _ = _survivors(stages, **{"nuisance.drop": "decision"})
    assert (decision <= n).all()
    _, tn10, _ = _survivors(stages, **{"nuisance.drop": "percent", "nuisance.tn": 10.0})
    _, tn50, _ = _survivors(stages, **{"nuisance.drop": "percent", "nuisance.tn": 50.0})
    assert (tn10 >= tn50).all() and tn10.sum() > tn50.sum()
    assert (np.abs(tn10 - 0.9 * n) <= 1).all() and (np.abs(tn50 - 0.5 * n) <= 1).all()
    assert not np.array_equal(decision, tn10) or not np.array_equal(decision, tn50)
    _, capped, _ = _survivors(stages, **{"nuisance.drop": "decision", "nuisance.max_drop": 0.1})
    assert (capped >= decision).all() and (capped >= np.floor(0.9 * n)).all()
    # the stage off: no nuisance bank is trained (pipeline.uses_nuisance), nothing is dropped
    assert not pipeline.uses_nuisance(replace(stages.cfg, **{"nuisance.enabled": False}))
    _, off, off_stage = _survivors(stages, stages.banks._replace(nuisance=None),
                                   **{"nuisance.enabled": False})  # fmt: skip
    np.testing.assert_array_equal(off, n)
    # the soft rule keeps every feature but ranks likely nuisances lower: other ranks than off,
    # and more so at a larger weight
    _, soft, soft_stage = _survivors(stages)
    _, _, heavy = _survivors(stages, **{"nuisance.weight": 2.0})
    np.testing.assert_array_equal(soft, n)
    r_off, r_soft = off_stage.result["rank"], soft_stage.result["rank"]
    assert not np.array_equal(r_off, r_soft) and not np.array_equal(r_soft, heavy.result["rank"])
    pose = _survivors(stages)[2].batch.place
    random = _survivors(stages, **{"selection.name": "random", "selection.seed": 3})[2].batch.place
    assert not np.array_equal(np.asarray(pose), np.asarray(random))


@pytest.mark.slow
def test_c_points_gives_every_point_the_same_weight():
    """classifier.c_points: a place of n points is trained with C * c_points / n — the same bank
    as training each place alone with that C (a plain per-place reference)."""
    import dataclasses as dc

    import jax
    import jax.numpy as jnp
    import numpy as np

    from placechange_jax.config import ClassifierConfig
    from placechange_jax.ops.svm import train_svm_bank
    from placechange_jax.pipeline import make_family
    from placechange_jax.predictors.sets import TrainingSets, gather
    from placechange_jax.predictors.train import train_sets

    rng = np.random.default_rng(0)
    pool = rng.integers(0, 255, (400, 128)).astype(np.uint8)
    sizes = [40, 160]  # two places, 4x apart in size
    rows = np.zeros((2, 160), np.int64)
    mask = np.zeros((2, 160), bool)
    y = np.zeros((2, 160), np.float32)
    for p, n in enumerate(sizes):
        rows[p, :n] = rng.choice(400, n, replace=False)
        mask[p, :n] = True
        y[p, :n] = np.where(np.arange(n) % 2, 1.0, -1.0)
    sets = TrainingSets(rows, y, mask)
    cfg = dc.replace(ClassifierConfig(), c=0.5, c_points=80, threads=1)
    bank = train_sets(make_family(cfg), pool, sets, cfg, jax.random.key(0), "anomaly")
    x, yy, m = gather(pool, sets, np.arange(2), cfg.scaling)
    for p, n in enumerate(sizes):
        ref = train_svm_bank(
            jnp.asarray(x[p : p + 1]), jnp.asarray(yy[p : p + 1]), jnp.asarray(m[p : p + 1]),
            jnp.asarray([0.5 * 80 / n]), tol=cfg.tol,
        )  # fmt: skip
        np.testing.assert_allclose(np.asarray(bank.params.w)[p], np.asarray(ref.w)[0], atol=2e-3)


def test_an_unread_experience_is_neither_generated_nor_loaded(tiny_summary, home, monkeypatch):
    """Unmatched positives (the default) never read the experience: no 8,655-frame city to render."""
    import placechange_jax.data as data

    def refuse(*args, **kwargs):
        raise AssertionError("the experience city was asked for")

    monkeypatch.setattr(data, "_synthetic_experience", refuse)
    cfg = _cfg(home, home / "run0", **{"nuisance.positives": "unmatched"})
    inputs = pipeline.load_inputs(cfg)
    assert inputs.experience is None and pipeline.extract_features(cfg, inputs).experience is None
    summary = pipeline._dataset_summary(cfg, inputs)
    assert summary["experience"] is None and summary["experience_seed"] is None
    with pytest.raises(AssertionError, match="asked for"):  # ... but farthest positives need it
        pipeline.load_inputs(
            _cfg(home, home / "run0", **{"nuisance.positives": "farthest_experience"})
        )


def test_features_stay_memory_mapped_uint8(tiny_summary, home):
    """The map's descriptors are read from the cache as a uint8 memory map, never loaded whole."""
    import numpy as np

    cfg = _cfg(home, home / "run0", **{"nuisance.positives": "farthest_experience"})
    feats = pipeline.extract_features(cfg, pipeline.load_inputs(cfg))
    for sift in (feats.sift, feats.experience):
        assert isinstance(sift.descriptors, np.memmap) and sift.descriptors.dtype == np.uint8
        assert not sift.descriptors.flags.writeable


def test_only_process_zero_writes_the_run_dir(tiny_summary, home, monkeypatch):
    """A multi-host run computes on every process; process 1 returns the summary, writes nothing."""
    out = home / "process1"
    monkeypatch.setattr(pipeline.jax, "process_index", lambda: 1)
    summary = pipeline.run(_cfg(home, out, **{"experiment.tn_sweep": (10.0, 50.0)}))
    assert summary["mean_rank"] == pytest.approx(tiny_summary["mean_rank"])
    assert not out.exists()


@pytest.mark.slow
def test_nuisance_family_differs_from_the_anomaly_family(home):
    """nuisance.family=mlp trains an MLP nuisance bank beside a linear anomaly bank; the bank
    records both, reads back, and placechange-query's scoring gives the run's survivors."""
    import numpy as np

    from placechange_jax import bank as B
    from placechange_jax.apps.query import score
    from placechange_jax.data import load_dataset
    from placechange_jax.features import extract_sift
    from placechange_jax.features.store import sift_from_frames
    from placechange_jax.ranking import Rule

    cfg = _cfg(home, home / "nmlp", **{"nuisance.family": "mlp", "classifier.hidden": 8,
                                       "classifier.steps": 30, "experiment.figures": False})  # fmt: skip
    s = pipeline.run(cfg)
    assert s["settings"]["nuisance"]["family"] == "mlp"
    bank = B.load(home / "nmlp" / "bank")
    assert (bank.anomaly.family, bank.nuisance.family) == ("linear_svm", "mlp")
    assert B.family_of(bank.manifest, "nuisance").name == "mlp"
    # scoring the run's queries from the bank alone reproduces the run's survivor counts
    rows = list(csv.DictReader(open(home / "nmlp" / "queries.csv")))
    seq, _ = load_dataset(cfg.dataset, cfg.paths)
    frames = [int(r["frame"]) for r in rows]
    feats = extract_sift(seq, cfg.features, cfg.paths.cache_dir)
    sub = sift_from_frames([feats.frame(f) for f in frames], feats.extractor)
    out = score(bank, sub, np.array([int(r["place"]) for r in rows]),
                Rule.of_config(cfg.nuisance))  # fmt: skip
    assert out["keep"].sum(1).tolist() == [int(r["n_survivors"]) for r in rows]
    with pytest.raises(ConfigError, match="nuisance.family"):
        pipeline.run(replace(cfg, **{"nuisance.family": "forest"}))


def test_features_workers_zero_is_every_core_in_every_app(tmp_path, monkeypatch):
    """features.workers=0 is one rule (features.n_workers): every core for the processes that
    render and extract, in `placechange` and in `placechange-bank add/retrain` alike (the bank
    app read it as one worker)."""
    import placechange_jax.data as data
    from placechange_jax.apps.bank import train_places

    class Stop(Exception):
        pass

    seen = []

    def load_dataset(dcfg, paths, *, workers=1, experience=True):
        seen.append(workers)
        raise Stop

    monkeypatch.setattr(data, "load_dataset", load_dataset)
    monkeypatch.setattr(pipeline, "load_dataset", load_dataset)
    monkeypatch.setattr(os, "cpu_count", lambda: 7)
    cfg = _cfg(tmp_path, tmp_path / "out", **{"features.workers": 0})
    for stage in (pipeline.load_inputs, train_places):
        with pytest.raises(Stop):
            stage(cfg)
    assert seen == [7, 7]
    seen.clear()
    for stage in (pipeline.load_inputs, train_places):
        with pytest.raises(Stop):
            stage(replace(cfg, **{"features.workers": 3}))
    assert seen == [3, 3]


@pytest.mark.parametrize(
    ("nuisance", "trained", "shown"),
    [({"enabled": True, "drop": "decision", "tn": 30.0}, True, "decision (score > 0)"),
     ({"enabled": True, "drop": "decision", "tn": 30.0, "max_drop": 0.2}, True,
      "decision (score > 0, at most 20 %)"),
     ({"enabled": True, "drop": "percent", "tn": 30.0}, True, "top 30 %"),
     ({"enabled": True, "drop": "soft", "tn": 30.0, "weight": 0.5}, True,
      "soft (ranked by change - 0.5 x nuisance, nothing dropped)"),
     ({"enabled": True, "drop": "percent", "tn": 0.0}, False, "off"),  # no bank trained
     ({"enabled": False, "drop": "decision", "tn": 0.0}, False, "off")],
)  # fmt: skip
def test_console_summary_names_the_nuisance_rule_that_ran(capsys, nuisance, trained, shown):
    """The console table says which filter the queries went through: under drop=decision Tn
    plays no part (it printed 'Tn=30 %' for every rule)."""
    from placechange_jax.outputs.writers import print_summary

    s = {"dataset": {"sequence": "city"}, "n_places": 6, "n_queries": 3, "mean_rank": 2.0,
         "settings": {"upd": {"upd": "baseline"}, "nuisance": nuisance,
                      "selection": {"name": "pose"}},
         "median_rank": 2.0, "misses": 0, "recall@1": 0.5, "recall@10": 1.0, "recall@100": 1.0,
         "seconds": {"dataset": 1.0}, "peak_rss_mib": {"dataset": {"self": 100.0}},
         "output_dir": "/x", "nuisance_matched_fraction": 0.5 if trained else None}  # fmt: skip
    print_summary(s)
    line = next(ln for ln in capsys.readouterr().err.splitlines() if "nuisance" in ln)
    assert shown in line and "Tn" not in line, line


def test_self_novelty_is_cached_beside_the_features(stages, tmp_path, monkeypatch):
    """The default memory's rows' self-novelty is measured once per map: a second build reads
    the cache (the same bits, no kernel call), another gap is another entry, and a damaged entry
    is measured again."""
    from placechange_jax.predictors import memory as M

    inputs, feats, places = stages.inputs, stages.feats, stages.places
    cfg = replace(stages.cfg, **{"paths.cache_dir": str(tmp_path / "cache")})  # an empty cache
    assert cfg.anomaly.normalise == "local"
    calls = []
    real = M._full_novelty
    monkeypatch.setattr(M, "_full_novelty", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = pipeline.build_place_memory(cfg, inputs, feats, places)
    files = sorted((tmp_path / "cache").glob("novelty-*.npz"))
    assert len(calls) == 1 and len(files) == 1
    again = pipeline.build_place_memory(cfg, inputs, feats, places)
    assert len(calls) == 1  # read from the cache
    np.testing.assert_array_equal(again.novelty, first.novelty)
    np.testing.assert_array_equal(again.reach, first.reach)
    np.testing.assert_array_equal(first.novelty, stages.banks.memory.novelty)  # the fixture's
    gap2 = replace(cfg, **{"anomaly.gap": 2})
    pipeline.build_place_memory(gap2, inputs, feats, places)
    assert len(calls) == 2 and len(list((tmp_path / "cache").glob("novelty-*.npz"))) == 2
    # the default measures 1024 rows per place; every row is its own entry, and agrees with it
    assert cfg.anomaly.novelty_rows == 1024
    every = pipeline.build_place_memory(replace(cfg, **{"anomaly.novelty_rows": None}), inputs,
                                        feats, places)  # fmt: skip
    assert len(calls) == 3 and len(list((tmp_path / "cache").glob("novelty-*.npz"))) == 3
    measured = np.isfinite(first.novelty)
    assert measured.sum() == sum(min(1024, n) for n in np.diff(first.offsets)) < len(measured)
    assert np.isfinite(every.novelty).all()
    np.testing.assert_array_equal(first.novelty[measured], every.novelty[measured])
    ratio = replace(cfg, **{"anomaly.normalise": "ratio"})  # reads every row's: not sampled
    assert pipeline.novelty_sample(ratio.anomaly) is None
    good = files[0].read_bytes()
    for n, bad in enumerate((b"not an npz", good[: len(good) // 2]), start=4):  # garbage, cut
        files[0].write_bytes(bad)
        damaged = pipeline.build_place_memory(cfg, inputs, feats, places)
        assert len(calls) == n
        np.testing.assert_array_equal(damaged.novelty, first.novelty)


def test_neighbour_distances_are_stored_and_cached_beside_the_features(
    stages, tmp_path, monkeypatch
):
    """The default head reads the absence, so the memory stores its rows' neighbour distances
    (measured once per map, then read from the cache with the same bits); a head without the
    absence builds a memory without them, and a damaged entry is measured again."""
    from placechange_jax.ranking import absent

    inputs, feats, places = stages.inputs, stages.feats, stages.places
    cfg = replace(stages.cfg, **{"paths.cache_dir": str(tmp_path / "cache")})
    calls = []
    real = absent.neighbour_distances
    monkeypatch.setattr(absent, "neighbour_distances",
                        lambda *a, **k: calls.append(1) or real(*a, **k))  # fmt: skip
    first = pipeline.build_place_memory(cfg, inputs, feats, places)
    assert first.near_frames == absent.FRAMES and len(calls) == 1
    np.testing.assert_array_equal(first.near, real(first._replace(near=None), "l2"))
    assert np.isfinite(first.near).mean() > 0.99  # a place of one frame has none
    again = pipeline.build_place_memory(cfg, inputs, feats, places)
    assert len(calls) == 1
    np.testing.assert_array_equal(again.near, first.near)
    np.testing.assert_array_equal(stages.banks.memory.near, first.near)  # the fixture's
    off = pipeline.build_place_memory(replace(cfg, **{"head.absent_weight": 0.0}), inputs, feats,
                                      places)  # fmt: skip
    assert off.near is None and off.near_frames == 0 and len(calls) == 1
    (entry,) = (tmp_path / "cache").glob("near-*.npy")
    entry.write_bytes(b"not an array")
    damaged = pipeline.build_place_memory(cfg, inputs, feats, places)
    assert len(calls) == 2
    np.testing.assert_array_equal(damaged.near, first.near)


def test_the_links_cache_replaces_a_damaged_entry(stages, tmp_path, monkeypatch):
    """The mutual-NN links of successive map frames are cached beside the features; a garbage,
    cut or wrong-typed entry is matched again and replaced, never a traceback from ``np.load``."""
    inputs, feats = stages.inputs, stages.feats
    cfg = replace(stages.cfg, **{"paths.cache_dir": str(tmp_path / "cache")})
    calls = []
    real = pipeline.S.match_links
    monkeypatch.setattr(pipeline.S, "match_links", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = pipeline.cached_links(inputs.seq, feats.sift, inputs.map_frames, cfg)
    (entry,) = (tmp_path / "cache").glob("links-*.npy")
    assert len(calls) == 1 and first.shape == (feats.sift.n_features,)
    np.testing.assert_array_equal(pipeline.cached_links(inputs.seq, feats.sift, inputs.map_frames,
                                                        cfg), first)  # fmt: skip
    assert len(calls) == 1  # read back
    good = entry.read_bytes()
    np.save(tmp_path / "floats.npy", first.astype(np.float32))
    wrong_type = (tmp_path / "floats.npy").read_bytes()
    for n, bad in enumerate((b"garbage", good[: len(good) // 2], wrong_type), start=2):
        entry.write_bytes(bad)
        again = pipeline.cached_links(inputs.seq, feats.sift, inputs.map_frames, cfg)
        assert len(calls) == n
        np.testing.assert_array_equal(again, first)
        assert entry.read_bytes() == good  # replaced by a whole entry
