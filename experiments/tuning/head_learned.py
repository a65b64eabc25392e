"""Run: ``python -m experiments.tuning.head_learned 100 101 102 103 104 [--drop border] [--on
'dataset=pcd dataset.root=PATH dataset.pairs=0:50'] [-- OVERRIDES]``.

Whether the head signals of ``head_signals`` order a head better together than the shipped
support alone (issue 30's recall@1): in every query whose 10 best survivors mix true changes and
static features, each signal is z-scored within its head, a logistic regression (scikit-learn,
the ``bench`` extra) is fitted on the other validation cities' heads (leave one city out), and
the held-out heads are ordered by its score. Signals: the score, the change score, the support
at σ 16 / 32 / 64 / 128 px and its count form, the σ 32 support of percentiles and of change
scores, the nuisance score, the keypoint's size and its distance to the border; not the image
row, a property of the synthetic camera (``docs/results.md``, fifth pass). Prints each fold's
coefficients and the share of held-out heads whose first feature is a change, shipped (the σ 32
mean) against learned, with the paired difference's 95 % CI (the reports' bootstrap, heads
resampled within their city). ``--drop`` also runs everything again without those signals; each
``--on OVERRIDES`` (a validation set of another dataset, scored as city 0) is ordered by a model
fitted on all the cities' heads, with the signals both have (a real walk has no nuisance
score). About 1 min per city warm. Never run on the report sets.
"""

from __future__ import annotations

import argparse
import shlex

import numpy as np

from experiments.tuning.head_signals import _z, head_signals
from experiments.tuning.top1_failures import cities_and_overrides
from placechange_jax.evaluation.compare import bootstrap_sums

SIGNALS = ("score", "change score", "mean16", "mean32", "mean64", "mean128", "count16",
           "count32", "count64", "mean32 of percentiles", "mean32 of change scores",
           "-nuisance", "size", "border")  # fmt: skip
SHIPPED = "mean32"


def head_matrix(sig: dict, names: tuple[str, ...]) -> np.ndarray:
    """(K, S) the head's signals, each z-scored within the head (``head_signals._z``)."""
    return np.stack([_z(np.asarray(sig[n], np.float64)) for n in names], 1)


def _fit(heads: list, names: tuple[str, ...]):
    from sklearn.linear_model import LogisticRegression

    x = np.concatenate([head_matrix(s, names) for _, s in heads])
    y = np.concatenate([label for label, _ in heads])
    return LogisticRegression(C=1.0, max_iter=2000).fit(x, y)


def _compare(model, heads: list, names: tuple[str, ...]) -> tuple[list, list]:
    """Per head, whether its first feature is a change: by the shipped support, by ``model``."""
    shipped = [label[np.argmax(sig[SHIPPED])] for label, sig in heads]
    learned = [label[np.argmax(model.decision_function(head_matrix(sig, names)))]
               for label, sig in heads]  # fmt: skip
    return shipped, learned


def _summary(what: str, shipped: list, learned: list, group) -> str:
    """The two shares and their paired difference's 95 % CI (the reports' bootstrap, heads
    resampled within their ``group``: the city)."""
    a, b = np.asarray(shipped, float), np.asarray(learned, float)
    lo, hi = np.percentile(bootstrap_sums([b - a], group)[:, 0] / len(a), [2.5, 97.5])
    return (f"{what}: {len(a)} mixed heads, top-1 a change: shipped {a.mean():.3f}, learned "
            f"{b.mean():.3f}, difference {(b - a).mean():+.3f} [{lo:+.3f}, {hi:+.3f}]")  # fmt: skip


def _names(*head_sets, drop=()) -> tuple[str, ...]:
    """The signals every head of every set has, less ``drop``."""
    every = [s for heads in head_sets for _, s in heads]
    return tuple(n for n in SIGNALS if n not in drop and all(n in s for s in every))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drop", action="append", default=[], help="a signal to leave out")
    ap.add_argument("--on", action="append", default=[], help="overrides of another set")
    args, extra = cities_and_overrides(ap)
    heads = {c: [r for r in head_signals(c, extra) if r is not None] for c in args.cities}
    city = np.concatenate([np.full(len(heads[c]), c) for c in args.cities])
    everything = [r for c in args.cities for r in heads[c]]
    others = [[r for r in head_signals(0, shlex.split(on)) if r is not None] for on in args.on]
    # every signal, then (with --drop) the same without the dropped ones
    for drop in ((), tuple(args.drop)) if args.drop else ((),):
        names = _names(*heads.values(), drop=drop)
        print(f"-- signals: {', '.join(names)}")
        shipped, learned = [], []
        for held in args.cities:
            model = _fit([r for c in args.cities if c != held for r in heads[c]], names)
            a, b = _compare(model, heads[held], names)
            shipped, learned = shipped + a, learned + b
            coef = ", ".join(f"{n} {w:+.2f}" for n, w in zip(names, model.coef_[0], strict=True))
            print(f"held out {held} ({len(heads[held])} mixed heads): {coef}")
        print(_summary("cities, each held out", shipped, learned, city))
        for on, other in zip(args.on, others, strict=True):
            both = _names(everything, other, drop=drop)
            fitted = _fit(everything, both)
            left = ", ".join(n for n in SIGNALS if n not in both) or "nothing"
            print(_summary(f"{on} (without {left})", *_compare(fitted, other, both),
                           np.zeros(len(other))))  # fmt: skip


if __name__ == "__main__":
    main()
