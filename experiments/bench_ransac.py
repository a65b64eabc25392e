"""Batched RANSAC (``placechange_jax.ops.ransac``) against OpenCV's loop over the same pairs.

Run from the repository root (full size: about 3 minutes on a busy 2-core VM, most of it
OpenCV's loop; ``--quick``: 20 pairs, under a minute)::

    .venv/bin/python -m experiments.bench_ransac [--quick] [--out bench_ransac.json]

Cases: 100 synthetic pairs × 500 matches, 0.5 px noise, threshold 3 px (``run(quick)``
returns the rows; ``bench_ops`` can call it):

* ``homography``: 60 % outliers, ours with 1000 hypotheses vs a loop of
  ``cv2.findHomography(src, dst, cv2.RANSAC, 3.0, maxIters=1000, confidence=1 − 2⁻⁵³)``. With
  that confidence OpenCV's adaptive count ``log(1 − conf) / log(1 − w⁴)`` exceeds 1000 while
  the inlier ratio ``w`` ≤ 0.43, so both sides draw 1000 hypotheses (target ≥ 2×).
* ``fundamental``: a two-view scene, 60 % outliers, 1000 hypotheses vs a loop of
  ``cv2.findFundamentalMat(..., cv2.FM_RANSAC, 3.0, 1 − 2⁻⁵³, 1000)``. At 40-50 % outliers
  OpenCV 5.1 stops before 1000 even at that confidence (its time stops growing with
  ``maxIters``); at 60 % it runs them all (1000 → 5000 takes 4× longer). There an 8-point
  sample is clean once in ~1,500 draws, so neither side finds every pair's geometry.
* ``homography_adaptive``: 40 % outliers, OpenCV's default confidence 0.995, which stops after
  ~40 hypotheses; ours still draws 1000 (no early stop in a batch): the honest worst case.
  ``homography_adaptive_h100``: the same with ours at 100 hypotheses (a miss chance of
  ``(1 − 0.6⁴)¹⁰⁰ ≈ 1e-6`` per pair at this outlier rate).

Timing: ``benchutil.time_interleaved`` (ours and OpenCV alternate, 4 rounds, median after a
warm-up that includes our compile), ``block_until_ready`` before the clock stops. ``agree``:
the mean share of matches classified alike by both; ``true found``: the share of the true
inliers each side marks; the load average is printed before and after (the CPU is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

import cv2
import numpy as np

if __package__ in (None, ""):  # run as a script: make ``experiments`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

from experiments.benchutil import time_interleaved  # noqa: E402
from placechange_jax.ops.ransac import ransac  # noqa: E402

W, H = 640.0, 480.0
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
CONF_ALL = 1.0 - 2.0**-53  # the largest double below 1: OpenCV's adaptive count hits maxIters


def synthetic_pairs(kind: str, rng, p: int, m: int, outliers: float, noise: float = 0.5):
    """``p`` pairs of ``m`` matches: (src, dst) float32 (p, m, 2) and the true inlier mask."""
    src, dst = np.zeros((2, p, m, 2))
    for i in range(p):
        if kind == "homography":
            h = np.eye(3) + rng.normal(0, [[0.1, 0.1, 20], [0.1, 0.1, 20], [1e-4, 1e-4, 0]])
            a = rng.uniform([0, 0], [W, H], (m, 2))
            b = np.c_[a, np.ones(m)] @ h.T
        else:
            x = np.c_[rng.uniform(-4, 4, m), rng.uniform(-3, 3, m), rng.uniform(4, 12, m)]
            rot, _ = cv2.Rodrigues(rng.normal(0, 0.1, 3))
            t = rng.normal(0, 1, 3) * [1, 1, 0.3]
            a, b = x @ K.T, (x @ rot.T + t) @ K.T
            a = a[:, :2] / a[:, 2:]
        src[i], dst[i] = a, b[:, :2] / b[:, 2:]
    src += rng.normal(0, noise, src.shape)
    dst += rng.normal(0, noise, dst.shape)
    out = rng.random((p, m)) < outliers
    dst[out] = rng.uniform([0, 0], [W, H], (out.sum(), 2))
    return src.astype(np.float32), dst.astype(np.float32), ~out


def _case(name, kind, p, m, outliers, confidence, repeats, hypotheses=1000) -> dict:
    src, dst, true = synthetic_pairs(kind, np.random.default_rng(0), p, m, outliers)
    key = jax.random.key(0)

    def ours():
        return ransac(key, src, dst, model=kind, threshold=3.0, hypotheses=hypotheses)

    def peer():
        masks = []
        for a, b in zip(src, dst, strict=True):
            if kind == "homography":
                _, mk = cv2.findHomography(a, b, cv2.RANSAC, 3.0, maxIters=1000,
                                           confidence=confidence)  # fmt: skip
            else:
                _, mk = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, 3.0, confidence, 1000)
            masks.append(mk.ravel().astype(bool))
        return np.stack(masks)

    times, results = time_interleaved({"ours": ours, "peer": peer}, repeats=repeats)
    ours_s, peer_s = statistics.median(times["ours"]), statistics.median(times["peer"])
    found = np.asarray(results["ours"].inliers)
    agree = float((found == results["peer"]).mean())
    return {"case": name, "pairs": p, "matches": m, "outliers": outliers,
            "ours_s": ours_s, "peer": f"cv2 loop, confidence {confidence}", "peer_s": peer_s,
            "speedup": peer_s / ours_s, "agree": agree, "hypotheses": hypotheses,
            "ours_true": float(found[true].mean()), "peer_true": float(results["peer"][true].mean()),
            "ours_ok": int(np.asarray(results["ours"].ok).sum())}  # fmt: skip


def run(quick: bool = False) -> dict:
    """The benchmark rows (and the load average before and after), as a dict."""
    p, repeats = (20, 2) if quick else (100, 4)
    load0 = os.getloadavg()
    rows = [_case("homography", "homography", p, 500, 0.6, CONF_ALL, repeats),
            _case("fundamental", "fundamental", p, 500, 0.6, CONF_ALL, repeats),
            _case("homography_adaptive", "homography", p, 500, 0.4, 0.995, repeats),
            _case("homography_adaptive_h100", "homography", p, 500, 0.4, 0.995, repeats, 100)]  # fmt: skip
    return {"rows": rows, "load_before": load0, "load_after": os.getloadavg(),
            "cpus": os.cpu_count(), "backend": jax.default_backend()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 pairs, 2 rounds")
    ap.add_argument("--out", type=Path, help="also write the rows as JSON here")
    args = ap.parse_args()
    res = run(args.quick)
    print(f"load average before {res['load_before']}, after {res['load_after']} "
          f"({res['cpus']} CPUs, JAX {res['backend']})")  # fmt: skip
    print(f"{'case':<26}{'pairs':>6}{'hyp':>6}{'ours s':>9}{'OpenCV s':>10}{'ratio':>8}"
          f"{'agree':>7}{'true found ours/cv':>20}")  # fmt: skip
    for r in res["rows"]:
        print(f"{r['case']:<26}{r['pairs']:>6}{r['hypotheses']:>6}{r['ours_s']:>9.3f}"
              f"{r['peer_s']:>10.3f}{r['speedup']:>7.1f}x{r['agree']:>7.3f}"
              f"{r['ours_true']:>13.3f} / {r['peer_true']:.3f}")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
