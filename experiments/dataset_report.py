"""Time + peak memory of generating and extracting a synthetic city, and a figure of it.

    python -m experiments.dataset_report [--size default] [--root /tmp/pc_cold] [--keep]

Starts from an empty ``--root`` (cold: generation + SIFT + LCF extraction of the map and the
visual experience), prints a table of seconds and peak memory per step (this process and its
worker processes), then writes ``experiments/figures/synthetic_SIZE_pair.jpg``: a first-lap map frame
beside its second-lap loop-closing query with the change boxes drawn. About 1-2 min on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from placechange_jax.config import Config, replace
from placechange_jax.data import load_dataset
from placechange_jax.data.queries import select_queries
from placechange_jax.features import extract_lcf, extract_sift
from placechange_jax.outputs.figures import draw_boxes

FIGURES = Path(__file__).parent / "figures"


def _peak_mb() -> tuple[float, float]:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return own, kids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="default")
    ap.add_argument("--root", type=Path, default=Path("/tmp/placechange_cold"))
    ap.add_argument("--keep", action="store_true", help="keep an existing root (warm run)")
    args = ap.parse_args()
    if args.root.exists() and not args.keep:
        shutil.rmtree(args.root)
    cfg = replace(
        Config(),
        **{
            "dataset.size": args.size,
            "paths.root": str(args.root),
            "paths.data_dir": str(args.root / "data"),
            "paths.cache_dir": str(args.root / "features"),
        },
    )
    rows = []
    t0 = time.perf_counter()
    seq, exp = load_dataset(cfg.dataset, cfg.paths, workers=os.cpu_count() or 1)
    rows.append(("generate + load (map and experience)", time.perf_counter() - t0, *_peak_mb()))
    t0 = time.perf_counter()
    sift = extract_sift(seq, cfg.features, cfg.paths.cache_dir)
    exp_sift = extract_sift(exp, cfg.features, cfg.paths.cache_dir)
    rows.append(("SIFT (map + experience)", time.perf_counter() - t0, *_peak_mb()))
    t0 = time.perf_counter()
    lcf = extract_lcf(seq, cfg.features, cfg.paths.cache_dir)
    rows.append((f"LCF {lcf.extractor[:40]}", time.perf_counter() - t0, *_peak_mb()))
    counts = sift.counts()
    print(f"\n{seq.name}: {len(seq)} frames, {len(exp)} experience frames, "
          f"SIFT per frame median {int(np.median(counts))} (min {counts.min()}, max {counts.max()}), "
          f"experience {exp_sift.n_features} features, LCF grid {lcf.grid_shape}, "
          f"{len(seq.boxes)} change boxes on {len(np.unique(seq.box_frame))} frames\n")  # fmt: skip
    print("| step | seconds | peak RSS main (MiB) | peak RSS workers (MiB) |\n|---|---|---|---|")
    for name, s, own, kids in rows:
        print(f"| {name} | {s:.1f} | {own:.0f} | {kids:.0f} |")
    print(f"| total | {sum(r[1] for r in rows):.1f} | | |")

    q = select_queries(seq, n_queries=109, seed=0)
    i = int(np.argmax([len(seq.boxes_of(f)) for f in q.frames]))
    frame, ref = int(q.frames[i]), int(q.refs[i])
    a = cv2.imread(str(seq.path(ref)))
    b = draw_boxes(cv2.imread(str(seq.path(frame))), seq.boxes_of(frame))
    for img, text in (
        (a, f"map frame {ref} (lap 1)"),
        (b, f"query frame {frame} (lap 2), change boxes"),
    ):
        cv2.putText(
            img, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA
        )
    FIGURES.mkdir(parents=True, exist_ok=True)
    out = FIGURES / f"synthetic_{args.size}_pair.jpg"
    cv2.imwrite(str(out), np.hstack([a, b]), [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"\nwrote {out} (reference {ref}, query {frame}, {q.ref_dist[i]:.1f} m apart)")


if __name__ == "__main__":
    main()
