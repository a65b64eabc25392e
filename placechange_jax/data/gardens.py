"""A real walk turned into a change-detection set: objects pasted into a revisit of the route.

Two traversals of one route with no poses and no change labels, frame ``i`` of one showing the
place of frame ``i`` of the other (e.g. Gardens Point Walking's ``day_left`` / ``day_right``),
become a folder dataset (docs/design.md §5.2): the first traversal is the map, the second the
query traversal, and into about half of its frames real object cut-outs are pasted, with exact
change masks and boxes (``kind=added``); everything else, the real nuisances included
(foliage, people, sun and shadow, a sideways shift), is left as it was.

The cut-outs come from hand-labelled change masks (TSUNAMI's: :func:`cutouts`,
:func:`component_cutouts`); :func:`plan_frame` places a frame's pastes, seeded by its index
alone, :func:`paste` composites one, and :func:`convert_walk` writes the dataset (its docstring
gives the layout).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from placechange_jax.data.errors import DatasetError
from placechange_jax.data.readers import list_images, mask_name
from placechange_jax.data.sequence import Sequence, write_folder
from placechange_jax.runtime.files import atomic_dir, write_json

__all__ = [
    "Cutout",
    "PasteConfig",
    "convert_walk",
    "cutouts",
    "paste",
    "plan_frame",
]


class Cutout(NamedTuple):
    """An object to paste: ``bgr`` (h, w, 3) uint8 and ``alpha`` (h, w) float32 in [0, 1]."""

    bgr: np.ndarray
    alpha: np.ndarray
    source: str  # where it was cut from, e.g. "tsunami/t1/00000050.jpg#3"


@dataclasses.dataclass(frozen=True)
class PasteConfig:
    """How objects are pasted into the revisit (image fractions are of the frame's height).

    Attributes:
      share: fraction of the revisit's frames that get pastes (each frame drawn independently).
      max_objects: a pasted frame gets 1 .. max_objects objects.
      horizon: image row (fraction of the height) where a pasted object would shrink to nothing.
      foot: range of the object's foot row (fractions of the height): the ground half.
      near_height: the height (fraction of the frame's) of an object standing at the bottom row.
      jitter: the height is multiplied by a factor drawn in [1 - jitter, 1 + jitter].
      max_upscale: a cut-out is never enlarged more than this (it would look blurred).
      seed: the pastes' seed.
      step_m: metres between successive frames (the positions of sequence.csv).
      quality: JPEG quality of the revisit's frames.
    """

    share: float = 0.5
    max_objects: int = 2
    horizon: float = 0.45
    foot: tuple[float, float] = (0.62, 0.97)
    near_height: float = 0.42
    jitter: float = 0.25
    max_upscale: float = 2.5
    seed: int = 0
    step_m: float = 2.0
    quality: int = 95


# --------------------------------------------------------------------------- cut-outs


def _texture(gray: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute Laplacian inside ``mask``: high on objects, low on sky, road and water."""
    lap = np.abs(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3))
    return float(lap[mask].mean()) if mask.any() else 0.0


def component_cutouts(
    images: Seq[np.ndarray],
    mask: np.ndarray,
    source: str,
    *,
    min_area: int = 2000,
    min_side: int = 40,
    max_width_frac: float = 0.25,
    max_aspect: float = 2.0,
    min_fill: float = 0.45,
    min_texture: float = 6.0,
) -> list[Cutout]:
    """The objects of one labelled change mask: its 8-connected components that look like one.

    A component is kept when its area is at least ``min_area`` px, both sides of its box at
    least ``min_side`` px, its width at most ``max_width_frac`` of the image's and at most
    ``max_aspect`` times its height (not a strip of street front), it fills at least ``min_fill`` of its box and, in the more textured of
    ``images`` (the one that shows the object, not the empty ground it left), its mean absolute
    Laplacian is at least ``min_texture``. Its alpha is the component, feathered by one pixel.

    Args:
      images: the pair's images (BGR, the mask's size), e.g. (before, after).
      mask: (H, W) bool change mask.
      source: a label for :attr:`Cutout.source` (``#k`` is appended).
    """
    m = np.asarray(mask, bool)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    grays = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in images]
    out = []
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        if area < min_area or min(w, h) < min_side or w > max_width_frac * m.shape[1]:
            continue
        if w > max_aspect * h:  # a strip of street front, not an object
            continue
        if area < min_fill * w * h:
            continue
        comp = lab[y : y + h, x : x + w] == k
        tex = [_texture(g[y : y + h, x : x + w], comp) for g in grays]
        best = int(np.argmax(tex))
        if tex[best] < min_texture:
            continue
        alpha = cv2.GaussianBlur(comp.astype(np.float32), (3, 3), 0) * comp  # feathered inside
        bgr = images[best][y : y + h, x : x + w].copy()
        out.append(Cutout(bgr, alpha, f"{source}[{best}]#{k}"))
    return out


