"""The folder dataset format (docs/design.md §5), the one layout every loader converts to.

``ROOT/sequence.csv`` (``image,t,x,y[,split]``) lists the frames; the optional
``ROOT/changes.csv`` (``image,x0,y0,x1,y1[,kind][,from_x0,from_y0,from_x1,from_y1]``) holds
their pixel boxes, ``ROOT/masks/<image>.png`` their change masks and
``ROOT/nuisance/<image>.png`` their known nuisances. docs/design.md §5.2 states every rule:
columns, units, bounds, mask names and the meaning of each ``kind`` (``added``, ``moved``,
``unknown``: change truth, §3.4; ``removed``, ``nuisance``: diagnostics only, read back by
``Sequence.removed_of`` and ``Sequence.nuisance_of``, a moved row's old place by
``Sequence.moved_from_of``). Every check names the file, the 1-based CSV line (line 1 is the
header) and the column (§6.3); the shared readers (image sizes, CSV fields, boxes, masks) are in
:mod:`placechange_jax.data.readers`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from placechange_jax.data.readers import (
    NUISANCE_DIR,
    csv_columns,
    csv_field,
    csv_number,
    dataset_name,
    find_masks,
    image_size,
    read_change_rows,
    read_csv,
)
from placechange_jax.data.sequence import DatasetError, Sequence

__all__ = ["SEQUENCE_COLUMNS", "SPLITS", "load_folder"]

SEQUENCE_COLUMNS = ("image", "t", "x", "y")
SPLITS = ("map", "query")


class _Rows:
    """The parsed rows of ``sequence.csv``: (N,) images, their CSV lines, t, xy, split."""

    def __init__(self, n: int):
        self.images: list[str] = []
        self.lines: list[int] = []
        self.t = np.empty(n, np.float64)
        self.xy = np.empty((n, 2), np.float64)
        self.split: list[str] = []


def _sequence_csv(root: Path) -> Path:
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist or is not a directory")
    seq_csv = root / "sequence.csv"
    if not seq_csv.is_file():
        raise DatasetError(
            f"{seq_csv} not found: a folder dataset needs sequence.csv with columns "
            "image,t,x,y[,split] (docs/design.md §5)"
        )
    return seq_csv


def _split_value(seq_csv: Path, line: int, value: str) -> str:
    s = value.lower()
    if s not in SPLITS:
        raise DatasetError(
            f"{seq_csv}: line {line}, column 'split': {value!r} is not one of map | query"
        )
    return s


def _read_rows(seq_csv: Path) -> tuple[_Rows, bool]:
    """Parses and checks every row of ``sequence.csv`` -> (rows, has a split column)."""
    header, rows = read_csv(seq_csv)
    cols = csv_columns(seq_csv, header, SEQUENCE_COLUMNS)
    has_split = "split" in cols
    if not rows:
        raise DatasetError(f"{seq_csv}: no frames (a header but no data rows)")
    out = _Rows(len(rows))
    first_line: dict[str, int] = {}
    for i, (line, fields) in enumerate(rows):
        image = csv_field(seq_csv, line, fields, header, cols["image"])
        if not image:
            raise DatasetError(f"{seq_csv}: line {line}, column 'image': empty image name")
        if image in first_line:
            raise DatasetError(
                f"{seq_csv}: line {line}, column 'image': duplicate image {image!r} "
                f"(first listed on line {first_line[image]})"
            )
        first_line[image] = line
        out.images.append(image)
        out.lines.append(line)
        out.t[i] = csv_number(seq_csv, line, "t", fields[cols["t"]])
        out.xy[i, 0] = csv_number(seq_csv, line, "x", fields[cols["x"]])
        out.xy[i, 1] = csv_number(seq_csv, line, "y", fields[cols["y"]])
        if has_split:
            out.split.append(_split_value(seq_csv, line, fields[cols["split"]]))
    _check_time_order(seq_csv, out.t, out.lines)
    return out, has_split


def _check_time_order(seq_csv: Path, t: np.ndarray, lines: list[int]) -> None:
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        j = int(back[0])
        raise DatasetError(
            f"{seq_csv}: column 't' must be non-decreasing (frames in time order), but it goes "
            f"from {float(t[j])!r} on line {lines[j]} back to {float(t[j + 1])!r} on line {lines[j + 1]}"
            + (f" ({back.size} such steps in all)" if back.size > 1 else "")
        )


def _size_reader(root: Path, seq_csv: Path, rows: _Rows, check_images: bool):
    """-> ``size_of(i)``: frame ``i``'s ``(width, height)``, read once (None: no such file).

    With ``check_images`` every image is read now, so a bad one fails the load; without it an
    image is opened only when a box or a mask asks for its size, and a missing one is skipped.
    """
    sizes: dict[int, tuple[int, int]] = {}

    def what(i: int) -> str:
        return f"image of {seq_csv} line {rows.lines[i]}:"

    if check_images:
        for i, image in enumerate(rows.images):
            sizes[i] = image_size(root / image, what=what(i))

    def size_of(i: int) -> tuple[int, int] | None:
        if i not in sizes:
            p = root / rows.images[i]
            if not check_images and not p.is_file():
                return None
            sizes[i] = image_size(p, what=what(i))
        return sizes[i]

    return size_of


def load_folder(
    root: str | Path, *, check_images: bool = True, name: str | None = None
) -> Sequence:
    """Loads a folder-format dataset into a :class:`Sequence`, validating everything.

    Args:
      root: the folder holding ``sequence.csv`` (and optionally ``changes.csv``, ``masks/``,
        ``nuisance/``).
      check_images: check that every image exists and is readable (headers, plus a decode of
        files that fail the quick check). Without it no image is opened, except the images of
        frames that carry change boxes or masks, whose size bounds them (when they exist).
      name: the Sequence name; default ``<basename>-<hash>`` of the resolved root and the
        content of ``sequence.csv`` (used in feature cache keys, so different datasets never
        share one; ``changes.csv`` and masks are left out of it: features do not depend on them).

    Raises:
      DatasetError: naming the file, line and column of the first problem found.
    """
    root = Path(root)
    seq_csv = _sequence_csv(root)
    rows, has_split = _read_rows(seq_csv)
    size_of = _size_reader(root, seq_csv, rows, check_images)
    changes = root / "changes.csv"
    extra = {}
    if changes.is_file():
        frame_of = {im: i for i, im in enumerate(rows.images)}
        got = read_change_rows(changes, frame_of, size_of, missing_hint=str(seq_csv))
        extra = dict(
            box_frame=got.box_frame, boxes=got.boxes,
            box_kind=got.kind if got.has_kind else None,
            box_from=got.moved_from if np.isfinite(got.moved_from).all(1).any() else None,
            removed_frame=got.removed_frame, removed_boxes=got.removed_boxes,
            nuisance_frame=got.nuisance_frame, nuisance_boxes=got.nuisance_boxes,
        )  # fmt: skip
    return Sequence(
        root=root,
        images=tuple(rows.images),
        t=rows.t,
        xy=rows.xy,
        split=np.asarray(rows.split) if has_split else None,
        masks=find_masks(root, rows.images, size_of),
        nuisance=find_masks(root, rows.images, size_of, NUISANCE_DIR),
        name=name or dataset_name(root, seq_csv.read_bytes()),
        **extra,
    )
