"""Figures like the paper's, drawn with OpenCV into the run directory.

* Fig. A — sample frames of one discovered place (``fig_a_place.png``).
* Fig. C — what the run's nuisance rule does to a query (``fig_c_nuisance.png``): under the
  percent rule its keypoints kept / dropped for Tn in {10, 30, 50}, under the decision rule the
  run's own kept / dropped, under the soft rule (nothing dropped) its top features by change
  score alone beside its top features after the rule (``run_figures`` is told the rule).
* Fig. D — a query with its ground truth (green, as on the run page) and the top-100 change
  features (red) (``fig_d_changes.png``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from placechange_jax.ranking import Rule, survivor_order
from placechange_jax.ranking.keep import nuisance_keep
from placechange_jax.ranking.rule import survivors

__all__ = ["draw_boxes", "fig_a", "fig_c", "fig_d", "run_figures"]

GREEN, RED, YELLOW, WHITE = (60, 200, 60), (40, 40, 230), (0, 220, 255), (255, 255, 255)
TRUTH = (60, 230, 60)  # BGR: the ground truth, in every figure and on the run page
FIG_WIDTH = 320  # pixels: a narrower frame is enlarged to it in Figs. C and D (titles fit)
MIN_SCALE = 0.3  # the smallest font scale a title shrinks to before its words wrap


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


def _label(img: np.ndarray, text: str, scale: float | None = None) -> np.ndarray:
    """``text`` in white over a darkened band at the top left of a copy of ``img``.

    One pass of the text: the black outline drawn under it before (the same text at thickness
    3) is wider than the text itself in OpenCV 5, whose glyph advance grows with the
    thickness, so every title was drawn twice, offset (Fig. D on the default city). A title
    wider than the image shrinks (down to :data:`MIN_SCALE`), then wraps at its spaces, so it
    is never cut at the right edge (Fig. D on the tiny city's 160-pixel frames).
    """
    out = img.copy()
    font = cv2.FONT_HERSHEY_SIMPLEX
    room = img.shape[1] - 12  # pixels a line may take: 6 each side
    scale = max(0.4, img.shape[1] / 900) if scale is None else scale
    width = cv2.getTextSize(text, font, scale, 1)[0][0]
    if width > room:
        scale = max(MIN_SCALE, scale * room / width)
    lines = _wrap(text, font, scale, room)
    (_, th), base = cv2.getTextSize(text, font, scale, 1)
    step = th + base + 4  # one line's height
    x, y = 6, th + 4
    tw = max(cv2.getTextSize(line, font, scale, 1)[0][0] for line in lines)
    band = out[0 : y + base + 3 + step * (len(lines) - 1), max(0, x - 4) : x + tw + 4]
    band[:] = (band * 0.35).astype(out.dtype)
    for i, line in enumerate(lines):
        cv2.putText(out, line, (x, y + i * step), font, scale, WHITE, 1, cv2.LINE_AA)
    return out


def _wrap(text: str, font: int, scale: float, room: int) -> list[str]:
    """``text`` cut at its spaces into lines at most ``room`` pixels wide (a longer word alone)."""
    lines: list[str] = []
    for word in text.split(" "):
        line = f"{lines[-1]} {word}" if lines else word
        if lines and cv2.getTextSize(line, font, scale, 1)[0][0] <= room:
            lines[-1] = line
        else:
            lines.append(word)
    return lines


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


def fig_c(
    img,
    xy,
    mask,
    nuisance,
    tns=(10, 30, 50),
    rule: Rule | None = None,
    change=None,
    ranked=None,
    top: int = 100,
) -> np.ndarray:
    """What the nuisance rule does to one query's keypoints (``rule`` None: the percent rule).

    * percent: one row per Tn of ``tns``; left the kept keypoints, right the dropped ones.
    * decision: one row, the rule's own kept / dropped (its cap ``max_drop`` included).
    * soft (nothing is dropped): the top-k by ``change`` alone (left; red: pushed out of the
      top by the rule) beside the top-k by ``ranked``, the scores the rule ranks by (right;
      yellow: moved into the top); k is ``top``, at most a fifth of the query's features.
      Without ``change`` / ``ranked``: one panel saying so.

    Args:
      img: (H, W, 3) the query; xy: (F, 2) keypoints; mask: (F,) real features;
      nuisance: (F,) nuisance scores; change / ranked: (F,) change scores before / after the rule.
    """
    n = int(mask.sum())
    if rule is not None and rule.drop == "soft":
        return _soft_shift(img, xy, mask, rule, change, ranked, top)
    if rule is not None and rule.drop == "decision":
        keep = np.asarray(survivors(rule, nuisance[None], mask[None]))[0] & mask
        return _kept_dropped(img, xy, mask, keep, f"{rule.describe()}: kept {int(keep.sum())}")
    rows = []
    for tn in tns:
        keep = np.asarray(nuisance_keep(nuisance[None], mask[None], float(tn)))[0] & mask
        rows.append(_kept_dropped(img, xy, mask, keep, f"Tn={tn}: kept {int(keep.sum())} of {n}"))
    return np.vstack(rows)


def _kept_dropped(img, xy, mask, keep, title: str) -> np.ndarray:
    """Kept keypoints (green, left) beside the dropped ones (red, right)."""
    kept = _label(_points(img, xy[keep], GREEN), title)
    drop = _label(_points(img, xy[~keep & mask], RED), f"nuisance {int((~keep & mask).sum())}")
    return np.hstack([kept, drop])


def _soft_shift(img, xy, mask, rule: Rule, change, ranked, top: int) -> np.ndarray:
    """The soft rule's ranking shift: the top by the change score alone, then after the rule."""
    if change is None or ranked is None:
        return _label(_points(img, xy[mask], GREEN),
                      f"{rule.describe()}: nothing dropped, {int(mask.sum())} kept")  # fmt: skip
    k = min(top, max(1, int(mask.sum()) // 5))  # at most a fifth of them: the shift shows
    before = survivor_order(np.asarray(change), mask)[:k]
    after = survivor_order(np.asarray(ranked), mask)[:k]
    out, came = np.setdiff1d(before, after), np.setdiff1d(after, before)
    stay = np.intersect1d(before, after)
    left = _points(_points(img, xy[stay], GREEN), xy[out], RED, r=4)
    right = _points(_points(img, xy[stay], GREEN), xy[came], YELLOW, r=4)
    return np.hstack([
        _label(left, f"top-{k} by change alone; red: {len(out)} the rule moves down"),
        _label(right, f"top-{k} under {rule.describe()}; yellow: {len(came)} moved up"),
    ])  # fmt: skip


def fig_d(img, xy, keep, anomaly, boxes, top: int = 100) -> np.ndarray:
    """Ground-truth boxes (green, :data:`TRUTH`) and the top-``top`` surviving change features
    (red)."""
    order = survivor_order(anomaly, keep)[: min(top, int(keep.sum()))]
    out = draw_boxes(_points(img, xy[order], RED, r=4), boxes, TRUTH)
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


def _legible(img: np.ndarray, xy: np.ndarray, boxes: np.ndarray, width: int = FIG_WIDTH):
    """A frame narrower than ``width`` enlarged to it, its keypoints and boxes scaled with it."""
    if img.shape[1] >= width:
        return img, xy, boxes
    s = width / img.shape[1]
    size = (width, round(img.shape[0] * s))
    return cv2.resize(img, size, interpolation=cv2.INTER_LINEAR), xy * s, boxes * s


def run_figures(out: Path, seq, table, batch, anomaly, nuisance, result, *,
                rule: Rule | None = None, change=None) -> list[Path]:  # fmt: skip
    """Writes Fig. A, C (when there is a nuisance bank) and D for the best-ranked query.

    Args:
      anomaly: (Q, F) the scores the survivors were ranked by (``result["score"]``).
      nuisance: (Q, F) nuisance scores or None.
      result: the evaluated queries (``keep``, ``rank``, ``miss``).
      rule: the run's nuisance rule (``ranking.Rule``): Fig. C shows what it does; None: the
        paper's percent rule at Tn 10 / 30 / 50.
      change: (Q, F) the change scores before the rule (Fig. C's ranking shift under soft).
    """
    out = Path(out)
    paths = []
    q = int(np.argmin(np.where(result["miss"], np.iinfo(np.int32).max, result["rank"])))
    frame = int(batch.frames[q])
    mask = np.asarray(batch.mask[q])
    boxes = np.asarray(batch.boxes[q])[np.asarray(batch.box_mask[q])]
    img, xy, boxes = _legible(_read(seq.path(frame)), np.asarray(batch.xy[q], np.float64), boxes)
    sizes = table.last - table.first + 1
    p = int(batch.place[q]) if sizes[int(batch.place[q])] >= 3 else int(np.argmax(sizes))
    figs = [("fig_a_place.png", fig_a(seq, table, p)),
            ("fig_d_changes.png", fig_d(img, xy, np.asarray(result["keep"][q]),
                                        np.asarray(anomaly[q]), boxes))]  # fmt: skip
    if nuisance is not None:
        before = None if change is None else np.asarray(change[q])
        figs.append(("fig_c_nuisance.png", fig_c(img, xy, mask, np.asarray(nuisance[q]),
                                                 rule=rule, change=before,
                                                 ranked=np.asarray(anomaly[q]))))  # fmt: skip
    for name, fig in figs:
        path = out / name
        cv2.imwrite(str(path), fig)
        paths.append(path)
    return paths
