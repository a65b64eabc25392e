"""Run: ``python -m experiments.tuning.head_size 100 101 102 103 104 [-- OVERRIDES]``
(``PILOT_ONLY=40,20``: that form and the default alone, as on the report sets).

A pilot of the thirteenth pass (docs/results.md): how long the head should be. The ninth pass
chose a head of 20 against 10 with the absence in its order, and the tenth found 15 worse; no
longer head was measured. A query that takes the absence (``Absence.on``: its reference frame
found well enough) and one that does not (TSUNAMI's, 71 % of the walk's) need not want the same
length: there the head is ordered by its support alone, which the ninth pass found to lift
foliage. Each city is scored once with the shipped default; each form re-orders it with a head
of ``on`` survivors for the queries that take the absence and ``off`` for the others. Paired
against the default (20 / 20) with the reports' stratified-bootstrap CI. The longer head for
the absence's queries became ``head.absent_size`` (not the default: at 40 the cities gain and
the real walk loses its mean rank). Never run on the report sets but with ``PILOT_ONLY``.
"""

from __future__ import annotations

import os

import numpy as np

from experiments.tuning.rule_forms import evaluated, run_forms
from experiments.tuning.top1_failures import scored_city
from placechange_jax import ranking
from placechange_jax.ranking import Head, Rule

BASE = "on 20, off 20"
# (on, off); (40, 40): the same length for every query
SIZES = [(20, 20), (25, 20), (30, 20), (40, 20), (50, 20), (60, 20), (20, 10), (40, 10), (40, 40)]
if os.environ.get("PILOT_ONLY"):  # the chosen form alone, e.g. "40,20" (as on the report sets)
    SIZES = [(20, 20), tuple(int(n) for n in os.environ["PILOT_ONLY"].split(","))]


def _city(city: int, extra: list[str]) -> dict[str, dict[str, np.ndarray]]:
    cfg, _, _, b, s = scored_city(city, extra)
    rule, head = Rule.of_config(cfg.nuisance), Head.of_config(cfg.head)
    on = np.zeros(len(b.frames), bool) if s.absent is None else np.asarray(s.absent.on, bool)
    by_size = {n: ranking.order(s, rule, b.mask, head._replace(size=n), b.xy)
               for n in {n for pair in SIZES for n in pair}}  # fmt: skip
    out = {}
    for n_on, n_off in SIZES:
        a, o = by_size[n_on], by_size[n_off]
        score = np.where(on[:, None], np.asarray(a.score), np.asarray(o.score))
        out[f"on {n_on}, off {n_off}"] = evaluated(b, a, score, city)
    print(f"city {city}: {on.sum()} of {on.size} queries take the absence", flush=True)
    return out


if __name__ == "__main__":
    run_forms(__doc__, _city, BASE)
