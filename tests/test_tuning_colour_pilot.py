"""The colour pilot (``experiments/tuning/colour_pilot.py``) against NumPy and a hand-worked case."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


def _chroma_reference(img, x, y, d, factor, grid):
    """Each cell's mean colour by plain slicing, then its opponent chromaticity."""
    h, w = img.shape[:2]
    half = max(2.0, factor * d)
    edges = np.linspace(-1.0, 1.0, grid + 1)
    out = []
    for gy in range(grid):
        for gx in range(grid):
            x0 = int(np.clip(np.rint(x + edges[gx] * half), 0, w - 1))
            x1 = int(np.clip(np.rint(x + edges[gx + 1] * half), x0 + 1, w))
            y0 = int(np.clip(np.rint(y + edges[gy] * half), 0, h - 1))
            y1 = int(np.clip(np.rint(y + edges[gy + 1] * half), y0 + 1, h))
            b, g, r = img[y0:y1, x0:x1].reshape(-1, 3).astype(np.float64).sum(0)
            s = r + g + b + 1e-6
            out += [(r - g) / s, (r + g - 2 * b) / s]
    return np.array(out)


@pytest.mark.parametrize("grid", [1, 2])
def test_chroma_equals_the_patch_means_of_plain_numpy(grid):
    from experiments.tuning.colour_pilot import chroma

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    # inside, on the border (clipped), a tiny one (half-width floor 2 px) and past the corner
    kp = np.array([[30.0, 20.0, 6.0], [1.0, 38.0, 9.0], [12.3, 7.7, 0.5], [59.0, 0.0, 30.0]])
    got = chroma(img, kp, 1.0, grid)
    want = np.stack([_chroma_reference(img, x, y, d, 1.0, grid) for x, y, d in kp])
    assert got.shape == (4, 2 * grid * grid)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_chroma_ignores_intensity():
    from experiments.tuning.colour_pilot import chroma

    img = np.full((20, 20, 3), (40, 80, 120), np.uint8)  # BGR
    kp = np.array([[10.0, 10.0, 4.0]])
    np.testing.assert_allclose(chroma(img, kp, 1.0, 1), chroma(2 * img, kp, 1.0, 1), atol=1e-6)


def test_colour_forms_joint_distance_weighs_colour_against_texture():
    from experiments.tuning.colour_pilot import chroma, colour_forms

    red = np.zeros((30, 30, 3), np.uint8)
    red[..., 2] = 200
    blue = np.zeros((30, 30, 3), np.uint8)
    blue[..., 0] = 200
    images = {0: red, 1: blue, 7: blue}  # map frames 0 (red) and 1 (blue); the query is frame 7
    rows = np.zeros((2, 128), np.uint8)
    rows[0, 0], rows[1, 1] = 255, 255  # orthogonal unit rows once scaled: distance sqrt 2
    memory = SimpleNamespace(
        offsets=np.array([0, 2]), rows=rows, frame=np.array([0, 1]),
        keypoints=np.array([[15.0, 15.0, 4.0, 0.0, 1.0]] * 2),
    )  # fmt: skip
    x = np.zeros((1, 2, 128), np.float32)
    x[0, 0, 0] = 1.0  # row 0's texture on a blue patch
    b = SimpleNamespace(x=x, xy=np.array([[[15.0, 15.0], [0.0, 0.0]]]), sizes=np.array([[4.0, 4.0]]),
                        mask=np.array([[True, False]]), place=np.array([0]), frames=np.array([7]))  # fmt: skip
    got = colour_forms(b, memory, images.__getitem__, "l2")
    at = np.array([[15.0, 15.0, 4.0]])
    c = chroma(red, at, 1.0, 1) - chroma(blue, at, 1.0, 1)
    c2 = float((c * c).sum())  # red against blue: (1, 1) - (0, -2) -> 1 + 9
    assert c2 == pytest.approx(10.0, rel=1e-4)
    assert got["plain"][0] == pytest.approx([0.0, 0.0], abs=1e-3)  # its texture's twin; padding 0
    assert got["1x1 f1 colour"][0, 0] == pytest.approx(0.0, abs=1e-3)  # the blue row
    # joint: row 0 costs 0 + beta^2 * 10, row 1 costs 2 + 0
    assert got["1x1 f1 b1"][0, 0] == pytest.approx(np.sqrt(2.0), abs=1e-3)
    assert got["2x2 f0.5 b1"][0, 0] == pytest.approx(np.sqrt(2.0), abs=1e-3)
