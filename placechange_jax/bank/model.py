"""The bank a robot carries: every place's predictors, its place index and its extractor settings.

A :class:`ClassifierBank` stacks one family's params on a leading place axis. A :class:`Bank` is
what a run writes to ``RUN/bank/``: the anomaly and (optional) nuisance banks, the
:class:`PlaceIndex` (each place's mean and keyframe position and its keyframe's LCF grid, for the
pose prior and the NBNN "no GPS" fallback), the map's poses (:class:`Track`) and a manifest with
the SIFT/LCF extractor identity and settings, the descriptor scaling and the config that made it.
Nothing of the map's images or features is kept. This module is the model: scoring, place edits
(take, remove, append), compatibility checks and :func:`from_run`; :mod:`.store` reads and writes
it as versions on disk.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.config import AnomalyConfig, Config
from placechange_jax.data.sequence import Sequence
from placechange_jax.errors import BankError
from placechange_jax.features.extract import extract_lcf
from placechange_jax.features.lcf import frame_size, lcf_grid_shape, lcf_identity, lcf_images
from placechange_jax.features.sift import sift_identity
from placechange_jax.features.store import cache_key, read_cached
from placechange_jax.places import PlaceTable
from placechange_jax.predictors.families import ClassifierFamily, family_from
from placechange_jax.predictors.memory import PlaceMemory
from placechange_jax.predictors.train import ClassifierBank
from placechange_jax.runtime.files import atomic_write

BANK_DIR_FORMAT = 1  # the bank/ directory: manifest, places.npz, anomaly/, nuisance/
SIFT_DIM = 128  # OpenCV SIFT descriptors: the dimension of banks written before meta["dim"]

# ClassifierBank.meta entries that hold one value per place (sliced and joined with the places).
_PER_PLACE_META = ("sizes", "objective")


class PlaceIndex(NamedTuple):
    """What selects a query's place, per place (K places); frame ids are of the place's source."""

    mean_xy: np.ndarray  # (K, 2) float64 mean position of the place's frames
    keyframe_xy: np.ndarray  # (K, 2) float64 position of its keyframe
    keyframe_grid: np.ndarray  # (K, G, C) LCF grid of its keyframe (storage dtype)
    frames: np.ndarray  # (K, 3) int64 first, keyframe, last frame in its source sequence
    source: np.ndarray  # (K,) int32 index into ``manifest["sources"]``

    @property
    def n_places(self) -> int:
        return int(self.source.shape[0])

    def nbytes(self) -> int:
        return int(sum(np.asarray(x).nbytes for x in self))


class Track(NamedTuple):
    """The map's poses (no images, no features): the pose prior's "nearest map frame"."""

    xy: np.ndarray  # (N, 2) float64 position of every map frame
    place: np.ndarray  # (N,) int32 its place
    # (N,) int64 its index in its source sequence (what the memory rows' frames count; the head's
    # reference frame); None in a bank written before it was stored
    frame: np.ndarray | None = None

    def nbytes(self) -> int:
        return int(
            self.xy.nbytes + self.place.nbytes + (0 if self.frame is None else self.frame.nbytes)
        )


class Bank(NamedTuple):
    """A self-contained bank: both predictors of every place, the place index, the manifest.

    ``manifest`` (JSON): ``format``, ``classifier`` (family settings), ``dim``, ``scaling``,
    ``extractor`` (``sift``/``lcf``: ``identity`` and ``config``; lcf also ``image_size``,
    ``grid_shape``), ``nuisance`` (the query-time ``tn``, ``drop`` and ``max_drop``), ``anomaly``
    (the change scorer: ``scorer``, ``k``, ``scope``, ``coreset``, ``normalise``, ``gap``),
    ``config`` (the whole run config), ``sources`` (``name`` and ``dataset`` config of each
    sequence places came from); on disk also ``parts`` (the files the version holds).
    """

    anomaly: ClassifierBank | None  # None when the change scorer is the memory alone
    nuisance: ClassifierBank | None  # None when the run had no nuisance stage
    places: PlaceIndex
    track: Track
    manifest: dict
    memory: PlaceMemory | None = None  # every place's memory (anomaly.scorer=memory | fused)

    @property
    def n_places(self) -> int:
        return self.places.n_places

    def bytes_per_place(self) -> dict[str, float]:
        """Bytes per place of each part (params and place index; the manifest is shared)."""
        k = max(self.n_places, 1)
        size = lambda part: 0 if part is None else part.nbytes()
        parts = {"anomaly": size(self.anomaly), "nuisance": size(self.nuisance),
                 "memory": size(self.memory),
                 "places": self.places.nbytes() + self.track.nbytes()}  # fmt: skip
        return {**{p: v / k for p, v in parts.items()}, "total": sum(parts.values()) / k}


# ----------------------------------------------------------------------------- scoring


def scorer_entry(manifest: dict) -> dict:
    """The bank's change scorer (``anomaly.scorer``, ``k``, ``scope``, ``coreset``,
    ``normalise``, ``gap``, ``eps``, ``alpha``, ``sigma``, ``geometry``, ``radius``): the one
    place where an older bank's missing keys get their values. Banks written before the memory
    existed score with the anomaly predictor, before the self-novelty and the geometry existed
    with the plain distance (``normalise=none``, ``geometry=none``, alpha 1; the other numbers:
    the config's)."""
    a = AnomalyConfig
    return {"scorer": "svm", "k": 1, "scope": "place", "coreset": 1.0, "normalise": "none",
            "gap": a.gap, "eps": a.eps, "alpha": 1.0, "sigma": a.sigma, "geometry": "none",
            "radius": a.radius, "geometry_weight": a.geometry_weight,
            **manifest.get("anomaly", {})}  # fmt: skip


def family_of(manifest: dict, which: str = "anomaly") -> ClassifierFamily:
    """The classifier family of a bank's ``which`` predictor (``anomaly`` | ``nuisance``).

    The ``classifier`` settings give it; the nuisance predictor's family may differ
    (``nuisance.family``, recorded in the manifest's ``nuisance`` entry).
    """
    c = manifest["classifier"]
    name = c["family"]
    if which == "nuisance":
        name = manifest.get("nuisance", {}).get("family") or name
    try:
        return family_from(name, loss=c["loss"], hidden=c["hidden"])
    except ValueError as err:
        raise BankError(f"bank {which} {err}") from err


# ----------------------------------------------------------------------------- place edits


def remove_places(bank: ClassifierBank, ids) -> ClassifierBank:
    """A bank without the given places (e.g. after the robot found a place changed)."""
    return take_places(bank, np.setdiff1d(np.arange(bank.n_places), np.asarray(ids)))


def take_places(bank: ClassifierBank, ids) -> ClassifierBank:
    """The bank of places ``ids`` (in that order)."""
    ids = np.asarray(ids, np.int64)
    params = jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[ids], bank.params)
    return bank._replace(params=params, trained=bank.trained[ids], meta=_meta_take(bank, ids))


