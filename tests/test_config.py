"""The Hydra config: composition, typed schema errors, range checks naming the setting."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ValidationError

from placechange_jax.apps.main import CONF_DIR, config_groups
from placechange_jax.config import (
    Config,
    ConfigError,
    compose_config,
    register_configs,
    replace,
    validate,
)

register_configs()


def _compose(overrides: list[str]) -> Config:
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        dcfg = compose(config_name="config", overrides=overrides)
    return OmegaConf.to_object(dcfg)


def test_defaults_compose_to_frozen_dataclasses():
    cfg = _compose([])
    assert isinstance(cfg, Config)
    assert cfg.dataset.name == "synthetic" and cfg.upd.name == "baseline"
    assert cfg.nuisance.positives == "unmatched" and cfg.classifier.sampling == "strided"
    assert cfg.nuisance.enabled and cfg.nuisance.tn == 30.0
    with pytest.raises(AttributeError):
        cfg.seed = 3  # frozen


def _flat(x, prefix: str = "") -> dict:
    """A config as YAML holds it, flat: ``{"nuisance.drop": "decision", ...}`` (tuples as lists)."""
    if dataclasses.is_dataclass(x):
        x = {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {k: v for key, sub in x.items() for k, v in _flat(sub, f"{prefix}{key}.").items()}
    return {prefix[:-1]: list(x) if isinstance(x, tuple | list) else x}


def test_the_dataclasses_default_to_what_conf_composes():
    """Config() is what `placechange` runs (one source of defaults): every setting of the
    composed default config equals the dataclass default, but two handled here: ``paths`` are
    Hydra interpolations (`${oc.env:PLACECHANGE_HOME,...}`, resolved when composed) and
    ``output_dir`` is filled from Hydra's run dir by the console script (None in both)."""
    composed, default = _compose([]), Config()
    assert composed.output_dir is None and default.output_dir is None
    raw = OmegaConf.to_container(OmegaConf.load(Path(CONF_DIR) / "paths" / "default.yaml"))
    assert dataclasses.asdict(default.paths) == raw  # the same interpolations ...
    assert composed.paths == OmegaConf.to_object(OmegaConf.structured(default.paths))  # resolved
    conf, dataclass = _flat(composed), _flat(default)
    assert conf.keys() == dataclass.keys()
    differ = {key: (conf[key], dataclass[key]) for key in conf
              if conf[key] != dataclass[key] and not key.startswith("paths.")}  # fmt: skip
    assert not differ, f"conf vs dataclass default: {differ}"


def test_normative_overrides():
    cfg = _compose([
        "dataset.size=tiny", "upd=time", "upd.num_places=7", "nuisance=off", "anomaly.mining=farthest",
        "selection=random", "seed=4",
    ])  # fmt: skip
    assert (cfg.dataset.size, cfg.upd.name, cfg.upd.num_places) == ("tiny", "time", 7)
    assert not cfg.nuisance.enabled and cfg.anomaly.mining == "farthest"
    assert cfg.selection.name == "random" and cfg.seed == 4
    cfg = _compose(["nuisance=on", "nuisance.tn=50", "upd=appearance", "upd.threshold=0.5"])
    assert cfg.nuisance.tn == 50.0 and cfg.upd.threshold == 0.5


def test_table_a_rows_compose():
    cfg = _compose(["experiment=table_a", "row=time80"])
    assert cfg.upd.name == "time" and cfg.upd.places_per_frame == pytest.approx(0.02386)
    assert list(cfg.experiment.tn_sweep) == [10, 20, 30, 40, 50]


PAPER = {
    "nuisance": {"enabled": True, "tn": 30.0, "drop": "percent", "matcher": "mutual",
                 "positives": "farthest_experience", "max_negatives": 1024},
    "classifier": {"family": "linear_svm", "loss": "hinge", "c": None, "max_points": 2048,
                   "sampling": "seeded"},
    "upd": {"name": "appearance", "places_per_frame": 0.038},
    "anomaly": {"scorer": "svm", "mining": "other_places"},
}  # fmt: skip


REAL_WALKS = ["dataset=folder", "dataset=gardenspoint", "dataset=malaga"]


