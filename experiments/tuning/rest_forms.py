"""Run: ``python -m experiments.tuning.rest_forms 100 101 102 103 104 [-- OVERRIDES]``.

How the survivors past the head should be ranked (issue 30's AP and AUROC): a change is a
region, so a feature's change score can borrow its neighbours' evidence. Scored once per
validation city, each form keeps the shipped head (the 10 best survivors under the rule,
re-ordered by their support) and ranks every other survivor by its change score blended with
the Gaussian-weighted mean change score of the query's features around it,
``(1 − w) · a + w · ā`` at σ 16 / 32 px and w 0.25 / 0.5 / 1 (``head.rest_weight``,
``head.rest_sigma``: ``ranking/head.py``), then the nuisance rule; at σ 16 also with the head's
10 protected survivors raised to 30 and 100, and the whole ranking blended (no protected head:
what PatchCore's blurred map does). Prints each form's rank, recall@1 / @10, AP, AUROC and the
top 10's nuisance share over the queries with a change, paired against the head alone (w 0)
with the 95 % CI of the reports' stratified bootstrap. About 1 min per city warm. Never run on
the report cities.
"""

from __future__ import annotations

import numpy as np

from experiments.tuning.rule_forms import evaluated, run_forms
from experiments.tuning.top1_failures import scored_city
from placechange_jax import ranking
from placechange_jax.ranking import Head, Rule
from placechange_jax.ranking.head import below_head, head_order, rest_scores
from placechange_jax.ranking.rule import ranking_scores

BASE = "head alone (w 0)"
HEAD = Head(10, 32.0)  # the shipped head


def forms(s, rule: Rule, keep, mask, xy) -> dict[str, np.ndarray]:
    """{name: (Q, F) ranking scores}: the head alone, then each blend past a protected head."""
    score = head_order(HEAD, ranking_scores(rule, s.anomaly, s.nuisance, mask), keep, xy)
    out = {BASE: score}
    for sigma in (16, 32):
        for w in (0.25, 0.5, 1.0):
            blend = rest_scores(HEAD._replace(rest_weight=w, rest_sigma=sigma), s.anomaly, mask, xy)
            rest = np.asarray(ranking_scores(rule, blend, s.nuisance, mask))
            sizes = (10, 30, 100, 0) if sigma == 16 else (10,)
            for size in sizes:
                name = f"s{sigma} w{w} " + (f"past {size}" if size else "everywhere")
                out[name] = below_head(score, rest, keep, size)
    return out


def _city(city: int, extra: list[str]) -> dict[str, dict[str, np.ndarray]]:
    cfg, _, _, b, s = scored_city(city, extra)
    rule = Rule.of_config(cfg.nuisance)
    ranked = ranking.order(s, rule, b.mask)  # the rule's survivors (the head off)
    keep, xy = np.asarray(ranked.keep), np.nan_to_num(np.asarray(b.xy, np.float32))
    return {name: evaluated(b, ranked, score, city)
            for name, score in forms(s, rule, keep, np.asarray(b.mask), xy).items()}  # fmt: skip


if __name__ == "__main__":
    run_forms(__doc__, _city, BASE)