def replace_places(bank: ClassifierBank, ids, params: Any, trained) -> ClassifierBank:
    """A bank whose places ``ids`` carry new (retrained) ``params`` (leaves (len(ids), ...))."""
    ids = np.asarray(ids)
    new = jax.tree_util.tree_map(
        lambda old, upd: jnp.asarray(old).at[ids].set(upd), bank.params, params
    )
    flags = bank.trained.copy()
    flags[ids] = np.asarray(trained)
    return bank._replace(params=new, trained=flags)


def concat_places(a: ClassifierBank, b: ClassifierBank) -> ClassifierBank:
    """``a``'s places then ``b``'s (same family and scaling; ``a``'s params stay bit-identical)."""
    if (a.family, a.scaling) != (b.family, b.scaling):
        raise BankError(
            f"cannot join a {a.family}/{a.scaling} bank and a {b.family}/{b.scaling} bank"
        )
    params = jax.tree_util.tree_map(
        lambda x, y: np.concatenate([np.asarray(x), np.asarray(y)]), a.params, b.params
    )
    meta = dict(a.meta)
    for k in _PER_PLACE_META:
        if k in a.meta and k in b.meta:
            meta[k] = list(a.meta[k]) + list(b.meta[k])
    meta["n_untrained"] = int((~a.trained).sum() + (~b.trained).sum())
    return ClassifierBank(a.family, params, np.concatenate([a.trained, b.trained]), a.scaling, meta)


