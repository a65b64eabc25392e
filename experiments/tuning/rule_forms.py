"""Run: ``python -m experiments.tuning.rule_forms 100 101 [-- OVERRIDES]``.

Which side of the soft nuisance rule moves recall@1 (issue 30): the default ranks by
``z(a) − w z(n)`` (both standardised per query), which demotes a likely nuisance *and* promotes
a feature the predictor calls surely static. Scored once per validation city, each form is
ranked and evaluated the pipeline's way: the rule off, the linear form at several weights, a
hinge ``z(a) − w max(z(n), c)`` (nuisance evidence only demotes), its mirror ``z(a) − w min(z(n),
c)`` (only promotes) and the linear form on the nuisance score's within-query percentile; with
``--border`` also the default less a prior on the distance to the image border, ``β max(0, 1 −
border / τ)`` (the wrong top-1s lie nearer the border: ``top1_failures``). Prints
each form's mean rank, recall@1, recall@10, AP and AUROC over the pooled queries, and its paired
difference from the default form in each, with the 95 % CI of the stratified bootstrap the
reports use (queries resampled within their city, ``evaluation.compare.bootstrap_sums``). About
1 min per city warm. Never run on the report cities.
"""

from __future__ import annotations

import argparse

import numpy as np

from experiments.tuning.top1_failures import border_px, cities_and_overrides, scored_city
from placechange_jax import ranking
from placechange_jax.evaluation import evaluate_queries
from placechange_jax.evaluation.compare import bootstrap_sums
from placechange_jax.evaluation.kinds import nuisance_shares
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
    kept = Ranked(s.anomaly, s.nuisance, mask, za, None)  # every form keeps every feature
    forms_ = forms(za, zn, mask, border_px(inputs, b) if border else None)
    return {name: evaluated(b, kept, score, city) for name, score in forms_.items()}


def evaluated(b, ranked: Ranked, score: np.ndarray, city: int) -> dict[str, np.ndarray]:
    """One form of a city: its per-query rank, AP and AUROC when ``ranked``'s survivors are
    ranked by ``score``, the share of its 10 best survivors on known nuisances (NaN where the
    dataset marks none), whether each query has a change to find and its city."""
    keep = np.asarray(ranked.keep)
    ranks = ranking.survivor_ranks(score, keep)
    r = evaluate_queries(b, ranked._replace(score=score, rank=ranks))
    out = {k: np.asarray(r[k], np.float64) for k in ("rank", "ap", "auroc")}
    out["nuisance10"] = (
        np.full(len(b.frames), np.nan)
        if b.on_nuisance is None
        else nuisance_shares(ranks, b.on_nuisance, b.nuisance_marked, 10)
    )
    out["positive"] = (np.asarray(b.inside) & np.asarray(b.mask)).any(1)
    out["city"] = np.full(len(b.frames), city)
    return out


METRICS = ("rank", "R@1", "R@10", "AP", "AUROC", "N@10")  # N@10: top-10 share on nuisances


def per_query(m: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each metric per query with a change to find (AP / AUROC NaN where undefined)."""
    rank = m["rank"]
    return {"rank": rank, "R@1": (rank == 1).astype(float), "R@10": (rank <= 10).astype(float),
            "AP": m["ap"], "AUROC": m["auroc"], "N@10": m["nuisance10"]}  # fmt: skip


def paired(form: dict, base: dict, city: np.ndarray) -> dict[str, tuple[float, float, float]]:
    """Each metric's mean difference form − base over the queries where both are defined, and
    its 95 % stratified-bootstrap CI (queries resampled within their city)."""
    out = {}
    for k in METRICS:
        d = form[k] - base[k]
        ok = np.isfinite(d)
        if not ok.any():  # e.g. N@10 where the dataset marks no nuisance
            out[k] = (float("nan"),) * 3
            continue
        sums = bootstrap_sums([d[ok]], city[ok])[:, 0] / max(int(ok.sum()), 1)
        out[k] = (float(d[ok].mean()), *map(float, np.percentile(sums, [2.5, 97.5])))
    return out


def _mean(v: np.ndarray) -> float:
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def report(per_city: list[dict[str, dict[str, np.ndarray]]], base: str) -> None:
    """Pools the cities' forms and prints each one's metrics over the queries with a change and
    its paired difference from the form ``base``."""
    pooled = {name: {k: np.concatenate([c[name][k] for c in per_city]) for k in ("rank", "ap",
              "auroc", "nuisance10", "positive", "city")} for name in per_city[0]}  # fmt: skip
    found = pooled[base]["positive"].astype(bool)  # the queries with a change to find
    city = pooled[base]["city"][found]
    per = {name: per_query({k: v[found] for k, v in m.items()}) for name, m in pooled.items()}
    print(f"{len(found)} queries, {int(found.sum())} with a change; each metric's paired "
          f"difference from {base} [95 % CI, resampled within each city]")  # fmt: skip
    print(f"{'form':22s} " + " ".join(f"{k:>6s}" for k in METRICS)
          + "".join(f"   Δ{k} [95 % CI]".ljust(29) for k in METRICS))  # fmt: skip
    for name, m in per.items():
        means = " ".join(f"{_mean(m[k]):6.3f}" if k != "rank" else f"{m[k].mean():6.1f}"
                         for k in METRICS)  # fmt: skip
        diffs = "".join(f"   {d:+.3f} [{lo:+.3f}, {hi:+.3f}]".ljust(29)
                        for d, lo, hi in paired(m, per[base], city).values())  # fmt: skip
        print(f"{name:22s} {means}{diffs}", flush=True)


def run_forms(doc: str, city, base: str) -> None:
    """A forms pilot's command line: ``CITIES [-- OVERRIDES]``, each city's forms by
    ``city(c, overrides)``, reported against the form ``base``."""
    args, extra = cities_and_overrides(argparse.ArgumentParser(description=doc.splitlines()[0]))
    report([city(c, extra) for c in args.cities], base)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--border", action="store_true", help="also the border prior's forms")
    args, extra = cities_and_overrides(ap)
    report([_city(c, extra, args.border) for c in args.cities], DEFAULT)


if __name__ == "__main__":
    main()
