"""Run: ``python -m experiments.tuning.colour_pilot CITY [-- CONFIG OVERRIDES]``.

Whether a feature's colour helps the memory's nearest distance (issue 30's TSUNAMI AUROC). SIFT
sees gray levels only; a descriptor that also carries its patch's chromaticity could tell a
changed surface from an unchanged one of the same texture. Every query feature and memory row
gets the opponent chromaticity ``(R − G, R + G − 2B) / (R + G + B)`` of its patch's mean colour
(:func:`chroma`: a square of half-width ``f ×`` the keypoint's diameter, one cell or a 2 × 2
grid) and is scored by the nearest row in the joint space ``d_sift² + β² d_colour²``, beside
the plain SIFT distance and the colour distance alone (:func:`colour_forms`). Every form keeps
every feature and is evaluated and reported the forms pilots' way (``rule_forms.evaluated`` and
``report``: rank, recall@1 / 10, AP, AUROC and the top 10's share on known nuisances over the
queries with a change, each paired against the plain distance with the stratified bootstrap's
95 % CI). Validation sets only; ~1 min on TSUNAMI 0-49, ~4 min on the walk's validation half
(2 vCPUs).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import cv2
import numpy as np

from experiments.tuning.rule_forms import evaluated, run_forms
from experiments.tuning.top1_failures import scored_city
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking import Ranked

GRIDS = (1, 2)  # cells per side
PATCHES = (0.5, 1.0, 2.0)  # half-width / keypoint diameter
BETAS = (1.0, 2.0, 4.0, 8.0)  # the colour's weight in the joint distance


def chroma(img: np.ndarray, kp: np.ndarray, factor: float, grid: int) -> np.ndarray:
    """(n, 2 grid²) float32 opponent chromaticity of each keypoint's patch.

    ``img`` (H, W, 3) BGR; ``kp`` (n, 3) x, y, diameter in pixels. The patch is the square of
    half-width ``max(2, factor × diameter)`` around the keypoint, clipped to the image (at least
    one pixel per cell), cut into ``grid × grid`` cells; each cell's mean colour gives
    ``((R − G) / S, (R + G − 2B) / S)`` with ``S = R + G + B`` (intensity-free)."""
    h, w = img.shape[:2]
    ii = cv2.integral(img.astype(np.float64))  # (h + 1, w + 1, 3): sums over [0, y) x [0, x)
    x, y = kp[:, 0], kp[:, 1]
    half = np.maximum(2.0, factor * kp[:, 2])
    edges = np.linspace(-1.0, 1.0, grid + 1)
    out = []
    for gy in range(grid):
        for gx in range(grid):
            x0 = np.clip(np.rint(x + edges[gx] * half), 0, w - 1).astype(int)
            x1 = np.clip(np.rint(x + edges[gx + 1] * half), x0 + 1, w).astype(int)
            y0 = np.clip(np.rint(y + edges[gy] * half), 0, h - 1).astype(int)
            y1 = np.clip(np.rint(y + edges[gy + 1] * half), y0 + 1, h).astype(int)
            s = ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]  # (n, 3) BGR sums
            b, g, r = s[:, 0], s[:, 1], s[:, 2]
            total = r + g + b + 1e-6
            out += [(r - g) / total, (r + g - 2 * b) / total]
    return np.stack(out, 1).astype(np.float32)


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1) - 2.0 * a @ b.T, 0.0)


def colour_forms(
    b, memory, image: Callable[[int], np.ndarray], scaling: str
) -> dict[str, np.ndarray]:
    """(Q, F) scores of every form (0 where padded), by name: ``plain`` (the nearest SIFT
    distance), ``G×G fF colour`` (the nearest colour distance alone) and ``G×G fF bB`` (the
    nearest row in the joint space). ``image(frame)`` reads a frame as BGR."""
    x, mask = np.asarray(b.x), np.asarray(b.mask)
    xy, sizes = np.asarray(b.xy), np.asarray(b.sizes)
    cells = [(g, f) for g in GRIDS for f in PATCHES]
    names = ["plain"] + [f"{g}x{g} f{f:g} {t}" for g, f in cells
                         for t in ("colour", *(f"b{be:g}" for be in BETAS))]  # fmt: skip
    out = {n: np.zeros(mask.shape, np.float32) for n in names}
    rows_chroma: dict[tuple, np.ndarray] = {}  # (place, grid, factor): its rows', once per place
    for i, p in enumerate(np.asarray(b.place)):
        lo, hi = int(memory.offsets[p]), int(memory.offsets[p + 1])
        rows = scale_descriptors(memory.rows[lo:hi], scaling).astype(np.float32)
        frame, rkp = np.asarray(memory.frame[lo:hi]), np.asarray(memory.keypoints[lo:hi])
        m = mask[i]
        qkp = np.concatenate([xy[i][m], sizes[i][m][:, None]], 1)
        d2 = _sq_dists(x[i][m], rows)
        out["plain"][i, m] = np.sqrt(d2.min(1))
        for g, f in cells:
            qc = chroma(image(int(b.frames[i])), qkp, f, g)
            if (p, g, f) not in rows_chroma:
                rc = np.zeros((hi - lo, qc.shape[1]), np.float32)
                for fr in np.unique(frame):
                    rc[frame == fr] = chroma(image(int(fr)), rkp[frame == fr, :3], f, g)
                rows_chroma[p, g, f] = rc
            rc = rows_chroma[p, g, f]
            c2 = _sq_dists(qc, rc)
            out[f"{g}x{g} f{f:g} colour"][i, m] = np.sqrt(c2.min(1))
            for be in BETAS:
                out[f"{g}x{g} f{f:g} b{be:g}"][i, m] = np.sqrt((d2 + be * be * c2).min(1))
    return out


def _city(city: int, extra: list[str]) -> dict[str, dict[str, np.ndarray]]:
    cfg, inputs, banks, b, _ = scored_city(city, extra)
    image = functools.cache(lambda f: cv2.imread(str(inputs.seq.path(f))))
    scores = colour_forms(b, banks.memory, image, cfg.classifier.scaling)
    mask = np.asarray(b.mask)
    kept = Ranked(scores["plain"], None, mask, scores["plain"], None)  # every feature kept
    return {name: evaluated(b, kept, s, city) for name, s in scores.items()}


if __name__ == "__main__":
    run_forms(__doc__, _city, "plain")
