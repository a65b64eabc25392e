"""Sequences on disk: the synthetic city, the folder format, Malaga; loop-closing queries.

:func:`load_dataset` is the one entry point the pipeline uses: it turns a ``DatasetConfig`` into
the map sequence and the visual experience sequence (DESIGN.md §3, nuisance pseudo-positives).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from placechange_jax.config import DatasetConfig, PathsConfig
from placechange_jax.data.folder import load_experience, load_folder
from placechange_jax.data.malaga import is_malaga, load_malaga
from placechange_jax.data.queries import Queries, loop_closing_refs, select_queries
from placechange_jax.data.sequence import DatasetError, Sequence, travelled_distance, write_folder

__all__ = [
    "DatasetError",
    "Queries",
    "Sequence",
    "expand_path",
    "is_malaga",
    "load_dataset",
    "load_experience",
    "load_folder",
    "load_malaga",
    "loop_closing_refs",
    "select_queries",
    "travelled_distance",
    "write_folder",
]


def expand_path(path: str | os.PathLike) -> Path:
    """``~`` and ``$VAR`` / ``${VAR}`` expanded; an unset variable is an error, not a literal."""
    s = os.path.expanduser(os.path.expandvars(os.fspath(path)))
    if "$" in s:
        raise DatasetError(
            f"path {os.fspath(path)!r}: unresolved variable in {s!r} (unset environment "
            "variable, or a Hydra interpolation that was not resolved)"
        )
    return Path(s)


def _resolved(paths: PathsConfig) -> PathsConfig:
    """Resolves ``${...}`` interpolations left in a PathsConfig built outside Hydra."""
    if not any("${" in str(v) for v in dataclasses.asdict(paths).values()):
        return paths
    from omegaconf import OmegaConf

    return OmegaConf.to_object(OmegaConf.structured(paths))


def _required(value: str | None, setting: str, why: str) -> Path:
    if not value:
        raise DatasetError(f"{setting} is not set: {why}")
    return expand_path(value)


def load_dataset(
    cfg: DatasetConfig, paths: PathsConfig, *, workers: int = 1
) -> tuple[Sequence, Sequence]:
    """-> (map sequence, visual experience sequence).

    ``workers``: processes that render the synthetic city on first use (output is identical).

    * ``synthetic``: the procedural city of ``cfg.city_seed`` and, as the experience, the one of
      ``cfg.experience_seed`` (generated on first use under ``paths.data_dir``).
    * ``folder``: ``load_folder(cfg.root)``; the experience is ``cfg.experience``: a folder
      dataset, a Malaga extract or a plain folder of images (:func:`load_experience`).
    * ``malaga``: ``load_malaga(cfg.root, changes=cfg.changes)``; the experience as above.
    """
    if cfg.name == "synthetic":
        from placechange_jax.data.synthetic import ensure_city

        data_dir = expand_path(_resolved(paths).data_dir)
        city = load_folder(ensure_city(data_dir, cfg.size, cfg.city_seed, workers=workers))
        exp = load_folder(
            ensure_city(data_dir, cfg.size, cfg.experience_seed, experience=True, workers=workers)
        )
        return city, exp
    if cfg.name == "folder":
        root = _required(cfg.root, "dataset.root", "dataset=folder needs dataset.root=PATH")
        seq = load_folder(root)
    elif cfg.name == "malaga":
        root = _required(cfg.root, "dataset.root", "dataset=malaga needs dataset.root=PATH")
        changes = expand_path(cfg.changes) if cfg.changes else None
        seq = load_malaga(root, changes=changes)
    else:
        raise DatasetError(f"dataset.name={cfg.name!r}: expected synthetic | folder | malaga")
    exp_path = _required(
        cfg.experience,
        "dataset.experience",
        f"dataset={cfg.name} needs a visual experience, dataset.experience=PATH (a folder "
        "dataset, a Malaga extract or a folder of images of a different traversal)",
    )
    return seq, load_experience(exp_path)
