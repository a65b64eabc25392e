"""Malaga Urban Dataset loader on a tiny fake extract written in the published layout."""

# The GPS file is written with the printf formats of MRPT's rawlog-edit, kept as % formats.
# ruff: noqa: UP031

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from placechange_jax.config import DatasetConfig, PathsConfig
from placechange_jax.data import load_dataset, load_experience
from placechange_jax.data.malaga import GPS_COLUMNS, is_malaga, load_malaga, parse_gps
from placechange_jax.data.sequence import DatasetError

NN = "07"
EXTRACT = f"malaga-urban-dataset-extract-{NN}"
IMG_DIR = f"{EXTRACT}_rectified_1024x768_Images"
T0 = 1261229981.0
W, H = 32, 24

# The header line exactly as MRPT's rawlog-edit --export-gps-txt writes it (column names with
# spaces, right-aligned in fixed widths).
HEADER = (
    "% "
    + "%14s " % "Time"
    + "%23s %23s %23s " % ("Lat", "Lon", "Alt")
    + "%4s %4s %11s %11s " % ("fix", "#sats", "speed", "dir")
    + "%23s %23s %23s " % ("Local X", "Local Y", "Local Z")
    + "%6s " % "rawlog ID"
    + ("%21s " * 12) % tuple(GPS_COLUMNS[12:24])
    + "%14s " % "SAT Time"
)
ROW = (
    "%14.4f %23.16f %23.16f %23.6f %4u %4u %11.6f %11.6f %23.16f %23.16f %23.16f %6i "
    + "%21.16f " * 12
    + "%14.4f "
)
LAT0, LON0 = np.deg2rad(36.7178), np.deg2rad(-4.4767)  # Malaga, radians


def _gps_line(t, fix, lx=0.0, ly=0.0, lat=LAT0, lon=LON0, k=0):
    return ROW % (t, lat, lon, 60.0, fix, 8, 0.1, 1.2, lx, ly, 0.0, k, *([0.0] * 12), t)


def _write_extract(root, left_times, gps_lines, *, images_txt=True, right=True):
    """Writes a fake extract under ``root``/EXTRACT; returns (extract dir, left names)."""
    ext = root / EXTRACT
    img_dir = ext / IMG_DIR
    img_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    names = []
    for t in left_times:
        for side in ("left", "right") if right else ("left",):
            name = f"img_CAMERA1_{t:.6f}_{side}.jpg"
            img = (rng.random((H, W, 3)) * 255).astype(np.uint8)
            assert cv2.imwrite(str(img_dir / name), img)
            names.append(name)
    if images_txt:
        (ext / f"{EXTRACT}_all-sensors_IMAGES.txt").write_text("\n".join(sorted(names)) + "\n")
    (ext / f"{EXTRACT}_all-sensors_GPS.txt").write_text("\n".join([HEADER, *gps_lines]) + "\n")
    return ext, [n for n in names if n.endswith("_left.jpg")]


# Trusted fixes at T0 + 0..3 s: Local XY (0,0) (10,0) (20,5) (20,15); a fix-0 row at T0 + 1.5
# with a wild position that must be ignored.
GPS = [
    _gps_line(T0 + 0, 1, 0.0, 0.0, k=1),
    _gps_line(T0 + 1, 1, 10.0, 0.0, k=2),
    _gps_line(T0 + 1.5, 0, 999.0, -999.0, k=3),
    _gps_line(T0 + 2, 4, 20.0, 5.0, k=4),
    _gps_line(T0 + 3, 1, 20.0, 15.0, k=5),
]
# Left image times (s after T0) and the hand-computed positions:
#  -3.0 -> dropped (more than 1 s before the first fix)
#  -0.5 -> extrapolated from the first two fixes: (0,0) + (-0.5)*(10,0)/1 = (-5, 0)
#  0.25 -> (2.5, 0);  1.5 -> halfway (10,0)-(20,5) = (15, 2.5);  2.9 -> (20, 5 + 0.9*10) = (20, 14)
#  3.4  -> extrapolated from the last two fixes: (20,15) + 0.4*(0,10) = (20, 19)
TIMES = [-3.0, -0.5, 0.25, 1.5, 2.9, 3.4]
EXPECTED_XY = [(-5, 0), (2.5, 0), (15, 2.5), (20, 14), (20, 19)]


@pytest.fixture
def extract(tmp_path):
    return _write_extract(tmp_path, [T0 + s for s in TIMES], GPS)


def test_header_matches_published_column_list():
    assert HEADER.startswith("%           Time ")
    assert len(GPS_COLUMNS) == 25
    assert len(_gps_line(T0, 1).split()) == 25


