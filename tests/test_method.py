"""The method works on a synthetic city, not only its invariants: the pose prior beats random
place selection, the default's change ranking beats chance, and the default's local
self-novelty ranks better than the plain memory distance it divides (issue 23's default), the
head's re-ordering by spatial support puts a change first more often than the rule's order, and
reading what the query no longer shows of its reference frame does so more often still.

The default city 0 (360 frames) under the defaults, through the pipeline's own stages; every
selection scores the same banks and memory. Cold (city generated, SIFT extracted) about 3 min
on 2 cores; with ``PLACECHANGE_HOME`` set its cache is used (about 1 min warm).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from placechange_jax import pipeline as P
from placechange_jax.config import Config, replace

# Measured on city 0 (2-core VM). Today's defaults (the place memory over its local self-novelty
# of 1024 rows per place, the soft rule at weight 0.5, the head of 20 with its absence at weight
# 1.5, the blend past it): pose prior mean rank 15.0 over 91 queries (14.9, AUROC 0.764, random
# selection 61.0 / 55.0 at weight 1); the same memory's plain distance 20.1 / AP 0.099
# (2026-12-25). Before the head and the blend
# (2026-12-24): 15.9 / AP 0.089; issue 23's default 19.0 / 0.077 / 0.731.
# Under the earlier default (decision rule capped at 0.7): pose prior 33.69, random selection
# 55.56 / 52.58 (seeds 0-1), AUROC 0.626 (random 0.555-0.563). Each selection's scoring ~17 s.
RANDOM_SEEDS = (0, 1)
POSE_OVER_RANDOM = 0.8  # the pose prior's mean rank below 80 % of random selection's (0.62 now)
CHANCE_AUROC = 0.52  # above chance (0.5) by a margin; 0.747 now
LOCAL_OVER_PLAIN_AP = 1.05  # the local self-novelty's mean AP above 105 % of the plain's (1.16 now)
# the head's re-ordering (head.size 20, the absence in it) raises recall@1 by at least 2 of the
# 91 queries (0.077 -> 0.220 now)
HEAD_RECALL_GAIN = 2 / 91
# the absence alone (the same head without it): recall@1 0.165 -> 0.220, AP 0.106 -> 0.112 now
# (at weight 1, the ninth pass: 0.242 / 0.113)
ABSENT_RECALL_GAIN = 3 / 91


@pytest.mark.slow
def test_the_pose_prior_beats_random_places_and_the_ranking_beats_chance(tmp_path_factory):
    home = os.environ.get("PLACECHANGE_HOME")
    home = Path(home) if home else tmp_path_factory.mktemp("city")
    cfg = replace(Config(), **{
        "dataset.size": "default", "paths.root": str(home), "paths.data_dir": str(home / "data"),
        "paths.cache_dir": str(home / "features"), "features.progress": False,
        "experiment.figures": False})  # fmt: skip
    inputs, feats, places, banks = P.train_stages(cfg)
    family = P.make_family(cfg.classifier)

    def metrics(**changes) -> dict:
        c = replace(cfg, **changes)
        return P.run_queries(c, family, inputs, feats, places, banks).result["metrics"]

    pose = metrics()
    random = [metrics(**{"selection.name": "random", "selection.seed": s})["mean_rank"]
              for s in RANDOM_SEEDS]  # fmt: skip
    print(f"pose prior: mean rank {pose['mean_rank']:.2f} over {pose['n_queries']} queries, "
          f"AUROC {pose['mean_auroc']:.4f}; random selection: {np.round(random, 2).tolist()}")  # fmt: skip
    assert pose["n_queries"] >= 50
    assert pose["mean_rank"] < POSE_OVER_RANDOM * np.mean(random), (pose["mean_rank"], random)
    assert pose["mean_auroc"] > CHANCE_AUROC, pose["mean_auroc"]
    assert cfg.anomaly.normalise == "local"
    plain = metrics(**{"anomaly.normalise": "none"})  # the same memory, its plain distance
    print(f"plain memory: mean rank {plain['mean_rank']:.2f}, AP {plain['mean_ap']:.4f}")
    assert pose["mean_ap"] > LOCAL_OVER_PLAIN_AP * plain["mean_ap"], (pose, plain)
    assert pose["mean_rank"] < plain["mean_rank"], (pose["mean_rank"], plain["mean_rank"])
    assert cfg.head.size > 0
    rule_order = metrics(**{"head.size": 0})  # the same scores, the head not re-ordered
    print(f"head off: recall@1 {rule_order['recall@1']:.3f} against {pose['recall@1']:.3f}")
    assert pose["recall@1"] >= rule_order["recall@1"] + HEAD_RECALL_GAIN, (pose, rule_order)
    assert pose["mean_rank"] <= rule_order["mean_rank"]  # only the head moves: never worse here
    unread = metrics(**{"head.absent_weight": 0.0})  # the same head, blind to what is gone
    print(f"absence off: recall@1 {unread['recall@1']:.3f}, AP {unread['mean_ap']:.4f}")
    assert pose["recall@1"] >= unread["recall@1"] + ABSENT_RECALL_GAIN, (pose, unread)
    assert pose["mean_ap"] > unread["mean_ap"], (pose["mean_ap"], unread["mean_ap"])