@pytest.mark.parametrize("walk", REAL_WALKS)
def test_a_real_walk_turns_the_nuisance_stage_off_unless_asked(walk):
    """On Gardens Point's validation half the stage cost AP and AUROC (docs/results.md, "Real
    walks"): a real walk's dataset selects nuisance=off; the command line, the paper and issue
    23's pinned default still turn it on, with the very settings they have on the cities."""
    walk_cfg = [walk, "dataset.root=/x"]
    assert not _compose(walk_cfg).nuisance.enabled
    assert _compose(walk_cfg + ["nuisance=on"]).nuisance == _compose(["nuisance=on"]).nuisance
    for pinned in ("experiment=paper", "experiment=memory_soft"):
        assert _compose(walk_cfg + [pinned]).nuisance == _compose([pinned]).nuisance, pinned
    assert _compose(["dataset=pcd", "dataset.root=/x"]).nuisance.enabled  # TSUNAMI tied: kept
    assert _compose([]).nuisance.enabled  # the synthetic cities keep it


def test_memory_soft_pins_issue_23s_default():
    """``experiment=memory_soft`` is the default every later one is paired against: the plain
    memory (every row, k 1, the selected place, no metric, no self-normalisation, no geometry),
    the soft rule at weight 0.5 and the rule's own order, whatever today's defaults are."""
    cfg = _compose(["experiment=memory_soft"])
    a = cfg.anomaly
    assert (a.scorer, a.coreset, a.k, a.scope, a.projection) == ("memory", 1.0, 1, "place", "none")
    assert (a.normalise, a.geometry) == ("none", "none")
    n = cfg.nuisance
    assert (n.enabled, n.drop, n.weight, n.matcher, n.positives) == (
        True,
        "soft",
        0.5,
        "ratio",
        "unmatched",
    )
    assert (cfg.head.size, cfg.head.rest_weight) == (0, 0.0)
    assert (_compose([]).anomaly.normalise, _compose([]).head.size) != ("none", 0)  # not today's


@pytest.mark.parametrize("walk", REAL_WALKS)
def test_the_bank_app_still_takes_a_real_walk(walk):
    """``placechange-bank add dataset=folder ...`` composes (the walk's nuisance choice lands in
    an unread field: the bank's recorded settings train the new places)."""
    from placechange_jax.apps.bank import BankAppConfig
    from placechange_jax.apps.hydra_app import register_schema

    register_schema("bank_schema", BankAppConfig)  # as placechange-bank's main does
    cfg = compose_config(["op=add", "bank=/b", walk, "dataset.root=/x"], config_name="bank")
    assert isinstance(cfg, BankAppConfig) and cfg.dataset.root == "/x"


@pytest.mark.parametrize("extra", [[], ["experiment=table_a", "row=tn30_ts100"]])
def test_paper_config_pins_the_papers_settings(extra):
    """experiment=paper (and Table A's rows, which start from it) is the paper's method, and
    its file names every one of those keys, so moving a project default cannot move it."""
    cfg = _compose(["experiment=paper", *extra])
    pinned = OmegaConf.load(Path(CONF_DIR) / "experiment" / "paper.yaml")
    for group, keys in PAPER.items():
        for key, want in keys.items():
            got = getattr(getattr(cfg, group), key)
            if not (extra and group == "upd"):  # a Table A row sets its own places
                assert got == (pytest.approx(want) if isinstance(want, float) else want), key
            assert key in pinned[group], f"experiment/paper.yaml does not pin {group}.{key}"
    assert cfg.dataset.experience_seed is None  # each city its own experience city (seed + 100)


@pytest.mark.parametrize("override", ["upd.bogus=1", "nuisance.tn=abc", "dataset.n_queries=1.5"])
def test_wrong_key_or_type_fails_at_start(override):
    with pytest.raises((ConfigCompositionException, ValidationError)):
        _compose([override])


