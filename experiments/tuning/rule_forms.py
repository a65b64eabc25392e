"""Run: ``python -m experiments.tuning.rule_forms 100 101 [-- OVERRIDES]``.

Which side of the soft nuisance rule moves recall@1 (issue 30): the default ranks by
``z(a) − w z(n)`` (both standardised per query), which demotes a likely nuisance *and* promotes
a feature the predictor calls surely static. Scored once per validation city, each form is
ranked and evaluated the pipeline's way: the rule off, the linear form at several weights, a
hinge ``z(a) − w max(z(n), c)`` (nuisance evidence only demotes), its mirror ``z(a) − w min(z(n),
c)`` (only promotes) and the linear form on the nuisance score's within-query percentile; with
``--border`` also the default less a prior on the distance to the image border, ``β max(0, 1 −
border / τ)`` (the wrong top-1s lie nearer the border: ``top1_failures``). Prints
each form's mean rank, recall@1, recall@10, AP and AUROC over the pooled queries, and the paired
95 % bootstrap CI of its recall@1 and mean-rank difference against the default form. About
1 min per city warm. Never run on the report cities.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from experiments.tuning.top1_failures import scored_city
from placechange_jax import ranking
from placechange_jax.evaluation import evaluate_queries
from placechange_jax.ranking import Ranked
from placechange_jax.ranking.rule import standardise

DEFAULT = "linear w0.5"


def percentile(z: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each real feature's share of its query's real features below it, centred on 0."""
    order = np.argsort(np.where(mask, z, np.inf), axis=1, kind="stable")
    r = np.empty_like(order)
    np.put_along_axis(r, order, np.arange(z.shape[1])[None], axis=1)
    n = np.maximum(mask.sum(1, keepdims=True), 1)
    return np.where(mask, (r + 0.5) / n - 0.5, 0.0)


def forms(za, zn, mask, border=None) -> dict[str, np.ndarray]:
    """Every ranking score the study compares, by name (``border``: (Q, F) px to the image's
    edge, for the border prior's forms)."""
    out = {"off": za}
    out |= {f"linear w{w:g}": za - w * zn for w in (0.25, 0.5, 0.75, 1.0)}
    for w in (0.5, 1.0):
        out |= {f"hinge w{w:g} c{c:g}": za - w * np.maximum(zn, c) for c in (-1.0, -0.5, 0.0)}
        out |= {f"promote w{w:g} c{c:g}": za - w * np.minimum(zn, c) for c in (0.0, 0.5, 1.0)}
    out |= {f"percentile w{w:g}": za - w * percentile(zn, mask) for w in (1.0, 2.0)}
    if border is not None:
        for tau in (48, 96, 160):
            near = np.clip(1 - border / tau, 0, 1)
            out |= {f"border t{tau} b{b:g}": za - 0.5 * zn - b * near for b in (0.5, 1.0)}
    return out


def _city(city: int, extra: list[str], border: bool) -> dict[str, dict[str, np.ndarray]]:
    _, inputs, _, b, s = scored_city(city, extra)
    mask = np.asarray(b.mask)
    za = standardise(s.anomaly, mask)
    zn = np.zeros_like(za) if s.nuisance is None else standardise(s.nuisance, mask)
    edge = None
    if border:
        h, w = cv2.imread(str(inputs.seq.path(int(b.frames[0]))), cv2.IMREAD_GRAYSCALE).shape
        x, y = np.asarray(b.xy)[..., 0], np.asarray(b.xy)[..., 1]
        edge = np.minimum.reduce([x, y, w - x, h - y])
    out = {}
    for name, score in forms(za, zn, mask, edge).items():
        ranks = ranking.survivor_ranks(score, mask)
        r = evaluate_queries(b, Ranked(s.anomaly, s.nuisance, mask, score, ranks))
        out[name] = {k: np.asarray(r[k], np.float64) for k in ("rank", "ap", "auroc")}
        out[name]["positive"] = (np.asarray(b.inside) & mask).any(1)
    return out


def _ci(diff: np.ndarray, rng: np.random.Generator, n: int = 2000) -> tuple[float, float]:
    means = diff[rng.integers(0, len(diff), (n, len(diff)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cities", nargs="+", type=int)
    ap.add_argument("--border", action="store_true", help="also the border prior's forms")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args, extra = ap.parse_args(argv[:cut]), argv[cut + 1 :]  # after "--": config overrides
    per_city = [_city(c, extra, args.border) for c in args.cities]
    pooled = {name: {k: np.concatenate([c[name][k] for c in per_city]) for k in ("rank", "ap",
              "auroc", "positive")} for name in per_city[0]}  # fmt: skip
    rng = np.random.default_rng(0)
    base = pooled[DEFAULT]
    found = base["positive"].astype(bool)  # the queries with a change to find
    print(f"{len(found)} queries, {int(found.sum())} with a change; paired against {DEFAULT}")
    print(f"{'form':22s} {'rank':>6s} {'R@1':>6s} {'R@10':>6s} {'AP':>6s} {'AUROC':>6s}"
          "   ΔR@1 [95 % CI]        Δrank [95 % CI]")  # fmt: skip
    for name, m in pooled.items():
        rank = m["rank"][found]
        r1, r1b = (rank == 1).astype(float), (base["rank"][found] == 1).astype(float)
        lo1, hi1 = _ci(r1 - r1b, rng)
        lor, hir = _ci(rank - base["rank"][found], rng)
        print(f"{name:22s} {rank.mean():6.1f} {r1.mean():6.3f} {(rank <= 10).mean():6.3f} "
              f"{np.nanmean(m['ap']):6.3f} {np.nanmean(m['auroc']):6.3f}   "
              f"{(r1 - r1b).mean():+.3f} [{lo1:+.3f}, {hi1:+.3f}]   "
              f"{(rank - base['rank'][found]).mean():+6.1f} [{lor:+.1f}, {hir:+.1f}]")  # fmt: skip


if __name__ == "__main__":
    main()
