"""``placechange-bank``: the life of a bank — inspect, grow, shrink, retrain, roll back.

    placechange-bank info bank=DIR                     # places, bytes per place, versions, settings
    placechange-bank versions bank=DIR
    placechange-bank restore bank=DIR version=N        # N written again as the newest version
    placechange-bank remove bank=DIR 'places=[3,4]'     # the places after them are renumbered
    placechange-bank add bank=DIR dataset=folder dataset.root=NEW_SEQ
    placechange-bank retrain bank=DIR dataset=synthetic ['places=[..]'] ['set=[classifier.c=0.5]']

Every operation but ``info`` / ``versions`` writes a new version (:func:`bank_op`); the result is
JSON on stdout, the logs go to stderr. The bank keeps nothing of the map but poses and keyframe
LCF grids, so ``add`` and ``retrain`` train on ``dataset=`` again (:func:`train_places`), with the
bank's recorded config (:func:`bank_config`).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml
from omegaconf import OmegaConf

from placechange_jax import bank as B
from placechange_jax.apps.hydra_app import hydra_main, register_schema, schema
from placechange_jax.bank.info import info
from placechange_jax.config import (
    Config,
    ConfigError,
    DatasetConfig,
    PathsConfig,
    replace,
    validate,
)

__all__ = ["OPS", "BankAppConfig", "bank_op", "bank_config", "renumbering", "train_places"]

OPS = ("info", "versions", "restore", "remove", "add", "retrain")

# Settings an older bank's recorded config may still hold, dropped before it is read: the
# worker-process pool and its `classifier.workers` option are gone (docs/notes/worker-pool.md).
RETIRED_KEYS = (("classifier", "workers"),)


@dataclass(frozen=True)
class BankAppConfig:
    op: str = "info"  # info | versions | restore | remove | add | retrain
    bank: str = "???"  # the bank directory (RUN/bank)
    dataset: DatasetConfig | None = None  # add / retrain: the training data (dataset=NAME ...)
    places: Any = None  # remove: place ids; retrain: the places to retrain (default all)
    version: int | None = None  # restore: the version to bring back
    set: Any = None  # add / retrain: ["classifier.c=0.5", ...] overrides of the bank's config
    # unread: where a real walk's dataset selects nuisance=off (conf/dataset/folder.yaml) it lands
    # here; add / retrain train the new places with the bank's recorded nuisance settings
    nuisance: Any = None
    paths: PathsConfig = field(default_factory=PathsConfig)  # data and feature cache here


# ----------------------------------------------------------------------------- training


def bank_config(bank: B.Bank, dataset: DatasetConfig, paths: PathsConfig, sets: Any) -> Config:
    """The config that trains places like the bank's: its recorded config, a new dataset;
    ``sets`` (``set=[KEY=VALUE, ...]``) overrides keys of it."""
    recorded = dict(bank.manifest["config"])
    for group, key in RETIRED_KEYS:
        if isinstance(recorded.get(group), dict) and key in recorded[group]:
            recorded[group] = {k: v for k, v in recorded[group].items() if k != key}
    base = OmegaConf.merge(schema(Config), recorded)
    cfg: Config = OmegaConf.to_object(base)
    cfg = dataclasses.replace(cfg, dataset=dataset, paths=paths, output_dir=None)
    changes = {}
    for item in sets or ():
        key, eq, value = str(item).partition("=")
        if not eq:
            raise ConfigError(f"set={item!r}: expected KEY=VALUE, e.g. classifier.c=0.5")
        changes[key] = yaml.safe_load(value)
    try:
        cfg = replace(cfg, **changes)
    except (TypeError, AttributeError) as e:
        raise ConfigError(f"set={list(sets)}: {e}") from e
    return validate(cfg)


def train_places(cfg: Config) -> B.Bank:
    """A bank of the places of ``cfg.dataset``: the pipeline's own training stages
    (``pipeline.train_stages``: dataset, features, places, both predictors).

    ``add`` and ``retrain`` need it because the bank keeps nothing of the map (no images, no
    features; only poses and keyframe LCF grids). No loop-closing queries are needed (a new
    sequence need not revisit itself).
    """
    from placechange_jax import pipeline as P

    inputs, _, places, banks = P.train_stages(cfg, queries=False)
    return P.with_places(cfg, inputs, places, banks)


def _need_dataset(cfg: BankAppConfig) -> DatasetConfig:
    if cfg.dataset is None:
        raise ConfigError(
            f"op={cfg.op} needs the training data: dataset=NAME (e.g. dataset=folder "
            "dataset.root=DIR); the bank keeps nothing of the map but poses and keyframe grids"
        )
    return cfg.dataset


def add(bank: B.Bank, new: B.Bank) -> B.Bank:
    """Appends ``new``'s places; refuses a source the bank already holds (retrain it instead)."""
    names = [s["name"] for s in bank.manifest["sources"]]
    for s in new.manifest["sources"]:
        if s["name"] in names and np.isin(names.index(s["name"]), bank.places.source).any():
            raise B.BankError(
                f"dataset {s['name']!r} is already in the bank: use retrain (or remove first)"
            )
    return B.append(bank, new)