def test_load_malaga_interpolates_local_xy(extract):
    ext, left = extract
    (ext / "changes.csv").write_text(
        f"image,x0,y0,x1,y1\n{left[3]},1,2,10,12\n{left[3]},0,0,{W},{H}\n"
    )
    with pytest.warns(UserWarning, match=r"dropped 1 of 6 left images"):
        seq = load_malaga(ext)
    assert seq.images == tuple(f"{IMG_DIR}/{n}" for n in left[1:])
    np.testing.assert_allclose(seq.t, [T0 + s for s in TIMES[1:]], rtol=0, atol=1e-6)
    np.testing.assert_allclose(seq.xy, EXPECTED_XY, atol=1e-6)
    assert seq.split is None
    np.testing.assert_array_equal(seq.box_frame, [2, 2])  # left[3] is frame 2 after the drop
    np.testing.assert_allclose(seq.boxes, [[1, 2, 10, 12], [0, 0, W, H]])
    assert all(p.is_file() for p in seq.paths())
    assert seq.name.startswith(EXTRACT + "-")


def test_no_extrapolation_drops_every_image_outside(extract):
    ext, left = extract
    with pytest.warns(UserWarning, match=r"dropped 3 of 6"):
        seq = load_malaga(ext, max_extrapolation_s=0.0)
    np.testing.assert_allclose(seq.xy, EXPECTED_XY[1:4], atol=1e-6)


def test_without_images_txt_and_from_parent_folder(tmp_path):
    ext, left = _write_extract(tmp_path, [T0 + s for s in TIMES[1:]], GPS, images_txt=False)
    seq = load_malaga(tmp_path)  # the folder holding the extract folder
    assert seq.root == ext
    assert seq.images == tuple(f"{IMG_DIR}/{n}" for n in left)
    np.testing.assert_allclose(seq.xy, EXPECTED_XY, atol=1e-6)


def _enu_reference(lat, lon, lat0, lon0):
    """Exact WGS84 geodetic (h = 0) -> ECEF -> local ENU about (lat0, lon0): (N, 2) east, north."""
    a, e2 = 6378137.0, 6.69437999014e-3

    def ecef(la, lo):
        n = a / np.sqrt(1 - e2 * np.sin(la) ** 2)
        return np.stack(
            [n * np.cos(la) * np.cos(lo), n * np.cos(la) * np.sin(lo), n * (1 - e2) * np.sin(la)],
            -1,
        )

    d = ecef(lat, lon) - ecef(np.float64(lat0), np.float64(lon0))
    east = -np.sin(lon0) * d[..., 0] + np.cos(lon0) * d[..., 1]
    north = (
        -np.sin(lat0) * np.cos(lon0) * d[..., 0]
        - np.sin(lat0) * np.sin(lon0) * d[..., 1]
        + np.cos(lat0) * d[..., 2]
    )
    return np.stack([east, north], -1)


def test_latlon_projection_when_local_xy_is_zero(tmp_path):
    rng = np.random.default_rng(1)
    dlat = np.concatenate([[0.0], rng.uniform(-2e-5, 2e-5, 3)])  # ~ +-130 m
    dlon = np.concatenate([[0.0], rng.uniform(-2e-5, 2e-5, 3)])
    gps = [
        _gps_line(T0 + k, 1, 0.0, 0.0, lat=LAT0 + dlat[k], lon=LON0 + dlon[k], k=k)
        for k in range(4)
    ]
    gps.insert(1, _gps_line(T0 - 0.5, 0, lat=0.1, lon=0.2))  # fix 0: not the origin, not used
    ext, _ = _write_extract(tmp_path, [T0 + k for k in range(4)], gps)
    seq = load_malaga(ext)
    ref = _enu_reference(LAT0 + dlat, LON0 + dlon, LAT0, LON0)
    np.testing.assert_allclose(seq.xy, ref, atol=0.05)
    assert np.abs(seq.xy).max() > 50  # the offsets are not trivially small


def test_gps_gap_warns(tmp_path):
    gps = [_gps_line(T0 + s, 1, 10.0 * s, 0.0) for s in (0, 1, 6, 7)]
    ext, _ = _write_extract(tmp_path, [T0 + 0.5, T0 + 3.5, T0 + 6.5], gps)
    with pytest.warns(UserWarning, match=r"1 left images are more than 2.0 s from any trusted"):
        seq = load_malaga(ext)
    np.testing.assert_allclose(seq.xy[:, 0], [5, 35, 65], atol=1e-6)


