"""The folder dataset format (DESIGN.md §5), the one layout every loader converts to.

::

    ROOT/sequence.csv   image,t,x,y[,split]   (image relative to ROOT; x, y metres; split: map|query)
    ROOT/changes.csv    image,x0,y0,x1,y1     (optional; pixel boxes; rows may repeat an image)
    ROOT/...            the images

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

import numpy as np

from placechange_jax.data.sequence import DatasetError, Sequence

__all__ = [
    "IMAGE_SUFFIXES",
    "image_size",
    "list_images",
    "load_experience",
    "load_folder",
    "read_changes",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
SEQUENCE_COLUMNS = ("image", "t", "x", "y")
CHANGES_COLUMNS = ("image", "x0", "y0", "x1", "y1")
SPLITS = ("map", "query")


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


def _read_csv(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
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


def _columns(path: Path, header: list[str], required: tuple[str, ...]) -> dict[str, int]:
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


def _field(path: Path, line: int, fields: list[str], header: list[str], col: int) -> str:
    if len(fields) != len(header):
        raise DatasetError(
            f"{path}: line {line} has {len(fields)} fields but the header has {len(header)} "
            f"({','.join(header)})"
        )
    return fields[col]


def _number(path: Path, line: int, name: str, value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise DatasetError(
            f"{path}: line {line}, column '{name}': {value!r} is not a number"
        ) from None
    if not np.isfinite(v):
        raise DatasetError(f"{path}: line {line}, column '{name}': {value!r} is not finite")
    return v


def read_changes(
    path: Path,
    frame_of: Mapping[str, int],
    size_of: Callable[[int], tuple[int, int] | None],
    *,
    missing_hint: str = "sequence.csv",
) -> tuple[np.ndarray, np.ndarray]:
    """Reads a ``changes.csv`` (``image,x0,y0,x1,y1``) and checks every box.

    Args:
      path: the CSV file.
      frame_of: image name as written in the CSV -> frame index.
      size_of: frame index -> ``(width, height)``, or None to skip the bounds check.
      missing_hint: where the image names come from, for the "not in ..." message.

    Returns:
      ``box_frame`` (B,) int64 and ``boxes`` (B, 4) float32 ``x0, y0, x1, y1``.
    """
    header, rows = _read_csv(path)
    cols = _columns(path, header, CHANGES_COLUMNS)
    box_frame, boxes = [], []
    for line, fields in rows:
        image = _field(path, line, fields, header, cols["image"])
        if image not in frame_of:
            raise DatasetError(
                f"{path}: line {line}, column 'image': {image!r} is not a frame of {missing_hint}"
            )
        x0, y0, x1, y1 = (
            _number(path, line, c, _field(path, line, fields, header, cols[c]))
            for c in CHANGES_COLUMNS[1:]
        )
        if x1 <= x0:
            raise DatasetError(f"{path}: line {line}: empty box, x1={x1:g} <= x0={x0:g}")
        if y1 <= y0:
            raise DatasetError(f"{path}: line {line}: empty box, y1={y1:g} <= y0={y0:g}")
        i = frame_of[image]
        size = size_of(i)
        if size is not None:
            w, h = size
            if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
                raise DatasetError(
                    f"{path}: line {line}: box ({x0:g}, {y0:g}, {x1:g}, {y1:g}) lies outside "
                    f"image {image!r} of size {w}x{h} (need 0 <= x0 < x1 <= {w}, "
                    f"0 <= y0 < y1 <= {h})"
                )
        box_frame.append(i)
        boxes.append((x0, y0, x1, y1))
    return (
        np.asarray(box_frame, np.int64).reshape(-1),
        np.asarray(boxes, np.float32).reshape(-1, 4),
    )


def _dataset_name(root: Path, *parts: bytes) -> str:
    """``<folder basename>-<10 hex digits>`` over the resolved root and the given bytes."""
    h = hashlib.sha1(str(root.resolve()).encode())
    for p in parts:
        h.update(hashlib.sha1(p).digest())
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", root.resolve().name) or "root"
    return f"{base}-{h.hexdigest()[:10]}"


# --------------------------------------------------------------------------- folder format


def load_folder(
    root: str | Path, *, check_images: bool = True, name: str | None = None
) -> Sequence:
    """Loads a folder-format dataset into a :class:`Sequence`, validating everything.

    Args:
      root: the folder holding ``sequence.csv`` (and optionally ``changes.csv``).
      check_images: check that every image exists and is readable (headers, plus a decode of
        files that fail the quick check). Without it no image is opened, except the images of
        frames that carry change boxes, whose size bounds the boxes (when they exist).
      name: the Sequence name; default ``<basename>-<hash>`` of the resolved root and the
        content of ``sequence.csv`` (used in feature cache keys, so different datasets never
        share one; ``changes.csv`` is left out of it because features do not depend on it).

    Raises:
      DatasetError: naming the file, line and column of the first problem found.
    """
    root = Path(root)
    seq_csv = root / "sequence.csv"
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist or is not a directory")
    if not seq_csv.is_file():
        raise DatasetError(
            f"{seq_csv} not found: a folder dataset needs sequence.csv with columns "
            "image,t,x,y[,split] (DESIGN.md §5)"
        )
    header, rows = _read_csv(seq_csv)
    cols = _columns(seq_csv, header, SEQUENCE_COLUMNS)
    has_split = "split" in cols
    if not rows:
        raise DatasetError(f"{seq_csv}: no frames (a header but no data rows)")

    images: list[str] = []
    lines: list[int] = []
    t = np.empty(len(rows), np.float64)
    xy = np.empty((len(rows), 2), np.float64)
    split: list[str] = []
    first_line: dict[str, int] = {}
    for i, (line, fields) in enumerate(rows):
        image = _field(seq_csv, line, fields, header, cols["image"])
        if not image:
            raise DatasetError(f"{seq_csv}: line {line}, column 'image': empty image name")
        if image in first_line:
            raise DatasetError(
                f"{seq_csv}: line {line}, column 'image': duplicate image {image!r} "
                f"(first listed on line {first_line[image]})"
            )
        first_line[image] = line
        images.append(image)
        lines.append(line)
        t[i] = _number(seq_csv, line, "t", fields[cols["t"]])
        xy[i, 0] = _number(seq_csv, line, "x", fields[cols["x"]])
        xy[i, 1] = _number(seq_csv, line, "y", fields[cols["y"]])
        if has_split:
            s = fields[cols["split"]].lower()
            if s not in SPLITS:
                raise DatasetError(
                    f"{seq_csv}: line {line}, column 'split': {fields[cols['split']]!r} is not "
                    "one of map | query"
                )
            split.append(s)
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        j = int(back[0])
        raise DatasetError(
            f"{seq_csv}: column 't' must be non-decreasing (frames in time order), but it goes "
            f"from {float(t[j])!r} on line {lines[j]} back to {float(t[j + 1])!r} on line {lines[j + 1]}"
            + (f" ({back.size} such steps in all)" if back.size > 1 else "")
        )

    sizes: dict[int, tuple[int, int]] = {}
    if check_images:
        for i, image in enumerate(images):
            sizes[i] = image_size(root / image, what=f"image of {seq_csv} line {lines[i]}:")

    def size_of(i: int) -> tuple[int, int] | None:
        if i not in sizes:
            p = root / images[i]
            if not check_images and not p.is_file():
                return None
            sizes[i] = image_size(p, what=f"image of {seq_csv} line {lines[i]}:")
        return sizes[i]

    box_frame = np.zeros((0,), np.int64)
    boxes = np.zeros((0, 4), np.float32)
    changes = root / "changes.csv"
    if changes.is_file():
        frame_of = {im: i for i, im in enumerate(images)}
        box_frame, boxes = read_changes(changes, frame_of, size_of, missing_hint=str(seq_csv))

    return Sequence(
        root=root,
        images=tuple(images),
        t=t,
        xy=xy,
        split=np.asarray(split) if has_split else None,
        box_frame=box_frame,
        boxes=boxes,
        name=name or _dataset_name(root, seq_csv.read_bytes()),
    )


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


def load_experience(path: str | Path, *, check_images: bool = True) -> Sequence:
    """Loads a visual experience: any sequence whose features serve as nuisance pseudo-positives.

    ``path`` may be a folder dataset (has ``sequence.csv``), a Malaga extract (has a
    ``*_GPS.txt``), or a plain folder of images (``list_images`` order; ``t`` = index,
    ``xy`` = 0, no boxes).
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"visual experience {path} does not exist or is not a directory")
    if (path / "sequence.csv").is_file():
        return load_folder(path, check_images=check_images)
    from placechange_jax.data import malaga

    if malaga.is_malaga(path):
        return malaga.load_malaga(path, check_images=check_images)
    images = list_images(path)
    if not images:
        raise DatasetError(
            f"visual experience {path}: no sequence.csv, no Malaga GPS file and no images "
            f"({'/'.join(IMAGE_SUFFIXES)}) under it"
        )
    if check_images:
        for im in images:
            image_size(path / im, what="visual experience image")
    n = len(images)
    return Sequence(
        root=path,
        images=tuple(images),
        t=np.arange(n, dtype=np.float64),
        xy=np.zeros((n, 2), np.float64),
        name=_dataset_name(path, "\n".join(images).encode()),
    )
