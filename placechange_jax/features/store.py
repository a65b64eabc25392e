"""The feature store: ragged SIFT in CSR form, LCF grids, cache keys and resumable chunked writes.

Feature extraction is the one stage that is not JAX: it runs once per (dataset, extractor config)
and writes plain arrays that every later stage reads. This module holds the array types
(:class:`SiftFeatures`, frame ``i`` owning rows ``offsets[i]:offsets[i + 1]``, strongest first;
:class:`LCFGrid`) and the on-disk layout of a cache entry (:func:`entry_dir`), whose
``meta.json``, written last, marks it complete; :mod:`placechange_jax.features.extract` drives
the extraction. Every file is written to a temporary name and renamed
(:mod:`placechange_jax.runtime.files`), so a reader (or a resumed run) never sees half a file;
a lock (:func:`locked`) serialises processes that extract the same entry at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import re
import shutil
import zipfile
from collections.abc import Iterator, Mapping
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from placechange_jax.data.sequence import Sequence
from placechange_jax.errors import FeatureError
from placechange_jax.runtime.files import atomic_path, atomic_write, write_json

__all__ = [
    "FORMAT_VERSION",
    "FeatureError",
    "LCFGrid",
    "PaddedFrames",
    "SiftFeatures",
    "cache_key",
    "concat_frames",
    "empty_sift",
    "entry_dir",
    "is_complete",
    "load_lcf",
    "load_sift",
    "pad_frames",
    "read_cached",
    "read_meta",
    "sift_from_frames",
]

# Bump when the meaning or layout of stored arrays changes: every cache key changes with it.
FORMAT_VERSION = 1

SIFT_ARRAYS = ("descriptors", "keypoints", "offsets")
LCF_ARRAYS = ("grid",)
_CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")


# ----------------------------------------------------------------------------------------------
# Array types.


class SiftFeatures(NamedTuple):
    """SIFT features of ``N`` frames in CSR form (``F`` features in all).

    Within a frame the features are sorted by response, strongest first (stable), so truncating
    a frame to its first ``fmax`` rows (:func:`pad_frames`) keeps its strongest features.

    Attributes:
      descriptors: uint8 (F, 128).
      keypoints: float32 (F, 5): x, y, size, angle, response, in original image pixels.
      offsets: int64 (N + 1,): frame i owns rows ``offsets[i]:offsets[i + 1]``.
      extractor: identity of what ran, e.g. ``"opencv-sift(cv2=5.1.0,nfeatures=0,...)"``.
    """

    descriptors: np.ndarray
    keypoints: np.ndarray
    offsets: np.ndarray
    extractor: str

    @property
    def n_frames(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_features(self) -> int:
        return int(self.offsets[-1])

    def counts(self) -> np.ndarray:
        """(N,) int64 number of features of every frame (0 is legal)."""
        return np.diff(np.asarray(self.offsets)).astype(np.int64)

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Features of frame ``i``: descriptors (n, 128) uint8, keypoints (n, 5) float32."""
        if not -self.n_frames <= i < self.n_frames:
            raise IndexError(f"frame {i} out of range for {self.n_frames} frames")
        i = i % self.n_frames
        lo, hi = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.descriptors[lo:hi], self.keypoints[lo:hi]


class PaddedFrames(NamedTuple):
    """A batch of frames padded to a common feature count ``Fmax``.

    Attributes:
      descriptors: uint8 (B, Fmax, 128), zero where ``mask`` is False.
      keypoints: float32 (B, Fmax, 5), zero where ``mask`` is False.
      mask: bool (B, Fmax): True for real features.
    """

    descriptors: np.ndarray
    keypoints: np.ndarray
    mask: np.ndarray


class LCFGrid(NamedTuple):
    """Local convolutional features: one (gh * gw, C) grid per frame.

    Attributes:
      grid: (N, G, C) with ``G = gh * gw`` cells in row-major (y, x) order, stored in
        ``LCFConfig.dtype`` (float16 by default).
      grid_shape: ``(gh, gw)``.
      extractor: identity of what ran, e.g. ``"dense-sift(...)"`` or ``"vgg16-pool5(...)"``.
    """

    grid: np.ndarray
    grid_shape: tuple[int, int]
    extractor: str


def empty_sift(n_frames: int, extractor: str) -> SiftFeatures:
    """``n_frames`` frames with no features at all."""
    return SiftFeatures(
        np.zeros((0, 128), np.uint8),
        np.zeros((0, 5), np.float32),
        np.zeros((n_frames + 1,), np.int64),
        extractor,
    )