def cutouts(tsunami: str | Path, pairs: Seq[int] | None = None) -> list[Cutout]:
    """Object cut-outs from a TSUNAMI-layout folder (``t0/``, ``t1/``, ``mask/``, docs/design.md
    §5.4): every pair's :func:`component_cutouts`, in pair order.

    Raises:
      DatasetError: the folder lacks the layout, or no component qualifies.
    """
    root = Path(tsunami)
    masks = sorted((root / "mask").glob("*.png")) if (root / "mask").is_dir() else []
    if not masks:
        raise DatasetError(f"{root}: no mask/*.png (expected TSUNAMI's t0/, t1/, mask/ layout)")
    chosen = masks if pairs is None else [masks[i] for i in pairs if 0 <= i < len(masks)]
    out: list[Cutout] = []
    for mp in chosen:
        stem = mp.stem
        ims = []
        for side in ("t0", "t1"):
            cands = [p for p in (root / side).glob(f"{stem}.*") if p.suffix.lower() != ".txt"]
            img = cv2.imread(str(cands[0])) if cands else None
            if img is None:
                raise DatasetError(f"{root / side}: no readable image {stem}.* for mask {mp}")
            ims.append(img)
        m = cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE)
        if m is None or m.shape != ims[0].shape[:2]:
            raise DatasetError(f"{mp}: unreadable, or not the size of its pair's images")
        out += component_cutouts(ims, m > 127, f"{root.name}/{stem}")
    if not out:
        raise DatasetError(f"{root}: no change-mask component looks like an object to paste")
    return out


# --------------------------------------------------------------------------- pasting


class Paste(NamedTuple):
    """One planned paste: which cut-out, its foot's centre and its height, in frame pixels."""

    cutout: int
    cx: float
    foot: float
    height: int
    flip: bool


def plan_frame(
    i: int, shape: tuple[int, int], pieces: Seq[Cutout], cfg: PasteConfig
) -> list[Paste]:
    """The pastes of revisit frame ``i`` (empty for about ``1 - share`` of the frames).

    A paste stands on the ground half of the frame (its foot row drawn in ``cfg.foot``); the
    lower its foot, the nearer and so the taller it is:
    ``height = near_height * (foot - horizon) / (1 - horizon)`` in fractions of the frame's
    height, times a factor drawn in ``[1 - jitter, 1 + jitter]``, and at most ``max_upscale``
    times the cut-out's own height.

    Drawn from ``default_rng([cfg.seed, i])``: a frame's pastes depend on nothing but its
    index, the frame size, the cut-outs and ``cfg`` (not on which frames were converted).
    """
    h, w = shape
    rng = np.random.default_rng([cfg.seed, int(i)])
    if rng.random() >= cfg.share:
        return []
    out = []
    for _ in range(int(rng.integers(1, cfg.max_objects + 1))):
        k = int(rng.integers(len(pieces)))
        foot = float(rng.uniform(*cfg.foot))
        scale = (foot - cfg.horizon) / (1.0 - cfg.horizon) * cfg.near_height
        scale *= float(rng.uniform(1.0 - cfg.jitter, 1.0 + cfg.jitter))
        ch, cw = pieces[k].alpha.shape
        height = int(round(min(scale * h, cfg.max_upscale * ch)))
        width = cw * height / ch
        cx = float(rng.uniform(width / 2, max(width / 2 + 1, w - width / 2)))
        out.append(Paste(k, cx, foot * h, max(height, 8), bool(rng.random() < 0.5)))
    return out


