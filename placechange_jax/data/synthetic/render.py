"""The synthetic city's renderer: textures, the pinhole camera and the painter's-order drawing.

Every textured planar quad is clipped against the near plane and the image borders in texture
space, then drawn with one ``cv2.warpPerspective`` into the bounding box of its projection
(mipmapped textures), in painter's order (ground, outer facades, objects hidden behind the inner
block, inner facades, the other objects far to near). A per-pixel id image (``LABEL_SKY`` ...
``OBJECT_ID0 + k``) is drawn alongside; the change boxes come from it, so they are exact,
clipped and occlusion-aware.
"""

from __future__ import annotations

import collections
import functools
import math
from typing import NamedTuple

import cv2
import numpy as np

from placechange_jax.data.synthetic.plan import (
    _FACADE_OFF,
    _FACE_ID,
    _FAR_M,
    _NEAR,
    _PPM,
    _PPM_GROUND,
    _ROAD_HALF,
    _WORDS,
    LABEL_FACADE,
    LABEL_GROUND,
    LABEL_OBJECT,
    LABEL_VEGETATION,
    OBJECT_ID0,
    Building,
    CityPlan,
    CitySize,
    Placement,
    Quad,
    _far_ground,
    plan_city,
)

# --------------------------------------------------------------------------- textures


def _noise(rng: np.random.Generator, h: int, w: int, scale: float) -> np.ndarray:
    """Smooth noise in [-1, 1]-ish at feature size ``scale`` texels -> (h, w) float32."""
    sh, sw = max(2, int(h / scale) + 2), max(2, int(w / scale) + 2)
    small = rng.standard_normal((sh, sw)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _clip8(a: np.ndarray) -> np.ndarray:
    return np.clip(a, 0, 255).astype(np.uint8)


def _text(img, text, x0, y0, x1, y1, color, rng, thick=None):
    """Fits ``text`` into the box (x0, y0)-(x1, y1) with cv2.putText."""
    font = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX][
        int(rng.integers(3))
    ]
    bw, bh = max(1, x1 - x0), max(1, y1 - y0)
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
    sc = min(0.9 * bw / max(tw, 1), 0.75 * bh / max(th, 1))
    if sc <= 0.05:
        return
    thick = thick or max(1, int(round(sc * 2)))
    (tw, th), _ = cv2.getTextSize(text, font, sc, thick)
    org = (int(x0 + (bw - tw) / 2), int(y0 + (bh + th) / 2))
    cv2.putText(img, text, org, font, sc, color, thick, cv2.LINE_AA)


def _rand_color(rng, lo=30, hi=230) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, 3))


