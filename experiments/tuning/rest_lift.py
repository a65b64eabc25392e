"""Run: ``python -m experiments.tuning.rest_lift 100 101 102 103 104 [-- OVERRIDES]``
(``PILOT_ONLY="up 1.0 down 0.25"``: that form and the default alone, as on the report sets).

A pilot of the twelfth pass (docs/results.md): past the head, a blend that rises more than it
sinks. The default blends each survivor past the head with its neighbourhood, ``a + w · (ā −
a)``; the seventh pass found that a heavier weight raises AP and AUROC everywhere (TSUNAMI's
AUROC, issue 30's last real target, most) but sinks a lone change feature among static ones,
which costs the walk's mean rank. Here a neighbourhood above the feature counts ``up``, one
below it ``down``: ``a + up · max(0, ā − a) − down · max(0, a − ā)`` ("lift": down 0). Each
city is scored once with the shipped default (its head of 20, the absence); each form changes
only the ranking past the head. Paired against the default (up = down = 0.25, 16 px) with the
reports' stratified-bootstrap CI. Not a library option: the form validation chose (up 1, down
0.25) lost the report cities' mean rank.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

import placechange_jax.ranking.head as head_mod
from experiments.tuning.rule_forms import evaluated, run_forms
from experiments.tuning.top1_failures import scored_city
from placechange_jax import ranking
from placechange_jax.ranking import Head, Rule

BASE = "default (linear 16 px, w 0.25)"
_linear = head_mod._blended


def _two_way(down: float):
    """The blend with a neighbourhood above counting ``weight`` and one below ``down``."""

    def one(a, valid, xy, sigma, weight):
        mean = head_mod.neighbourhood_mean(a, valid, xy, sigma)
        up = weight * jnp.maximum(mean - a, 0.0) - down * jnp.maximum(a - mean, 0.0)
        return jnp.where(valid, a + up, a)

    @jax.jit
    def blended(a, valid, xy, sigma, weight):
        return jax.lax.map(lambda q: one(*q, sigma, weight), (a, valid, xy))

    return blended


LIFT = _two_way(0.0)  # down 0: a feature's score only rises
FORMS = {  # name: (blend, sigma, weight)
    BASE: (_linear, 16.0, 0.25),
    "linear 16 px w 0.5": (_linear, 16.0, 0.5),
    **{f"lift {s} px w {w}": (LIFT, float(s), w) for s in (16, 32) for w in (0.25, 0.5, 1.0)},
    **{f"lift {s} px w {w}": (LIFT, float(s), w) for s, w in ((16, 1.5), (16, 2.0), (24, 1.0))},
    **{f"up {u} down {d}": (_two_way(d), 16.0, u) for u in (1.0, 1.5) for d in (0.25, 0.5)},
}


if os.environ.get("PILOT_ONLY"):  # e.g. the chosen form on the report sets: "up 1.0 down 0.25"
    FORMS = {k: v for k, v in FORMS.items() if k in (BASE, os.environ["PILOT_ONLY"])}


def _city(city: int, extra: list[str]) -> dict[str, dict[str, np.ndarray]]:
    cfg, _, _, b, s = scored_city(city, extra)
    rule, head = Rule.of_config(cfg.nuisance), Head.of_config(cfg.head)
    out = {}
    for name, (blend, sigma, w) in FORMS.items():
        head_mod._blended = blend
        ranked = ranking.order(s, rule, b.mask, head._replace(rest_sigma=sigma, rest_weight=w),
                               b.xy)  # fmt: skip
        out[name] = evaluated(b, ranked, np.asarray(ranked.score), city)
    head_mod._blended = _linear
    return out


if __name__ == "__main__":
    run_forms(__doc__, _city, BASE)
