"""The bank on disk: one orbax checkpoint per predictor, and versions of the ``bank/`` directory.

:func:`save_bank` / :func:`load_bank` write and read one :class:`ClassifierBank` (its params as
flat leaves, ``meta.json`` written last). A ``bank/`` directory holds ``versions/NNNN/`` (both
predictors, ``places.npz``, ``config.yaml``, ``manifest.json`` written last) and a ``CURRENT``
pointer replaced atomically, so an interrupted save never replaces the last good version.
:func:`load` refuses a format, extractor or dimension mismatch with a :class:`BankError` that
names both sides.
"""

from __future__ import annotations

import datetime
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from placechange_jax.bank.model import (
    BANK_DIR_FORMAT,
    Bank,
    BankError,
    ClassifierBank,
    PlaceIndex,
    Track,
    _check_loaded,
    family_of,
)
from placechange_jax.predictors.families import ClassifierFamily
from placechange_jax.runtime.files import atomic_dir, atomic_write, write_json

BANK_FORMAT = 2  # one ClassifierBank checkpoint

# orbax reports every save step at INFO through absl; a run directory wants warnings only.
logging.getLogger("absl").setLevel(logging.WARNING)


def save_bank(path: str | Path, bank: ClassifierBank) -> Path:
    """Writes the bank to ``path`` (a directory, replaced if it exists)."""
    path = Path(path).absolute()
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    # The family's pytree (a NamedTuple, a flax dict ...) is stored as its flat leaves; load_bank
    # rebuilds it from the family's own structure, so any family round-trips.
    leaves = jax.tree_util.tree_leaves(bank.params)
    tree = {"leaves": {f"{i:03d}": np.asarray(x) for i, x in enumerate(leaves)},
            "trained": np.asarray(bank.trained)}  # fmt: skip
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(path / "arrays", tree)
    meta = {
        "format": BANK_FORMAT,
        "family": bank.family,
        "scaling": bank.scaling,
        "n_places": bank.n_places,
        "meta": bank.meta,
    }
    write_json(path / "meta.json", meta, indent=1)  # last: marks the checkpoint complete
    return path


def load_bank(path: str | Path, family: ClassifierFamily, dim: int = 128) -> ClassifierBank:
    """Reads a bank written by :func:`save_bank`; ``family`` (and the feature ``dim``) give the
    structure of its params."""
    path = Path(path).absolute()
    if not (path / "meta.json").is_file():
        raise BankError(
            f"{path}: no meta.json — not a classifier bank, or a half-written checkpoint "
            "(the run that wrote it was interrupted); retrain to rebuild it"
        )
    meta = json.loads((path / "meta.json").read_text())
    if meta.get("format") != BANK_FORMAT:
        raise BankError(f"{path}: bank format {meta.get('format')} != {BANK_FORMAT}")
    with ocp.StandardCheckpointer() as ckpt:
        tree = ckpt.restore(path / "arrays")
    trained = np.asarray(tree["trained"])
    if trained.shape != (meta["n_places"],):
        raise BankError(f"{path}: {trained.shape[0]} trained flags for {meta['n_places']} places")
    if meta["family"] != family.name:
        raise BankError(f"{path}: a {meta['family']} bank, not {family.name}")
    template = family.init(jax.random.key(0), dim)
    treedef = jax.tree_util.tree_structure(template)
    leaves = [np.asarray(tree["leaves"][k]) for k in sorted(tree["leaves"])]
    if len(leaves) != treedef.num_leaves:
        raise BankError(
            f"{path}: {len(leaves)} arrays, the {family.name} family has {treedef.num_leaves}"
        )
    for leaf, want in zip(leaves, jax.tree_util.tree_leaves(template), strict=True):
        if leaf.shape[1:] != np.shape(want):
            raise BankError(
                f"{path}: a parameter of shape {leaf.shape[1:]} per place, the {family.name} "
                f"family at descriptor dim {dim} has {np.shape(want)}"
            )
    params = jax.tree_util.tree_unflatten(treedef, leaves)
    return ClassifierBank(meta["family"], params, trained, meta["scaling"], meta["meta"])


# ----------------------------------------------------------------------------- bank/ directory


def _version_dirs(root: Path) -> dict[int, Path]:
    folder = root / "versions"
    if not folder.is_dir():
        return {}
    return {int(p.name): p for p in folder.iterdir() if p.name.isdigit()}