def paste(img: np.ndarray, piece: Cutout, p: Paste) -> tuple[np.ndarray, np.ndarray]:
    """Composites ``piece`` into ``img`` at ``p`` -> (new image, (H, W) bool pasted pixels).

    The cut-out is resized to ``p.height`` (aspect kept), mirrored when ``p.flip``, its
    brightness scaled to the ground behind it (gain clipped to [0.6, 1.6]) and alpha-blended;
    the change mask is where the resized alpha exceeds 0.5, clipped to the frame.
    """
    h, w = img.shape[:2]
    ch, cw = piece.alpha.shape
    ph = int(p.height)
    pw = max(1, int(round(cw * ph / ch)))
    interp = cv2.INTER_AREA if ph < ch else cv2.INTER_LINEAR
    bgr = cv2.resize(piece.bgr, (pw, ph), interpolation=interp).astype(np.float32)
    alpha = np.clip(cv2.resize(piece.alpha, (pw, ph), interpolation=interp), 0.0, 1.0)
    if p.flip:
        bgr, alpha = bgr[:, ::-1], alpha[:, ::-1]
    x0 = int(round(p.cx - pw / 2))
    y0 = int(round(p.foot)) - ph
    # the part inside the frame
    ax0, ay0, ax1, ay1 = max(0, x0), max(0, y0), min(w, x0 + pw), min(h, y0 + ph)
    out = img.copy()
    mask = np.zeros((h, w), bool)
    if ax1 <= ax0 or ay1 <= ay0:
        return out, mask
    sub = (slice(ay0 - y0, ay1 - y0), slice(ax0 - x0, ax1 - x0))
    a = alpha[sub][..., None]  # (h', w', 1)
    fg = bgr[sub]
    bg = out[ay0:ay1, ax0:ax1].astype(np.float32)
    inside = a[..., 0] > 0.5
    if inside.any():
        gain = float(np.clip(bg.mean() / max(fg[inside].mean(), 1.0), 0.6, 1.6))
        fg = fg * gain
    out[ay0:ay1, ax0:ax1] = np.clip(a * fg + (1.0 - a) * bg + 0.5, 0, 255).astype(np.uint8)
    mask[ay0:ay1, ax0:ax1] = inside
    return out, mask


def _box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


# --------------------------------------------------------------------------- conversion


def _traversal(folder: Path) -> list[str]:
    if not folder.is_dir():
        raise DatasetError(f"traversal {folder} does not exist or is not a directory")
    names = list_images(folder)
    if not names:
        raise DatasetError(f"traversal {folder}: no images")
    return names


