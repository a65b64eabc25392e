"""The embedded synthetic city: a seeded procedural loop of streets rendered with OpenCV.

A rectangular loop of streets (rounded corners) lined with textured facades, a textured road
and sidewalks, parked objects (cars, vans, bins, boards: textured 3-D boxes) and vegetation
(trees, hedges) is driven twice by a forward-looking pinhole camera. Between the laps parked
objects are added, removed or moved (the changes: every object of lap 2 that was not at its
spot in lap 1 gets per-frame boxes of its visible part), the lighting shifts a little and the
camera's lateral offset changes. Vegetation redraws its leaves every frame (the nuisances).
Each box has a kind (added / moved, with a moved object's old position), the removed objects'
boxes and each frame's vegetation mask (the known nuisances) are written beside it
(:func:`frame_truth`).

Three modules: :mod:`.plan` (layout, poses, objects, changes; no pixels), :mod:`.render`
(textures and drawing) and :mod:`.disk` (:func:`ensure_city`, the folder format on disk).
"""

from __future__ import annotations

from placechange_jax.data.synthetic.disk import city_root, ensure_city
from placechange_jax.data.synthetic.plan import (
    GENERATOR_VERSION,
    LABEL_FACADE,
    LABEL_GROUND,
    LABEL_OBJECT,
    LABEL_SKY,
    LABEL_VEGETATION,
    OBJECT_ID0,
    SIZES,
    CityPlan,
    CitySize,
    plan_city,
)
from placechange_jax.data.synthetic.render import (
    FrameTruth,
    change_boxes,
    frame_truth,
    render_city,
    render_frame,
)

__all__ = [
    "GENERATOR_VERSION",
    "LABEL_FACADE",
    "LABEL_GROUND",
    "LABEL_OBJECT",
    "LABEL_SKY",
    "LABEL_VEGETATION",
    "OBJECT_ID0",
    "SIZES",
    "CityPlan",
    "CitySize",
    "FrameTruth",
    "change_boxes",
    "city_root",
    "ensure_city",
    "frame_truth",
    "plan_city",
    "render_city",
    "render_frame",
]
