"""Run: ``python -m experiments.tuning.tsunami_placed ROOT [--pairs 0:50]``.

How far "where things stand" can take TSUNAMI's AUROC (issue 30 asks 0.72) when the alignment
is known instead of estimated. A PCD pair's map is crops of ``t0`` at known left edges
(``data.pcd.crop_starts``), so every memory row has a position in the panorama, the query's own
frame. Each query feature is scored by its nearest memory row's distance among the rows within
``r`` px of its own position (a square window; ``x r``: a column band of ``±r`` px, any row),
beside the plain distance to every row, the default's change score and its final ranking. A
feature with no row in its window scores 2 (unit rows: past every real distance). Prints each
form's mean AP and AUROC over the validation pairs and its paired AUROC difference from the
plain distance (95 % CI, the reports' bootstrap). The geometry-verified memory estimates this
alignment (``anomaly.geometry``); this bounds what the estimate could give. Validation pairs only.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from experiments.tuning.top1_failures import scored_city
from placechange_jax import ranking
from placechange_jax.data.pcd import PAIR_SPACING_M, crop_starts
from placechange_jax.evaluation import evaluate_queries
from placechange_jax.evaluation.compare import bootstrap_sums
from placechange_jax.evaluation.metrics import ap_auroc
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking import Head, Rule

WINDOWS = (16, 32, 64, 128)  # px: square windows
BANDS = (64, 128)  # px: column bands


def placed_forms(b, memory, starts: np.ndarray, frame_x: np.ndarray) -> dict[str, np.ndarray]:
    """(Q, F) scores of every aligned form (0 where padded), by name. ``frame_x``: each map
    frame's position in metres (pair k's crop c lies at ``1000 k + c``: ``data.pcd``)."""
    x, xy, mask = np.asarray(b.x), np.asarray(b.xy), np.asarray(b.mask)
    names = ["plain", *(f"r {r}" for r in WINDOWS), *(f"x {r}" for r in BANDS)]
    out = {n: np.zeros(mask.shape, np.float32) for n in names}
    for i, p in enumerate(np.asarray(b.place)):
        lo, hi = int(memory.offsets[p]), int(memory.offsets[p + 1])
        rows = scale_descriptors(memory.rows[lo:hi], "l2").astype(np.float32)
        frame = np.asarray(memory.frame[lo:hi])
        kp = np.asarray(memory.keypoints[lo:hi], np.float32)
        crop = np.rint(frame_x[frame]).astype(np.int64) % int(PAIR_SPACING_M)
        px, py = kp[:, 0] + starts[crop], kp[:, 1]  # the panorama's coordinates
        m = mask[i]
        q, (qx, qy) = x[i][m], xy[i][m].T
        d2 = np.maximum((q * q).sum(1)[:, None] + (rows * rows).sum(1) - 2.0 * q @ rows.T, 0.0)
        dx, dy = np.abs(qx[:, None] - px), np.abs(qy[:, None] - py)
        windows = {"plain": np.ones_like(d2, bool)}
        windows |= {f"r {r}": (dx <= r) & (dy <= r) for r in WINDOWS}
        windows |= {f"x {r}": dx <= r for r in BANDS}
        for name, near in windows.items():
            nearest = np.where(near, d2, np.inf).min(1)
            out[name][i, m] = np.where(np.isfinite(nearest), np.sqrt(nearest), 2.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="the PCD (TSUNAMI) folder")
    ap.add_argument("--pairs", default="0:50", help="validation pairs (never the report's)")
    args = ap.parse_args()
    cfg, inputs, banks, b, s = scored_city(
        0, ["dataset=pcd", f"dataset.root={args.root}", f"dataset.pairs={args.pairs}"]
    )
    ranked = ranking.order(s, Rule.of_config(cfg.nuisance), b.mask, Head.of_config(cfg.head),
                           kp=b.xy)  # fmt: skip
    final = np.asarray(evaluate_queries(b, ranked)["score"])
    width = cv2.imread(str(inputs.seq.path(int(b.frames[0])))).shape[1]
    _, starts = crop_starts(width, int(cfg.dataset.crops), float(cfg.dataset.crop_width))
    forms = {"the default's ranking": final, "its change score": np.asarray(s.anomaly)}
    forms |= placed_forms(b, banks.memory, starts, np.asarray(inputs.seq.xy)[:, 0])
    mask, inside = np.asarray(b.mask), np.asarray(b.inside)
    metrics = {n: [np.asarray(v) for v in ap_auroc(f, mask, mask, inside)]
               for n, f in forms.items()}  # fmt: skip
    plain = metrics["plain"][1]
    print(f"{len(mask)} queries, pairs {args.pairs}")
    for name, (ap_, auroc) in metrics.items():
        ok = np.isfinite(auroc) & np.isfinite(plain)
        d = auroc[ok] - plain[ok]
        sums = bootstrap_sums([d], np.zeros(int(ok.sum())))[:, 0] / max(int(ok.sum()), 1)
        lo, hi = np.percentile(sums, [2.5, 97.5])
        print(f"  {name:22s} AP {np.nanmean(ap_):.3f}  AUROC {np.nanmean(auroc):.3f}  "
              f"vs plain {d.mean():+.3f} [{lo:+.3f}, {hi:+.3f}]")  # fmt: skip


if __name__ == "__main__":
    main()
