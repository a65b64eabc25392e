"""Why the nuisance filter behaves as it does on the synthetic city: statistics by scene class.

    python -m experiments.nuisance_diagnosis --run RUN_DIR [--root ~/.cache/placechange_jax]

For the map frames of a finished default run (its cached SIFT features and its nuisance bank),
re-renders each sampled frame's per-pixel class image and reports, per class (facade, ground,
vegetation, parked objects): the share of SIFT keypoints, the share taking part in a mutual-NN
match with a neighbouring frame (the nuisance negatives), and the share the nuisance predictor
of the frame's place would drop at Tn=30. About 1 min.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from placechange_jax import evaluate
from placechange_jax.bank import load, score_queries
from placechange_jax.config import Config, replace
from placechange_jax.data import load_dataset
from placechange_jax.data import synthetic as syn
from placechange_jax.features import extract_sift, pad_frames
from placechange_jax.pipeline import make_family
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.predictors.sets import matched_rows

CLASSES = {"facade": [syn.LABEL_FACADE], "ground": [syn.LABEL_GROUND],
           "vegetation": [syn.LABEL_VEGETATION], "objects": None}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--root", default=None, help="paths.root of that run")
    ap.add_argument("--frames", type=int, default=24, help="sampled map frames")
    args = ap.parse_args()
    summary = json.loads((args.run / "summary.json").read_text())
    root = args.root or str(Path(summary["dataset"]["root"]).parents[1])
    cfg = replace(Config(), **{"paths.root": root, "paths.data_dir": f"{root}/data",
                               "paths.cache_dir": f"{root}/features", "features.workers": 1})  # fmt: skip
    seq, _ = load_dataset(cfg.dataset, cfg.paths)
    sift = extract_sift(seq, cfg.features, cfg.paths.cache_dir)
    family = make_family(cfg.classifier)
    run_bank = load(args.run / "bank")  # the run's bank/ (its nuisance predictors, map poses)
    bank, places = run_bank.nuisance, np.asarray(run_bank.track.place)
    plan = syn.plan_city(summary["dataset"]["size"], cfg.dataset.city_seed)
    frames = np.linspace(1, len(seq) - 2, args.frames).round().astype(int)
    # matches with both neighbours, as the pipeline computes them
    matched = np.zeros(sift.n_features, bool)
    for f in frames:
        matched |= matched_rows(sift.descriptors, sift.offsets, np.array([f - 1, f, f + 1]))
    padded = pad_frames(sift, frames, multiple=128)
    x = jnp.asarray(scale_descriptors(padded.descriptors, bank.scaling)) * padded.mask[..., None]
    scores = score_queries(family, bank, x, places[frames])
    keep = np.asarray(evaluate.nuisance_keep(scores, jnp.asarray(padded.mask), 30.0))
    stats = {c: [0, 0, 0] for c in CLASSES}
    for b, f in enumerate(frames):
        _, ids = syn.render_frame(plan, int(f))
        n = int(padded.mask[b].sum())
        xy = padded.keypoints[b, :n, :2].round().astype(int)
        xy[:, 0] = xy[:, 0].clip(0, ids.shape[1] - 1)
        xy[:, 1] = xy[:, 1].clip(0, ids.shape[0] - 1)
        cls = ids[xy[:, 1], xy[:, 0]]
        rows = sift.offsets[f] + np.arange(n)
        for name, labels in CLASSES.items():
            sel = cls >= syn.OBJECT_ID0 if labels is None else np.isin(cls, labels)
            stats[name][0] += int(sel.sum())
            stats[name][1] += int(matched[rows][sel].sum())
            stats[name][2] += int((~keep[b, :n])[sel].sum())
    total = sum(v[0] for v in stats.values())
    print(f"{len(frames)} map frames of {seq.name}, nuisance bank of {args.run}\n")
    print("| class | share of keypoints | matched (mutual NN, negatives) | dropped at Tn=30 |")
    print("|---|---|---|---|")
    for name, (n, m, d) in stats.items():
        print(f"| {name} | {n / total:.1%} | {m / max(n, 1):.1%} | {d / max(n, 1):.1%} |")


if __name__ == "__main__":
    main()
