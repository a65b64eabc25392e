"""The Malaga Urban Dataset extracts as published (docs/design.md §5), with user-made change boxes.

An extract ``malaga-urban-dataset-extract-NN/`` (layout of the dataset's README_extracts) holds
``…_rectified_1024x768_Images/`` (``img_CAMERA1_<unix time>_left.jpg`` and ``_right.jpg``,
20 Hz), an optional list of them (``…_all-sensors_IMAGES.txt``), the 1 Hz GPS file
(``…_all-sensors_GPS.txt``, written by MRPT's ``rawlog-edit``; :data:`GPS_COLUMNS`,
:func:`parse_gps`) and the user-made ``changes.csv`` (``image,x0,y0,x1,y1``). docs/design.md
§5.3 states every rule: the GPS header check, Lat/Lon in WGS84 radians, which fixes are trusted,
and how each image of the chosen camera (default left) gets its position at the time in its
name (Local X/Y interpolated, or Lat/Lon projected by :func:`project_latlon`).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from placechange_jax.data.errors import DatasetError
from placechange_jax.data.readers import dataset_name, image_size, read_changes
from placechange_jax.data.sequence import Sequence

__all__ = ["CAMERAS", "GPS_COLUMNS", "is_malaga", "load_malaga", "parse_gps", "project_latlon"]

# Column order of ``*_all-sensors_GPS.txt`` (MRPT rawlog-edit --export-gps-txt).
GPS_COLUMNS = (
    "Time", "Lat", "Lon", "Alt", "fix", "#sats", "speed", "dir",
    "Local X", "Local Y", "Local Z", "rawlog ID", "Geocen X", "Geocen Y", "Geocen Z",
    "GPS X", "GPS Y", "GPS Z", "GPS VX", "GPS VY", "GPS VZ",
    "Local VX", "Local VY", "Local VZ", "SAT Time",
)  # fmt: skip
_TIME, _LAT, _LON, _FIX, _LX, _LY = 0, 1, 2, 4, 8, 9

CAMERAS = ("left", "right")


def _name_pattern(camera: str) -> re.Pattern:
    """``img_CAMERA1_<unix time>_<camera>.jpg``; group 1 is the time."""
    return re.compile(rf"^img_[A-Za-z0-9]+_(\d+(?:\.\d*)?)_{camera}\.(?:jpe?g|png)$", re.IGNORECASE)


# WGS84 ellipsoid.
_A = 6378137.0
_E2 = 6.69437999014e-3


def _find_gps(root: Path) -> Path | None:
    found = sorted(root.glob("*_all-sensors_GPS.txt")) or sorted(root.glob("*_GPS.txt"))
    if len(found) > 1:
        raise DatasetError(
            f"Malaga extract {root}: several GPS files {[p.name for p in found]}; keep one"
        )
    return found[0] if found else None


def _extract_dir(root: Path) -> Path:
    """``root`` itself, or its single ``malaga-urban-dataset-extract-*`` sub-folder."""
    if _find_gps(root) is not None:
        return root
    subs = [p for p in sorted(root.glob("malaga-urban-dataset-extract-*")) if p.is_dir()]
    subs = [p for p in subs if _find_gps(p) is not None]
    if len(subs) == 1:
        return subs[0]
    raise DatasetError(
        f"Malaga extract {root}: no *_all-sensors_GPS.txt found in it"
        + (f" (and {len(subs)} extract sub-folders: name one)" if len(subs) > 1 else "")
    )


def is_malaga(path: str | Path) -> bool:
    """Whether ``path`` looks like a Malaga extract (holds a ``*_GPS.txt``)."""
    path = Path(path)
    try:
        return path.is_dir() and _extract_dir(path) is not None
    except DatasetError:
        return False


def _image_dir(root: Path) -> Path:
    dirs = [p for p in sorted(root.iterdir()) if p.is_dir()]
    for pattern in (r"rectified.*1024x768.*Images$", r"rectified.*Images$", r"^Images$"):
        hits = [p for p in dirs if re.search(pattern, p.name)]
        if hits:
            return hits[0]
    raise DatasetError(
        f"Malaga extract {root}: no image folder (expected "
        f"{root.name}_rectified_1024x768_Images/ holding img_CAMERA1_<time>_left.jpg)"
    )


def parse_gps(path: str | Path) -> np.ndarray:
    """Reads a Malaga ``*_GPS.txt`` -> (R, C) float64 rows (header and blank lines skipped).

    Fields are split on whitespace. The column names of the ``%`` header line contain spaces
    (``Local X``, ``rawlog ID``), so columns are taken by position (:data:`GPS_COLUMNS`) and the
    header is only checked to start with ``Time Lat Lon Alt fix``.

    Raises DatasetError naming the line and column of a malformed value, a wrong header, or
    rows with differing column counts.
    """
    path = Path(path)
    rows: list[list[float]] = []
    ncols = None
    with open(path, encoding="utf-8", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            text = line.strip()
            if not text:
                continue
            if text.startswith("%"):
                if not rows and line_no == 1:
                    norm = " ".join(text.lstrip("%").replace("_", " ").lower().split())
                    if not norm.startswith("time lat lon alt fix"):
                        raise DatasetError(
                            f"{path}: line 1: header {text[:80]!r} does not start with "
                            "'% Time Lat Lon Alt fix' (expected the columns "
                            f"{' | '.join(GPS_COLUMNS)})"
                        )
                continue
            fields = text.split()
            if ncols is None:
                ncols = len(fields)
                if ncols <= _FIX:
                    raise DatasetError(
                        f"{path}: line {line_no} has {ncols} columns; need at least "
                        f"{_FIX + 1} ({' '.join(GPS_COLUMNS[: _FIX + 1])})"
                    )
            elif len(fields) != ncols:
                raise DatasetError(
                    f"{path}: line {line_no} has {len(fields)} columns, earlier lines {ncols}"
                )
            values = []
            for c, v in enumerate(fields):
                try:
                    values.append(float(v))
                except ValueError:
                    name = GPS_COLUMNS[c] if c < len(GPS_COLUMNS) else f"#{c + 1}"
                    raise DatasetError(
                        f"{path}: line {line_no}, column {c + 1} ({name}): {v!r} is not a number"
                    ) from None
            rows.append(values)
    if not rows:
        raise DatasetError(f"{path}: no GPS rows")
    return np.asarray(rows, np.float64)


def project_latlon(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """Equirectangular projection of WGS84 radians about ``(lat0, lon0)`` -> (N, 2) metres (east, north).

    Uses the ellipsoid's radii of curvature at ``lat0``: prime vertical ``N`` for east and
    meridional ``M`` for north, so it agrees with a local ENU frame to well under a metre over
    a few kilometres.
    """
    s2 = np.sin(lat0) ** 2
    n = _A / np.sqrt(1.0 - _E2 * s2)
    m = _A * (1.0 - _E2) / (1.0 - _E2 * s2) ** 1.5
    east = (np.asarray(lon, np.float64) - lon0) * n * np.cos(lat0)
    north = (np.asarray(lat, np.float64) - lat0) * m
    return np.stack([east, north], axis=-1)


def _interp_xy(t: np.ndarray, gt: np.ndarray, gxy: np.ndarray) -> np.ndarray:
    """Linear interpolation of (R, 2) positions at times ``t``; linear extrapolation beyond the
    ends (from the first / last two fixes) for the few images the caller keeps there."""
    out = np.stack([np.interp(t, gt, gxy[:, k]) for k in range(2)], axis=-1)
    if len(gt) >= 2:
        for sel, (a, b) in ((t < gt[0], (0, 1)), (t > gt[-1], (-2, -1))):
            if sel.any():
                v = (gxy[b] - gxy[a]) / max(gt[b] - gt[a], 1e-9)  # (2,) m/s
                ref = 0 if a == 0 else -1
                out[sel] = gxy[ref] + (t[sel] - gt[ref])[:, None] * v
    return out


def _camera_images(root: Path, img_dir: Path, camera: str) -> tuple[list[str], np.ndarray, str]:
    """-> (image file names of ``camera`` in time order, (N,) their times, where they came from)."""
    tag = f"_{camera}."
    lists = sorted(root.glob("*_IMAGES.txt"))
    if lists:
        names = [Path(ln.strip()).name for ln in lists[0].read_text().splitlines() if ln.strip()]
        names = [n for n in names if tag in n.lower()]
        source = str(lists[0])
    else:
        names = [p.name for p in img_dir.iterdir() if tag in p.name.lower()]
        source = str(img_dir)
    if not names:
        raise DatasetError(
            f"Malaga extract {root}: no *_{camera}.jpg images listed in {source} "
            "(dataset.camera=left|right picks the camera)"
        )
    pattern = _name_pattern(camera)
    times = []
    for n in names:
        m = pattern.match(n)
        if m is None:
            raise DatasetError(
                f"{source}: image name {n!r} is not img_CAMERA1_<unix time>_{camera}.jpg"
            )
        times.append(float(m.group(1)))
    t_img = np.asarray(times, np.float64)
    order = np.argsort(t_img, kind="stable")
    names = [names[i] for i in order]
    t_img = t_img[order]
    dup = np.flatnonzero(np.diff(t_img) == 0)
    if dup.size:
        raise DatasetError(
            f"{source}: images {names[dup[0]]!r} and {names[dup[0] + 1]!r} have the same time"
        )
    return names, t_img, source


def _trusted_fixes(gps_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """-> (R,) times and (R, 2) metres of the GPS rows with a fix, sorted, one per time."""
    gps = parse_gps(gps_path)
    trusted = gps[gps[:, _FIX] != 0]
    if not len(trusted):
        raise DatasetError(f"{gps_path}: every row has fix 0 (signal lost): no position")
    trusted = trusted[np.argsort(trusted[:, _TIME], kind="stable")]
    keep = np.concatenate([[True], np.diff(trusted[:, _TIME]) > 0])
    trusted = trusted[keep]
    gt = trusted[:, _TIME]
    has_local = gps.shape[1] > _LY and bool(np.any(trusted[:, [_LX, _LY]] != 0))
    if has_local:
        gxy = trusted[:, [_LX, _LY]]
    else:
        gxy = project_latlon(trusted[:, _LAT], trusted[:, _LON], trusted[0, _LAT], trusted[0, _LON])
    used = np.concatenate([gt[:, None], gxy], axis=1)
    if not np.all(np.isfinite(used)):
        r = int(np.flatnonzero(~np.all(np.isfinite(used), axis=1))[0])
        raise DatasetError(
            f"{gps_path}: non-finite time or position in trusted fix at t={float(gt[r])!r}"
        )
    return gt, gxy


def _within_gps_range(
    root: Path, gps_path: Path, names: list[str], t_img: np.ndarray, gt: np.ndarray,
    max_extrapolation_s: float, camera: str,
) -> np.ndarray:  # fmt: skip
    """(N,) bool images at most ``max_extrapolation_s`` outside the trusted time range."""
    inside = (t_img >= gt[0] - max_extrapolation_s) & (t_img <= gt[-1] + max_extrapolation_s)
    if not inside.any():
        raise DatasetError(
            f"Malaga extract {root}: no {camera} image lies within the trusted GPS time range "
            f"[{gt[0]:.3f}, {gt[-1]:.3f}] s of {gps_path.name} (images span "
            f"[{t_img[0]:.3f}, {t_img[-1]:.3f}] s)"
        )
    if not inside.all():
        warnings.warn(
            f"Malaga extract {root}: dropped {int((~inside).sum())} of {len(names)} {camera} "
            f"images more than {max_extrapolation_s} s outside the trusted GPS time range "
            f"[{gt[0]:.3f}, {gt[-1]:.3f}] s",
            stacklevel=3,
        )
    return inside


def _warn_gaps(root: Path, names, t_img, gt, max_gap_s: float, camera: str) -> None:
    j = np.searchsorted(gt, t_img)  # gt[j - 1] < t <= gt[j]: the fixes either side
    lo, hi = np.clip(j - 1, 0, len(gt) - 1), np.clip(j, 0, len(gt) - 1)
    gap = np.minimum(np.abs(t_img - gt[lo]), np.abs(t_img - gt[hi]))  # (N,) s to nearest fix
    far = gap > max_gap_s
    if far.any():
        warnings.warn(
            f"Malaga extract {root}: {int(far.sum())} {camera} images are more than {max_gap_s} s "
            f"from any trusted GPS fix (first: {names[int(np.argmax(far))]}); their positions "
            "are interpolated across the gap",
            stacklevel=3,
        )


def _malaga_boxes(
    root: Path, names: list[str], rel: list[str], changes, check_images: bool, camera: str
) -> tuple[np.ndarray, np.ndarray]:
    """Change boxes of the kept images (``changes`` or ``ROOT/changes.csv``), bounds-checked."""
    what = f"Malaga {camera} image"
    sizes: dict[int, tuple[int, int]] = {}
    if check_images:
        for i, r in enumerate(rel):
            sizes[i] = image_size(root / r, what=what)

    def size_of(i: int) -> tuple[int, int] | None:
        if i not in sizes:
            p = root / rel[i]
            if not p.is_file():
                return None
            sizes[i] = image_size(p, what=what)
        return sizes[i]

    changes_path = Path(changes).expanduser() if changes is not None else root / "changes.csv"
    if changes is not None and not changes_path.is_file():
        raise DatasetError(f"dataset.changes: {changes_path} does not exist")
    if not changes_path.is_file():
        return np.zeros((0,), np.int64), np.zeros((0, 4), np.float32)
    frame_of = {n: i for i, n in enumerate(names)} | {r: i for i, r in enumerate(rel)}
    return read_changes(
        changes_path,
        frame_of,
        size_of,
        missing_hint=f"the {camera} images of {root} that have GPS positions",
    )


def load_malaga(
    root: str | Path,
    *,
    changes: str | Path | None = None,
    check_images: bool = True,
    max_extrapolation_s: float = 1.0,
    max_gap_s: float = 2.0,
    camera: str = "left",
) -> Sequence:
    """Loads one Malaga extract: one camera's images, GPS positions, change boxes.

    Args:
      root: the extract folder (or a folder holding exactly one extract folder).
      changes: change boxes (folder ``changes.csv`` layout, image names = the camera's image
        file names); default ``ROOT/changes.csv`` when it exists.
      check_images: check every image of the camera exists and is readable.
      max_extrapolation_s: images up to this long before the first / after the last trusted
        fix get linearly extrapolated positions; images farther out are dropped (a warning
        gives the count). 0 drops every image outside the trusted GPS time range.
      max_gap_s: warn about images farther than this from every trusted fix (GPS outage).
      camera: ``left`` or ``right``: which camera's images (``*_left.jpg`` / ``*_right.jpg``).

    Returns:
      A Sequence of the camera's images in time order; ``t`` is UNIX time in seconds, parsed
      from the file name, and ``xy`` is Local X/Y in metres, linearly interpolated
      (``np.interp``) at that time between the fixes with ``fix != 0`` (``fix == 0``: signal
      lost). Where Local X/Y are absent or all zero, Lat/Lon are projected to metres about the
      first trusted fix instead (:func:`project_latlon`).
    """
    if camera not in CAMERAS:
        raise DatasetError(f"dataset.camera={camera!r}: expected left | right")
    root = _extract_dir(Path(root))
    gps_path = _find_gps(root)
    assert gps_path is not None
    img_dir = _image_dir(root)
    names, t_img, _ = _camera_images(root, img_dir, camera)
    gt, gxy = _trusted_fixes(gps_path)
    inside = _within_gps_range(root, gps_path, names, t_img, gt, max_extrapolation_s, camera)
    names = [n for n, k in zip(names, inside, strict=True) if k]
    t_img = t_img[inside]
    xy = _interp_xy(t_img, gt, gxy)
    _warn_gaps(root, names, t_img, gt, max_gap_s, camera)
    rel = [f"{img_dir.name}/{n}" for n in names]
    box_frame, boxes = _malaga_boxes(root, names, rel, changes, check_images, camera)
    return Sequence(
        root=root,
        images=tuple(rel),
        t=t_img,
        xy=xy,
        box_frame=box_frame,
        boxes=boxes,
        name=dataset_name(root, gps_path.read_bytes(), "\n".join(rel).encode()),
    )
