"""The one in-memory form of every dataset: a view-sequence map with poses and change boxes."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["DatasetError", "Sequence", "travelled_distance", "write_folder"]


class DatasetError(ValueError):
    """Bad dataset input; the message names the file, row, column or frame."""


@dataclasses.dataclass(frozen=True, eq=False)
class Sequence:
    """Frames ``i = 0..N-1`` in time order (DESIGN.md §3).

    Attributes:
      root: folder the image names are relative to.
      images: (N,) image paths relative to ``root``.
      t: (N,) float64 timestamps in seconds.
      xy: (N, 2) float64 positions in metres (local metric frame).
      split: (N,) ``"map"`` / ``"query"`` strings, or None when the whole sequence is the map.
      box_frame: (B,) int64 frame index of each change box.
      boxes: (B, 4) float32 change boxes ``x0, y0, x1, y1`` in pixels of the original image.
      name: a short identity used in cache keys and reports.
    """

    root: Path
    images: tuple[str, ...]
    t: np.ndarray
    xy: np.ndarray
    split: np.ndarray | None = None
    box_frame: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0,), np.int64))
    boxes: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4), np.float32))
    name: str = "sequence"

    def __len__(self) -> int:
        return len(self.images)

    def path(self, i: int) -> Path:
        return Path(self.root) / self.images[i]

    def paths(self) -> list[Path]:
        return [Path(self.root) / im for im in self.images]

    def boxes_of(self, i: int) -> np.ndarray:
        """(k, 4) change boxes of frame ``i`` (k may be 0)."""
        return self.boxes[self.box_frame == i]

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
    """Writes ``sequence.csv`` (and ``changes.csv`` when there are boxes) in DESIGN.md §5 layout.

    Images are not copied: ``seq.images`` must already lie under ``root`` (default ``seq.root``).
    Each CSV is written to a temporary name and renamed, so a reader never sees half a file.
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
    return root


def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    tmp.replace(path)
