"""Sequences on disk: the synthetic city, the folder format, PCD, Malaga; loop-closing queries.

:func:`load_dataset` is the one dispatcher the pipeline uses: it turns a ``DatasetConfig`` into
the map sequence and the visual experience sequence (docs/design.md §3, nuisance pseudo-positives);
:func:`load_experience` is the one that tells a folder dataset, a Malaga extract and a folder of
plain images apart. The loaders themselves never call each other. :mod:`.gardens` writes a real
walk (a map traversal and a revisit with objects pasted in) as a folder dataset.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from placechange_jax.config import DatasetConfig, PathsConfig
from placechange_jax.data.errors import DatasetError
from placechange_jax.data.folder import load_folder
from placechange_jax.data.malaga import is_malaga, load_malaga
from placechange_jax.data.queries import Queries, loop_closing_refs, select_queries
from placechange_jax.data.readers import IMAGE_SUFFIXES, dataset_name, image_size, list_images
from placechange_jax.data.sequence import Sequence, travelled_distance, write_folder

__all__ = [
    "DatasetError",
    "Queries",
    "Sequence",
    "expand_path",
    "experience_seed",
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


def load_experience(path: str | Path, *, check_images: bool = True) -> Sequence:
    """Loads a visual experience: any sequence whose features serve as nuisance pseudo-positives.

    ``path`` may be a folder dataset (has ``sequence.csv``), a Malaga extract (has a
    ``*_GPS.txt``), or a plain folder of images (``list_images`` order; ``t`` = index,
    ``xy`` = 0, no boxes).
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"visual experience {path} does not exist or is not a directory")
    if (path / "sequence.csv").is_file():
        return load_folder(path, check_images=check_images)
    if is_malaga(path):
        return load_malaga(path, check_images=check_images)
    images = list_images(path)
    if not images:
        raise DatasetError(
            f"visual experience {path}: no sequence.csv, no Malaga GPS file and no images "
            f"({'/'.join(IMAGE_SUFFIXES)}) under it"
        )
    if check_images:
        for im in images:
            image_size(path / im, what="visual experience image")
    n = len(images)
    return Sequence(
        root=path,
        images=tuple(images),
        t=np.arange(n, dtype=np.float64),
        xy=np.zeros((n, 2), np.float64),
        name=dataset_name(path, "\n".join(images).encode()),
    )


def experience_seed(cfg: DatasetConfig) -> int:
    """The synthetic visual experience's city: ``experience_seed``, or ``city_seed + 100``."""
    return cfg.city_seed + 100 if cfg.experience_seed is None else int(cfg.experience_seed)


def _synthetic_experience(cfg: DatasetConfig, data_dir: Path, workers: int) -> Sequence:
    from placechange_jax.data.synthetic import ensure_city

    root = ensure_city(data_dir, cfg.size, experience_seed(cfg), experience=True, workers=workers)
    return load_folder(root)


def load_dataset(
    cfg: DatasetConfig, paths: PathsConfig, *, workers: int = 1, experience: bool = True
) -> tuple[Sequence, Sequence | None]:
    """-> (map sequence, visual experience sequence, or None where ``experience`` is False).

    ``workers``: processes that render the synthetic city on first use (output is identical).
    ``experience=False`` (a run that never reads the experience, e.g. unmatched positives)
    neither loads nor generates it, and ``dataset.experience`` is not required.

    * ``synthetic``: the procedural city of ``cfg.city_seed`` and, as the experience, the one of
      :func:`experience_seed` (generated on first use under ``paths.data_dir``).
    * ``folder``: ``load_folder(cfg.root)``; the experience is ``cfg.experience``: a folder
      dataset, a Malaga extract or a plain folder of images (:func:`load_experience`).
    * ``malaga``: ``load_malaga(cfg.root, changes=cfg.changes, camera=cfg.camera)``; the
      experience as above.
    * ``pcd``: ``load_pcd(cfg.root, ...)`` (crops cached under ``paths.data_dir``); the
      experience is ``cfg.experience`` when set, else the synthetic experience city of
      ``cfg.size`` / ``cfg.experience_seed``, never the PCD set itself.
    """
    if cfg.name == "synthetic":
        from placechange_jax.data.synthetic import ensure_city

        data_dir = expand_path(_resolved(paths).data_dir)
        city = load_folder(ensure_city(data_dir, cfg.size, cfg.city_seed, workers=workers))
        return city, _synthetic_experience(cfg, data_dir, workers) if experience else None
    if cfg.name == "pcd":
        from placechange_jax.data.pcd import load_pcd, parse_pairs

        root = _required(cfg.root, "dataset.root", "dataset=pcd needs dataset.root=PATH")
        data_dir = expand_path(_resolved(paths).data_dir)
        seq = load_pcd(
            root, data_dir, crops=cfg.crops, crop_width=cfg.crop_width,
            pairs=parse_pairs(cfg.pairs),
        )  # fmt: skip
        if not experience:
            return seq, None
        if not cfg.experience:
            return seq, _synthetic_experience(cfg, data_dir, workers)
        return seq, load_experience(expand_path(cfg.experience))
    if cfg.name == "folder":
        root = _required(cfg.root, "dataset.root", "dataset=folder needs dataset.root=PATH")
        seq = load_folder(root)
    elif cfg.name == "malaga":
        root = _required(cfg.root, "dataset.root", "dataset=malaga needs dataset.root=PATH")
        changes = expand_path(cfg.changes) if cfg.changes else None
        seq = load_malaga(root, changes=changes, camera=cfg.camera)
    else:
        raise DatasetError(f"dataset.name={cfg.name!r}: expected synthetic | folder | malaga | pcd")
    if not experience:
        return seq, None
    exp_path = _required(
        cfg.experience,
        "dataset.experience",
        f"dataset={cfg.name} needs a visual experience, dataset.experience=PATH (a folder "
        "dataset, a Malaga extract or a folder of images of a different traversal)",
    )
    return seq, load_experience(exp_path)
