"""Figures like the paper's, drawn with OpenCV into the run directory.

* Fig. A — sample frames of one discovered place (``fig_a_place.png``).
* Fig. C — a query's keypoints kept / filtered as nuisance for Tn in {10, 30, 50} (``fig_c_nuisance.png``).
* Fig. D — a query with its ground-truth boxes and the top-100 change features (``fig_d_changes.png``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from placechange_jax.ranking import survivor_order
from placechange_jax.ranking.keep import nuisance_keep

__all__ = ["draw_boxes", "fig_a", "fig_c", "fig_d", "run_figures"]

GREEN, RED, YELLOW, WHITE = (60, 200, 60), (40, 40, 230), (0, 220, 255), (255, 255, 255)


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


def _label(img: np.ndarray, text: str, scale: float | None = None) -> np.ndarray:
    """``text`` in white over a darkened band at the top left of a copy of ``img``.

    One pass of the text: the black outline drawn under it before (the same text at thickness
    3) is wider than the text itself in OpenCV 5, whose glyph advance grows with the
    thickness, so every title was drawn twice, offset (Fig. D on the default city).
    """
    out = img.copy()
    scale = max(0.4, img.shape[1] / 900) if scale is None else scale
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize(text, font, scale, 1)
    x, y = 6, int(22 * scale)
    band = out[max(0, y - th - 4) : y + base + 3, max(0, x - 4) : x + tw + 4]
    band[:] = (band * 0.35).astype(out.dtype)
    cv2.putText(out, text, (x, y), font, scale, WHITE, 1, cv2.LINE_AA)
    return out


def draw_boxes(img: np.ndarray, boxes: np.ndarray, color=YELLOW) -> np.ndarray:
    out = img.copy()
    for x0, y0, x1, y1 in np.asarray(boxes):
        cv2.rectangle(out, (int(x0), int(y0)), (int(x1), int(y1)), color, 2)
    return out


def _points(img: np.ndarray, xy: np.ndarray, color, r: int = 3) -> np.ndarray:
    out = img.copy()
    for x, y in np.asarray(xy):
        cv2.circle(out, (int(round(x)), int(round(y))), r, color, 1, cv2.LINE_AA)
    return out


def fig_a(seq, table, place: int, n: int = 7) -> np.ndarray:
    """Up to ``n`` evenly spaced frames of one place, side by side."""
    first, last = int(table.first[place]), int(table.last[place])
    frames = np.unique(np.linspace(first, last, min(n, last - first + 1)).round().astype(int))
    tiles = [_label(_thumb(_read(seq.path(f))), f"frame {f}") for f in frames]
    return _grid(tiles, cols=len(tiles))


def fig_c(img, xy, mask, nuisance, tns=(10, 30, 50)) -> np.ndarray:
    """Rows: Tn; left kept (non-nuisance) keypoints, right filtered (nuisance) ones."""
    rows = []
    for tn in tns:
        keep = np.asarray(nuisance_keep(nuisance[None], mask[None], float(tn)))[0]
        kept = _label(
            _points(img, xy[keep & mask], GREEN), f"Tn={tn}: kept {int((keep & mask).sum())}"
        )
        drop = _label(_points(img, xy[~keep & mask], RED), f"nuisance {int((~keep & mask).sum())}")
        rows.append(np.hstack([kept, drop]))
    return np.vstack(rows)


def fig_d(img, xy, keep, anomaly, boxes, top: int = 100) -> np.ndarray:
    """Ground-truth boxes (yellow) and the top-``top`` surviving change features (red)."""
    order = survivor_order(anomaly, keep)[: min(top, int(keep.sum()))]
    out = draw_boxes(_points(img, xy[order], RED, r=4), boxes)
    return _label(out, f"top-{len(order)} change features, {len(boxes)} true change box(es)")


def _thumb(img: np.ndarray, width: int = 320) -> np.ndarray:
    if img.shape[1] <= width:
        return img
    return cv2.resize(
        img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA
    )


def _grid(tiles, cols: int) -> np.ndarray:
    h, w = tiles[0].shape[:2]
    tiles = [cv2.resize(t, (w, h)) for t in tiles]
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    return np.vstack([np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)])


def run_figures(out: Path, seq, table, batch, anomaly, nuisance, result) -> list[Path]:
    """Writes Fig. A, C (when there is a nuisance bank) and D for the best-ranked query."""
    out = Path(out)
    paths = []
    q = int(np.argmin(np.where(result["miss"], np.iinfo(np.int32).max, result["rank"])))
    frame = int(batch.frames[q])
    img = _read(seq.path(frame))
    mask = np.asarray(batch.mask[q])
    xy = np.asarray(batch.xy[q])
    boxes = batch.boxes[q][batch.box_mask[q]]
    sizes = table.last - table.first + 1
    p = int(batch.place[q]) if sizes[int(batch.place[q])] >= 3 else int(np.argmax(sizes))
    for name, fig in [
        ("fig_a_place.png", fig_a(seq, table, p)),
        (
            "fig_d_changes.png",
            fig_d(img, xy, np.asarray(result["keep"][q]), np.asarray(anomaly[q]), boxes),
        ),
    ] + (
        [("fig_c_nuisance.png", fig_c(img, xy, mask, np.asarray(nuisance[q])))]
        if nuisance is not None
        else []
    ):
        path = out / name
        cv2.imwrite(str(path), fig)
        paths.append(path)
    return paths
