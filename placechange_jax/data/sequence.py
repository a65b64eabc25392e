"""The one in-memory form of every dataset: a view-sequence map with poses and ground truth."""

from __future__ import annotations

import csv
import dataclasses
import shutil
from pathlib import Path

import numpy as np

from placechange_jax.data.errors import DatasetError
from placechange_jax.data.readers import mask_name, read_mask
from placechange_jax.runtime.files import atomic_path, atomic_write

__all__ = ["DatasetError", "Sequence", "travelled_distance", "write_folder"]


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

    def __post_init__(self):
        if self.masks is not None and len(self.masks) != len(self.images):
            raise DatasetError(
                f"sequence {self.name!r}: {len(self.masks)} mask entries for "
                f"{len(self.images)} frames"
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
    Change masks are copied to ``root/masks/<image>.png`` when they lie elsewhere. Each file is
    written to a temporary name and renamed, so a reader never sees half a file.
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
    if len(seq.boxes):
        box_rows = [
            [seq.images[int(f)], *(f"{v:.2f}" for v in b)]
            for f, b in zip(seq.box_frame, seq.boxes, strict=True)
        ]
        _write_csv(root / "changes.csv", ["image", "x0", "y0", "x1", "y1"], box_rows)
    _write_masks(seq, root)
    return root


def _write_masks(seq: Sequence, root: Path) -> None:
    if seq.masks is None or Path(seq.root).resolve() == root.resolve():
        return  # already in place
    for image, mask in zip(seq.images, seq.masks, strict=True):
        if mask is None:
            continue
        src, dst = Path(seq.root) / mask, root / mask_name(image)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)


def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    def write(f) -> None:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)

    atomic_write(path, write, text=True)