def _window(img, rng, x0, y0, x1, y1, frame_col, style):
    """A window with frame, glass with reflection and mullions."""
    cv2.rectangle(img, (x0 - 3, y0 - 3), (x1 + 3, y1 + 3), frame_col, -1)
    gh, gw = y1 - y0, x1 - x0
    if gh < 4 or gw < 4:
        return
    base = np.array(rng.integers(25, 90, 3), np.float32)
    yy, xx = np.mgrid[0:gh, 0:gw].astype(np.float32)
    refl = np.clip(1.0 - np.abs((xx + yy * float(rng.uniform(0.4, 1.2))) / max(gw, 1)
                                - float(rng.uniform(0.2, 1.0))) * 3.0, 0, 1)  # fmt: skip
    glass = base[None, None] + refl[..., None] * float(rng.uniform(60, 140)) + yy[..., None] * 0.4
    img[y0:y1, x0:x1] = _clip8(glass)
    if style == 1:  # curtain
        cw = int(gw * rng.uniform(0.2, 0.45))
        img[y0:y1, x0 : x0 + cw] = _rand_color(rng, 120, 240)
    elif style == 2:  # blinds
        for y in range(y0, y0 + int(gh * rng.uniform(0.3, 0.9)), 4):
            cv2.line(img, (x0, y), (x1 - 1, y), (200, 200, 190), 1)
    th = max(2, gw // 12)
    cv2.rectangle(
        img, ((x0 + x1) // 2 - th // 2, y0), ((x0 + x1) // 2 + th // 2, y1), frame_col, -1
    )
    ym = y0 + int(gh * 0.35)
    cv2.rectangle(img, (x0, ym - th // 2), (x1, ym + th // 2), frame_col, -1)
    cv2.rectangle(img, (x0 - 5, y1 + 3), (x1 + 5, y1 + 7), (205, 210, 215), -1)  # sill


def _facade(seed: int, key: int, w: int, h: int) -> np.ndarray:
    """A building facade (h, w, 3) BGR: wall material, floors of windows, shop front, signs."""
    rng = np.random.default_rng([seed, 11, key])
    style = int(rng.integers(3))
    wall = np.array(_rand_color(rng, 60, 220), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    if style == 0:  # bricks with mortar and per-brick colour noise
        bh_, bw_ = int(rng.integers(4, 6)), int(rng.integers(11, 16))
        row = yy // bh_
        col = (xx + (row % 2) * (bw_ // 2)) // bw_
        bid = (row * 1009 + col) % 4096
        tint = np.random.default_rng([seed, 12, key]).normal(0, 18, (4096, 3)).astype(np.float32)
        img = wall[None, None] * 0.85 + tint[bid]
        mortar = ((yy % bh_) == 0) | (((xx + (row % 2) * (bw_ // 2)) % bw_) == 0)
        img[mortar] = (185, 190, 195)
    elif style == 1:  # plaster
        img = wall[None, None] + (_noise(rng, h, w, 6)[..., None] * 10
                                  + rng.normal(0, 5, (h, w, 1)).astype(np.float32))  # fmt: skip
    else:  # panels
        pw, ph = int(rng.integers(40, 80)), int(rng.integers(30, 60))
        img = wall[None, None] + rng.normal(0, 4, (h, w, 1)).astype(np.float32)
        img[(xx % pw < 2) | (yy % ph < 2)] *= 0.6
    img = _clip8(img)
    floor_h = int(rng.uniform(2.8, 3.6) * _PPM)
    win_w = int(rng.uniform(0.8, 1.6) * _PPM)
    win_h = int(rng.uniform(1.2, 1.8) * _PPM)
    pitch = int(rng.uniform(2.2, 3.6) * _PPM)
    frame_col = _rand_color(rng, 150, 250) if rng.random() < 0.7 else _rand_color(rng, 20, 70)
    ncol = max(1, (w - 20) // pitch)
    margin = (w - ncol * pitch) // 2
    ground_h = int(rng.uniform(3.5, 4.5) * _PPM)
    # upper floors
    y_top = h - ground_h
    fl = 0
    while y_top - floor_h * (fl + 1) >= 10:
        yb = y_top - floor_h * fl - int(0.9 * _PPM)
        for c in range(ncol):
            if rng.random() < 0.08:
                continue
            xc = margin + c * pitch + pitch // 2
            _window(img, rng, xc - win_w // 2, yb - win_h, xc + win_w // 2, yb, frame_col,
                    int(rng.integers(3)))  # fmt: skip
        cv2.line(img, (0, y_top - floor_h * fl), (w, y_top - floor_h * fl),
                 tuple(int(c * 0.7) for c in wall), 3)  # fmt: skip
        fl += 1
    cv2.rectangle(img, (0, 0), (w, 10), tuple(int(c * 0.6) for c in wall), -1)  # cornice
    # ground floor: shop fronts, door, signs with text
    x = 10
    while x < w - 60:
        sw_ = int(min(w - 10 - x, rng.uniform(3.0, 7.0) * _PPM))
        kind = rng.random()
        sign_y0 = y_top + 8
        sign_h = int(0.7 * _PPM)
        if kind < 0.6:  # shop: sign + display window + door
            sc = _rand_color(rng)
            cv2.rectangle(img, (x, sign_y0), (x + sw_, sign_y0 + sign_h), sc, -1)
            txt_col = (255, 255, 255) if sum(sc) < 380 else (20, 20, 20)
            word = str(rng.choice(_WORDS)) + (
                "" if rng.random() < 0.5 else f" {rng.integers(1, 99)}"
            )
            _text(img, word, x + 4, sign_y0, x + sw_ - 4, sign_y0 + sign_h, txt_col, rng)
            dw = int(1.0 * _PPM)
            _window(img, rng, x + 6, sign_y0 + sign_h + 10, x + sw_ - dw - 14, h - 12, frame_col, 0)
            cv2.rectangle(img, (x + sw_ - dw - 6, sign_y0 + sign_h + 10), (x + sw_ - 6, h),
                          (40, 50, 60), -1)  # fmt: skip
        else:  # house door with number
            dw, dh = int(1.1 * _PPM), int(2.3 * _PPM)
            dx = x + (sw_ - dw) // 2
            cv2.rectangle(img, (dx - 4, h - dh - 4), (dx + dw + 4, h), frame_col, -1)
            cv2.rectangle(img, (dx, h - dh), (dx + dw, h), _rand_color(rng, 20, 120), -1)
            cv2.circle(img, (dx + dw - 8, h - dh // 2), 3, (200, 200, 80), -1)
            _text(img, str(int(rng.integers(1, 200))), dx, h - dh - 34, dx + dw, h - dh - 6,
                  (240, 240, 240), rng)  # fmt: skip
        x += sw_ + int(rng.integers(8, 30))
    if rng.random() < 0.5:  # drainpipe
        px = int(rng.integers(5, w - 5))
        cv2.line(img, (px, 0), (px, h), (90, 90, 95), 4)
    return img


def _ground(seed: int, street: int, k: int, s0: float, w: int, h: int) -> np.ndarray:
    """Asphalt with lane markings and curbs, paving slabs on the sidewalks -> (h, w, 3)."""
    rng = np.random.default_rng([seed, 13, street, k])
    ppm = _PPM_GROUND
    g = 95 + _noise(rng, h, w, 20) * 8 + _noise(rng, h, w, 3) * 6 + rng.normal(0, 7, (h, w))
    img = np.repeat(g[..., None], 3, 2)
    img[..., 0] += 4
    lat = (np.arange(h) + 0.5) / ppm - _FACADE_OFF  # lateral of each texture row (right +)
    along = s0 + (np.arange(w) + 0.5) / ppm
    # sidewalk slabs
    walk = np.abs(lat) > _ROAD_HALF
    slab = rng.normal(0, 10, (64, 64))
    si = (np.floor(along / 0.6).astype(int) % 64)[None, :]
    sj = (np.floor((lat + 10) / 0.6).astype(int) % 64)[:, None]
    slab_val = 150 + slab[sj, si]
    joint = ((along % 0.6) < 0.04)[None, :] | (((lat + 10) % 0.6) < 0.04)[:, None]
    slab_val = np.where(joint, 110, slab_val) + rng.normal(0, 4, (h, w))
    img[walk] = np.stack([slab_val] * 3, -1)[walk] * np.array([0.95, 1.0, 1.05])
    curb = np.abs(np.abs(lat) - _ROAD_HALF) < 0.12
    img[curb] = (190, 190, 190)
    # markings: dashed centre line (continuous across chunks), edge lines
    dash = ((along % 6.0) < 3.0)[None, :] & (np.abs(lat) < 0.07)[:, None]
    img[dash] = (225, 225, 225)
    edge = (np.abs(np.abs(lat) - (_ROAD_HALF - 1.9)) < 0.06)[:, None] & ((along % 2.0) < 1.6)[None]
    img[edge] = (210, 210, 210)
    out = _clip8(img)
    # a few cracks and patches
    for _ in range(int(rng.integers(1, 4))):
        pts = np.cumsum(rng.normal(0, 6, (8, 2)), 0) + rng.uniform([0, 0], [w, h])
        cv2.polylines(out, [pts.astype(np.int32)], False, (60, 60, 60), 1, cv2.LINE_AA)
    if rng.random() < 0.3:
        c = (int(rng.uniform(20, w - 20)), int(rng.uniform(h * 0.3, h * 0.7)))
        cv2.circle(out, c, 14, (70, 70, 75), -1)
        cv2.circle(out, c, 14, (140, 140, 140), 2)
    return out


def _object_face(seed: int, obj: int, kind: str, face: str, w: int, h: int) -> np.ndarray:
    """The texture of one face of a parked object -> (h, w, 3)."""
    rng = np.random.default_rng([seed, 14, obj])
    body = np.array(_rand_color(rng, 20, 235), np.float32)
    frng = np.random.default_rng([seed, 15, obj, _FACE_ID[face]])
    img = _clip8(body[None, None] + frng.normal(0, 5, (h, w, 1)))
    dark = (35, 35, 40)
    if kind in ("car", "van"):
        if face == "side":
            wy = int(h * (0.08 if kind == "car" else 0.05))
            wb = int(h * 0.45)
            cv2.rectangle(img, (int(w * 0.15), wy), (int(w * 0.85), wb), (60, 55, 50), -1)
            cv2.line(img, (int(w * 0.15), wb - 4), (int(w * 0.5), wy + 2), (140, 140, 140), 2)
            for xf in (0.38, 0.62):
                cv2.line(img, (int(w * xf), wy), (int(w * xf), h - 12), (30, 30, 30), 2)
                cv2.rectangle(
                    img, (int(w * xf) + 6, wb + 8), (int(w * xf) + 16, wb + 11), (200,) * 3, -1
                )
            r = int(h * 0.22)
            for xf in (0.18, 0.82):
                c = (int(w * xf), h - r // 2)
                cv2.circle(img, c, r, (20, 20, 20), -1)
                cv2.circle(img, c, r // 2, (170, 170, 170), -1)
                cv2.circle(img, c, r // 5, (60, 60, 60), -1)
            cv2.line(
                img, (0, int(h * 0.62)), (w, int(h * 0.62)), tuple(int(c * 0.6) for c in body), 2
            )
        elif face in ("front", "back"):
            cv2.rectangle(
                img, (int(w * 0.1), int(h * 0.06)), (int(w * 0.9), int(h * 0.42)), (55, 55, 60), -1
            )
            lc = (40, 40, 220) if face == "back" else (230, 230, 210)
            for x0 in (int(w * 0.05), int(w * 0.78)):
                cv2.rectangle(img, (x0, int(h * 0.5)), (x0 + int(w * 0.17), int(h * 0.62)), lc, -1)
            px0, px1, py0 = int(w * 0.32), int(w * 0.68), int(h * 0.66)
            cv2.rectangle(img, (px0, py0), (px1, py0 + int(h * 0.14)), (245, 245, 245), -1)
            letters = "".join(frng.choice(list("BCDFGHJKLMNPRSTVWXYZ"), 3))
            plate = f"{int(frng.integers(1000, 9999))} {letters}"
            _text(img, plate, px0 + 1, py0, px1 - 1, py0 + int(h * 0.14), (10, 10, 10), frng, 1)
            cv2.rectangle(img, (0, h - int(h * 0.12)), (w, h), dark, -1)
        else:  # top
            cv2.rectangle(
                img, (int(w * 0.2), int(h * 0.1)), (int(w * 0.35), int(h * 0.9)), (60, 60, 65), -1
            )
    elif kind == "bin":
        if face == "top":
            img[:] = tuple(int(c * 0.7) for c in body)
        else:
            for x in range(4, w, 7):
                cv2.line(img, (x, 8), (x, h - 4), tuple(int(c * 0.75) for c in body), 1)
            cv2.rectangle(img, (0, 0), (w, 7), tuple(int(c * 0.5) for c in body), -1)
            _text(img, str(rng.choice(["RECICLA", "ORGANICO", "VIDRIO", "PAPEL"])), 2,
                  int(h * 0.3), w - 2, int(h * 0.5), (250, 250, 250), frng, 1)  # fmt: skip
    elif kind == "board":
        if face in ("front", "back"):
            cv2.rectangle(img, (3, 3), (w - 3, int(h * 0.7)), _rand_color(frng, 150, 255), -1)
            words = [str(frng.choice(_WORDS)), f"{int(frng.integers(2, 9))}0%", "OPEN",
                     f"{int(frng.integers(1, 30))}.{int(frng.integers(10, 99))}"]  # fmt: skip
            for i in range(3):
                y0 = 8 + i * int(h * 0.2)
                _text(img, words[i], 6, y0, w - 6, y0 + int(h * 0.18),
                      _rand_color(frng, 0, 120), frng)  # fmt: skip
            cv2.rectangle(img, (0, int(h * 0.7)), (w, h), (50, 50, 50), -1)
            cv2.rectangle(
                img, (int(w * 0.45), int(h * 0.7)), (int(w * 0.55), h), (140, 140, 140), -1
            )
    elif kind == "trunk":
        bark = 70 + _noise(frng, h, w, 2)[..., None] * 15
        img = _clip8(bark * np.array([0.6, 0.8, 1.0]))
    return img


def _leaves(rng: np.random.Generator, w: int, h: int, crown: bool) -> np.ndarray:
    """Fresh random leaves (new every frame) -> (h, w, 4) BGRA with holes in the alpha."""
    blobs = _noise(rng, h, w, 3.0)
    shade = _noise(rng, h, w, 9.0)
    g = 95 + 35 * shade + 30 * blobs
    img = np.stack([g * 0.35, g, g * 0.45], -1)
    leaf = blobs > (-0.1 if crown else -0.6)
    np.multiply(img, 0.35, out=img, where=~leaf[..., None])  # in place, no gathered copy
    if crown:
        shape = np.zeros((h, w), np.uint8)
        cv2.ellipse(shape, (w // 2, h // 2), (w // 2 - 1, h // 2 - 1), 0, 0, 360, 255, -1)
        alpha = np.where(leaf | (blobs > -0.5), shape, 0)
    else:
        alpha = np.full((h, w), 255, np.uint8)
    return np.dstack([_clip8(img), alpha.astype(np.uint8)])


class _TextureCache:
    """LRU of mipmap pyramids of the static textures of one process."""

    def __init__(self, maxsize: int = 400):
        self.maxsize = maxsize
        self.items: collections.OrderedDict = collections.OrderedDict()

    def get(self, key, make):
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        pyr = _pyramid(make())
        self.items[key] = pyr
        if len(self.items) > self.maxsize:
            self.items.popitem(last=False)
        return pyr


_CACHE = _TextureCache()


def _pyramid(img: np.ndarray) -> list[np.ndarray]:
    pyr = [img]
    while min(pyr[-1].shape[:2]) > 16 and len(pyr) < 7:
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def _facade_far(seed: int, key: int, w: int, h: int) -> np.ndarray:
    """A cheap low-detail stand-in of :func:`_facade` (same wall colour) for far buildings."""
    rng = np.random.default_rng([seed, 11, key])
    rng.integers(3)
    wall = _rand_color(rng, 60, 220)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = wall
    img[(np.arange(h) % 4 < 2)[:, None] & (np.arange(w) % 4 < 2)[None, :]] = (70, 60, 50)
    img[-max(1, h // 5) :] = tuple(int(c * 0.6) for c in wall)
    return img


def _static_texture(seed: int, key: tuple, size: tuple[int, int]) -> list[np.ndarray]:
    w, h = size

    def make():
        if key[0] == "ground_far":
            return np.full((h, w, 3), 95, np.uint8)
        if key[0] == "facade_far":
            return _facade_far(seed, key[1], w, h)
        if key[0] == "facade":
            return _facade(seed, key[1], w, h)
        if key[0] == "ground":
            return _ground(seed, key[1], key[2], key[3], w, h)
        return _object_face(seed, key[1], key[2], key[3], w, h)

    return _CACHE.get((seed, key, size), make)


def _lazy(seed: int, key: tuple, size: tuple[int, int]):
    return functools.partial(_static_texture, seed, key, size)


# --------------------------------------------------------------------------- rendering


class Camera(NamedTuple):
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) world -> camera (x right, y down, z forward)
    C: np.ndarray  # (3,) centre in the world
    width: int
    height: int


def _camera(plan: CityPlan, i: int) -> Camera:
    prm = plan.params
    f = prm.width / 2 / math.tan(math.radians(prm.hfov_deg) / 2)
    K = np.array([[f, 0, prm.width / 2], [0, f, prm.height / 2], [0, 0, 1.0]])
    th, ph = float(plan.yaw[i]), float(plan.pitch[i])
    fwd = np.array([math.cos(th) * math.cos(ph), math.sin(th) * math.cos(ph), math.sin(ph)])
    right = np.array([math.sin(th), -math.cos(th), 0.0])
    down = np.cross(fwd, right)
    C = np.array([plan.xy[i, 0], plan.xy[i, 1], plan.cam_z[i]])
    return Camera(K, np.stack([right, down, fwd]), C, prm.width, prm.height)


def _clip_poly(poly: list, a: float, bu: float, bv: float) -> list:
    """Sutherland-Hodgman: the part of ``poly`` (texel coords) where ``a + bu i + bv j >= 0``."""
    out = []
    n = len(poly)
    for k in range(n):
        p, q = poly[k], poly[(k + 1) % n]
        fp = a + bu * p[0] + bv * p[1]
        fq = a + bu * q[0] + bv * q[1]
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            tt = fp / (fp - fq)
            out.append((p[0] + tt * (q[0] - p[0]), p[1] + tt * (q[1] - p[1])))
    return out


def _draw_quad(
    img: np.ndarray, ids: np.ndarray, cam: Camera, q: Quad, pyr, label: int,
    gain: float = 1.0,
) -> bool:  # fmt: skip
    """Draws one textured quad (clipped to the near plane and the image) -> drawn at all.

    ``pyr`` is the texture's mipmap pyramid, or a function making it (called only when needed).
    """
    if q.normal is not None and (cam.C - q.origin) @ q.normal <= 0:
        return False  # back face
    a = cam.R @ (q.origin - cam.C)  # camera coords of texel (0, 0)
    bu, bv = cam.R @ q.u, cam.R @ q.v  # per texel steps
    f, cx, cy = cam.K[0, 0], cam.K[0, 2], cam.K[1, 2]
    m = 2.0
    # half spaces n . P >= 0 in camera coords: near plane and the four image borders
    planes = (
        (np.array([0.0, 0.0, 1.0]), -_NEAR),
        (np.array([f, 0.0, cx + m]), 0.0),
        (np.array([-f, 0.0, cam.width + m - cx]), 0.0),
        (np.array([0.0, f, cy + m]), 0.0),
        (np.array([0.0, -f, cam.height + m - cy]), 0.0),
    )
    tw, th = q.size
    poly = [(0.0, 0.0), (float(tw), 0.0), (float(tw), float(th)), (0.0, float(th))]
    for n, c0 in planes:
        poly = _clip_poly(poly, float(n @ a + c0), float(n @ bu), float(n @ bv))
        if len(poly) < 3:
            return False
    H = cam.K @ np.stack([bu, bv, a], 1)  # texel (i, j, 1) -> image (homogeneous)
    P = np.array(poly)
    ph = np.hstack([P, np.ones((len(P), 1))]) @ H.T
    pts = ph[:, :2] / ph[:, 2:3]
    x0, y0 = np.floor(pts.min(0)).astype(int)
    x1, y1 = np.ceil(pts.max(0)).astype(int)
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1 + 1, cam.width), min(y1 + 1, cam.height)
    if x1 - x0 < 1 or y1 - y0 < 1:
        return False
    if callable(pyr):  # textures are made only for quads that are in view
        pyr = pyr()

    # mipmap level: texels per pixel from the areas of the clipped polygon
    def area(p):
        prev = np.concatenate([p[-1:], p[:-1]])  # each vertex's predecessor (np.roll by 1)
        return 0.5 * abs(float(np.dot(p[:, 0], prev[:, 1]) - np.dot(p[:, 1], prev[:, 0])))

    ratio = area(P) / max(area(pts), 1e-6)
    level = int(np.clip(np.floor(0.5 * math.log2(max(ratio, 1e-12))), 0, len(pyr) - 1))
    tex = pyr[level]
    sc = tw / tex.shape[1], th / tex.shape[0]
    T = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
    S = np.array([[sc[0], 0, 0.5 * sc[0] - 0.5], [0, sc[1], 0.5 * sc[1] - 0.5], [0, 0, 1.0]])
    Hl = T @ H @ S
    size = (int(x1 - x0), int(y1 - y0))
    warped = cv2.warpPerspective(
        tex, Hl, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    mask = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillConvexPoly(mask, np.round((pts - [x0, y0]) * 16).astype(np.int32), 255, cv2.LINE_8, 4)
    if warped.shape[2] == 4:
        mask &= np.where(warped[..., 3] > 127, 255, 0).astype(np.uint8)
        warped = warped[..., :3]
    if gain != 1.0:
        warped = cv2.convertScaleAbs(warped, alpha=gain)
    sel = mask > 0
    if not sel.any():
        return False
    # in place through the mask (boolean indexing would gather and scatter copies)
    np.copyto(img[y0:y1, x0:x1], warped, where=sel[..., None])
    np.copyto(ids[y0:y1, x0:x1], label, where=sel)
    return True


def _seg_dist(c: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> float:
    d = p1 - p0
    t = float(np.clip((c - p0) @ d / max(d @ d, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(c - (p0 + t * d)))


def _facade_quad(b: Building, far: bool = False) -> Quad:
    """The facade of a building; ``far``: the low-detail texture at 1/8 resolution."""
    w_m = float(np.linalg.norm(b.p1 - b.p0))
    ppm = _PPM / 8 if far else _PPM
    tw, th = int(round(w_m * ppm)), int(round(b.height * ppm))
    d = (b.p1 - b.p0) / w_m
    return Quad(
        np.array([b.p0[0], b.p0[1], b.height]),
        np.array([d[0], d[1], 0.0]) * (w_m / tw),
        np.array([0.0, 0.0, -b.height / th]),
        (tw, th),
        ("facade_far" if far else "facade", b.key),
        LABEL_FACADE,
        np.array([b.normal[0], b.normal[1], 0.0]),
    )


def _box_faces(p: Placement) -> list[tuple[Quad, str]]:
    """The 4 sides and the top of an object's box as quads, with their face names."""
    L, W, H = p.dims
    e1 = np.array([math.cos(p.yaw), math.sin(p.yaw), 0.0])
    e2 = np.array([-math.sin(p.yaw), math.cos(p.yaw), 0.0])
    c = np.array([p.xy[0], p.xy[1], 0.0])
    z = np.array([0.0, 0.0, 1.0])
    faces = []
    for n, half, width, name in ((e1, L / 2, W, "front"), (-e1, L / 2, W, "back"),
                                 (e2, W / 2, L, "side"), (-e2, W / 2, L, "side")):  # fmt: skip
        r = np.array([-n[1], n[0], 0.0])  # right as seen from in front
        o = c + n * half - r * width / 2 + z * H
        tw, th = max(2, int(round(width * _PPM))), max(2, int(round(H * _PPM)))
        faces.append((Quad(o, r * width / tw, -z * H / th, (tw, th), None, 0, n), name))
    tw, th = max(2, int(round(L * _PPM))), max(2, int(round(W * _PPM)))
    o = c - e1 * L / 2 + e2 * W / 2 + z * H
    faces.append((Quad(o, e1 * L / tw, -e2 * W / th, (tw, th), None, 0, z), "top"))
    return faces


def _sky(prm: CitySize, light: tuple[float, float, float]) -> np.ndarray:
    rows = np.linspace(0, 1, prm.height)[:, None]
    top, bottom = np.array([200, 150, 90.0]), np.array([245, 230, 215.0])
    col = top * (1 - rows) + bottom * rows
    return np.repeat(_clip8(col)[:, None, :], prm.width, 1)


def _shade(normal: np.ndarray | None, sun: float) -> float:
    if normal is None or abs(normal[2]) > 0.5:
        return 1.0
    return 0.72 + 0.28 * max(0.0, math.cos(math.atan2(normal[1], normal[0]) - sun))


def _hidden_by_block(plan: CityPlan, cam: Camera, pts: np.ndarray) -> bool:
    """Whether the sight line to any of ``pts`` (k, 2) crosses the inner block (slab test)."""
    lo = np.array([_FACADE_OFF, _FACADE_OFF]) + 0.05
    hi = np.array([plan.params.loop_w, plan.params.loop_h]) - _FACADE_OFF - 0.05
    c = cam.C[:2]
    for p in pts:
        d = p - c
        t0, t1 = 0.0, 1.0
        for k in range(2):
            if abs(d[k]) < 1e-12:
                if not lo[k] <= c[k] <= hi[k]:
                    t0, t1 = 1.0, 0.0
                continue
            ta, tb = (lo[k] - c[k]) / d[k], (hi[k] - c[k]) / d[k]
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 < t1:
            return True
    return False


def _in_range(cam: Camera, xy: np.ndarray, max_d: float) -> bool:
    d = xy - cam.C[:2]
    dist = float(np.hypot(*d))
    return dist < max_d and (dist < 8.0 or d @ cam.R[2, :2] > -2.0)


def _draw_placement(img, ids, cam, plan, i, k, p, gain_of) -> None:
    seed = plan.seed
    oid = OBJECT_ID0 + k
    if p.kind == "tree":
        d = np.array([math.cos(p.yaw), math.sin(p.yaw), 0.0])
        n = np.array([-d[1], d[0], 0.0])
        base = np.array([p.xy[0], p.xy[1], 0.0])
        tw, th = 12, int(3.2 * _PPM)
        trunk_pyr = _lazy(seed, ("obj", p.obj, "trunk", "side"), (tw, th))
        for ax in (d, n):
            o = base - ax * 0.15 + np.array([0, 0, 3.2])
            _draw_quad(img, ids, cam, Quad(o, ax * 0.3 / tw, np.array([0, 0, -3.2 / th]), (tw, th),
                                           None, 0, None), trunk_pyr, LABEL_OBJECT)  # fmt: skip
        ppm = float(np.clip(cam.K[0, 0] / 6.0, 10.0, _PPM))  # leaves: no finer than needed
        for j, (ax, width) in enumerate(((d, 4.2), (n, 2.6))):
            rng = np.random.default_rng([seed, 31, i, k, j])
            cw, ch = int(width * ppm), int(3.8 * ppm)
            pyr = functools.partial(lambda r, a, b: _pyramid(_leaves(r, a, b, True)), rng, cw, ch)
            o = base - ax * width / 2 + np.array([0, 0, 6.2])
            q = Quad(o, ax * width / cw, np.array([0, 0, -3.8 / ch]), (cw, ch), None, 0, None)
            _draw_quad(img, ids, cam, q, pyr, LABEL_VEGETATION)
        return
    for q, face in _box_faces(p):
        if p.kind == "hedge":
            if face == "back":
                continue
            rng = np.random.default_rng([seed, 32, i, k, _FACE_ID[face]])
            sc = float(np.clip(cam.K[0, 0] / 6.0, 10.0, _PPM)) / _PPM
            lw, lh = max(2, int(q.size[0] * sc)), max(2, int(q.size[1] * sc))
            q = q._replace(u=q.u * (q.size[0] / lw), v=q.v * (q.size[1] / lh), size=(lw, lh))
            pyr = functools.partial(lambda r, a, b: _pyramid(_leaves(r, a, b, False)), rng, lw, lh)
            _draw_quad(img, ids, cam, q, pyr, LABEL_VEGETATION, gain_of(q.normal))
            continue
        pyr = _lazy(seed, ("obj", p.obj, p.kind, face), q.size)
        _draw_quad(img, ids, cam, q, pyr, oid, gain_of(q.normal))


def render_frame(
    plan: CityPlan,
    i: int,
    *,
    hide_changed: bool = False,
    extra: tuple[Placement, ...] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """Renders frame ``i`` -> (image (H, W, 3) uint8 BGR, ids (H, W) int32).

    ``ids`` holds the class (:data:`LABEL_SKY`, ``LABEL_GROUND``, ``LABEL_FACADE``,
    ``LABEL_VEGETATION``, ``LABEL_OBJECT`` for tree trunks) or ``OBJECT_ID0 + k`` for the
    k-th placement of the frame's lap (``plan.placements[lap][k]``) of each pixel.
    ``hide_changed`` leaves out the lap-2 objects that are changes (for tests). ``extra``
    placements are drawn as if present, numbered after the lap's own (``k = len(lap) + j``):
    :func:`frame_truth` draws the objects that left their spot to see where they would show.
    """
    prm = plan.params
    lap = int(plan.lap[i])
    gain, gamma, sun = plan.light[lap]
    cam = _camera(plan, i)
    img = _sky(prm, plan.light[lap]).copy()
    ids = np.zeros((prm.height, prm.width), np.int32)

    def gain_of(normal):
        return _shade(normal, sun)

    for q in _far_ground(prm.loop_w, prm.loop_h):
        _draw_quad(img, ids, cam, q, _lazy(plan.seed, q.tex, q.size), LABEL_GROUND)
    for q in plan.ground:
        mid = q.origin[:2] + (q.u[:2] * q.size[0] + q.v[:2] * q.size[1]) / 2
        if _in_range(cam, mid, _FAR_M):
            _draw_quad(img, ids, cam, q, _lazy(plan.seed, q.tex, q.size), LABEL_GROUND)
    fac = [(b, _facade_quad(b, _seg_dist(cam.C[:2], b.p0, b.p1) > _FAR_M)) for b in plan.buildings]
    for b, q in fac:
        if not b.inner:
            pyr = _lazy(plan.seed, q.tex, q.size)
            _draw_quad(img, ids, cam, q, pyr, LABEL_FACADE, gain_of(q.normal))
    items = []
    for k, p in enumerate(tuple(plan.placements[lap]) + tuple(extra)):
        if hide_changed and p.changed:
            continue
        if not _in_range(cam, p.xy, 70.0):
            continue
        hl, hw = (2.1, 0.3) if p.kind == "tree" else (p.dims[0] / 2, p.dims[1] / 2)
        e1, e2 = (
            np.array([math.cos(p.yaw), math.sin(p.yaw)]),
            np.array([-math.sin(p.yaw), math.cos(p.yaw)]),
        )
        corners = p.xy + np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]) @ np.stack(
            [e1 * hl, e2 * hw]
        )
        dist = float(np.hypot(*(p.xy - cam.C[:2])))
        items.append((_hidden_by_block(plan, cam, corners), -dist, k, p))
    items.sort(key=lambda it: (not it[0], it[1], it[2]))  # hidden first, then far to near
    for hidden, _, k, p in items:
        if hidden:
            _draw_placement(img, ids, cam, plan, i, k, p, gain_of)
    for b, q in fac:
        if b.inner:
            pyr = _lazy(plan.seed, q.tex, q.size)
            _draw_quad(img, ids, cam, q, pyr, LABEL_FACADE, gain_of(q.normal))
    for hidden, _, k, p in items:
        if not hidden:
            _draw_placement(img, ids, cam, plan, i, k, p, gain_of)
    # lighting of the lap and sensor noise
    lut = _clip8(255.0 * gain * (np.arange(256) / 255.0) ** gamma)
    img = cv2.LUT(img, lut)
    noise = np.random.default_rng([plan.seed, 41, i]).normal(0, 1.5, img.shape)
    return _clip8(img + noise), ids


def _visible_box(plan: CityPlan, ids: np.ndarray, oid: int) -> np.ndarray | None:
    """(4,) float32 box of the pixels drawn with id ``oid``, or None (none, or too small)."""
    ys, xs = np.nonzero(ids == oid)
    if len(xs) == 0:
        return None
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    if min(x1 - x0, y1 - y0) < plan.params.min_box_px:
        return None
    return np.array((x0, y0, x1, y1), np.float32)


def _changed_boxes(plan: CityPlan, i: int, ids: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """``(k, box)`` of every visible changed placement of frame ``i``'s lap, in order of k."""
    lap = int(plan.lap[i])
    out = []
    for k, p in enumerate(plan.placements[lap]):
        if not p.changed:
            continue
        box = _visible_box(plan, ids, OBJECT_ID0 + k)
        if box is not None:
            out.append((k, box))
    return out


def change_boxes(plan: CityPlan, i: int, ids: np.ndarray) -> np.ndarray:
    """(k, 4) float32 boxes x0, y0, x1, y1 of the visible changed objects of frame ``i``."""
    return np.array([b for _, b in _changed_boxes(plan, i, ids)], np.float32).reshape(-1, 4)


class FrameTruth(NamedTuple):
    """What is known about one frame beyond its change boxes (:func:`frame_truth`).

    Attributes:
      boxes: (k, 4) float32, :func:`change_boxes` of the frame.
      kinds: (k,) ``added`` (an object not in lap 1) or ``moved`` (one that stood elsewhere).
      moved_from: (k, 4) float32 where a moved object stood in lap 1, seen from this frame's
        camera (its visible part; NaN where out of view or for an added one).
      removed: (r, 4) float32 where the lap-1 objects absent from lap 2 would be seen.
      nuisance: (H, W) bool the leaves of trees and hedges, redrawn every frame.
    """

    boxes: np.ndarray
    kinds: tuple[str, ...]
    moved_from: np.ndarray
    removed: np.ndarray
    nuisance: np.ndarray


def _departed(plan: CityPlan) -> tuple[tuple[Placement, ...], frozenset[int]]:
    """The lap-1 placements of objects that left their spot (removed or moved), and the ids
    of the objects present in lap 2."""
    if len(plan.placements) < 2:
        return (), frozenset()
    lap1, lap2 = plan.placements
    now = frozenset(p.obj for p in lap2)
    moved = {p.obj for p in lap2 if p.changed}
    return tuple(p for p in lap1 if p.obj not in now or p.obj in moved), now


def frame_truth(plan: CityPlan, i: int, ids: np.ndarray) -> FrameTruth:
    """Kinds, old positions, removed objects and nuisances of frame ``i`` (ids from
    :func:`render_frame`). Lap-2 frames with a departed object in range are drawn a second time
    with those objects put back (``extra``), so their boxes are exact and occlusion-aware."""
    changed = _changed_boxes(plan, i, ids)
    boxes = np.array([b for _, b in changed], np.float32).reshape(-1, 4)
    lap = int(plan.lap[i])
    departed, now = _departed(plan) if lap == 1 else ((), frozenset())
    lap1_objs = {p.obj for p in plan.placements[0]}
    kinds = tuple(
        "moved" if plan.placements[lap][k].obj in lap1_objs else "added" for k, _ in changed
    )
    ghost: dict[int, np.ndarray] = {}  # obj -> its lap-1 box in this frame
    cam = _camera(plan, i)
    if any(_in_range(cam, p.xy, 70.0) for p in departed):
        _, ids2 = render_frame(plan, i, extra=departed)
        k0 = OBJECT_ID0 + len(plan.placements[lap])
        for j, p in enumerate(departed):
            box = _visible_box(plan, ids2, k0 + j)
            if box is not None:
                ghost[p.obj] = box
    nan = np.full(4, np.nan, np.float32)
    moved_from = np.array(
        [ghost.get(plan.placements[lap][k].obj, nan) if kd == "moved" else nan
         for (k, _), kd in zip(changed, kinds, strict=True)], np.float32,
    ).reshape(-1, 4)  # fmt: skip
    removed = np.array(
        [ghost[p.obj] for p in departed if p.obj not in now and p.obj in ghost], np.float32
    ).reshape(-1, 4)
    return FrameTruth(boxes, kinds, moved_from, removed, ids == LABEL_VEGETATION)


def render_city(size: str = "default", seed: int = 0, experience: bool = False, frames=None):
    """Yields ``(i, image, boxes)`` for the frames (default: all) of a city, in memory."""
    plan = plan_city(size, seed, experience)
    for i in range(len(plan)) if frames is None else frames:
        img, ids = render_frame(plan, int(i))
        yield int(i), img, change_boxes(plan, int(i), ids)