def _meta_take(bank: ClassifierBank, ids: np.ndarray) -> dict:
    meta = dict(bank.meta)
    for k in _PER_PLACE_META:
        if k in meta and len(meta[k]) == bank.n_places:
            meta[k] = [meta[k][i] for i in ids]
    if "n_untrained" in meta:
        meta["n_untrained"] = int((~bank.trained[ids]).sum())
    return meta


def take(bank: Bank, ids) -> Bank:
    """The bank of places ``ids`` (in that order): predictors and place index alike."""
    ids = np.asarray(ids, np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= bank.n_places):
        raise BankError(f"places={ids.tolist()}: the bank has places 0..{bank.n_places - 1}")
    nb = None if bank.nuisance is None else take_places(bank.nuisance, ids)
    places = PlaceIndex(*(np.asarray(x)[ids] for x in bank.places))
    new_id = np.full(bank.n_places, -1, np.int64)
    new_id[ids] = np.arange(len(ids))
    rows = np.flatnonzero(new_id[bank.track.place] >= 0)
    rows = rows[np.argsort(new_id[bank.track.place[rows]], kind="stable")]  # follow ``ids``
    track = Track(bank.track.xy[rows], new_id[bank.track.place[rows]].astype(np.int32),
                  None if bank.track.frame is None else bank.track.frame[rows])  # fmt: skip
    anomaly = None if bank.anomaly is None else take_places(bank.anomaly, ids)
    memory = None if bank.memory is None else bank.memory.take(ids)
    return Bank(anomaly, nb, places, track, bank.manifest, memory)


def remove(bank: Bank, ids) -> Bank:
    """The bank without places ``ids``; the others keep their order (and their bits).

    Raises:
      BankError: an id outside the bank, or ids naming every place (a bank keeps at least one:
        an empty one could not be saved, nor score a query).
    """
    ids = np.asarray(ids, np.int64).reshape(-1)
    bad = ids[(ids < 0) | (ids >= bank.n_places)]
    if bad.size:
        raise BankError(f"places={bad.tolist()}: the bank has places 0..{bank.n_places - 1}")
    keep = np.setdiff1d(np.arange(bank.n_places), ids)
    if keep.size == 0:
        raise BankError(
            f"places={sorted(set(ids.tolist()))}: that is every place of the bank, and a bank "
            "keeps at least one place (nothing was removed)"
        )
    return take(bank, keep)


def append(bank: Bank, new: Bank) -> Bank:
    """``bank``'s places then ``new``'s; existing places stay bit-identical.

    ``new`` must come from the same extractor, family, scaling and nuisance setting; its
    sources are merged into ``bank``'s (a source already there keeps its index).
    """
    check_compatible(bank.manifest, new.manifest)
    if (bank.nuisance is None) != (new.nuisance is None):
        raise BankError("cannot join a bank with a nuisance predictor and one without")
    mine, theirs = scorer_entry(bank.manifest), scorer_entry(new.manifest)
    if mine != theirs:
        raise BankError(f"bank change scorer: {mine} in the bank, {theirs} new")
    sources = list(bank.manifest["sources"])
    index = []
    for s in new.manifest["sources"]:
        if s not in sources:
            sources.append(s)
        index.append(sources.index(s))
    moved = new.places._replace(source=np.asarray(index, np.int32)[new.places.source])
    places = PlaceIndex(*(np.concatenate([a, b]) for a, b in zip(bank.places, moved, strict=True)))
    nb = None if bank.nuisance is None else concat_places(bank.nuisance, new.nuisance)
    frames = (bank.track.frame, new.track.frame)
    track = Track(
        np.concatenate([bank.track.xy, new.track.xy]),
        np.concatenate([bank.track.place, new.track.place + bank.n_places]).astype(np.int32),
        None if any(f is None for f in frames) else np.concatenate(frames),
    )
    manifest = {**bank.manifest, "sources": sources}
    anomaly = None if bank.anomaly is None else concat_places(bank.anomaly, new.anomaly)
    memory = None if bank.memory is None else bank.memory.concat(new.memory)
    return Bank(anomaly, nb, places, track, manifest, memory)


