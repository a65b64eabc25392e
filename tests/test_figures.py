"""The paper's figures drawn with OpenCV (outputs/figures.py)."""

from __future__ import annotations

import cv2
import numpy as np

from placechange_jax.outputs import figures


def test_a_figure_title_is_drawn_once():
    # Fig. D's title on the default city (640 wide) was drawn twice, offset: a black copy at
    # thickness 3 under the white one, and OpenCV 5 widens a glyph's advance with thickness.
    text = "top-100 change features, 2 true change box(es)"
    img = np.full((480, 640, 3), 255, np.uint8)
    out = figures._label(img, text)
    scale = 640 / 900
    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cols = np.flatnonzero((out != img).any(axis=(0, 2)))
    assert cols.max() <= 6 + tw + 4  # nothing drawn past the one text's width (and its band)
