"""Run: ``python -m experiments.tuning.head_forms 100 101 [--ref FORM] [-- OVERRIDES]``.

Which re-ordering of each query's head raises recall@1 (issue 30): the rule's order ranks first
a static feature that scores high alone (``top1_failures``), while a change is an object whose
features are novel together. Scored once per validation city, each query's best ``size``
survivors under the default rule are re-ordered by their spatial support (``ranking/head.py``):
``mean``, the Gaussian-weighted (σ px) mean ranking score of the survivors around each (the
shipped rule, ``head.size`` / ``head.sigma``), or ``top50``, the Gaussian-weighted count of the
query's 50 best survivors around each, for σ 16 / 32 / 64 and heads of 5 / 10 / 20; then, at
σ 32 and heads of 10 / 20, the mean without the feature itself (shrunk to the query's median), a
centre-surround difference and a blend with the feature's own score. Prints each
form's mean rank, recall@1, recall@10, AP and AUROC over the queries with a change and its
paired difference from the rule's own order (``head.size=0``) with the 95 % CI of the reports'
stratified bootstrap (``rule_forms.paired``). About 1 min per city warm. Never run on the report
cities.
"""

from __future__ import annotations

import argparse

import numpy as np

from experiments.tuning.rule_forms import evaluated, report
from experiments.tuning.top1_failures import cities_and_overrides, scored_city
from placechange_jax import ranking
from placechange_jax.ranking import Head, Rule
from placechange_jax.ranking.head import head_order

SIGMAS, HEADS, TOP = (16, 32, 64), (5, 10, 20), 50
BASE = "rule order (head off)"


def top_support(score, keep, xy, size: int, sigma: float) -> np.ndarray:
    """The ``top50`` form: the head re-ordered by the Gaussian-weighted count of the query's
    ``TOP`` best survivors around each (itself not counted); the head keeps its own values."""
    count = lambda d2, sv, sh, own: _gauss(d2, sigma).sum(1) - 1.0  # noqa: E731
    return reordered(score, keep, xy, size, count, pool=TOP)


def reordered(score, keep, xy, size: int, support, pool: int | None = None) -> np.ndarray:
    """Each query's head re-ordered by ``support(d2, pool's scores, head's scores, is_self)``
    ((K,) values, higher first) over its ``pool`` best survivors (all of them if None); the
    head keeps its own values."""
    out = score.copy()
    for q in range(len(score)):
        surv = np.flatnonzero(keep[q])
        if not len(surv):
            continue
        ranked = surv[np.argsort(-score[q, surv], kind="stable")]
        head, near = ranked[:size], ranked[:pool] if pool is not None else surv
        d2 = ((xy[q, head][:, None] - xy[q, near][None]) ** 2).sum(-1)
        sup = support(d2, score[q, near], score[q, head], head[:, None] == near[None])
        out[q, head[np.argsort(-sup, kind="stable")]] = score[q, head]
    return out


def _gauss(d2, sigma):
    return np.exp(-d2 / (2 * sigma**2))


def neighbours_only(sigma: float, prior: float):
    """The mean of the survivors around each, itself left out, shrunk to the query's median
    survivor by ``prior`` pseudo-counts (a lone feature gets the median, not its own score)."""

    def support(d2, sv, sh, own):
        w = np.where(own, 0.0, _gauss(d2, sigma))
        return (w @ sv + prior * np.median(sv)) / (w.sum(1) + prior)

    return support


def centre_surround(inner: float, outer: float):
    """The mean around each at ``inner`` px less the mean at ``outer`` px (an object stands out
    of its surroundings; a foliage patch does not)."""

    def support(d2, sv, sh, own):
        wi, wo = _gauss(d2, inner), _gauss(d2, outer)
        return (wi @ sv) / wi.sum(1) - (wo @ sv) / wo.sum(1)

    return support


def blended(sigma: float, lam: float):
    """``lam`` × the mean support + (1 − ``lam``) × the feature's own score."""

    def support(d2, sv, sh, own):
        w = _gauss(d2, sigma)
        return lam * (w @ sv) / w.sum(1) + (1 - lam) * sh

    return support


def forms(score, keep, xy) -> dict[str, np.ndarray]:
    out = {BASE: score}
    for sigma in SIGMAS:
        for size in HEADS:
            out[f"mean s{sigma} head{size}"] = head_order(Head(size, sigma), score, keep, xy)
            out[f"top{TOP} s{sigma} head{size}"] = top_support(score, keep, xy, size, sigma)
    for size in (10, 20):  # the fifth pass's forms (docs/results.md)
        for prior in (0.5, 1.0, 2.0):
            out[f"neighbours p{prior} s32 head{size}"] = reordered(
                score, keep, xy, size, neighbours_only(32, prior)
            )
        for outer in (96, 128):
            out[f"centre-surround 32/{outer} head{size}"] = reordered(
                score, keep, xy, size, centre_surround(32, outer)
            )
        out[f"blend 0.5 s32 head{size}"] = reordered(score, keep, xy, size, blended(32, 0.5))
    return out


def _city(city: int, extra: list[str]) -> dict[str, dict[str, np.ndarray]]:
    cfg, _, _, b, s = scored_city(city, extra)
    ranked = ranking.order(s, Rule.of_config(cfg.nuisance), b.mask)  # the rule, head off
    keep, xy = np.asarray(ranked.keep), np.nan_to_num(np.asarray(b.xy, np.float32))
    return {name: evaluated(b, ranked, score, city)
            for name, score in forms(np.asarray(ranked.score), keep, xy).items()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default=BASE, help="the form every other is paired against, e.g. "
                    "'mean s32 head10' (the shipped head)")  # fmt: skip
    args, extra = cities_and_overrides(ap)
    report([_city(c, extra) for c in args.cities], args.ref)


if __name__ == "__main__":
    main()
