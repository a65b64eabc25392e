"""The Panoramic Change Detection layout (PCD: TSUNAMI, GSV) as a view-sequence map with queries.

``ROOT/t0/<name>.jpg``, ``ROOT/t1/<name>.jpg`` and ``ROOT/mask/<name>.png`` (same names; mask
> 127 = changed) hold pairs of panoramas of one scene. Pair ``k`` becomes one place: its map is
``crops`` overlapping full-height crops of ``t0_k``, ``round(crop_width * W)`` wide, starting at
``linspace(0, W - w, crops)`` (a camera panning across the scene, so successive-frame matching
and every UPD strategy see overlapping views); its query is the whole ``t1_k`` (split=query)
with the thresholded mask as ground truth. Map frame ``c`` of pair ``k`` lies at
``x = 1000 k + c`` metres (y = 0), the query at its middle crop, ``x = 1000 k + (crops - 1) // 2``,
so the nearest map frame, and the pose prior's place, is pair ``k``'s. The crops (PNG, lossless),
the queries and binary masks are written once into a folder-format dataset under the data dir,
keyed by the root, its files and the crop settings; the visual experience never comes from the
PCD set (``load_dataset`` uses the synthetic experience city).
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Sequence as Seq
from pathlib import Path

import numpy as np

from placechange_jax.config import ConfigError
from placechange_jax.data.errors import DatasetError
from placechange_jax.data.folder import load_folder
from placechange_jax.data.readers import IMAGE_SUFFIXES, image_size, mask_name
from placechange_jax.data.sequence import Sequence, write_folder
from placechange_jax.runtime.files import atomic_dir, write_json

__all__ = ["PAIR_SPACING_M", "crop_starts", "load_pcd", "parse_pairs", "pcd_pairs"]

PAIR_SPACING_M = 1000.0  # metres between pairs: far beyond any max_ref_dist_m
_VERSION = 1  # of the cache layout below; bump to rebuild every cache


def parse_pairs(spec: str | int | Seq[int] | None) -> slice | list[int] | None:
    """``dataset.pairs`` -> a slice (``"start:stop"``), a list (``"0,3,7"`` or ints), or None."""
    if spec is None or isinstance(spec, slice):
        return spec
    if isinstance(spec, int):
        return [spec]
    if not isinstance(spec, str):
        return [int(v) for v in spec]
    text = spec.strip()
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return slice(int(a) if a.strip() else None, int(b) if b.strip() else None)
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(
            f"dataset.pairs={spec!r}: expected 'start:stop' or a comma list of pair indices"
        ) from None


def crop_starts(width: int, crops: int, crop_width: float) -> tuple[int, np.ndarray]:
    """-> (crop width in pixels ``w``, (crops,) int64 left edges from 0 to ``width - w``)."""
    w = min(width, max(1, int(round(crop_width * width))))
    return w, np.round(np.linspace(0, width - w, crops)).astype(np.int64)


def _find(folder: Path, stem: str, suffixes) -> Path | None:
    for s in suffixes:
        for cand in (folder / f"{stem}{s}", folder / f"{stem}{s.upper()}"):
            if cand.is_file():
                return cand
    return None


def pcd_pairs(root: str | Path) -> list[tuple[Path, Path, Path]]:
    """``(t0, t1, mask)`` files of every pair, in the natural order of the t0 names.

    Raises:
      DatasetError: no such folder, no ``t0`` images, or a t0 image without its t1 or mask.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"PCD folder {root} does not exist or is not a directory")
    t0 = root / "t0"
    found = sorted(
        (p for p in t0.glob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: [int(v) if v.isdigit() else v for v in re.split(r"(\d+)", p.stem)],
    ) if t0.is_dir() else []  # fmt: skip
    if not found:
        raise DatasetError(
            f"PCD folder {root}: no images in {t0} (expected t0/*.jpg, t1/*.jpg, mask/*.png "
            "with matching names)"
        )
    pairs = []
    for a in found:
        b = _find(root / "t1", a.stem, IMAGE_SUFFIXES)
        if b is None:
            raise DatasetError(f"PCD folder {root}: {a} has no t1 image {root / 't1' / a.name}")
        m = _find(root / "mask", a.stem, (".png",))
        if m is None:
            raise DatasetError(f"PCD folder {root}: {a} has no mask {root / 'mask' / a.stem}.png")
        pairs.append((a, b, m))
    return pairs


def _select(n: int, pairs: slice | list[int] | None) -> list[int]:
    if pairs is None:
        return list(range(n))
    if isinstance(pairs, slice):
        chosen = list(range(n))[pairs]
    else:
        bad = [k for k in pairs if not 0 <= k < n]
        if bad:
            raise ConfigError(f"dataset.pairs: {bad} out of range; the PCD folder has {n} pairs")
        chosen = sorted(set(pairs))
    if not chosen:
        raise ConfigError(f"dataset.pairs selects no pair of the {n} in the PCD folder")
    return chosen


def _check_settings(crops: int, crop_width: float) -> None:
    if int(crops) < 1:
        raise ConfigError(f"dataset.crops={crops!r}: must be >= 1")
    if not 0 < float(crop_width) <= 1:
        raise ConfigError(f"dataset.crop_width={crop_width!r}: a fraction in (0, 1]")


def _meta(root: Path, chosen, files, crops: int, crop_width: float) -> dict:
    """What the cache depends on: the root, every used file's name / size / mtime, the crops."""
    stat = [[str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns] for p in files]
    return {
        "version": _VERSION,
        "root": str(root.resolve()),
        "pairs": chosen,
        "crops": int(crops),
        "crop_width": float(crop_width),
        "files": stat,
    }


def _read(path: Path, flags: int, what: str) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"{what} {path} is unreadable (cv2.imread returns None)")
    return img


