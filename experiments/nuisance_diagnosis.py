"""Why each nuisance option helps or hurts on a synthetic city: what it drops, by scene class.

    python -m experiments.nuisance_diagnosis --run RUN_DIR [RUN_DIR ...] [--figure PNG]

For the map frames of finished runs of one synthetic city (their cached SIFT features and their
nuisance banks), re-renders each sampled frame's per-pixel class image and reports, per run and
class (facade, ground, vegetation, parked objects — where the changes are): the share of SIFT
keypoints, the share the run's matcher (``nuisance.matcher``) calls non-nuisance, and the share
its nuisance filter drops (the run's ``nuisance.drop`` rule and Tn), applied to each frame with
its own place's predictor. A filter that helps drops vegetation and keeps parked objects.
``--figure`` draws the dropped shares as grouped bars. About 20 s per run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from placechange_jax.bank import family_of, load
from placechange_jax.config import Config, replace
from placechange_jax.data import load_dataset
from placechange_jax.data import synthetic as syn
from placechange_jax.features import extract_sift, pad_frames
from placechange_jax.pipeline import cached_matches
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.ranking import keep as evaluation
from placechange_jax.ranking.score import score_queries

CLASSES = {"facade": [syn.LABEL_FACADE], "ground": [syn.LABEL_GROUND],
           "vegetation": [syn.LABEL_VEGETATION], "objects": None}  # fmt: skip
NUISANCE_KEYS = ("matcher", "ratio", "min_track", "ratio_test", "drop", "tn", "positives")


def run_config(run: Path, root: str | None) -> tuple[Config, dict]:
    """The settings a diagnosis needs, read back from the run's ``summary.json``."""
    summary = json.loads((run / "summary.json").read_text())
    root = root or str(Path(summary["dataset"]["root"]).parents[1])
    n = summary["settings"]["nuisance"]
    d = summary["dataset"]
    cfg = replace(Config(), **{
        "paths.root": root, "paths.data_dir": f"{root}/data", "paths.cache_dir": f"{root}/features",
        "features.workers": 1, "features.progress": False, "dataset.size": d["size"],
        "dataset.city_seed": d["city_seed"],
        **{f"nuisance.{k}": n[k] for k in NUISANCE_KEYS},
    })  # fmt: skip
    return cfg, summary


def diagnose(run: Path, root: str | None, n_frames: int) -> dict[str, list[float]]:
    """Per class: [keypoint share, matched share, dropped share] over sampled map frames."""
    cfg, summary = run_config(run, root)
    if summary["dataset"]["name"] != "synthetic":
        raise SystemExit(f"{run}: a {summary['dataset']['name']} run; the diagnosis needs the "
                         "synthetic city's per-pixel classes")  # fmt: skip
    seq, _ = load_dataset(cfg.dataset, cfg.paths)
    sift = extract_sift(seq, cfg.features, cfg.paths.cache_dir)
    run_bank = load(run / "bank")  # the run's bank/ (its nuisance predictors, map poses)
    if run_bank.nuisance is None:
        raise SystemExit(f"{run}: the nuisance stage was off in this run")
    family = family_of(run_bank.manifest, "nuisance")
    bank, places = run_bank.nuisance, np.asarray(run_bank.track.place)
    plan = syn.plan_city(cfg.dataset.size, cfg.dataset.city_seed)
    matched = cached_matches(seq, sift, np.arange(len(seq)), cfg)  # the run's matcher
    frames = np.linspace(1, len(seq) - 2, n_frames).round().astype(int)
    padded = pad_frames(sift, frames, multiple=128)
    x = jnp.asarray(scale_descriptors(padded.descriptors, bank.scaling)) * padded.mask[..., None]
    scores = score_queries(family, bank, x, places[frames])
    mask = jnp.asarray(padded.mask)
    if cfg.nuisance.drop == "decision":
        keep = evaluation.nuisance_keep_decision(scores, mask)
    else:
        keep = evaluation.nuisance_keep(scores, mask, cfg.nuisance.tn)
    keep = np.asarray(keep)
    counts = {c: [0, 0, 0] for c in CLASSES}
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
            counts[name][0] += int(sel.sum())
            counts[name][1] += int(matched[rows][sel].sum())
            counts[name][2] += int((~keep[b, :n])[sel].sum())
    total = sum(v[0] for v in counts.values())
    return {c: [n / total, m / max(n, 1), d / max(n, 1)] for c, (n, m, d) in counts.items()}


def label_of(run: Path) -> str:
    """A run's name: its study row (``sweep/<row>/<job>``) or its directory."""
    return run.parent.name if run.parent.parent.name == "sweep" else run.name


def figure(rows: dict[str, dict[str, list[float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 3.4))
    width = 0.8 / len(rows)
    for i, (label, stats) in enumerate(rows.items()):
        xs = np.arange(len(CLASSES)) + i * width
        ax.bar(xs, [100 * stats[c][2] for c in CLASSES], width, label=label)
    ax.set_xticks(np.arange(len(CLASSES)) + 0.4 - width / 2, list(CLASSES))
    ax.set_ylabel("% of the class's keypoints dropped")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, nargs="+", required=True)
    ap.add_argument("--root", default=None, help="paths.root of those runs")
    ap.add_argument("--frames", type=int, default=24, help="sampled map frames")
    ap.add_argument("--figure", type=Path, default=None, help="grouped bars of the dropped shares")
    ap.add_argument("--labels", default=None, help="comma-separated names of the runs")
    args = ap.parse_args()
    labels = args.labels.split(",") if args.labels else [label_of(r) for r in args.run]
    if len(labels) != len(args.run):
        ap.error(f"--labels: {len(labels)} names for {len(args.run)} runs")
    rows = {k: diagnose(r, args.root, args.frames) for k, r in zip(labels, args.run, strict=True)}
    share = next(iter(rows.values()))
    print(f"{args.frames} map frames; keypoint share by class: "
          + ", ".join(f"{c} {share[c][0]:.1%}" for c in CLASSES) + "\n")  # fmt: skip
    print("| run | " + " | ".join(f"{c}: matched / dropped" for c in CLASSES) + " |")
    print("|---" * (len(CLASSES) + 1) + "|")
    for label, stats in rows.items():
        cells = [f"{stats[c][1]:.0%} / {stats[c][2]:.0%}" for c in CLASSES]
        print(f"| {label} | " + " | ".join(cells) + " |")
    if args.figure:
        figure(rows, args.figure)
        print(f"\nwrote {args.figure}")


if __name__ == "__main__":
    main()
