"""The bank on disk: one orbax checkpoint per predictor, and versions of the ``bank/`` directory.

:func:`save_bank` / :func:`load_bank` write and read one :class:`ClassifierBank` (its params as
flat leaves, ``meta.json`` written last). A ``bank/`` directory holds ``versions/NNNN/`` (both
predictors, ``places.npz``, ``config.yaml``, ``manifest.json`` written last) and a ``CURRENT``
pointer replaced atomically, so an interrupted save never replaces the last good version.
:func:`load` refuses a format, extractor or dimension mismatch with a :class:`BankError` that
names both sides. A file that cannot be read as written (a truncated ``manifest.json``, an
emptied ``places.npz``, corrupted checkpoint bytes) is a :class:`BankDamaged` naming the file and
the version, and how to go back to an earlier one (``placechange-bank versions`` / ``restore``,
which keep working when the current version is damaged).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import shutil
import sys
import traceback
import zipfile
from collections.abc import Callable, Iterator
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
    scorer_entry,
)
from placechange_jax.errors import BankDamaged
from placechange_jax.predictors.families import ClassifierFamily
from placechange_jax.predictors.memory import PER_ROW, PlaceMemory
from placechange_jax.runtime.files import atomic_dir, atomic_write, write_json

BANK_FORMAT = 2  # one ClassifierBank checkpoint

# orbax reports every save step at INFO through absl; a run directory wants warnings only.
logging.getLogger("absl").setLevel(logging.WARNING)


def _checkpointer() -> ocp.StandardCheckpointer:
    """An orbax checkpointer for this process alone: under ``jax.distributed`` only process 0
    writes the bank, and orbax's default (every process joins each save's barriers) would wait
    for the others forever."""
    me = jax.process_index()
    return ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(
            primary_host=me, active_processes={me}
        )
    )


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
    with _checkpointer() as ckpt:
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
    with _reading(path / "meta.json"):
        meta = json.loads((path / "meta.json").read_text())
        fmt = meta.get("format")
    if fmt != BANK_FORMAT:
        raise BankError(f"{path}: bank format {fmt} != {BANK_FORMAT}")
    with _reading(path / "meta.json"):
        n_places, name, scaling, extra = (
            meta[k] for k in ("n_places", "family", "scaling", "meta")
        )
    with _reading(path / "arrays"):
        tree = _restore(path / "arrays")
        trained = np.asarray(tree["trained"])
        leaves = [np.asarray(tree["leaves"][k]) for k in sorted(tree["leaves"])]
    if trained.shape != (n_places,):
        raise BankError(f"{path}: {trained.shape[0]} trained flags for {n_places} places")
    if name != family.name:
        raise BankError(f"{path}: a {name} bank, not {family.name}")
    template = family.init(jax.random.key(0), dim)
    treedef = jax.tree_util.tree_structure(template)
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
    return ClassifierBank(name, params, trained, scaling, extra)


def _restore(arrays: Path) -> Any:
    """The orbax checkpoint at ``arrays``. The late reads of a failed restore are quieted from
    before it starts: they can land while the error is still on its way out of orbax."""
    undo = _quiet_late_reads()
    with _checkpointer() as ckpt:
        tree = ckpt.restore(arrays)  # on an error the quieting stays: its reads land later
    undo()
    return tree


def _quiet_late_reads() -> Callable[[], None]:
    """After a failed restore, orbax's other reads of it are still in flight: each completes
    later into its closed event loop, and Python reports every one as an unraisable
    ``RuntimeError: Event loop is closed`` — or, when tensorstore's thread calls back into
    asyncio, through ``sys.excepthook`` (``PyErr_Print``) — a traceback on stderr after the
    one-line error. A read that failed on the same damaged bytes leaves its task's or future's
    exception unretrieved, which asyncio logs (``Task exception was never retrieved``, or
    ``Future ...``) when it is collected. While installed, those reports, and only those, are
    dropped; the returned function uninstalls it (a no-op where an earlier call's quieting is
    still in place)."""
    previous = sys.unraisablehook
    if getattr(previous, "quiets_late_reads", False):
        return lambda: None
    logging.getLogger("asyncio").addFilter(_drop_unretrieved_reads)

    def hook(unraisable) -> None:
        late = unraisable.object is None and _late_read(unraisable.exc_value)
        if not late:
            previous(unraisable)

    previous_except = sys.excepthook

    def excepthook(kind, value, tb) -> None:
        if not (_late_read(value) and _only_asyncio(tb)):
            previous_except(kind, value, tb)

    hook.quiets_late_reads = True
    sys.unraisablehook, sys.excepthook = hook, excepthook

    def undo() -> None:
        logging.getLogger("asyncio").removeFilter(_drop_unretrieved_reads)
        if sys.unraisablehook is hook:
            sys.unraisablehook = previous
        if sys.excepthook is excepthook:
            sys.excepthook = previous_except

    return undo


def _drop_unretrieved_reads(record: logging.LogRecord) -> bool:
    """A logging filter: False (drop) for asyncio's report of a failed read's task or future
    (``Future.__del__`` names the class: ``Task`` or ``Future``)."""
    first = str(record.msg).split("\n", 1)[0]
    return first not in (
        "Task exception was never retrieved",
        "Future exception was never retrieved",
    )


def _late_read(exc: BaseException | None) -> bool:
    return isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"


def _only_asyncio(tb) -> bool:
    """Every frame of ``tb`` is asyncio's own (a callback from outside Python into a closed loop)."""
    frames = traceback.extract_tb(tb)
    return bool(frames) and all(f"{os.sep}asyncio{os.sep}" in f.filename for f in frames)


