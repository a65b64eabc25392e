"""The classifier bank: every place's predictor stacked on a leading place axis, checkpointed.

Querying needs the bank alone (DESIGN.md §2): ``params`` of the family (a pytree whose leaves
have a leading axis of size P), which places could be trained, the place table, and the
descriptor scaling the classifiers were trained with. Saved with orbax; ``meta.json`` is
written last, so a half-written checkpoint is recognised and refused on load.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from placechange_jax.predictors.families import ClassifierFamily

__all__ = [
    "BankError",
    "ClassifierBank",
    "load_bank",
    "remove_places",
    "replace_places",
    "save_bank",
    "score_queries",
]

BANK_FORMAT = 2

# orbax reports every save step at INFO through absl; a run directory wants warnings only.
logging.getLogger("absl").setLevel(logging.WARNING)


class BankError(RuntimeError):
    """A missing, half-written or inconsistent checkpoint; the message names the path."""


class ClassifierBank(NamedTuple):
    family: str  # name of the classifier family, e.g. "linear_svm"
    params: Any  # pytree, every leaf (P, ...)
    trained: (
        np.ndarray
    )  # (P,) bool: False where a place had one class only (defined, untrained result)
    scaling: str  # descriptor scaling used for training and required at query time
    meta: dict  # json-serialisable: place table, settings, extractor identity

    @property
    def n_places(self) -> int:
        return int(self.trained.shape[0])

    def nbytes(self) -> int:
        return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(self.params)))


def score_queries(
    family: ClassifierFamily, bank: ClassifierBank, x: jax.Array, place: jax.Array
) -> jax.Array:
    """Scores each query's features with the predictor of its selected place.

    Args:
      family: the family the bank was trained with (its ``apply``).
      bank: the bank.
      x: (Q, F, D) scaled query features.
      place: (Q,) int selected place per query.
    Returns:
      (Q, F) scores, higher = positive class (nuisance / change).
    """
    return _score(family.apply, bank.params, x, jnp.asarray(place))


def _score(apply, params, x, place):
    chosen = jax.tree_util.tree_map(lambda leaf: leaf[place], params)  # (Q, ...)
    return jax.vmap(apply)(chosen, x)


_score = jax.jit(_score, static_argnums=0)


def remove_places(bank: ClassifierBank, ids) -> ClassifierBank:
    """A bank without the given places (e.g. after the robot found a place changed)."""
    keep = np.setdiff1d(np.arange(bank.n_places), np.asarray(ids))
    params = jax.tree_util.tree_map(lambda leaf: leaf[keep], bank.params)
    return bank._replace(params=params, trained=bank.trained[keep])


def replace_places(bank: ClassifierBank, ids, params: Any, trained) -> ClassifierBank:
    """A bank whose places ``ids`` carry new (retrained) ``params`` (leaves (len(ids), ...))."""
    ids = np.asarray(ids)
    new = jax.tree_util.tree_map(
        lambda old, upd: jnp.asarray(old).at[ids].set(upd), bank.params, params
    )
    flags = bank.trained.copy()
    flags[ids] = np.asarray(trained)
    return bank._replace(params=new, trained=flags)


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
    tmp = path / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1, default=_json_default))
    tmp.replace(path / "meta.json")  # last: marks the checkpoint complete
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
    treedef = jax.tree_util.tree_structure(family.init(jax.random.key(0), dim))
    leaves = [tree["leaves"][k] for k in sorted(tree["leaves"])]
    if len(leaves) != treedef.num_leaves:
        raise BankError(
            f"{path}: {len(leaves)} arrays, the {family.name} family has {treedef.num_leaves}"
        )
    params = jax.tree_util.tree_unflatten(treedef, leaves)
    return ClassifierBank(meta["family"], params, trained, meta["scaling"], meta["meta"])


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not json-serialisable: {type(x).__name__}")
