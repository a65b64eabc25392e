"""The one in-memory form of every dataset: a view-sequence map with poses and ground truth."""

from __future__ import annotations

import csv
import dataclasses
import shutil
from pathlib import Path

import numpy as np

from placechange_jax.data.errors import DatasetError
from placechange_jax.data.readers import (
    BOX_KINDS,
    CHANGES_COLUMNS,
    FROM_COLUMNS,
    KIND_COLUMN,
    NUISANCE_DIR,
    TRUTH_KINDS,
    boxes_mask,
    image_size,
    mask_name,
    read_mask,
)
from placechange_jax.runtime.files import atomic_path, atomic_write

__all__ = ["BOX_KINDS", "DatasetError", "Sequence", "travelled_distance", "write_folder"]


@dataclasses.dataclass(frozen=True, eq=False)
class Sequence:
    """Frames ``i = 0..N-1`` in time order (docs/design.md §3).

    Attributes:
      root: folder the image names are relative to.
      images: (N,) image paths relative to ``root``.
      t: (N,) float64 timestamps in seconds.
      xy: (N, 2) float64 positions in metres (local metric frame).
      split: (N,) ``"map"`` / ``"query"`` strings, or None when the whole sequence is the map.
      box_frame: (B,) int64 frame index of each change box.
      boxes: (B, 4) float32 change boxes ``x0, y0, x1, y1`` in pixels of the original image.
      name: a short identity used in cache keys and reports.
      masks: (N,) change-mask paths relative to ``root`` (None for a frame without one), or None
        when no frame has a mask; read one with :meth:`mask_of`.
      box_kind: (B,) kind of each change box, ``added`` / ``moved`` / ``unknown``, or None when
        the dataset does not say (every box ``unknown``); see :meth:`kinds_of`.
      box_from: (B, 4) float32 a moved box's old position in the same frame's pixels (NaN where
        unknown, not moved or not in view), or None; see :meth:`moved_from_of`.
      removed_frame, removed_boxes: (R,) int64 and (R, 4) float32, where an object of the map
        is missing from the frame (not change truth: the frame shows what stood behind it).
      nuisance: (N,) known-nuisance mask paths relative to ``root`` (foliage, anything that is
        redrawn between passes), or None; with ``nuisance_frame`` / ``nuisance_boxes`` ((U,)
        int64, (U, 4) float32 boxes) read by :meth:`nuisance_of`.
    """

    root: Path
    images: tuple[str, ...]
    t: np.ndarray
    xy: np.ndarray
    split: np.ndarray | None = None
    box_frame: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    boxes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4), np.float32))
    name: str = "sequence"
    masks: tuple[str | None, ...] | None = None
    box_kind: tuple[str, ...] | None = None
    box_from: np.ndarray | None = None
    removed_frame: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    removed_boxes: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros((0, 4), np.float32)
    )
    nuisance: tuple[str | None, ...] | None = None
    nuisance_frame: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    nuisance_boxes: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros((0, 4), np.float32)
    )

    def __post_init__(self):
        n, b = len(self.images), len(self.boxes)
        for what, v in (("mask", self.masks), ("nuisance mask", self.nuisance)):
            if v is not None and len(v) != n:
                raise DatasetError(
                    f"sequence {self.name!r}: {len(v)} {what} entries for {n} frames"
                )
        if self.box_kind is not None:
            if len(self.box_kind) != b:
                raise DatasetError(
                    f"sequence {self.name!r}: {len(self.box_kind)} box kinds for {b} boxes"
                )
            bad = sorted(set(self.box_kind) - set(TRUTH_KINDS))
            if bad:
                raise DatasetError(
                    f"sequence {self.name!r}: box kind(s) {bad} are not change truth (expected "
                    f"{' | '.join(TRUTH_KINDS)}; removed / nuisance boxes have their own fields)"
                )
        if self.box_from is not None and np.shape(self.box_from) != (b, 4):
            raise DatasetError(
                f"sequence {self.name!r}: box_from has shape {np.shape(self.box_from)}, "
                f"expected ({b}, 4)"
            )

    def __len__(self) -> int:
        return len(self.images)

    def path(self, i: int) -> Path:
        return Path(self.root) / self.images[i]

    def paths(self) -> list[Path]:
        return [Path(self.root) / im for im in self.images]

    def boxes_of(self, i: int) -> np.ndarray:
        """(k, 4) change boxes of frame ``i`` (k may be 0)."""
        return self.boxes[self.box_frame == i]

    def kinds_of(self, i: int) -> list[str]:
        """The kind of each of :meth:`boxes_of` ``(i)``: ``added`` / ``moved`` / ``unknown``."""
        k = int(np.count_nonzero(self.box_frame == i))
        if self.box_kind is None:
            return ["unknown"] * k
        return [self.box_kind[j] for j in np.flatnonzero(self.box_frame == i)]

    def moved_from_of(self, i: int) -> np.ndarray:
        """(k, 4) float32, aligned with :meth:`boxes_of` ``(i)``: where each moved box's object
        stood before, in frame ``i``'s pixels; NaN rows for the others (and where not in view)."""
        sel = self.box_frame == i
        if self.box_from is None:
            return np.full((int(sel.sum()), 4), np.nan, np.float32)
        return np.asarray(self.box_from, np.float32)[sel]

    def removed_of(self, i: int) -> np.ndarray:
        """(r, 4) float32 boxes of frame ``i`` where an object of the map is now missing."""
        return self.removed_boxes[self.removed_frame == i]

    def nuisance_of(self, i: int) -> np.ndarray | None:
        """(H, W) bool known nuisances of frame ``i`` (its nuisance mask united with its
        nuisance boxes, pixels as in §3.4), or None when the dataset marks none there."""
        boxes = self.nuisance_boxes[self.nuisance_frame == i]
        path = None if self.nuisance is None else self.nuisance[i]
        if path is None and not len(boxes):
            return None
        if path is not None:
            m = read_mask(Path(self.root) / path, what="nuisance mask")
        else:
            w, h = image_size(self.path(i))
            m = np.zeros((h, w), bool)
        return m | boxes_mask(boxes, m.shape) if len(boxes) else m

    def mask_of(self, i: int) -> np.ndarray | None:
        """(H, W) bool change mask of frame ``i`` (any non-zero channel), or None without one.

        A keypoint ``(x, y)`` in original-image pixels is inside a change when
        ``mask[round(y), round(x)]`` (indices clipped to the image) is set.
        """
        if self.masks is None or self.masks[i] is None:
            return None
        return read_mask(Path(self.root) / self.masks[i])

    @property
    def truth_frames(self) -> np.ndarray:
        """(N,) bool: frames with ground truth, change boxes or a change mask."""
        has = np.zeros(len(self), bool)
        has[np.asarray(self.box_frame, np.int64)] = True
        if self.masks is not None:
            has |= np.array([m is not None for m in self.masks], bool)
        return has

    @property
    def map_mask(self) -> np.ndarray:
        """(N,) bool: frames that train classifiers (all frames when there is no split)."""
        if self.split is None:
            return np.ones(len(self), bool)
        return self.split == "map"

    @property
    def travelled(self) -> np.ndarray:
        return travelled_distance(self.xy)