# ----------------------------------------------------------------------------- checks


_SAME = ("format", "dim", "scaling")


def check_compatible(have: dict, new: dict) -> None:
    """Two manifests describe banks that can be joined; BankError naming both sides otherwise."""
    for key in _SAME:
        if have.get(key) != new.get(key):
            raise BankError(f"bank {key}: {have.get(key)!r} in the bank, {new.get(key)!r} new")
    for which in ("anomaly", "nuisance"):
        a, b = family_of(have, which).name, family_of(new, which).name
        if a != b:
            raise BankError(f"bank {which} family: {a!r} in the bank, {b!r} new")
    for what in ("sift", "lcf"):
        check_extractor(have, what, new["extractor"][what]["identity"])


def check_extractor(manifest: dict, what: str, identity: str) -> None:
    """The bank's ``what`` (sift | lcf) extractor is ``identity``; BankError naming both."""
    mine = manifest["extractor"][what]["identity"]
    if mine != identity:
        raise BankError(
            f"{what} extractor mismatch: the bank was made with {mine!r}, "
            f"this one is {identity!r} (re-extract with the bank's settings or retrain the bank)"
        )


def _check_loaded(path: Path, bank: Bank) -> None:
    """Dimensions agree across the parts: params, place index, manifest."""
    m, k = bank.manifest, bank.n_places
    if bank.memory is not None and bank.memory.n_places != k:
        raise BankError(f"{path}: a memory of {bank.memory.n_places} places, index has {k}")
    if bank.anomaly is None and bank.memory is None:
        raise BankError(f"{path}: neither an anomaly predictor nor a place memory")
    for name, cb in (("anomaly", bank.anomaly), ("nuisance", bank.nuisance)):
        if cb is not None and cb.n_places != k:
            raise BankError(f"{path}: {name} predictors for {cb.n_places} places, index has {k}")
    grid = bank.places.keyframe_grid
    lcf = m["extractor"]["lcf"]
    want = (int(np.prod(lcf["grid_shape"])), int(lcf["dim"]))
    if tuple(grid.shape[1:]) != want:
        raise BankError(
            f"{path}: keyframe LCF grids are {tuple(grid.shape[1:])} (cells, dim), the manifest's "
            f"extractor {lcf['identity']!r} gives {want}"
        )


# ----------------------------------------------------------------------------- from a run