def current_version(root: str | Path) -> int:
    """The version ``root/CURRENT`` points at; BankError when ``root`` is not a bank."""
    root = Path(root)
    pointer = root / "CURRENT"
    if not pointer.is_file():
        raise BankError(
            f"{root}: not a bank directory (no CURRENT file; a run writes one to RUN_DIR/bank)"
        )
    text = pointer.read_text().strip()
    if not text.isdigit() or int(text) not in _version_dirs(root):
        raise BankError(f"{pointer}: points at {text!r}, which is not a saved version")
    return int(text)


def versions(root: str | Path) -> list[dict[str, Any]]:
    """Every complete version: ``version``, ``op``, ``parent``, ``created``, ``n_places``,
    ``current``; oldest first."""
    root = Path(root)
    cur = current_version(root)
    out = []
    for n, path in sorted(_version_dirs(root).items()):
        if not (path / "manifest.json").is_file():
            continue
        m = json.loads((path / "manifest.json").read_text())
        out.append({"version": n, **m.get("history", {}), "n_places": m.get("n_places"),
                    "current": n == cur})  # fmt: skip
    return out


def save(root: str | Path, bank: Bank, *, op: str, parent: int | None = None) -> int:
    """Writes ``bank`` as the next version of ``root`` and points CURRENT at it; returns it.

    Everything is written to a temporary folder that is renamed into ``versions/NNNN`` only
    when complete, and CURRENT is replaced (tmp + rename) last: an exception or a kill at any
    point leaves CURRENT on the last good version.
    """
    from omegaconf import OmegaConf

    root = Path(root).absolute()
    (root / "versions").mkdir(parents=True, exist_ok=True)
    for stale in (root / "versions").glob("*.tmp"):  # left by an interrupted save
        shutil.rmtree(stale, ignore_errors=True)
    n = max(_version_dirs(root), default=0) + 1
    with atomic_dir(root / "versions" / f"{n:04d}") as tmp:
        save_bank(tmp / "anomaly", bank.anomaly)
        if bank.nuisance is not None:
            save_bank(tmp / "nuisance", bank.nuisance)
        np.savez(tmp / "places.npz", **bank.places._asdict(),
                 **{f"track_{k}": v for k, v in bank.track._asdict().items()})  # fmt: skip
        config = OmegaConf.to_yaml(OmegaConf.create(bank.manifest["config"]))
        (tmp / "config.yaml").write_text(config)
        history = {"op": op, "parent": parent,
                   "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}  # fmt: skip
        manifest = {**bank.manifest, "format": BANK_DIR_FORMAT, "n_places": bank.n_places,
                    "history": history}  # fmt: skip
        write_json(tmp / "manifest.json", manifest, indent=1)  # last inside the version
    atomic_write(root / "CURRENT", lambda f: f.write(f"{n:04d}\n".encode()))
    return n


def load(root: str | Path, version: int | None = None) -> Bank:
    """Reads the CURRENT (or the given) version of the bank directory ``root``.

    Raises:
      BankError: naming the path when it is not a bank, a version is missing or half-written,
        the format is another one, or the parts disagree on the number of places or dimensions.
    """
    root = Path(root).absolute()
    if not root.is_dir():
        raise BankError(f"bank={root}: no such directory")
    n = current_version(root) if version is None else int(version)
    path = _version_dirs(root).get(n)
    if path is None or not (path / "manifest.json").is_file():
        have = [v["version"] for v in versions(root)]
        raise BankError(f"{root}: no complete version {n} (versions: {have})")
    manifest = json.loads((path / "manifest.json").read_text())
    if manifest.get("format") != BANK_DIR_FORMAT:
        raise BankError(
            f"{path}: bank format {manifest.get('format')!r}, this code reads {BANK_DIR_FORMAT}"
        )
    family, dim = family_of(manifest), int(manifest["dim"])
    anomaly = load_bank(path / "anomaly", family, dim)
    nuisance = None
    if (path / "nuisance").is_dir():
        nuisance = load_bank(path / "nuisance", family_of(manifest, "nuisance"), dim)
    with np.load(path / "places.npz") as z:
        places = PlaceIndex(**{k: z[k] for k in PlaceIndex._fields})
        track = Track(**{k: z[f"track_{k}"] for k in Track._fields})
    bank = Bank(anomaly, nuisance, places, track, manifest)
    _check_loaded(path, bank)
    return bank


def restore(root: str | Path, version: int) -> int:
    """Writes version ``version`` again as a new version (history only grows); returns it."""
    bank = load(root, version)
    return save(root, bank, op=f"restore {int(version)}", parent=current_version(root))
