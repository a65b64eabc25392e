"""Run: ``python -m experiments.tuning.head_signals 100 101 102 103 104 [-- OVERRIDES]``.

What could order a query's head better than its support (issue 30's recall@1): for every query
whose 10 best survivors under the default rule mix true changes and static features, how well
each per-feature signal separates the two inside the head — the within-head AUC (the chance that
a change in the head scores above a static feature there) and the share of those queries whose
head's top feature by the signal is a change. Signals: the ranking score itself, the Gaussian-
weighted mean of the survivors' scores around each feature at σ 16 / 32 / 64 / 128 px (the
shipped head at 32), the same over their percentile ranks or the pre-rule change scores, the
weighted count of survivors nearby, the nuisance score, the keypoint's size, its distance to the
image border and its image row (``--geometry``: also the geometry-verified memory's distance and
its ratio to the plain one, each city scored twice more); then the σ 32 and 64 means blended
with a per-head z-score of size, border or row. About 1 min per city warm. Never run on the
report cities.
"""

from __future__ import annotations

import argparse

import numpy as np

from experiments.tuning.top1_failures import border_px, cities_and_overrides, scored_city
from placechange_jax import ranking
from placechange_jax.ranking import Rule

HEAD = 10


def _weights(at: np.ndarray, xy: np.ndarray, sigmas) -> dict[int, np.ndarray]:
    """{σ: (K, N) Gaussian weights of the survivors ``xy`` around each of ``at``}, the
    distances computed once."""
    d2 = ((at[:, None] - xy[None]) ** 2).sum(-1)
    return {sigma: np.exp(-d2 / (2 * sigma**2)) for sigma in sigmas}


def _weighted_mean(w: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(K,) the ``w``-weighted mean of ``values`` around each head feature (itself included)."""
    return (w @ values) / w.sum(1)


def _percentiles(v: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(v, kind="stable"), kind="stable") / max(len(v) - 1, 1)


GEOMETRY = ["anomaly.normalise=none", "anomaly.geometry=homography"]


def head_signals(
    city: int, extra: list[str], geometry: bool = False
) -> list[tuple[np.ndarray, dict] | None]:
    """Per query with a full head: (which head features are changes, {signal: (K,) values}),
    or None where the head is all changes or all static (no signal can reorder it usefully).
    With ``geometry`` also the geometry-verified memory's distance (the nearest row its query's
    model places at the feature: "seen here") and its ratio to the plain distance."""
    cfg, inputs, _, b, s = scored_city(city, extra)
    placed = plain = None
    if geometry:
        placed = np.asarray(scored_city(city, [*extra, *GEOMETRY])[4].anomaly)
        w0 = [*extra, *GEOMETRY, "anomaly.geometry_weight=0"]
        plain = np.asarray(scored_city(city, w0)[4].anomaly)
    ranked = ranking.order(s, Rule.of_config(cfg.nuisance), b.mask)
    keep, score = np.asarray(ranked.keep), np.asarray(ranked.score)
    anomaly = np.asarray(ranked.anomaly)
    nuisance = None if ranked.nuisance is None else np.asarray(ranked.nuisance)
    xy = np.nan_to_num(np.asarray(b.xy, np.float32))[..., :2]
    inside, sizes, border = np.asarray(b.inside), np.asarray(b.sizes), border_px(inputs, b)
    out = []
    for q in range(len(score)):
        surv = np.flatnonzero(keep[q])
        if len(surv) < HEAD:
            continue
        head = surv[np.argsort(-score[q, surv], kind="stable")][:HEAD]
        label = inside[q, head]
        if label.all() or not label.any():
            out.append(None)
            continue
        at = xy[q, head]
        sig = {"score": score[q, head], "change score": anomaly[q, head]}
        w = _weights(at, xy[q, surv], (16, 32, 64, 128))
        for sigma, ws in w.items():
            sig[f"mean{sigma}"] = _weighted_mean(ws, score[q, surv])
            sig[f"count{sigma}"] = ws.sum(1) - 1.0  # the weights less its own
        sig["mean32 of percentiles"] = _weighted_mean(w[32], _percentiles(score[q, surv]))
        sig["mean32 of change scores"] = _weighted_mean(w[32], anomaly[q, surv])
        if nuisance is not None:
            sig["-nuisance"] = -nuisance[q, head]
        sig["size"], sig["border"], sig["row"] = sizes[q, head], border[q, head], at[:, 1]
        if placed is not None:
            sig["placed distance"] = placed[q, head]
            sig["placed / plain"] = placed[q, head] / np.maximum(plain[q, head], 1e-6)
        out.append((label, sig))
    return out


def _auc(label: np.ndarray, v: np.ndarray) -> float:
    p, n = v[label][:, None], v[~label][None]
    return float((p > n).mean() + 0.5 * (p == n).mean())


def _z(v: np.ndarray) -> np.ndarray:
    sd = v.std()
    return (v - v.mean()) / sd if sd > 0 else np.zeros_like(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--geometry", action="store_true", help="also the placed distance's signals")
    args, extra = cities_and_overrides(ap)
    rows = [r for c in args.cities for r in head_signals(c, extra, args.geometry)]
    mixed = [r for r in rows if r is not None]
    print(f"{len(rows)} queries with a full head of {HEAD}; {len(mixed)} mix changes and static")
    print(f"{'signal':28s} {'AUC':>6s} {'top-1 a change':>15s}")
    for name in mixed[0][1]:
        auc = np.mean([_auc(label, sig[name]) for label, sig in mixed])
        top = np.mean([label[np.argmax(sig[name])] for label, sig in mixed])
        print(f"{name:28s} {auc:6.3f} {top:15.3f}")
    blends = ("size", "border", "row") + (("placed / plain",) if args.geometry else ())
    for base in ("mean32", "mean64"):
        for other in blends:
            for lam in (0.25, 0.5, 1.0):
                top = np.mean([label[np.argmax(_z(sig[base]) + lam * _z(sig[other]))]
                               for label, sig in mixed])  # fmt: skip
                print(f"{f'{base} + {lam} z({other})':28s} {'':6s} {top:15.3f}")


if __name__ == "__main__":
    main()