def _write_pair(out: Path, k: int, files: tuple[Path, Path, Path], crops: int, crop_width: float):
    """Writes pair ``k``'s crops, query and mask under ``out`` -> its rows of sequence.csv."""
    import cv2

    t0, t1, mask = files
    a = _read(t0, cv2.IMREAD_COLOR, "PCD t0 image")  # (H, W, 3)
    h, w_full = a.shape[:2]
    size1 = image_size(t1, what="PCD t1 image")
    if size1 != (w_full, h):
        raise DatasetError(
            f"PCD pair {t0.stem}: t1 image {t1} is {size1[0]}x{size1[1]} but t0 image {t0} is "
            f"{w_full}x{h} (a pair must have one size)"
        )
    m = _read(mask, cv2.IMREAD_GRAYSCALE, "PCD mask")  # (H, W)
    if m.shape != (h, w_full):
        raise DatasetError(
            f"PCD mask {mask} is {m.shape[1]}x{m.shape[0]} but its t1 image {t1} is "
            f"{w_full}x{h} (a mask must have its image's size)"
        )
    w, starts = crop_starts(w_full, crops, crop_width)
    folder = out / "images" / t0.stem
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    base_t, base_x = float(k * (crops + 1)), PAIR_SPACING_M * k
    for c, x0 in enumerate(starts):
        name = f"images/{t0.stem}/t0_c{c:02d}.png"
        if not cv2.imwrite(str(out / name), np.ascontiguousarray(a[:, x0 : x0 + w])):
            raise DatasetError(f"could not write the crop {out / name}")
        rows.append((name, base_t + c, base_x + c, "map"))
    query = f"images/{t0.stem}/t1{t1.suffix.lower()}"
    shutil.copyfile(t1, out / query)
    (out / mask_name(query)).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out / mask_name(query)), np.where(m > 127, 255, 0).astype(np.uint8)):
        raise DatasetError(f"could not write the mask {out / mask_name(query)}")
    rows.append((query, base_t + crops, base_x + (crops - 1) // 2, "query"))
    return rows


def _build(out: Path, pairs, chosen: list[int], crops: int, crop_width: float, meta: dict):
    """Writes the whole folder dataset into a fresh temporary folder, then renames it to ``out``."""
    with atomic_dir(out, replace=True) as tmp:  # replaces a build of other settings or files
        rows = []
        for k in chosen:
            rows += _write_pair(tmp, k, pairs[k], crops, crop_width)
        seq = Sequence(
            root=tmp,
            images=tuple(r[0] for r in rows),
            t=np.array([r[1] for r in rows], np.float64),
            xy=np.array([[r[2], 0.0] for r in rows], np.float64),
            split=np.array([r[3] for r in rows]),
        )
        write_folder(seq)
        write_json(tmp / "COMPLETE.json", meta, indent=1, sort_keys=True)


def load_pcd(
    root: str | Path,
    data_dir: str | Path,
    *,
    crops: int = 10,
    crop_width: float = 0.3,
    pairs: slice | list[int] | str | None = None,
) -> Sequence:
    """A PCD folder as a folder-format :class:`Sequence` (see the module doc for the protocol).

    Args:
      root: the PCD folder (``t0/``, ``t1/``, ``mask/``).
      data_dir: where the crops are cached, in ``pcd-<basename>-<hash>/`` (built once; rebuilt
        when a setting or a file of the root changes).
      crops: map frames per pair (``dataset.crops``).
      crop_width: crop width as a fraction of the panorama width (``dataset.crop_width``).
      pairs: a subset of the pairs (indices into the t0 names in natural order): a slice, a
        list, or ``dataset.pairs``'s string; positions keep the pair's index in the whole set.

    Raises:
      DatasetError: a missing t1 / mask, sizes that differ, an empty or unreadable folder.
      ConfigError: ``crops`` < 1, ``crop_width`` outside (0, 1], ``pairs`` out of range.
    """
    _check_settings(crops, crop_width)
    root = Path(root)
    found = pcd_pairs(root)
    chosen = _select(len(found), parse_pairs(pairs))
    used = [p for k in chosen for p in found[k]]
    meta = _meta(root, chosen, used, crops, crop_width)
    key = hashlib.sha1(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:10]
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", root.resolve().name) or "root"
    out = Path(data_dir) / f"pcd-{base}-{key}"
    marker = out / "COMPLETE.json"
    if not (marker.is_file() and json.loads(marker.read_text()) == meta):
        out.parent.mkdir(parents=True, exist_ok=True)
        _build(out, found, chosen, int(crops), float(crop_width), meta)
    return load_folder(out)