# ----------------------------------------------------------------------------- damaged files


def _why(err: BaseException) -> str:
    """``err`` in one short line (tensorstore appends its whole spec: cut)."""
    text = " ".join(str(err).split(" [tensorstore_spec=")[0].split())
    text = text if len(text) <= 200 else text[:197] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


@contextlib.contextmanager
def _reading(file: Path) -> Iterator[None]:
    """Reads of ``file``: any error but the store's own BankError means the file is damaged."""
    try:
        yield
    except BankError:
        raise
    except Exception as err:  # JSON, npz, orbax / tensorstore: each fails in its own way
        raise BankDamaged(f"{file}: damaged ({_why(err)})") from err


def _go_back(root: Path) -> str:
    return (
        f"`placechange-bank versions bank={root}` lists its versions and `placechange-bank "
        f"restore bank={root} version=N` makes an earlier one current"
    )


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
    text = pointer.read_text(errors="replace").strip()
    if not text.isdigit() or int(text) not in _version_dirs(root):
        raise BankError(
            f"{pointer}: points at {text[:40]!r}, which is not a saved version; {_go_back(root)}"
        )
    return int(text)


def _current_or_none(root: Path) -> int | None:
    """:func:`current_version`, or None when CURRENT is damaged but versions are there."""
    try:
        return current_version(root)
    except BankError:
        if not _version_dirs(Path(root)):
            raise
        return None