def convert_walk(
    map_dir: str | Path,
    revisit_dir: str | Path,
    pieces: Seq[Cutout],
    out: str | Path,
    *,
    frames: range | None = None,
    cfg: PasteConfig = PasteConfig(),
) -> Path:
    """Writes two traversals of one route as a folder dataset with objects pasted into the
    revisit: the map is ``map_dir``, the queries ``revisit_dir``, frame ``i`` of one at the place
    of frame ``i`` of the other (both listed in natural order). There are no poses: both frames
    ``i`` are placed at ``x = i * cfg.step_m``, ``y = 0``. Layout::

        OUT/sequence.csv        image,t,x,y,split  map frames first, then the queries; t = the
                                row's index (0, 1, ...)
        OUT/changes.csv         image,x0,y0,x1,y1,kind (kind = added; one row per paste)
        OUT/images/map/<name>   the map traversal's frames, copied byte for byte
        OUT/images/query/<name> the revisit's frames, all re-encoded alike as .jpg
                                (JPEG quality ``cfg.quality``, 95 by default)
        OUT/masks/images/query/<name>.png  the change mask of each pasted frame (255 = pasted)
        OUT/gardens.json        the settings and every paste (cut-out, place, size)

    Args:
      map_dir, revisit_dir: folders of frames (the same count; frame i ~ frame i).
      pieces: the objects to paste (:func:`cutouts`).
      out: the folder to write (replaced atomically when it exists).
      frames: which frame indices to convert (default: all), e.g. ``range(0, 100)``.
      cfg: how to paste.

    Raises:
      DatasetError: a missing or empty traversal, different frame counts, an unreadable frame,
        a frame range outside the traversals, or no cut-outs.
    """
    map_dir, revisit_dir, out = Path(map_dir), Path(revisit_dir), Path(out)
    a, b = _traversal(map_dir), _traversal(revisit_dir)
    if len(a) != len(b):
        raise DatasetError(
            f"traversals {map_dir} ({len(a)} frames) and {revisit_dir} ({len(b)} frames) differ "
            "in length: frame i of one must show the place of frame i of the other"
        )
    if not pieces:
        raise DatasetError("convert_walk: no cut-outs to paste")
    frames = range(len(a)) if frames is None else frames
    if len(frames) == 0 or min(frames) < 0 or max(frames) >= len(a):
        raise DatasetError(f"frames {frames}: outside the traversals' 0..{len(a) - 1}")
    with atomic_dir(out, replace=True) as tmp:
        images, t, xy, split, log = [], [], [], [], []
        box_frame, boxes = [], []
        masks: list[str | None] = []
        for j, i in enumerate(frames):  # the map
            name = f"images/map/{a[i]}"
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(map_dir / a[i], tmp / name)
            images.append(name)
            t.append(float(j))
            xy.append((i * cfg.step_m, 0.0))
            split.append("map")
            masks.append(None)
        for j, i in enumerate(frames):  # the revisit, pasted
            name = f"images/query/{Path(b[i]).with_suffix('.jpg').as_posix()}"
            img = cv2.imread(str(revisit_dir / b[i]))
            if img is None:
                raise DatasetError(f"revisit frame {revisit_dir / b[i]} is unreadable")
            plan = plan_frame(i, img.shape[:2], pieces, cfg)
            union = np.zeros(img.shape[:2], bool)
            for p in plan:
                img, m = paste(img, pieces[p.cutout], p)
                union |= m
                box = _box(m)
                if box is not None:
                    box_frame.append(len(images))
                    boxes.append(box)
                log.append({"frame": i, "image": name, "cutout": pieces[p.cutout].source,
                            "cx": p.cx, "foot": p.foot, "height": p.height, "flip": p.flip,
                            "box": box})  # fmt: skip
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(tmp / name), img, [cv2.IMWRITE_JPEG_QUALITY, cfg.quality]):
                raise DatasetError(f"could not write {tmp / name}")
            if union.any():
                mp = tmp / mask_name(name)
                mp.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(mp), union.astype(np.uint8) * 255)
                masks.append(mask_name(name))
            else:
                masks.append(None)
            images.append(name)
            t.append(float(len(frames) + j))
            xy.append((i * cfg.step_m, 0.0))
            split.append("query")
        seq = Sequence(
            root=tmp, images=tuple(images), t=np.asarray(t), xy=np.asarray(xy, np.float64),
            split=np.asarray(split), box_frame=np.asarray(box_frame, np.int64),
            boxes=np.asarray(boxes, np.float32).reshape(-1, 4), masks=tuple(masks),
            box_kind=("added",) * len(boxes),
        )  # fmt: skip
        write_folder(seq)
        write_json(tmp / "gardens.json", {
            "map": str(map_dir), "revisit": str(revisit_dir),
            "frames": [frames.start, frames.stop], "paste": dataclasses.asdict(cfg),
            "n_cutouts": len(pieces), "pastes": log,
        }, indent=1)  # fmt: skip
    return out


def read_log(out: str | Path) -> dict:
    """The ``gardens.json`` a conversion wrote (settings and pastes)."""
    return json.loads((Path(out) / "gardens.json").read_text())