@pytest.mark.parametrize(
    "changes, setting",
    [
        ({"nuisance.tn": 100.0}, "nuisance.tn"),
        ({"nuisance.tn": -1.0}, "nuisance.tn"),
        ({"upd.threshold": 0.0}, "upd.threshold"),
        ({"upd.num_places": 0}, "upd.num_places"),
        ({"dataset.name": "folder"}, "dataset.root"),
        ({"classifier.c": -1.0}, "classifier.c"),
        ({"selection.name": "gps"}, "selection.name"),
        ({"experiment.tn_sweep": (10.0, 120.0)}, "experiment.tn_sweep"),
        ({"nuisance.drop": "top"}, "nuisance.drop"),
        ({"nuisance.weight": -0.5}, "nuisance.weight"),
        ({"nuisance.weight": float("inf")}, "nuisance.weight"),  # accepted before (nan was not)
        ({"experiment.weight_sweep": (0.5, float("nan"))}, "experiment.weight_sweep"),
        ({"anomaly.normalise": "zscore"}, "anomaly.normalise"),
        ({"anomaly.gap": 0}, "anomaly.gap"),
        ({"anomaly.alpha": 1.5}, "anomaly.alpha"),
        ({"anomaly.geometry": "affine"}, "anomaly.geometry"),
        ({"anomaly.geometry_weight": -0.1}, "anomaly.geometry_weight"),
        ({"anomaly.radius": float("inf")}, "anomaly.radius"),
        ({"anomaly.sigma": 0.0}, "anomaly.sigma"),
        ({"anomaly.novelty_rows": 0}, "anomaly.novelty_rows"),
        ({"anomaly.normalise": "locale"}, "anomaly.normalise"),
        ({"classifier.family": "svm"}, "classifier.family"),
        ({"anomaly.scorer": "patchcore"}, "anomaly.scorer"),
        ({"anomaly.scope": "map"}, "anomaly.scope"),
    ],
)
def test_out_of_range_settings_are_named(changes, setting):
    with pytest.raises(ConfigError, match=setting.replace(".", r"\.")):
        validate(replace(Config(), **changes))


def _cli(*args: str) -> str:
    cmd = [sys.executable, "-m", "placechange_jax.apps.main", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True,
                          cwd=Path(CONF_DIR).parent)  # fmt: skip
    return done.stdout


@pytest.mark.slow
def test_help_names_the_app_and_offers_no_schema():
    text = _cli("--help")
    assert text.startswith("placechange:") and "powered by Hydra" not in text
    assert "_schema" not in text
    groups = [p.name for p in Path(CONF_DIR).iterdir() if p.is_dir() and p.name != "hydra"]
    for group in groups:  # every group is listed with its own description line
        line = next((ln for ln in text.splitlines() if ln.startswith(f"  {group} ")), None)
        assert line is not None and len(line.split()) > 2, group
    assert "synthetic*" in text and "baseline*" in text  # the current choices
    assert "time*" in _cli("upd=time", "--help")


def test_cfg_job_still_prints_the_config():
    text = _cli("--cfg", "job", "nuisance.tn=12")
    assert "tn: 12" in text and "dataset:" in text and "hydra:" not in text


def test_config_groups_lists_files_only(tmp_path):
    for rel in ("b/x.yaml", "b/y.yaml", "a/only.yaml", "hydra/help/h.yaml"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    text = config_groups({"a": "the a group"}, {"b": "y", "a": None}, str(tmp_path))
    assert text.splitlines() == [
        "  a           the a group", "              only",
        "  b           ", "              x, y*",
    ]  # fmt: skip


def test_a_setting_the_rule_ignores_is_named_once():
    """nuisance.tn under the soft rule, and a sweep over it, changed nothing and said nothing
    (the report then showed +0.0 % [+0.0, +0.0]): each gets one line naming what the rule reads."""
    from placechange_jax.ranking.rule import ignored_settings

    soft = replace(Config(), **{"nuisance.tn": 10.0}).nuisance
    lines = ignored_settings(soft, {"tn": (10.0, 50.0), "max_drop": (), "weight": (0.25,)})
    assert len(lines) == 2 and "nuisance.tn=10" in lines[0] and "nuisance.weight" in lines[0]
    assert "experiment.tn_sweep" in lines[1] and "experiment.weight_sweep" in lines[1]
    assert ignored_settings(Config().nuisance, {"tn": (), "max_drop": (), "weight": ()}) == []
    percent = replace(Config(), **{"nuisance.drop": "percent", "nuisance.weight": 2.0}).nuisance
    assert ignored_settings(percent, {"tn": (10.0,)}) == [
        "nuisance.weight=2 is ignored by nuisance.drop=percent (it reads nuisance.tn)"
    ]