def retrain(bank: B.Bank, new: B.Bank, places: Any = None) -> B.Bank:
    """``bank`` with the places of ``new``'s source replaced by ``new``'s (all, or ``places``).

    ``new`` holds every place of that source, re-trained in one vectorised call
    (:func:`train_places`); with ``places`` only those are replaced and the others are kept as
    they are. The re-discovered places must be the bank's (same frames), else BankError.
    """
    name = new.manifest["sources"][0]["name"]
    names = [s["name"] for s in bank.manifest["sources"]]
    if name not in names:
        raise B.BankError(f"dataset {name!r} is not in the bank (sources: {names}); use add")
    ids = np.flatnonzero(bank.places.source == names.index(name))
    if not np.array_equal(bank.places.frames[ids], new.places.frames):
        raise B.BankError(
            f"dataset {name!r}: place discovery now gives {new.n_places} places, the bank holds "
            f"{len(ids)} other ones (upd settings changed?): remove them and add instead"
        )
    if places is None:
        chosen = np.arange(len(ids))  # positions in the source's places
    else:
        pos = {int(p): i for i, p in enumerate(ids)}  # bank place id -> position
        wanted = [int(p) for p in places]
        bad = [p for p in wanted if p not in pos]
        if bad:
            raise ConfigError(f"places={bad}: not places of {name!r} ({ids.tolist()})")
        # a place named twice is retrained once (not joined twice, one place more)
        chosen = np.unique(np.asarray([pos[p] for p in wanted], np.int64))
    keep = np.setdiff1d(np.arange(bank.n_places), ids[chosen])
    order = np.argsort(np.r_[keep, ids[chosen]], kind="stable")  # back to the bank's order
    fresh = B.take(new, chosen)._replace(manifest=bank.manifest)
    fresh = fresh._replace(places=fresh.places._replace(
        source=np.full(len(chosen), names.index(name), np.int32)))  # fmt: skip
    joined = B.append(B.take(bank, keep), fresh)
    return B.take(joined, order)


# ----------------------------------------------------------------------------- operations


def place_ids(places: Any) -> list[int]:
    """``places=`` as a list of ints (``places=3`` is ``[3]``, unset is ``[]``); ConfigError
    naming the setting on anything else (``places=[a]``, ``places=1.5``)."""
    given = [] if places is None else places if isinstance(places, list | tuple) else [places]
    if not all(isinstance(p, int) and not isinstance(p, bool) for p in given):
        raise ConfigError(f"places={places}: expected place ids, e.g. 'places=[3,4]'")
    return [int(p) for p in given]


