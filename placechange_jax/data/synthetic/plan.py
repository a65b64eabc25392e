"""The synthetic city's plan: streets, facades, camera poses, objects and their changes (no pixels).

Everything here is cheap and seeded: :func:`plan_city` gives the same :class:`CityPlan` for the
same ``(size, seed, experience)``; the renderer (:mod:`.render`) turns it into images.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import numpy as np

from placechange_jax.data.errors import DatasetError

GENERATOR_VERSION = 1

# Per-pixel ids drawn by render_frame: classes below OBJECT_ID0, placement k -> OBJECT_ID0 + k.
LABEL_SKY, LABEL_GROUND, LABEL_FACADE, LABEL_VEGETATION, LABEL_OBJECT = 0, 1, 2, 3, 4
OBJECT_ID0 = 16

_PPM = 40.0  # facade / object texture resolution, pixels per metre
_PPM_GROUND = 24.0
_ROAD_HALF = 4.0  # road half width (m); sidewalk from 4.0 to _FACADE_OFF
_FACADE_OFF = 6.5  # lateral offset of the facades from the street centre line
_CORNER_R = 4.0  # radius of the driven path at corners
_CAM_Z = 1.6
_NEAR = 0.25
_CHUNK_M = 10.0  # length of one ground texture chunk
_FAR_M = 130.0  # facades / ground further than this get low-detail textures


@dataclasses.dataclass(frozen=True)
class CitySize:
    """Parameters of one size of the city.

    Attributes:
      width, height: image size in pixels.
      frames_per_lap: frames per lap (the map has two laps, the experience one).
      loop_w, loop_h: the rectangle of street centre lines, metres.
      ext: image file extension (".png" or ".jpg", JPEG quality 95).
      min_box_px: change boxes with a side shorter than this are dropped.
      chunk: frames rendered (and made resumable) together.
      hfov_deg: horizontal field of view.
      speed: metres per second (timestamps).
    """

    width: int
    height: int
    frames_per_lap: int
    loop_w: float
    loop_h: float
    ext: str
    min_box_px: int
    chunk: int
    hfov_deg: float = 65.0
    speed: float = 8.0


SIZES: dict[str, CitySize] = {
    "tiny": CitySize(160, 120, 30, 170.0, 85.0, ".png", 4, 30),
    "default": CitySize(640, 480, 180, 170.0, 85.0, ".jpg", 8, 45),
    "malaga": CitySize(1024, 768, 8655, 1500.0, 700.0, ".jpg", 12, 200),
}

_WORDS = (
    "CAFE", "BAR", "HOTEL", "PIZZA", "BANK", "FARMACIA", "BOOKS", "SHOES", "MODA", "BAKERY",
    "TAPAS", "DELI", "OPTICA", "HAIR", "FLORES", "TOYS", "PHONE", "SUSHI", "KEBAB", "MARKET",
    "GYM", "TAXI", "PHOTO", "JOYERIA", "VINOS", "LIBROS", "HELADOS", "CARNES", "DENTAL", "BIKES",
)  # fmt: skip


# --------------------------------------------------------------------------- scene plan


class Quad(NamedTuple):
    """A textured planar rectangle: texel (i, j) lies at ``origin + i * u + j * v`` (metres)."""

    origin: np.ndarray  # (3,)
    u: np.ndarray  # (3,) world step per texel along the texture's x axis
    v: np.ndarray  # (3,) world step per texel along the texture's y axis
    size: tuple[int, int]  # texture (width, height) in texels
    tex: tuple  # texture key (see _texture)
    label: int
    normal: np.ndarray | None  # (3,) front normal for back-face culling / shading; None: both


class Building(NamedTuple):
    p0: np.ndarray  # (2,) left end seen from the street
    p1: np.ndarray  # (2,)
    height: float
    normal: np.ndarray  # (2,) towards the street
    inner: bool  # on the inner block (can occlude objects)
    key: int


class Placement(NamedTuple):
    """One parked object (or vegetation item) at one pose in one lap."""

    obj: int  # object identity (texture seed); a moved object keeps it
    kind: str  # car | van | bin | board | tree | hedge
    xy: np.ndarray  # (2,) ground centre
    yaw: float  # direction of the box's first axis
    dims: tuple[float, float, float]  # length (first axis), width, height
    changed: bool  # lap 2: not at this spot in lap 1 -> gets change boxes


_DIMS = {
    "car": (4.2, 1.8, 1.45),
    "van": (5.0, 2.0, 2.1),
    "bin": (0.7, 0.6, 1.1),
    "board": (0.12, 1.3, 1.8),
    "hedge": (0.0, 0.9, 1.2),  # length set per hedge
    "tree": (0.0, 0.0, 6.0),
}
_MOVABLE = ("car", "van", "bin", "board")
_FACE_ID = {"front": 0, "back": 1, "side": 2, "top": 3}


@dataclasses.dataclass(frozen=True, eq=False)
class CityPlan:
    """Everything about one city that does not depend on pixels (cheap to build).

    Attributes:
      size, seed, experience: what was asked for.
      params: the :class:`CitySize`.
      xy: (N, 2) camera positions, metres.  yaw, pitch: (N,) radians.  cam_z: (N,) metres.
      t: (N,) seconds.  lap: (N,) int lap index (0 or 1).
      perimeter: length of one lap of the centre line, metres.
      buildings: every facade.  ground: the road / sidewalk quads.
      placements: per lap, the objects and vegetation present.
      light: per lap (gain, gamma, sun azimuth).
    """

    size: str
    seed: int
    experience: bool
    params: CitySize
    xy: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    cam_z: np.ndarray
    t: np.ndarray
    lap: np.ndarray
    perimeter: float
    buildings: tuple[Building, ...]
    ground: tuple[Quad, ...]
    placements: tuple[tuple[Placement, ...], ...]
    light: tuple[tuple[float, float, float], ...]

    def __len__(self) -> int:
        return len(self.xy)

    @property
    def image_names(self) -> tuple[str, ...]:
        return tuple(f"images/{i:06d}{self.params.ext}" for i in range(len(self)))


def _loop_path(w: float, h: float, r: float, step: float = 0.05) -> np.ndarray:
    """Dense counter-clockwise rectangle of centre lines with rounded corners -> (M, 2), closed."""
    parts = []
    corners = [((w - r, r), -90), ((w - r, h - r), 0), ((r, h - r), 90), ((r, r), 180)]
    starts = [(r, 0.0), (w, r), (w - r, h), (0.0, h - r)]
    for (c, a0), s in zip(corners, starts, strict=True):
        end = (c[0] + r * math.cos(math.radians(a0)), c[1] + r * math.sin(math.radians(a0)))
        n = max(2, int(math.hypot(end[0] - s[0], end[1] - s[1]) / step))
        parts.append(np.linspace(s, end, n, endpoint=False))
        ang = np.radians(np.linspace(a0, a0 + 90, max(2, int(r * math.pi / 2 / step)), False))
        parts.append(np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], 1))
    pts = np.concatenate(parts + [parts[0][:1]])
    return pts


def _streets(w: float, h: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """The 4 straight streets: (start, unit direction, length); right of travel is outside."""
    return [
        (np.array([0.0, 0.0]), np.array([1.0, 0.0]), w),
        (np.array([w, 0.0]), np.array([0.0, 1.0]), h),
        (np.array([w, h]), np.array([-1.0, 0.0]), w),
        (np.array([0.0, h]), np.array([0.0, -1.0]), h),
    ]


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def _plan_buildings(rng: np.random.Generator, w: float, h: float) -> tuple[Building, ...]:
    out = []
    for street, (a, d, length) in enumerate(_streets(w, h)):
        rn = _right(d)
        for inner in (False, True):
            lat = -_FACADE_OFF if inner else _FACADE_OFF
            s0, s1 = (
                (_FACADE_OFF, length - _FACADE_OFF)
                if inner
                else (-_FACADE_OFF, length + _FACADE_OFF)
            )
            normal = rn if inner else -rn
            s = s0
            while s < s1 - 1e-6:
                bw = float(rng.uniform(8.0, 20.0))
                if s1 - (s + bw) < 8.0:
                    bw = s1 - s
                e0, e1 = a + d * s + rn * lat, a + d * (s + bw) + rn * lat
                rdir = np.array([-normal[1], normal[0]])
                p0, p1 = (e0, e1) if (e1 - e0) @ rdir > 0 else (e1, e0)
                key = len(out)
                out.append(Building(p0, p1, float(rng.uniform(8.0, 22.0)), normal, inner, key))
                s += bw
        del street
    return tuple(out)


def _plan_ground(w: float, h: float) -> tuple[Quad, ...]:
    quads = []
    for street, (a, d, length) in enumerate(_streets(w, h)):
        rn = _right(d)
        s, k = -_FACADE_OFF, 0
        while s < length + _FACADE_OFF - 1e-6:
            cl = min(_CHUNK_M, length + _FACADE_OFF - s)
            tw, th = int(round(cl * _PPM_GROUND)), int(round(2 * _FACADE_OFF * _PPM_GROUND))
            o = a + d * s - rn * _FACADE_OFF
            quads.append(
                Quad(
                    np.array([o[0], o[1], 0.0]),
                    np.array([d[0], d[1], 0.0]) * (cl / tw),
                    np.array([rn[0], rn[1], 0.0]) * (2 * _FACADE_OFF / th),
                    (tw, th),
                    ("ground", street, k, round(s, 3)),
                    LABEL_GROUND,
                    None,
                )
            )
            s, k = s + cl, k + 1
    return tuple(quads)


def _far_ground(w: float, h: float) -> tuple[Quad, ...]:
    """One flat asphalt quad per street, drawn under the detailed chunks (far away)."""
    out = []
    for street, (a, d, length) in enumerate(_streets(w, h)):
        rn = _right(d)
        o = a - d * _FACADE_OFF - rn * _FACADE_OFF
        full = length + 2 * _FACADE_OFF
        out.append(Quad(np.array([o[0], o[1], 0.0]), np.array([d[0], d[1], 0.0]) * full / 8,
                        np.array([rn[0], rn[1], 0.0]) * (2 * _FACADE_OFF / 8), (8, 8),
                        ("ground_far", street), LABEL_GROUND, None))  # fmt: skip
    return tuple(out)


def _plan_objects(
    rng: np.random.Generator, w: float, h: float, experience: bool
) -> tuple[tuple[Placement, ...], ...]:
    """Static objects, vegetation and the lap-2 changes (added, removed, moved)."""
    slots = []  # (street, side, s) slots along every street
    streets = _streets(w, h)
    for street, (_, _, length) in enumerate(streets):
        for side in (-1, 1):
            for s in np.arange(_FACADE_OFF + 4.0, length - _FACADE_OFF - 4.0, 6.5):
                slots.append((street, side, float(s)))

    def pose(slot, lateral):
        street, side, s = slot
        a, d, _ = streets[street]
        return a + d * s + _right(d) * side * lateral, math.atan2(d[1], d[0])

    lap1, empty_lane, empty_walk = [], [], []
    obj = 0
    for slot in slots:
        u = rng.random(3)
        # the parking lane
        if u[0] < 0.3:
            kind = "car" if rng.random() < 0.8 else "van"
            xy, yaw = pose(slot, 3.0)
            lap1.append(Placement(obj, kind, xy, yaw, _DIMS[kind], False))
            obj += 1
        else:
            empty_lane.append(slot)
        # the sidewalk
        if u[1] < 0.16:
            xy, yaw = pose(slot, 5.1)
            lap1.append(Placement(obj, "tree", xy, yaw, _DIMS["tree"], False))
            obj += 1
        elif u[1] < 0.26:
            kind = "bin" if rng.random() < 0.6 else "board"
            xy, yaw = pose(slot, 5.2)
            lap1.append(Placement(obj, kind, xy, yaw, _DIMS[kind], False))
            obj += 1
        else:
            empty_walk.append(slot)
        # hedges in front of the facades
        if u[2] < 0.2:
            xy, yaw = pose(slot, 6.0)
            length = float(rng.uniform(2.5, 5.0))
            lap1.append(Placement(obj, "hedge", xy, yaw, (length, 0.9, 1.2), False))
            obj += 1
    if experience:
        return (tuple(lap1),)
    perimeter = 2 * (w + h)
    n_add, n_move, n_remove = (max(1, round(perimeter / d)) for d in (55.0, 120.0, 120.0))
    movable = [i for i, p in enumerate(lap1) if p.kind in _MOVABLE]
    pick = rng.permutation(len(movable))
    moved = [movable[i] for i in pick[:n_move]]
    removed = set(movable[i] for i in pick[n_move : n_move + n_remove])
    lap2 = [p for i, p in enumerate(lap1) if i not in removed and i not in moved]
    free = {"lane": list(empty_lane), "walk": list(empty_walk)}

    def take(where: str, near: tuple | None = None):
        cands = free[where]
        if near is not None:
            cands = [c for c in cands if c[:2] == near[:2] and 0 < abs(c[2] - near[2]) < 30]
        if not cands:
            return None
        slot = cands[int(rng.integers(len(cands)))]
        free[where].remove(slot)
        return slot

    for i in moved:
        p = lap1[i]
        where = "lane" if p.kind in ("car", "van") else "walk"
        # the slot the object came from, recovered from its position
        src = min(
            slots,
            key=lambda sl: float(
                np.linalg.norm(pose(sl, 3.0 if where == "lane" else 5.2)[0] - p.xy)
            ),
        )
        slot = take(where, src)
        if slot is None:
            continue
        xy, yaw = pose(slot, 3.0 if where == "lane" else 5.2)
        lap2.append(Placement(p.obj, p.kind, xy, yaw, p.dims, True))
    for _ in range(n_add):
        kind = str(rng.choice(["car", "car", "van", "bin", "board"]))
        where = "lane" if kind in ("car", "van") else "walk"
        slot = take(where)
        if slot is None:
            continue
        xy, yaw = pose(slot, 3.0 if where == "lane" else 5.2)
        lap2.append(Placement(obj, kind, xy, yaw, _DIMS[kind], True))
        obj += 1
    return tuple(lap1), tuple(lap2)


@functools.lru_cache(maxsize=8)
def plan_city(size: str = "default", seed: int = 0, experience: bool = False) -> CityPlan:
    """The layout, camera poses, objects and lighting of a city (no pixels).

    Raises:
      DatasetError: an unknown ``size``.
    """
    if size not in SIZES:
        raise DatasetError(f"synthetic city size={size!r}: expected one of {sorted(SIZES)}")
    prm = SIZES[size]
    seed = int(seed)
    tag = 1 if experience else 0
    rng = np.random.default_rng([seed, tag, 0])
    path = _loop_path(prm.loop_w, prm.loop_h, _CORNER_R)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    perimeter = float(arc[-1])
    heading = np.unwrap(np.arctan2(*np.diff(path, axis=0).T[::-1]))
    heading = np.concatenate([heading, heading[-1:]])
    n_laps = 1 if experience else 2
    lpf = prm.frames_per_lap
    n = n_laps * lpf
    lap = np.arange(n) // lpf
    s = (np.arange(n) % lpf) * (perimeter / lpf)
    base_xy = np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], 1)
    yaw0 = np.interp(s, arc, heading)
    # lateral offset per lap (right of travel positive) plus small per-frame jitter
    off1 = float(rng.uniform(-0.5, 0.0))
    off = np.array([off1, off1 + float(rng.choice([-1, 1]) * rng.uniform(0.3, 1.0))])
    off[1] = np.clip(off[1], -1.2, 1.2)
    jit = np.stack([np.random.default_rng([seed, tag, 7, i]).normal(size=4) for i in range(n)])
    lateral = off[lap] + 0.04 * jit[:, 0]
    right = np.stack([np.sin(yaw0), -np.cos(yaw0)], 1)
    xy = base_xy + right * lateral[:, None]
    yaw = yaw0 + np.radians(0.4) * jit[:, 1]
    pitch = np.radians(0.4) * jit[:, 2]
    cam_z = _CAM_Z + 0.02 * jit[:, 3]
    step = perimeter / lpf
    t = np.arange(n) * (step / prm.speed)
    light = []
    sun = float(rng.uniform(0, 2 * math.pi))
    for k in range(n_laps):
        lr = np.random.default_rng([seed, tag, 5, k])
        if k == 0:
            light.append((float(lr.uniform(0.95, 1.05)), 1.0, sun))
        else:
            gain = float(lr.choice([-1, 1]) * lr.uniform(0.07, 0.15) + 1.0)
            gamma = float(lr.choice([-1, 1]) * lr.uniform(0.07, 0.15) + 1.0)
            light.append((gain, gamma, sun + float(lr.choice([-1, 1]) * lr.uniform(0.3, 0.8))))
    buildings = _plan_buildings(np.random.default_rng([seed, tag, 1]), prm.loop_w, prm.loop_h)
    placements = _plan_objects(
        np.random.default_rng([seed, tag, 2]), prm.loop_w, prm.loop_h, experience
    )
    return CityPlan(
        size, seed, experience, prm, xy, yaw, pitch, cam_z, t, lap, perimeter, buildings,
        _plan_ground(prm.loop_w, prm.loop_h), placements, tuple(light),
    )  # fmt: skip
