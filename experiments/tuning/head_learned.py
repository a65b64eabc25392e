"""Run: ``python -m experiments.tuning.head_learned 100 101 102 103 104 [-- OVERRIDES]``.

Whether the head signals of ``head_signals`` order a head better together than the shipped
support alone (issue 30's recall@1): in every query whose 10 best survivors mix true changes and
static features, each signal is z-scored within its head, a logistic regression (scikit-learn,
the ``bench`` extra) is fitted on the other validation cities' heads (leave one city out), and
the held-out heads are ordered by its score. Signals: the score, the change score, the support
at σ 16 / 32 / 64 / 128 px and its count form, the σ 32 support of percentiles and of change
scores, the nuisance score, the keypoint's size and its distance to the border; not the image
row, a property of the synthetic camera (``docs/results.md``, fifth pass). Prints each fold's
coefficients and the share of held-out heads whose first feature is a change, shipped (the σ 32
mean) against learned, with the paired difference's 95 % bootstrap CI over heads. About 1 min
per city warm. Never run on the report cities.
"""

from __future__ import annotations

import argparse

import numpy as np

from experiments.tuning.head_signals import head_signals
from experiments.tuning.top1_failures import cities_and_overrides

SIGNALS = ("score", "change score", "mean16", "mean32", "mean64", "mean128", "count16",
           "count32", "count64", "mean32 of percentiles", "mean32 of change scores",
           "-nuisance", "size", "border")  # fmt: skip
SHIPPED = "mean32"


def head_matrix(sig: dict, names: tuple[str, ...]) -> np.ndarray:
    """(K, S) the head's signals, each z-scored within the head (0 where constant)."""
    cols = []
    for name in names:
        v = np.asarray(sig[name], np.float64)
        sd = v.std()
        cols.append((v - v.mean()) / sd if sd > 0 else np.zeros_like(v))
    return np.stack(cols, 1)


def main() -> None:
    from sklearn.linear_model import LogisticRegression

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args, extra = cities_and_overrides(ap)
    heads = {c: [r for r in head_signals(c, extra) if r is not None] for c in args.cities}
    names = tuple(n for n in SIGNALS if all(n in s for c in heads for _, s in heads[c]))
    shipped, learned = [], []
    for held in args.cities:
        train = [r for c in args.cities if c != held for r in heads[c]]
        x = np.concatenate([head_matrix(s, names) for _, s in train])
        y = np.concatenate([label for label, _ in train])
        model = LogisticRegression(C=1.0, max_iter=2000).fit(x, y)
        for label, sig in heads[held]:
            shipped.append(label[np.argmax(sig[SHIPPED])])
            learned.append(label[np.argmax(model.decision_function(head_matrix(sig, names)))])
        coef = ", ".join(f"{n} {w:+.2f}" for n, w in zip(names, model.coef_[0], strict=True))
        print(f"held out {held} ({len(heads[held])} mixed heads): {coef}")
    a, b = np.asarray(shipped, float), np.asarray(learned, float)
    rng = np.random.default_rng(0)
    boot = [(b[i] - a[i]).mean() for i in (rng.integers(0, len(a), len(a)) for _ in range(4000))]
    lo, hi = np.percentile(boot, [2.5, 97.5])
    print(
        f"{len(a)} mixed heads, top-1 a change: shipped {a.mean():.3f}, learned {b.mean():.3f}, "
        f"difference {(b - a).mean():+.3f} [{lo:+.3f}, {hi:+.3f}]"
    )


if __name__ == "__main__":
    main()