def from_run(
    cfg: Config,
    seq: Sequence,
    map_frames: np.ndarray,
    table: PlaceTable,
    anomaly: ClassifierBank | None,
    nuisance: ClassifierBank | None,
    memory: PlaceMemory | None = None,
) -> Bank:
    """The self-contained bank of a trained map: predictors, place index, manifest.

    Args:
      cfg: the run's config (recorded whole; its extractor settings are the bank's).
      seq: the map sequence; only its keyframes' images are read (their LCF grids, from the
        feature cache when the appearance cue has it, else extracted).
      map_frames: (M,) frames of ``seq`` that make the map (``table`` indexes them).
      table: the places (UPD).
      anomaly, nuisance: the trained predictors (``nuisance`` None when off, ``anomaly`` None
        under the memory scorer).
      memory: every place's memory (``anomaly.scorer=memory | fused``).
    """
    frames = np.asarray(map_frames)[np.stack([table.first, table.keyframe, table.last], 1)]
    grid, lcf_info = _keyframe_grids(cfg, seq, frames[:, 1])
    places = PlaceIndex(
        np.asarray(table.mean_xy, np.float64), np.asarray(seq.xy, np.float64)[frames[:, 1]],
        grid, frames.astype(np.int64), np.zeros(table.n_places, np.int32),
    )  # fmt: skip
    sift_cfg, a = cfg.features.sift, cfg.anomaly
    manifest = {
        "format": BANK_DIR_FORMAT,
        "classifier": dataclasses.asdict(cfg.classifier),
        # the descriptor dimension the predictors were trained on (not a params leaf's shape:
        # an MLP's first leaf is a bias of the hidden width)
        "dim": SIFT_DIM if anomaly is None else int(anomaly.meta.get("dim", SIFT_DIM)),
        "scaling": cfg.classifier.scaling,
        "extractor": {
            "sift": {"identity": sift_identity(sift_cfg), "config": dataclasses.asdict(sift_cfg)},
            "lcf": lcf_info,
        },
        "nuisance": {
            "tn": float(cfg.nuisance.tn) if nuisance is not None else 0.0,
            "drop": cfg.nuisance.drop,
            "max_drop": float(cfg.nuisance.max_drop),
            "weight": float(cfg.nuisance.weight),
            "family": cfg.nuisance.family or cfg.classifier.family,
        },
        "head": {
            "size": int(cfg.head.size),
            "sigma": float(cfg.head.sigma),
            "form": cfg.head.form,
            "prior": float(cfg.head.prior),
            "rest_weight": float(cfg.head.rest_weight),
            "rest_sigma": float(cfg.head.rest_sigma),
            "absent_weight": float(cfg.head.absent_weight),
            "absent_sigma": float(cfg.head.absent_sigma),
            "absent_gate": float(cfg.head.absent_gate),
            "absent_size": int(cfg.head.absent_size),
        },
        "anomaly": {
            "scorer": a.scorer,
            "k": a.k,
            "scope": a.scope,
            "coreset": a.coreset,
            "projection": a.projection,
            "normalise": a.normalise,
            "gap": a.gap,
            "eps": a.eps,
            "alpha": a.alpha,
            "sigma": a.sigma,
            "geometry": a.geometry,
            "radius": a.radius,
            "geometry_weight": a.geometry_weight,
        },  # fmt: skip
        "config": dataclasses.asdict(cfg),
        "sources": [{"name": seq.name, "dataset": dataclasses.asdict(cfg.dataset)}],
    }
    track = Track(np.asarray(seq.xy, np.float64)[map_frames], table.place.astype(np.int32),
                  np.asarray(map_frames, np.int64))  # fmt: skip
    return Bank(anomaly, nuisance, places, track, manifest, memory)


def _keyframe_grids(cfg: Config, seq: Sequence, keyframes: np.ndarray) -> tuple[np.ndarray, dict]:
    """(K, G, C) LCF grids of the keyframes and the LCF part of the manifest."""
    lcf_cfg = cfg.features.lcf
    size = frame_size(lcf_cfg, seq.path(0))  # the sequence's own rule: frame 0 sets a 0 size
    if cfg.upd.name == "appearance":  # already in the feature cache: a load, no extraction
        grid = np.asarray(extract_lcf(seq, cfg.features, cfg.paths.cache_dir).grid[keyframes])
    else:
        grid = _cached_keyframe_grids(cfg, seq, keyframes, size)
    info = {
        "identity": lcf_identity(lcf_cfg, size),
        "config": dataclasses.asdict(lcf_cfg),
        "image_size": list(size),
        "grid_shape": list(lcf_grid_shape(lcf_cfg, size)),
        "dim": int(grid.shape[-1]),
    }
    return grid, info


def _cached_keyframe_grids(cfg: Config, seq: Sequence, keyframes, size) -> np.ndarray:
    """The keyframes' LCF grids, extracted (about a second for 36 keyframes on a CPU) or read
    from the cache beside the features, where a run without the appearance cue keeps them: a
    function of the images, the LCF settings and the keyframes alone."""
    lcf_cfg = dataclasses.replace(cfg.features.lcf, image_width=size[0], image_height=size[1])
    keyframes = np.asarray(keyframes, np.int64)
    spec = {**dataclasses.asdict(lcf_cfg), "keyframes": keyframes.tolist()}
    key = cache_key(seq, "lcf_keyframes", spec, lcf_identity(cfg.features.lcf, size))
    path = Path(cfg.paths.cache_dir) / f"lcf-keyframes-{key}.npy"
    grid = read_cached(path, np.load)
    cells = int(np.prod(lcf_grid_shape(lcf_cfg, size)))
    if grid is not None and grid.ndim == 3 and grid.shape[:2] == (len(keyframes), cells) \
            and grid.dtype.kind == "f":  # fmt: skip
        return grid
    grid = np.asarray(lcf_images([seq.path(int(k)) for k in keyframes], lcf_cfg).grid)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: np.save(f, grid))
    return grid