def travelled_distance(xy: np.ndarray) -> np.ndarray:
    """``d_i = sum_{k<i} |p_{k+1} - p_k|`` -> (N,) float64."""
    steps = np.linalg.norm(np.diff(np.asarray(xy, np.float64), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def write_folder(seq: Sequence, root: Path | None = None) -> Path:
    """Writes ``sequence.csv`` (and ``changes.csv`` when there are boxes) in docs/design.md §5 layout.

    Images are not copied: ``seq.images`` must already lie under ``root`` (default ``seq.root``).
    Change masks are copied to ``root/masks/<image>.png`` (nuisance masks to
    ``root/nuisance/<image>.png``) when they lie elsewhere. ``changes.csv`` gets a ``kind``
    column when the sequence has kinds, removed or nuisance boxes, and ``from_*`` columns when
    a moved box has an old position. Each file is written to a temporary name and renamed, so a
    reader never sees half a file.
    """
    root = Path(root if root is not None else seq.root)
    root.mkdir(parents=True, exist_ok=True)
    header = ["image", "t", "x", "y"] + (["split"] if seq.split is not None else [])
    rows = []
    for i, im in enumerate(seq.images):
        row = [im, repr(float(seq.t[i])), repr(float(seq.xy[i, 0])), repr(float(seq.xy[i, 1]))]
        if seq.split is not None:
            row.append(str(seq.split[i]))
        rows.append(row)
    _write_csv(root / "sequence.csv", header, rows)
    header, box_rows = _change_rows(seq)
    if box_rows:
        _write_csv(root / "changes.csv", header, box_rows)
    _write_masks(seq, root, seq.masks, "masks")
    _write_masks(seq, root, seq.nuisance, NUISANCE_DIR)
    return root


def _change_rows(seq: Sequence) -> tuple[list[str], list[list[str]]]:
    """The header and rows of ``changes.csv``: the change boxes, then removed, then nuisance."""
    kinds = seq.box_kind if seq.box_kind is not None else ("unknown",) * len(seq.boxes)
    with_kind = (
        seq.box_kind is not None or len(seq.removed_boxes) > 0 or len(seq.nuisance_boxes) > 0
    )
    old = (
        np.full((len(seq.boxes), 4), np.nan, np.float32)
        if seq.box_from is None
        else np.asarray(seq.box_from, np.float32)
    )
    with_from = bool(np.isfinite(old).all(axis=1).any())

    def row(f, b, kind, frm=None) -> list[str]:
        r = [seq.images[int(f)], *(f"{v:.2f}" for v in b)]
        if with_kind:
            r.append(kind)
        if with_from:
            r += (
                [""] * 4 if frm is None or not np.isfinite(frm).all() else [f"{v:.2f}" for v in frm]
            )
        return r

    rows = [
        row(f, b, k, o) for f, b, k, o in zip(seq.box_frame, seq.boxes, kinds, old, strict=True)
    ]
    rows += [
        row(f, b, "removed") for f, b in zip(seq.removed_frame, seq.removed_boxes, strict=True)
    ]
    rows += [
        row(f, b, "nuisance") for f, b in zip(seq.nuisance_frame, seq.nuisance_boxes, strict=True)
    ]
    header = list(CHANGES_COLUMNS) + ([KIND_COLUMN] if with_kind else [])
    return header + (list(FROM_COLUMNS) if with_from else []), rows


def _write_masks(seq: Sequence, root: Path, masks, folder: str) -> None:
    if masks is None or Path(seq.root).resolve() == root.resolve():
        return  # already in place
    for image, mask in zip(seq.images, masks, strict=True):
        if mask is None:
            continue
        src, dst = Path(seq.root) / mask, root / mask_name(image, folder)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)


def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    def write(f) -> None:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)

    atomic_write(path, write, text=True)
