"""Run: ``python -m experiments.tuning.colour_pilot CITY [-- CONFIG OVERRIDES]``.

Whether a feature's colour helps the memory's nearest distance (issue 30's TSUNAMI AUROC). SIFT
sees gray levels only; a descriptor that also carries its patch's chromaticity could tell a
changed surface from an unchanged one of the same texture. Every query feature and memory row
gets the opponent chromaticity ``(R − G, R + G − 2B) / (R + G + B)`` of its patch's mean colour
(:func:`chroma`: a square of half-width ``f ×`` the keypoint's diameter, one cell or a 2 × 2
grid) and is scored by the nearest row in the joint space ``d_sift² + β² d_colour²``, beside
the plain SIFT distance and the colour distance alone (:func:`colour_forms`). Prints each
form's mean AP, AUROC, first-hit rank and (cities) top 10's share on known nuisances, with the
paired differences from the plain distance (95 % CIs, the reports' bootstrap). Validation sets
only; ~1 min on TSUNAMI 0-49, ~4 min on the walk's validation half (2 vCPUs).
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable

import cv2
import numpy as np

from experiments.tuning.top1_failures import cities_and_overrides, scored_city
from placechange_jax.evaluation.compare import bootstrap_sums
from placechange_jax.evaluation.metrics import ap_auroc
from placechange_jax.predictors.scaling import scale_descriptors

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


def first_rank(score: np.ndarray, valid: np.ndarray, inside: np.ndarray) -> float:
    """1 + the number of valid unchanged features above the best changed one (NaN: none)."""
    pos = valid & inside
    if not pos.any():
        return np.nan
    return 1.0 + float(((score > score[pos].max()) & valid & ~inside).sum())


def top_share(score: np.ndarray, valid: np.ndarray, on: np.ndarray, k: int = 10) -> float:
    """The share of the ``k`` best valid features that lie on known nuisances."""
    top = np.argsort(-np.where(valid, score, -np.inf), kind="stable")[: min(k, int(valid.sum()))]
    return float(on[top].mean()) if len(top) else np.nan


def _paired(a: np.ndarray, base: np.ndarray) -> str:
    ok = np.isfinite(a) & np.isfinite(base)
    d = a[ok] - base[ok]
    sums = bootstrap_sums([d], np.zeros(int(ok.sum())))[:, 0] / max(int(ok.sum()), 1)
    lo, hi = np.percentile(sums, [2.5, 97.5])
    return f"{d.mean():+.3f} [{lo:+.3f}, {hi:+.3f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args, extra = cities_and_overrides(ap)
    metrics: dict[str, list[np.ndarray]] = {}
    n_q, chance = 0, []
    for city in args.cities:
        cfg, inputs, banks, b, _ = scored_city(city, extra)
        image = functools.cache(lambda f, seq=inputs.seq: cv2.imread(str(seq.path(f))))
        mask, inside = np.asarray(b.mask), np.asarray(b.inside)
        for name, s in colour_forms(b, banks.memory, image, cfg.classifier.scaling).items():
            ap_, au = (np.asarray(v) for v in ap_auroc(s, mask, mask, inside))
            rk = np.array([first_rank(s[i], mask[i], inside[i]) for i in range(len(s))])
            nu = np.full(len(s), np.nan)
            if b.on_nuisance is not None:
                nu = np.array([top_share(s[i], mask[i], b.on_nuisance[i])
                               if b.nuisance_marked[i] else np.nan for i in range(len(s))])  # fmt: skip
            for j, v in enumerate((ap_, au, rk, nu)):
                metrics.setdefault(name, [[], [], [], []])[j].append(v)
        n_q, chance = n_q + len(mask), [*chance, inside[mask]]
        print(f"city {city}: {len(mask)} queries", flush=True)
    print(f"{n_q} queries, chance AP {np.concatenate(chance).mean():.3f}; "
          "vs plain: AUROC, rank (negative: better), top 10 on known nuisances")  # fmt: skip
    cat = {n: [np.concatenate(v) for v in vs] for n, vs in metrics.items()}
    _, pau, prk, pnu = cat["plain"]
    marked = bool(np.isfinite(pnu).any())
    for name, (ap_, au, rk, nu) in cat.items():
        line = (f"  {name:16s} AP {np.nanmean(ap_):.3f} AUROC {np.nanmean(au):.3f} "
                f"rank {np.nanmean(rk):6.2f}  {_paired(au, pau)}  {_paired(rk, prk)}")  # fmt: skip
        if marked:
            line += f"  N@10 {100 * np.nanmean(nu):4.1f} % {_paired(nu, pnu)}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