def sift_from_frames(per_frame: Seq[tuple[np.ndarray, np.ndarray]], extractor: str) -> SiftFeatures:
    """Packs per-frame ``(descriptors (n, 128), keypoints (n, 5))`` into CSR form."""
    counts = np.array([len(d) for d, _ in per_frame], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if not per_frame or offsets[-1] == 0:
        return empty_sift(len(per_frame), extractor)
    desc = np.concatenate([d for d, _ in per_frame]).astype(np.uint8, copy=False)
    kp = np.concatenate([k for _, k in per_frame]).astype(np.float32, copy=False)
    return SiftFeatures(desc, kp, offsets, extractor)


def _frames_array(feats: SiftFeatures, frames: Any) -> np.ndarray:
    frames = np.asarray(frames, np.int64).reshape(-1)
    n = feats.n_frames
    bad = (frames < 0) | (frames >= n)
    if bad.any():
        raise IndexError(f"frame {int(frames[bad][0])} out of range for {n} frames")
    return frames


def pad_frames(
    feats: SiftFeatures, frames: Any, fmax: int | None = None, multiple: int = 1
) -> PaddedFrames:
    """Gathers frames into a padded batch (vectorised; no Python loop over features).

    Args:
      feats: the CSR store.
      frames: (B,) frame indices (any int array-like; repeats allowed).
      fmax: slots per frame. None: the largest count over ``frames`` rounded up to ``multiple``
        (at least ``multiple``, so a batch of empty frames still has one masked slot); bucketing
        with ``multiple`` keeps the number of distinct jit shapes small. A frame with more than
        ``fmax`` features keeps its first ``fmax``, which are its strongest (frames are stored
        strongest-first).
      multiple: round the automatic ``fmax`` up to a multiple of this.

    Returns:
      PaddedFrames with descriptors (B, Fmax, 128), keypoints (B, Fmax, 5), mask (B, Fmax).
    """
    if multiple < 1:
        raise ValueError(f"multiple={multiple}: must be >= 1")
    frames = _frames_array(feats, frames)
    offsets = np.asarray(feats.offsets, np.int64)
    starts = offsets[frames]  # (B,)
    counts = offsets[frames + 1] - starts  # (B,)
    if fmax is None:
        longest = max(int(counts.max(initial=0)), 1)
        fmax = -(-longest // multiple) * multiple
    if fmax < 0:
        raise ValueError(f"fmax={fmax}: must be >= 0")
    slots = np.arange(fmax, dtype=np.int64)  # (Fmax,)
    mask = slots[None, :] < counts[:, None]  # (B, Fmax)
    b = len(frames)
    if feats.n_features == 0 or fmax == 0:
        return PaddedFrames(
            np.zeros((b, fmax, 128), np.uint8), np.zeros((b, fmax, 5), np.float32), mask
        )
    rows = np.where(mask, starts[:, None] + slots[None, :], 0)  # (B, Fmax) row of each slot
    desc = np.asarray(feats.descriptors[rows.reshape(-1)]).reshape(b, fmax, -1)
    kp = np.asarray(feats.keypoints[rows.reshape(-1)]).reshape(b, fmax, -1)
    desc = np.where(mask[..., None], desc, 0).astype(np.uint8)
    kp = np.where(mask[..., None], kp, 0).astype(np.float32)
    return PaddedFrames(desc, kp, mask)


def concat_frames(feats: SiftFeatures, frames: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All features of ``frames``, concatenated in the order of ``frames``.

    Args:
      feats: the CSR store.
      frames: (B,) frame indices.

    Returns:
      descriptors uint8 (F', 128), keypoints float32 (F', 5) and ``frame_of`` int64 (F',): the
      frame index (a value from ``frames``, not its position) each row came from.
    """
    frames = _frames_array(feats, frames)
    offsets = np.asarray(feats.offsets, np.int64)
    starts = offsets[frames]  # (B,)
    counts = offsets[frames + 1] - starts  # (B,)
    total = int(counts.sum())
    # Row r of the output is feature (r - first output row of its frame) of that frame.
    out_start = np.cumsum(counts) - counts  # (B,)
    rows = np.arange(total, dtype=np.int64) + np.repeat(starts - out_start, counts)  # (F',)
    frame_of = np.repeat(frames, counts)
    if total == 0:
        return np.zeros((0, 128), np.uint8), np.zeros((0, 5), np.float32), frame_of
    return np.asarray(feats.descriptors[rows]), np.asarray(feats.keypoints[rows]), frame_of


# ----------------------------------------------------------------------------------------------
# Cache keys and entries.


def read_cached(path: Path, read):
    """``read(path)`` of a cache entry beside the features, or None where there is none or it is
    damaged (truncated, garbage, a key missing): the caller measures it again and replaces it."""
    if not path.is_file():
        return None
    try:
        return read(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def cache_key(seq: Sequence, what: str, extractor_cfg: Any, identity: str = "") -> str:
    """A short hash naming the cache entry of ``what`` extracted from ``seq``.

    It covers ``seq.name``, the image names (in order), the frozen extractor config
    (``dataclasses.asdict``), ``FORMAT_VERSION`` and ``identity`` (the extractor identity string,
    which holds e.g. the OpenCV version or the weights file's hash). Any change -> a new key.
    ``seq.root`` is deliberately not part of it, so a moved dataset keeps its cache.

    Args:
      seq: the sequence.
      what: ``"sift"`` or ``"lcf"``.
      extractor_cfg: a frozen dataclass (SiftConfig, LCFConfig) or a mapping.
      identity: extra text that must change the key when it changes.

    Returns:
      16 hex characters.
    """
    if dataclasses.is_dataclass(extractor_cfg) and not isinstance(extractor_cfg, type):
        cfg = dataclasses.asdict(extractor_cfg)
    else:
        cfg = dict(extractor_cfg)
    payload = {
        "format_version": FORMAT_VERSION,
        "what": what,
        "dataset": seq.name,
        "images": list(seq.images),
        "config": cfg,
        "identity": identity,
    }
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def entry_dir(cache_dir: str | Path, what: str, key: str) -> Path:
    """The folder of a cache entry, ``cache_dir/<what>-<key>/``.

    It holds::

        descriptors.npy keypoints.npy offsets.npy   (what = "sift")
        grid.npy                                    (what = "lcf")
        meta.json                                   written LAST: its presence marks it complete
        chunks/layout.json chunks/chunk_000012.npz  only while extracting (deleted after merging)
    """
    return Path(cache_dir) / f"{what}-{key}"


def is_complete(entry: Path) -> bool:
    """True when ``entry`` holds a finished extraction (its meta.json exists)."""
    return (Path(entry) / "meta.json").is_file()


def read_meta(entry: Path) -> dict[str, Any]:
    path = Path(entry) / "meta.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise FeatureError(f"cannot read cache metadata {path}: {e}") from e


@contextlib.contextmanager
def locked(entry: Path) -> Iterator[None]:
    """Holds an exclusive ``flock`` on ``entry/.lock`` (creating ``entry``).

    It serialises processes that extract the same entry at once (e.g. parallel Hydra multirun
    jobs): the second one waits and then finds the finished entry.
    """
    entry.mkdir(parents=True, exist_ok=True)
    with open(entry / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# ----------------------------------------------------------------------------------------------
# Chunks: resumable extraction.


def chunk_path(entry: Path, c: int) -> Path:
    return Path(entry) / "chunks" / f"chunk_{c:06d}.npz"


def chunk_ranges(n_frames: int, chunk_size: int) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` frame ranges of the chunks."""
    return [(s, min(s + chunk_size, n_frames)) for s in range(0, n_frames, chunk_size)]


def _npz_header(path: Path, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of array ``name`` in an ``.npz`` without reading its data."""
    with zipfile.ZipFile(path) as z, z.open(f"{name}.npy") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    return tuple(shape), dtype


def _chunk_ok(path: Path, names: Seq[str], frames_key: str, n_frames: int) -> bool:
    """A finished chunk is readable, holds every array in ``names`` and ``n_frames`` frames."""
    try:
        with zipfile.ZipFile(path) as z:
            if z.testzip() is not None:
                return False
        for name in names:
            _npz_header(path, name)
        return _npz_header(path, frames_key)[0][0] == n_frames
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return False


def prepare_chunks(
    entry: Path, n_frames: int, chunk_size: int, names: Seq[str], frames_key: str
) -> list[int]:
    """Readies ``entry/chunks`` for a (resumed) run and returns the chunk indices still to do.

    Leftover temporary files are removed; finished chunks that are unreadable or of the wrong
    size are removed (and so recomputed); a chunk folder written with another ``chunk_size`` or
    frame count is cleared. Call while holding :func:`locked`.

    Args:
      entry: the cache entry.
      n_frames: frames in the sequence.
      chunk_size: frames per chunk.
      names: arrays every chunk holds.
      frames_key: the array whose first axis counts the chunk's frames.
    """
    chunks = Path(entry) / "chunks"
    chunks.mkdir(parents=True, exist_ok=True)
    layout = {"n_frames": n_frames, "chunk_size": chunk_size, "format_version": FORMAT_VERSION}
    layout_path = chunks / "layout.json"
    try:
        old = json.loads(layout_path.read_text()) if layout_path.exists() else None
    except ValueError:
        old = None
    if old != layout:
        shutil.rmtree(chunks)
        chunks.mkdir(parents=True)
        write_json(layout_path, layout, sort_keys=True)
    for tmp in chunks.glob("*.tmp"):
        tmp.unlink(missing_ok=True)
    pending = []
    for c, (start, stop) in enumerate(chunk_ranges(n_frames, chunk_size)):
        path = chunk_path(entry, c)
        if path.exists() and _chunk_ok(path, names, frames_key, stop - start):
            continue
        path.unlink(missing_ok=True)
        pending.append(c)
    return pending


def _concat_chunks_into(out: Path, files: Seq[Path], name: str) -> int:
    """Concatenates array ``name`` of ``files`` along axis 0 into ``out`` (an ``.npy``).

    Memory stays bounded by one chunk: the output is a memmap filled chunk by chunk.
    Returns its first-axis length.
    """
    headers = [_npz_header(f, name) for f in files]
    rows = sum(shape[0] for shape, _ in headers)
    (shape0, dtype) = headers[0]
    with atomic_path(out) as tmp:
        arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=(rows, *shape0[1:]))
        at = 0
        for f in files:
            with np.load(f) as z:
                part = z[name]
            arr[at : at + len(part)] = part
            at += len(part)
        arr.flush()
        del arr
    return rows


def merge_sift_chunks(entry: Path, n_chunks: int) -> int:
    """Merges the SIFT chunks into ``descriptors/keypoints/offsets.npy``; returns F."""
    files = [chunk_path(entry, c) for c in range(n_chunks)]
    counts = []
    for f in files:
        with np.load(f) as z:
            counts.append(z["counts"])
    offsets = np.concatenate([[0], np.cumsum(np.concatenate(counts))]).astype(np.int64)
    atomic_write(Path(entry) / "offsets.npy", lambda f: np.save(f, offsets))
    n_desc = _concat_chunks_into(Path(entry) / "descriptors.npy", files, "descriptors")
    n_kp = _concat_chunks_into(Path(entry) / "keypoints.npy", files, "keypoints")
    if not n_desc == n_kp == offsets[-1]:
        raise FeatureError(f"inconsistent SIFT chunks in {entry}: {n_desc}, {n_kp}, {offsets[-1]}")
    return n_desc


def merge_lcf_chunks(entry: Path, n_chunks: int) -> int:
    """Merges the LCF chunks into ``grid.npy``; returns N."""
    files = [chunk_path(entry, c) for c in range(n_chunks)]
    return _concat_chunks_into(Path(entry) / "grid.npy", files, "grid")


def finish_entry(entry: Path, meta: Mapping[str, Any]) -> None:
    """Writes meta.json (last: it marks the entry complete), then deletes the chunks."""
    write_json(Path(entry) / "meta.json", dict(meta), sort_keys=True)
    shutil.rmtree(Path(entry) / "chunks", ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# Loading.


def _load_npy(entry: Path, name: str, mmap_mode: str | None) -> np.ndarray:
    path = Path(entry) / f"{name}.npy"
    try:
        return np.load(path, mmap_mode=mmap_mode)
    except (OSError, ValueError) as e:
        raise FeatureError(f"cannot read cached array {path}: {e}; delete {entry} to redo") from e


def load_sift(entry: str | Path, mmap_mode: str | None = None) -> SiftFeatures:
    """Loads a complete SIFT cache entry (``mmap_mode="r"`` maps the arrays instead)."""
    entry = Path(entry)
    meta = read_meta(entry)
    desc, kp, offsets = (_load_npy(entry, n, mmap_mode) for n in SIFT_ARRAYS)
    if len(offsets) != meta["n_frames"] + 1 or len(desc) != offsets[-1] or len(kp) != len(desc):
        raise FeatureError(f"cache entry {entry} is inconsistent with its meta.json; delete it")
    return SiftFeatures(desc, kp, np.asarray(offsets), meta["extractor"])


def load_lcf(entry: str | Path, mmap_mode: str | None = None) -> LCFGrid:
    """Loads a complete LCF cache entry (``mmap_mode="r"`` maps the grid instead)."""
    entry = Path(entry)
    meta = read_meta(entry)
    grid = _load_npy(entry, "grid", mmap_mode)
    gh, gw = meta["grid_shape"]
    if grid.shape[0] != meta["n_frames"] or grid.shape[1] != gh * gw:
        raise FeatureError(f"cache entry {entry} is inconsistent with its meta.json; delete it")
    return LCFGrid(grid, (int(gh), int(gw)), meta["extractor"])