def renumbering(n_places: int, removed: Any) -> str:
    """Which old place ids became which new ones once ``removed`` are gone, in one line.

    The remaining places keep their order and take the ids 0..n-1, so every place after a
    removed one moves down: removing [1, 4] of 7 gives ``"2..3 -> 1..2, 5..6 -> 3..4"`` (runs of
    consecutive old ids, each with its new ids); ``"none"`` when no id changed.
    """
    keep = np.setdiff1d(np.arange(n_places), np.asarray(removed, np.int64))  # old ids, in order
    new = np.arange(len(keep))  # their new ids
    old, new = keep[keep != new], new[keep != new]  # the places whose id changed
    if not old.size:
        return "none"
    runs = np.split(np.arange(old.size), np.flatnonzero(np.diff(old) != 1) + 1)
    span = lambda ids: f"{ids[0]}" if len(ids) == 1 else f"{ids[0]}..{ids[-1]}"
    return ", ".join(f"{span(old[r])} -> {span(new[r])}" for r in runs)


def bank_op(cfg: BankAppConfig) -> dict[str, Any]:
    """Runs one operation; returns what it did (``version`` written, ``n_places`` ...).

    Every operation but ``info`` / ``versions`` writes a new version; ``remove`` says which
    places were renumbered (``"renumbered": "5..9 -> 3..7"``: ids stay 0..n-1,
    :func:`renumbering`). The plain function the tests call; :func:`main` is its Hydra app.
    """
    if cfg.op not in OPS:
        raise ConfigError(f"op={cfg.op!r}: expected {' | '.join(OPS)}")
    if not cfg.bank or cfg.bank == "???":
        raise ConfigError("bank: give bank=DIR (a run's bank/ folder)")
    root = cfg.bank
    if cfg.op == "info":
        return info(root)
    if cfg.op == "versions":
        return {"versions": B.versions(root)}
    if cfg.op == "restore":  # works when the current version (or CURRENT) is damaged
        if cfg.version is None:
            raise ConfigError("op=restore needs version=N (placechange-bank versions lists them)")
        n = B.restore(root, cfg.version)
        return {"version": n, "n_places": B.load(root).n_places}
    parent = B.current_version(root)
    bank = B.load(root)
    said = {}  # what the operation adds to its result
    if cfg.op == "remove":
        ids = place_ids(cfg.places)
        if not ids:
            raise ConfigError("op=remove needs 'places=[..]' (the place ids to remove)")
        new, what = B.remove(bank, ids), f"remove {ids}"
        said = {"renumbered": renumbering(bank.n_places, ids)}
    else:
        trained = train_places(bank_config(bank, _need_dataset(cfg), cfg.paths, cfg.set))
        if cfg.op == "add":
            new, what = add(bank, trained), f"add {trained.manifest['sources'][0]['name']}"
        else:
            new = retrain(bank, trained, None if cfg.places is None else place_ids(cfg.places))
            what = f"retrain {trained.manifest['sources'][0]['name']} places={cfg.places or 'all'}"
            new = new._replace(manifest={**new.manifest, "config": trained.manifest["config"],
                                         "classifier": trained.manifest["classifier"]})  # fmt: skip
    n = B.save(root, new, op=what, parent=parent)
    return {"version": n, "n_places": new.n_places, "op": what, **said}


# ----------------------------------------------------------------------------- Hydra app


def _job(dcfg) -> None:
    result = bank_op(OmegaConf.to_object(dcfg))
    print(json.dumps(result, indent=1, default=str))


def main() -> None:
    """``placechange-bank OP key=value ...`` (Hydra; config ``conf/bank.yaml``; OP = ``op=OP``);
    the result is JSON on stdout, the logs go to stderr; the project's errors end it with one
    line (errors.py), not a traceback."""
    if len(sys.argv) > 1 and sys.argv[1] in OPS:
        sys.argv[1] = f"op={sys.argv[1]}"
    register_schema("bank_schema", BankAppConfig)
    hydra_main("placechange-bank", "bank", _job)()


if __name__ == "__main__":
    main()