def versions(root: str | Path) -> list[dict[str, Any]]:
    """Every complete version: ``version``, ``op``, ``parent``, ``created``, ``n_places``,
    ``current``; oldest first. A version whose manifest is damaged is listed with ``damaged``
    (the reason) instead; with CURRENT damaged no version is ``current``."""
    root = Path(root)
    cur = _current_or_none(root)
    out = []
    for n, path in sorted(_version_dirs(root).items()):
        file = path / "manifest.json"
        if not file.is_file():
            continue
        try:
            with _reading(file):
                m = json.loads(file.read_text())
                entry = {"version": n, **m.get("history", {}), "n_places": m.get("n_places"),
                         "current": n == cur}  # fmt: skip
        except BankDamaged as e:
            entry = {"version": n, "damaged": str(e), "current": n == cur}
        out.append(entry)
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
        if bank.anomaly is not None:
            save_bank(tmp / "anomaly", bank.anomaly)
        if bank.memory is not None:  # uint8 rows as extracted: 1 byte per descriptor entry
            np.savez(tmp / "memory.npz", **_memory_arrays(bank.memory))
        if bank.nuisance is not None:
            save_bank(tmp / "nuisance", bank.nuisance)
        np.savez(tmp / "places.npz", **bank.places._asdict(),
                 **{f"track_{k}": v for k, v in bank.track._asdict().items() if v is not None})  # fmt: skip
        config = OmegaConf.to_yaml(OmegaConf.create(bank.manifest["config"]))
        (tmp / "config.yaml").write_text(config)
        history = {"op": op, "parent": parent,
                   "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}  # fmt: skip
        manifest = {**bank.manifest, "format": BANK_DIR_FORMAT, "n_places": bank.n_places,
                    "parts": _parts(bank), "history": history}  # fmt: skip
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
    try:
        return _load_version(path)
    except BankDamaged as e:
        msg = f"{e}: version {n} of the bank {root} cannot be read; {_go_back(root)}"
        raise BankDamaged(msg) from e.__cause__


def _load_version(path: Path) -> Bank:
    """The bank of one version folder; BankDamaged names the file that cannot be read."""
    file = path / "manifest.json"
    with _reading(file):
        manifest = json.loads(file.read_text())
        fmt = manifest.get("format")
    if fmt != BANK_DIR_FORMAT:
        raise BankError(f"{path}: bank format {fmt!r}, this code reads {BANK_DIR_FORMAT}")
    with _reading(file):
        family, dim = family_of(manifest), int(manifest["dim"])
    for part in _expected_parts(manifest):
        if not (path / part).exists():
            raise BankDamaged(f"{path / part}: damaged (missing; the version was written with it)")
    anomaly = load_bank(path / "anomaly", family, dim) if (path / "anomaly").is_dir() else None
    memory = None
    if (path / "memory.npz").is_file():
        with _reading(path / "memory.npz"), _npz(path / "memory.npz") as z:
            memory = _memory_of(path / "memory.npz", z)
    nuisance = None
    if (path / "nuisance").is_dir():
        with _reading(file):
            nuisance_family = family_of(manifest, "nuisance")
        nuisance = load_bank(path / "nuisance", nuisance_family, dim)
    with _reading(path / "places.npz"), _npz(path / "places.npz") as z:
        places = PlaceIndex(**{k: z[k] for k in PlaceIndex._fields})
        # a bank from before the track stored its frames has none (the head's absence is off)
        track = Track(**{k: z[f"track_{k}"] for k in Track._fields if f"track_{k}" in z})
    bank = Bank(anomaly, nuisance, places, track, manifest, memory)
    with _reading(file):
        _check_loaded(path, bank)
    return bank


# ----------------------------------------------------------------------------- parts and files


def _parts(bank: Bank) -> list[str]:
    """The files and folders of a version besides the manifest (recorded in it)."""
    have = {"anomaly": bank.anomaly, "memory.npz": bank.memory, "nuisance": bank.nuisance}
    return [name for name, part in have.items() if part is not None] + ["places.npz"]


def _expected_parts(manifest: dict) -> list[str]:
    """What a version must hold: its manifest's ``parts``; for a version written before they
    were recorded, what its change scorer reads (every scorer but the SVM reads the memory)."""
    if "parts" in manifest:
        return list(manifest["parts"])
    scorer = scorer_entry(manifest)["scorer"]
    return [p for p, need in (("anomaly", scorer != "memory"), ("memory.npz", scorer != "svm"))
            if need]  # fmt: skip


@contextlib.contextmanager
def _npz(file: Path) -> Iterator[Any]:
    """``np.load`` of an ``.npz`` written by :func:`save`; anything else (an emptied or garbage
    file) is damaged — never loaded as a pickle, whatever numpy would suggest."""
    if not zipfile.is_zipfile(file):
        raise BankDamaged(f"{file}: damaged (not an .npz archive: {file.stat().st_size} bytes)")
    with np.load(file, allow_pickle=False) as z:
        yield z


def _memory_arrays(memory: PlaceMemory) -> dict[str, np.ndarray]:
    """The arrays of ``memory.npz``: rows, offsets, the learned metric's params, the per-row
    extras that were built (frame, keypoints, self-novelty and reach, neighbour distances) and
    their settings."""
    out = {"rows": memory.rows, "offsets": memory.offsets}
    out |= {f"projection/{k}": v for k, v in (memory.projection or {}).items()}
    out |= {f: getattr(memory, f) for f in PER_ROW if getattr(memory, f) is not None}
    if memory.novelty is not None:
        out["novelty_settings"] = np.array([memory.gap, memory.novelty_k], np.int64)
    if memory.near is not None:
        out["near_settings"] = np.array([memory.near_frames], np.int64)
    return out


def _memory_of(file: Path, z) -> PlaceMemory:
    """The :class:`PlaceMemory` of an open ``memory.npz`` (an older one lacks the extras: it
    scores with ``anomaly.normalise=none``); BankDamaged when its arrays disagree."""
    learned = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("projection/")}
    rows, offsets = z["rows"], z["offsets"]
    extras = {f: z[f] if f in z.files else None for f in PER_ROW}
    for f, v in extras.items():
        if v is not None and len(v) != len(rows):
            raise BankDamaged(f"{file}: damaged ({f} has {len(v)} entries for {len(rows)} rows)")
    if offsets.ndim != 1 or len(offsets) == 0 or offsets[-1] != len(rows):
        raise BankDamaged(f"{file}: damaged (offsets do not end at its {len(rows)} rows)")
    if (extras["novelty"] is None) != (extras["reach"] is None):
        raise BankDamaged(f"{file}: damaged (self-novelty without its reach, or the reverse)")
    gap, k = z["novelty_settings"].tolist() if "novelty_settings" in z.files else (0, 0)
    if (extras["near"] is not None) != ("near_settings" in z.files):
        raise BankDamaged(
            f"{file}: damaged (neighbour distances without their settings, or the reverse)"
        )
    near_frames = int(z["near_settings"][0]) if extras["near"] is not None else 0
    return PlaceMemory(rows, offsets, learned or None, **extras, gap=int(gap), novelty_k=int(k),
                       near_frames=near_frames)  # fmt: skip


def restore(root: str | Path, version: int) -> int:
    """Writes version ``version`` again as a new version (history only grows); returns it."""
    bank = load(root, version)
    return save(root, bank, op=f"restore {int(version)}", parent=_current_or_none(Path(root)))
