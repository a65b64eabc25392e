"""Run: ``PILOT_W=W python -m experiments.tuning.head_local --cities 100,101,102,103,104 --out DIR
--only memory_local_s64_a50_r1024 [-- OVERRIDES]`` (the arguments of
``experiments.memory_study``).

A pilot of the eleventh pass (docs/results.md): inside the head, the order key less ``W`` × the
z-score (over the query's features) of ``log(u(p) + 0.05)``, ``u(p)`` the local self-novelty the
default scorer divides by. Foliage lands where the map's own rows were foliage, so its ``u`` is
high. This is the local normalisation applied to the head's order only, where ``anomaly.alpha``
moves the whole ranking. It wraps ``memory_study`` and changes every rule that reads the
absence; each run's rows are therefore ``memory_study``'s with the term, all at one ``W``, and
are paired against a plain ``memory_study`` run's ``…_default``. Not a library option: on cities
100–104 every W tried (0.15–1) loses mean rank.
"""

from __future__ import annotations

import os

import numpy as np

import placechange_jax.predictors.memory as memory
from experiments import memory_study
from placechange_jax import ranking
from placechange_jax.ranking.rule import standardise

WEIGHT = float(os.environ.get("PILOT_W", "0.25"))
_last: dict[str, np.ndarray] = {}  # the last scoring's u(p): the study scores one batch per city
_local_novelty, _order = memory._local_novelty, ranking.order


def _kept_local_novelty(*args, **kwargs):
    u = _local_novelty(*args, **kwargs)
    _last["u"] = np.asarray(u)
    return u


def _order_with_u(scores, rule, mask, head=ranking.OFF, kp=None):
    if head.reads_absence and scores.absent is not None and WEIGHT > 0:
        zu = standardise(np.log(_last["u"] + 0.05), mask)
        # absent_order's key is score + absent_weight · z: fold the term into z
        z = scores.absent.z - (WEIGHT / head.absent_weight) * zu
        scores = scores._replace(absent=scores.absent._replace(z=z.astype(np.float32)))
    return _order(scores, rule, mask, head, kp)


if __name__ == "__main__":
    memory._local_novelty = _kept_local_novelty
    ranking.order = _order_with_u
    memory_study.main()
