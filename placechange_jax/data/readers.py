"""Readers shared by every loader: image sizes from headers, CSV fields, change boxes, masks.

Every check names the file, the 1-based line number in the CSV (line 1 is the header) and the
column, so a bad row can be fixed in an editor. Images are validated from their headers (PNG
IHDR, JPEG SOF) plus a check that the file ends where a complete PNG/JPEG ends; only a file
that fails those is decoded with ``cv2.imread``, so checking 17,000 frames takes seconds, not
minutes, and still agrees with OpenCV about which files are unreadable.
"""

from __future__ import annotations

import csv
import hashlib
import os
import re
import struct
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from placechange_jax.data.errors import DatasetError

__all__ = [
    "BOX_KINDS",
    "CHANGES_COLUMNS",
    "FROM_COLUMNS",
    "IMAGE_SUFFIXES",
    "NUISANCE_DIR",
    "TRUTH_KINDS",
    "ChangeRows",
    "boxes_mask",
    "csv_columns",
    "csv_field",
    "csv_number",
    "dataset_name",
    "image_size",
    "find_masks",
    "list_images",
    "mask_hits",
    "mask_name",
    "nuisance_name",
    "read_change_rows",
    "read_changes",
    "read_csv",
    "read_mask",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
CHANGES_COLUMNS = ("image", "x0", "y0", "x1", "y1")
# Optional columns of changes.csv: the kind of each row, and a moved object's old position.
KIND_COLUMN = "kind"
FROM_COLUMNS = ("from_x0", "from_y0", "from_x1", "from_y1")
# What a changes.csv row is (docs/design.md §5.2). ``added`` / ``moved`` / ``unknown`` rows are
# change truth (§3.4); ``removed`` marks where an object of the map is missing from the frame
# (the frame shows what was behind it) and ``nuisance`` a known unstable region (foliage, a
# pedestrian): neither is change truth, both are kept beside it for per-kind diagnostics.
BOX_KINDS = ("added", "moved", "removed", "nuisance", "unknown")
TRUTH_KINDS = ("added", "moved", "unknown")


# --------------------------------------------------------------------------- image headers


def _png_size(head: bytes) -> tuple[int, int] | None:
    # 8-byte signature, then the IHDR chunk: length (4) b"IHDR" width (4, BE) height (4, BE).
    if len(head) >= 24 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    return None


_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(f) -> tuple[int, int] | None:
    """Walks the JPEG marker segments up to the first SOF; None if not a plain JPEG.

    A file with an EXIF (APP1) segment returns None: OpenCV applies the EXIF orientation when
    it decodes, which may swap width and height, so the caller falls back to decoding.
    """
    f.seek(0)
    if f.read(2) != b"\xff\xd8":
        return None
    while True:
        b = f.read(1)
        while b == b"\xff":  # fill bytes before a marker
            b = f.read(1)
        if not b:
            return None
        marker = b[0]
        if marker == 0xD8 or 0xD0 <= marker <= 0xD7 or marker == 0x01:
            continue  # standalone markers carry no length
        if marker in (0xD9, 0xDA):
            return None  # end of image / start of scan before any frame header
        seg = f.read(2)
        if len(seg) < 2:
            return None
        (length,) = struct.unpack(">H", seg)
        if length < 2:
            return None
        if marker in _SOF_MARKERS:
            body = f.read(5)  # precision (1) height (2) width (2)
            if len(body) < 5:
                return None
            h, w = struct.unpack(">HH", body[1:5])
            return (int(w), int(h)) if w > 0 and h > 0 else None
        if marker == 0xE1:
            if f.read(4) == b"Exif":
                return None
            f.seek(length - 2 - 4, os.SEEK_CUR)
            continue
        f.seek(length - 2, os.SEEK_CUR)


def _complete_tail(tail: bytes, kind: str) -> bool:
    if kind == "png":
        return b"IEND" in tail
    return tail.rstrip(b"\x00\r\n\t ").endswith(b"\xff\xd9")


def _decoded_size(path: Path) -> tuple[int, int] | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return int(img.shape[1]), int(img.shape[0])


def image_size(path: str | Path, *, what: str = "image") -> tuple[int, int]:
    """``(width, height)`` of an image as ``cv2.imread`` would load it, or DatasetError.

    Reads the PNG / JPEG header (and the last bytes, to catch a truncated file) instead of
    decoding; other formats, EXIF JPEGs and files failing the quick check are decoded.

    Args:
      path: the image file.
      what: how the error message introduces the file (e.g. ``"image of line 7 of x.csv"``).
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(32)
            kind = "png" if head[:8] == b"\x89PNG\r\n\x1a\n" else "jpeg"
            size = _png_size(head) if kind == "png" else _jpeg_size(f)
            f.seek(0, os.SEEK_END)
            n = f.tell()
            f.seek(max(0, n - 32))
            tail = f.read(32)
    except FileNotFoundError:
        raise DatasetError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise DatasetError(f"{what} {path} is a directory, not an image") from None
    except OSError as e:
        raise DatasetError(f"{what} {path} cannot be read: {e}") from None
    if size is not None and _complete_tail(tail, kind):
        return size
    decoded = _decoded_size(path)
    if decoded is None:
        raise DatasetError(
            f"{what} {path} is unreadable (cv2.imread returns None: corrupt, truncated or "
            "not an image)"
        )
    if size is not None:  # header fine, end missing, but OpenCV still decodes it
        warnings.warn(
            f"{what} {path} looks truncated (no end marker); OpenCV decodes it anyway",
            stacklevel=2,
        )
    return decoded


# --------------------------------------------------------------------------- CSV helpers


def read_csv(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """-> (header names stripped and lower-cased, [(1-based line number, fields)]); blank rows skipped."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            header: list[str] | None = None
            rows: list[tuple[int, list[str]]] = []
            for fields in reader:
                if not fields or all(not v.strip() for v in fields):
                    continue
                if header is None:
                    header = [v.strip().lower() for v in fields]
                    continue
                rows.append((reader.line_num, [v.strip() for v in fields]))
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not a UTF-8 text file ({e})") from None
    except csv.Error as e:
        raise DatasetError(f"{path}: malformed CSV ({e})") from None
    if header is None:
        raise DatasetError(f"{path} is empty: expected a header line")
    return header, rows


def csv_columns(path: Path, header: list[str], required: tuple[str, ...]) -> dict[str, int]:
    missing = [c for c in required if c not in header]
    if missing:
        raise DatasetError(
            f"{path}: missing column(s) {', '.join(repr(c) for c in missing)}; "
            f"found columns {header} (expected {', '.join(required)})"
        )
    dup = sorted({c for c in header if c and header.count(c) > 1})
    if dup:
        raise DatasetError(f"{path}: column(s) {dup} appear more than once in the header")
    return {c: i for i, c in enumerate(header)}


def csv_field(path: Path, line: int, fields: list[str], header: list[str], col: int) -> str:
    if len(fields) != len(header):
        raise DatasetError(
            f"{path}: line {line} has {len(fields)} fields but the header has {len(header)} "
            f"({','.join(header)})"
        )
    return fields[col]


def csv_number(path: Path, line: int, name: str, value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise DatasetError(
            f"{path}: line {line}, column '{name}': {value!r} is not a number"
        ) from None
    if not np.isfinite(v):
        raise DatasetError(f"{path}: line {line}, column '{name}': {value!r} is not finite")
    return v


class ChangeRows(NamedTuple):
    """Everything a ``changes.csv`` holds, split by what each row is.

    Attributes:
      box_frame: (B,) int64 frame of each change box (kinds ``added`` / ``moved`` / ``unknown``).
      boxes: (B, 4) float32 change boxes ``x0, y0, x1, y1``.
      kind: (B,) the kind of each change box (``unknown`` where the CSV has no ``kind``).
      moved_from: (B, 4) float32 a moved box's old position in the same frame's pixels; NaN
        where the row gives none.
      removed_frame: (R,) int64 and removed_boxes: (R, 4) float32, the ``removed`` rows.
      nuisance_frame: (U,) int64 and nuisance_boxes: (U, 4) float32, the ``nuisance`` rows.
      has_kind: whether the CSV has a ``kind`` column.
    """

    box_frame: np.ndarray
    boxes: np.ndarray
    kind: tuple[str, ...]
    moved_from: np.ndarray
    removed_frame: np.ndarray
    removed_boxes: np.ndarray
    nuisance_frame: np.ndarray
    nuisance_boxes: np.ndarray
    has_kind: bool


def _check_box(path, line, image, box, size, what="box") -> None:
    x0, y0, x1, y1 = box
    if x1 <= x0:
        raise DatasetError(f"{path}: line {line}: empty {what}, x1={x1:g} <= x0={x0:g}")
    if y1 <= y0:
        raise DatasetError(f"{path}: line {line}: empty {what}, y1={y1:g} <= y0={y0:g}")
    if size is not None:
        w, h = size
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            raise DatasetError(
                f"{path}: line {line}: {what} ({x0:g}, {y0:g}, {x1:g}, {y1:g}) lies outside "
                f"image {image!r} of size {w}x{h} (need 0 <= x0 < x1 <= {w}, "
                f"0 <= y0 < y1 <= {h})"
            )


def _kind_value(path: Path, line: int, value: str) -> str:
    kind = value.strip().lower() or "unknown"
    if kind not in BOX_KINDS:
        raise DatasetError(
            f"{path}: line {line}, column 'kind': {value!r} is not one of "
            f"{' | '.join(BOX_KINDS)} (or empty: unknown)"
        )
    return kind


def _from_box(path: Path, line: int, fields, header, cols, kind: str):
    """The ``from_*`` columns of one row -> 4 floats, or None where they are all empty."""
    values = [csv_field(path, line, fields, header, cols[c]) for c in FROM_COLUMNS]
    if not any(values):
        return None
    if not all(values):
        empty = [c for c, v in zip(FROM_COLUMNS, values, strict=True) if not v]
        raise DatasetError(
            f"{path}: line {line}: column(s) {empty} empty but other from_* columns set "
            "(give all four of from_x0,from_y0,from_x1,from_y1 or none)"
        )
    if kind != "moved":
        raise DatasetError(
            f"{path}: line {line}: from_* columns are set on a row of kind {kind!r}; only a "
            "'moved' row has an old position"
        )
    return tuple(csv_number(path, line, c, v) for c, v in zip(FROM_COLUMNS, values, strict=True))


def read_change_rows(
    path: Path,
    frame_of: Mapping[str, int],
    size_of: Callable[[int], tuple[int, int] | None],
    *,
    missing_hint: str = "sequence.csv",
) -> ChangeRows:
    """Reads a ``changes.csv`` and checks every row (docs/design.md §5.2).

    Columns ``image,x0,y0,x1,y1`` and optionally ``kind`` (:data:`BOX_KINDS`; empty =
    ``unknown``) and ``from_x0,from_y0,from_x1,from_y1`` (a ``moved`` row's old position).

    Args:
      path: the CSV file.
      frame_of: image name as written in the CSV -> frame index.
      size_of: frame index -> ``(width, height)``, or None to skip the bounds check.
      missing_hint: where the image names come from, for the "not in ..." message.

    Raises:
      DatasetError: naming the file, the line and the column of the first bad value.
    """
    header, rows = read_csv(path)
    cols = csv_columns(path, header, CHANGES_COLUMNS)
    has_kind = KIND_COLUMN in cols
    present = [c for c in FROM_COLUMNS if c in cols]
    if present and len(present) != len(FROM_COLUMNS):
        raise DatasetError(
            f"{path}: has column(s) {present} but not all of {', '.join(FROM_COLUMNS)}"
        )
    by_kind: dict[str, tuple[list, list]] = {"removed": ([], []), "nuisance": ([], [])}
    box_frame, boxes, kinds, moved_from = [], [], [], []
    nan4 = (float("nan"),) * 4
    for line, fields in rows:
        image = csv_field(path, line, fields, header, cols["image"])
        if image not in frame_of:
            raise DatasetError(
                f"{path}: line {line}, column 'image': {image!r} is not a frame of {missing_hint}"
            )
        box = tuple(csv_number(path, line, c, fields[cols[c]]) for c in CHANGES_COLUMNS[1:])
        kind = _kind_value(path, line, fields[cols[KIND_COLUMN]]) if has_kind else "unknown"
        i = frame_of[image]
        size = size_of(i)
        _check_box(path, line, image, box, size)
        old = _from_box(path, line, fields, header, cols, kind) if present else None
        if old is not None:
            _check_box(path, line, image, old, size, what="from_* box")
        if kind in by_kind:
            by_kind[kind][0].append(i)
            by_kind[kind][1].append(box)
            continue
        box_frame.append(i)
        boxes.append(box)
        kinds.append(kind)
        moved_from.append(nan4 if old is None else old)

    def frames(v):
        return np.asarray(v, np.int64).reshape(-1)

    def quads(v):
        return np.asarray(v, np.float32).reshape(-1, 4)

    return ChangeRows(
        frames(box_frame), quads(boxes), tuple(kinds), quads(moved_from),
        frames(by_kind["removed"][0]), quads(by_kind["removed"][1]),
        frames(by_kind["nuisance"][0]), quads(by_kind["nuisance"][1]), has_kind,
    )  # fmt: skip


def read_changes(
    path: Path,
    frame_of: Mapping[str, int],
    size_of: Callable[[int], tuple[int, int] | None],
    *,
    missing_hint: str = "sequence.csv",
) -> tuple[np.ndarray, np.ndarray]:
    """The change boxes of a ``changes.csv`` (:func:`read_change_rows` without the extras).

    Returns:
      ``box_frame`` (B,) int64 and ``boxes`` (B, 4) float32 ``x0, y0, x1, y1``: the rows that
      are change truth (kinds ``added`` / ``moved`` / ``unknown``, or every row without a
      ``kind`` column).
    """
    got = read_change_rows(path, frame_of, size_of, missing_hint=missing_hint)
    return got.box_frame, got.boxes


def dataset_name(root: Path, *parts: bytes) -> str:
    """``<folder basename>-<10 hex digits>`` over the resolved root and the given bytes."""
    h = hashlib.sha1(str(root.resolve()).encode())
    for p in parts:
        h.update(hashlib.sha1(p).digest())
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", root.resolve().name) or "root"
    return f"{base}-{h.hexdigest()[:10]}"


def _natural_key(s: str) -> list:
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", s)]


def list_images(folder: str | Path) -> list[str]:
    """Image files under ``folder`` (recursive; ``IMAGE_SUFFIXES``, any case), as relative
    POSIX paths in natural order (``img2`` before ``img10``)."""
    folder = Path(folder)
    found = [
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    ]
    return sorted(found, key=_natural_key)


# --------------------------------------------------------------------------- change masks

MASK_DIR = "masks"
NUISANCE_DIR = "nuisance"  # known nuisance masks, the same layout as the change masks


def mask_name(image: str, folder: str = MASK_DIR) -> str:
    """Where the mask of ``image`` lies, relative to the root: ``masks/<image>.png``.

    ``folder``: :data:`MASK_DIR` (change masks) or :data:`NUISANCE_DIR` (nuisance masks).
    """
    return f"{folder}/{image}.png"


def nuisance_name(image: str) -> str:
    """Where the nuisance mask of ``image`` lies: ``nuisance/<image>.png``."""
    return mask_name(image, NUISANCE_DIR)


def _mask_alternative(image: str, folder: str) -> str:
    # Also accepted: the image's suffix replaced, masks/images/000012.png for images/000012.jpg.
    return f"{folder}/{Path(image).with_suffix('.png').as_posix()}"


_MASK_WHAT = {MASK_DIR: "change mask", NUISANCE_DIR: "nuisance mask"}


def find_masks(
    root: Path,
    images: tuple[str, ...] | list[str],
    size_of: Callable[[int], tuple[int, int] | None],
    folder: str = MASK_DIR,
) -> tuple[str | None, ...] | None:
    """The mask of every frame, found under ``ROOT/masks/`` (docs/design.md §5).

    Args:
      root: the dataset root.
      images: (N,) image paths relative to ``root``.
      size_of: frame index -> ``(width, height)`` of its image, or None to skip the size check.
      folder: :data:`MASK_DIR` (change masks) or :data:`NUISANCE_DIR` (known nuisances).

    Returns:
      (N,) mask paths relative to ``root`` (None for a frame without one), or None when
      ``ROOT/<folder>/`` does not exist.

    Raises:
      DatasetError: a mask that matches no image, two masks for one image, an unreadable mask,
        or one whose size differs from its image's.
    """
    what = _MASK_WHAT.get(folder, "mask")
    base = root / folder
    if not base.is_dir():
        return None
    found = {
        f"{folder}/{p.relative_to(base).as_posix()}"
        for p in base.rglob("*")
        if p.is_file() and p.suffix.lower() == ".png"
    }
    out: list[str | None] = []
    for i, image in enumerate(images):
        names = [
            n
            for n in dict.fromkeys((mask_name(image, folder), _mask_alternative(image, folder)))
            if n in found
        ]
        if len(names) > 1:
            raise DatasetError(f"{root}: image {image!r} has two {what}s, {names}; keep one")
        out.append(names[0] if names else None)
        if names:
            found.discard(names[0])
            _check_mask_size(root / names[0], image, size_of(i), what)
    if found:
        stray = sorted(found)
        raise DatasetError(
            f"{root / stray[0]}: {what} of no image in the sequence (expected "
            f"{folder}/<image path>.png; {len(stray)} such file(s))"
        )
    return tuple(out)


def _check_mask_size(
    path: Path, image: str, size: tuple[int, int] | None, what: str = "change mask"
) -> None:
    mw, mh = image_size(path, what=what)
    if size is not None and (mw, mh) != tuple(size):
        raise DatasetError(
            f"{what} {path} is {mw}x{mh} but its image {image!r} is {size[0]}x{size[1]} "
            "(a mask must have its image's size)"
        )


def boxes_mask(boxes: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the pixels whose centre ``(col, row)`` lies in a box (edges included, §3.4).

    Args:
      boxes: (k, 4) ``x0, y0, x1, y1`` in pixels.
      shape: ``(H, W)``.
    """
    h, w = shape
    out = np.zeros((h, w), bool)
    for x0, y0, x1, y1 in np.asarray(boxes, np.float64).reshape(-1, 4):
        c0, c1 = max(0, int(np.ceil(x0))), min(w - 1, int(np.floor(x1)))
        r0, r1 = max(0, int(np.ceil(y0))), min(h - 1, int(np.floor(y1)))
        if c0 <= c1 and r0 <= r1:
            out[r0 : r1 + 1, c0 : c1 + 1] = True
    return out


def read_mask(path: str | Path, what: str = "change mask") -> np.ndarray:
    """(H, W) bool mask: any non-zero channel of the PNG (read ``IMREAD_UNCHANGED``)."""
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DatasetError(f"{what} {path} is unreadable (cv2.imread returns None)")
    return np.any(m != 0, axis=2) if m.ndim == 3 else m != 0


def mask_hits(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Whether keypoints lie inside a change: ``mask[round(y), round(x)]``, clipped to the image.

    Args:
      mask: (H, W) bool change mask (:meth:`Sequence.mask_of`).
      xy: (K, 2) keypoint ``x, y`` in pixels of the original image.

    Returns:
      (K,) bool.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    h, w = mask.shape
    col = np.clip(np.rint(xy[:, 0]).astype(np.int64), 0, w - 1)  # (K,)
    row = np.clip(np.rint(xy[:, 1]).astype(np.int64), 0, h - 1)  # (K,)
    return np.asarray(mask, bool)[row, col]
