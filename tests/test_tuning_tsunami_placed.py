"""The aligned-memory pilot (``experiments/tuning/tsunami_placed.py``) against a hand-worked case."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


def test_placed_distances_read_only_the_rows_at_the_features_panorama_position():
    from experiments.tuning.tsunami_placed import placed_forms

    # one place of two crops (frames 0 and 1, at 0 and 1 m: crops 0 and 1, left edges 0 / 100 px)
    rows = np.zeros((3, 128), np.uint8)
    rows[0, 0], rows[1, 1], rows[2, 2] = 255, 255, 255  # three orthogonal unit rows once scaled
    memory = SimpleNamespace(
        offsets=np.array([0, 3]), rows=rows, frame=np.array([0, 0, 1]),
        keypoints=np.array([[10.0, 10.0], [50.0, 10.0], [10.0, 10.0]]),  # row 2: x 110 in crop 1
    )  # fmt: skip
    x = np.zeros((1, 3, 128), np.float32)
    x[0, 0, 0] = 1.0  # row 0's descriptor, standing at row 2's panorama position
    x[0, 1, 2] = 1.0  # row 2's descriptor, at row 2's position
    x[0, 2, 1] = 1.0  # row 1's descriptor, 300 px from every row
    b = SimpleNamespace(x=x, xy=np.array([[[110.0, 10.0], [110.0, 10.0], [400.0, 10.0]]]),
                        mask=np.ones((1, 3), bool), place=np.array([0]))  # fmt: skip
    got = placed_forms(b, memory, np.array([0, 100]), np.array([0.0, 1.0]))
    assert got["plain"][0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)  # each has its twin
    # within 16 px only row 2 stands by features 0 and 1; feature 2 has no row: 2
    assert got["r 16"][0] == pytest.approx([np.sqrt(2.0), 0.0, 2.0], abs=1e-3)
    # a 128 px column band around x 110 holds all three rows; none is within 128 px of x 400
    assert got["x 128"][0] == pytest.approx([0.0, 0.0, 2.0], abs=1e-3)