def test_parse_gps_reads_every_column(extract):
    ext, _ = extract
    rows = parse_gps(ext / f"{EXTRACT}_all-sensors_GPS.txt")
    assert rows.shape == (5, 25)
    np.testing.assert_allclose(rows[:, 4], [1, 1, 0, 4, 1])
    np.testing.assert_allclose(rows[:, 8], [0, 10, 999, 20, 20])


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        (lambda s: s.replace("Time", "Stamp", 1), r"line 1: header .* does not start with"),
        (
            lambda s: s.replace("10.0000000000000000", "ten", 1),
            r"line 3, column 9 \(Local X\): 'ten' is not a number",
        ),
        (
            lambda s: s.rsplit("\n", 2)[0] + "\n1261229990.0 1 2\n",
            r"line 6 has 3 columns, earlier lines 25",
        ),
        (
            lambda s: "\n".join(
                ln
                if ln.startswith("%")
                else ln.replace("    1    8 ", "    0    8 ").replace("    4    8 ", "    0    8 ")
                for ln in s.splitlines()
            ),
            r"every row has fix 0",
        ),
    ],
)
def test_gps_file_errors(extract, edit, pattern):
    ext, _ = extract
    p = ext / f"{EXTRACT}_all-sensors_GPS.txt"
    p.write_text(edit(p.read_text()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetError, match=pattern) as e:
            load_malaga(ext)
    assert "GPS.txt" in str(e.value)


def test_changes_errors(extract, tmp_path):
    ext, left = extract
    right = left[2].replace("_left", "_right")
    bad = {
        f"{right},0,0,5,5\n": "is not a frame of the left images",
        f"{left[0]},0,0,5,5\n": "is not a frame of the left images",  # dropped: outside GPS time
        f"{left[2]},0,0,{W + 5},5\n": f"outside image .* of size {W}x{H}",
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for body, pattern in bad.items():
            other = tmp_path / "elsewhere.csv"
            other.write_text("image,x0,y0,x1,y1\n" + body)
            with pytest.raises(DatasetError, match=pattern):
                load_malaga(ext, changes=other)
        with pytest.raises(DatasetError, match="dataset.changes: .*does not exist"):
            load_malaga(ext, changes=tmp_path / "absent.csv")
        other.write_text(f"image,x0,y0,x1,y1\n{left[2]},0,0,5,5\n")
        assert len(load_malaga(ext, changes=other).boxes) == 1


def test_image_errors(extract):
    ext, left = extract
    (ext / IMG_DIR / left[2]).unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DatasetError, match=rf"Malaga left image .*{left[2]} does not exist"):
            load_malaga(ext)
        assert len(load_malaga(ext, check_images=False)) == 5
        (ext / IMG_DIR / left[2]).write_bytes(b"garbage")
        with pytest.raises(DatasetError, match=rf"{left[2]} is unreadable"):
            load_malaga(ext, check_images=True)


def test_bad_layout(tmp_path):
    assert not is_malaga(tmp_path)
    with pytest.raises(DatasetError, match="no \\*_all-sensors_GPS.txt"):
        load_malaga(tmp_path)
    ext = tmp_path / EXTRACT
    ext.mkdir()
    (ext / f"{EXTRACT}_all-sensors_GPS.txt").write_text(HEADER + "\n" + GPS[0] + "\n")
    assert is_malaga(ext) and is_malaga(tmp_path)
    with pytest.raises(DatasetError, match="no image folder"):
        load_malaga(ext)
    (ext / IMG_DIR).mkdir()
    (ext / IMG_DIR / "frame_001_left.jpg").write_bytes(b"")
    with pytest.raises(
        DatasetError, match=r"'frame_001_left.jpg' is not img_CAMERA1_<unix time>_left.jpg"
    ):
        load_malaga(ext)


def test_experience_and_dispatcher(tmp_path):
    ext_a, _ = _write_extract(tmp_path / "a", [T0 + s for s in TIMES[1:]], GPS)
    ext_b, _ = _write_extract(tmp_path / "b", [T0 + s for s in (0.0, 1.0, 2.0)], GPS)
    exp = load_experience(ext_b)
    assert len(exp) == 3 and exp.name != load_malaga(ext_a).name
    cfg = DatasetConfig(name="malaga", root=str(ext_a), experience=str(ext_b))
    seq, exp2 = load_dataset(cfg, PathsConfig())
    np.testing.assert_allclose(seq.xy, EXPECTED_XY, atol=1e-6)
    np.testing.assert_allclose(exp2.xy, [(0, 0), (10, 0), (20, 5)], atol=1e-6)
    with pytest.raises(DatasetError, match="dataset.experience"):
        load_dataset(DatasetConfig(name="malaga", root=str(ext_a)), PathsConfig())
    seq3, none = load_dataset(
        DatasetConfig(name="malaga", root=str(ext_a)), PathsConfig(), experience=False
    )
    assert none is None and len(seq3) == len(seq)


def test_camera_right_reads_the_right_images(extract, tmp_path):
    ext, left = extract
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lseq = load_malaga(ext)
        rseq = load_malaga(ext, camera="right")
    assert all(im.endswith("_right.jpg") for im in rseq.images)
    assert [im.replace("_right", "_left") for im in rseq.images] == list(lseq.images)
    np.testing.assert_array_equal(rseq.t, lseq.t)
    np.testing.assert_allclose(rseq.xy, EXPECTED_XY)
    assert rseq.name != lseq.name  # other images, other feature cache
    with pytest.raises(DatasetError, match="dataset.camera='middle': expected left | right"):
        load_malaga(ext, camera="middle")
    only_left, _ = _write_extract(tmp_path / "l", [T0 + s for s in TIMES], GPS, right=False)
    with pytest.raises(DatasetError, match=r"no \*_right.jpg images .*dataset.camera"):
        load_malaga(only_left, camera="right")
    cfg = DatasetConfig(name="malaga", root=str(ext), experience=str(ext), camera="right")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq, _ = load_dataset(cfg, PathsConfig(root=str(tmp_path)))
    assert seq.images == rseq.images
