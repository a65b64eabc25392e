"""Run: ``python -m experiments.tuning.self_novelty_forms CITY [overrides...]``.

The pilot behind docs/notes/self-novelty.md's table of forms (issue 30): on one validation set
(``100`` for city 100, or ``0 dataset=gardenspoint dataset.root=DIR/val``, ``0 dataset=pcd
dataset.root=PATH dataset.pairs=0:50``) the memory is scored once, the plain distance ``d``,
the descriptor-side self-novelty ``s*`` and the local ``u(p)`` (σ 32, 64) recovered from
``memory_scores``, and every form of them is ranked with the nuisance stage off and under the
soft rule. Validation sets only; a few minutes each on 2 cores (warm features).
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax import pipeline as P
from placechange_jax import ranking
from placechange_jax.config import compose_config, register_configs
from placechange_jax.evaluation import evaluate_queries, query_batch
from placechange_jax.predictors.memory import memory_scores
from placechange_jax.ranking import Rule, Scorer
from placechange_jax.ranking.select import reference_places

EPS = 0.05


def forms(d, s, u_of):
    """Every form of the pilot's table: name -> (Q, F) scores."""
    out = {"plain": d, "ratio a.75": d / (s + EPS) ** 0.75}
    for sigma, u in u_of.items():
        out |= {
            f"local{sigma} a1": d / (u + EPS),
            f"local{sigma} a.5": d / (u + EPS) ** 0.5,
            f"local{sigma} e.2": d / (u + 0.2),
            f"local{sigma} max(s,u)": d / (np.maximum(s, u) + EPS),
            f"local{sigma} both": d / ((s + EPS) * (u + EPS)) ** 0.5,
            f"local{sigma} (s+u)/2": d / ((s + u) / 2 + EPS),
        }
    return out


def main() -> None:
    register_configs()
    city, extra = int(sys.argv[1]), sys.argv[2:]
    base = [f"dataset.city_seed={city}", "anomaly=memory", "anomaly.normalise=local", *extra]
    cfg = compose_config(base)
    inputs = P.load_inputs(cfg)
    feats = P.extract_features(cfg, inputs)
    places = P.discover_places(cfg, inputs, feats)
    nfam = P.make_family(cfg.classifier, cfg.nuisance.family)
    key = jax.random.fold_in(jax.random.key(cfg.seed), 1)
    nb = P.train_nuisance_bank(cfg, nfam, inputs, feats, places, key)
    place = reference_places(inputs.queries.refs, places.of_frame, places.table.n_places,
                             cfg.selection.name, cfg.selection.seed)  # fmt: skip
    batch = query_batch(inputs.seq, feats.sift, inputs.queries, np.asarray(place),
                        cfg.classifier.scaling)  # fmt: skip
    nuisance = ranking.score(Scorer("svm"), ranking.Predictors(cfg.classifier.scaling, nfam, nb),
                             batch.x, batch.mask, batch.place)  # fmt: skip
    memory = P.build_place_memory(cfg, inputs, feats, places)
    args, m = (memory, batch.x, batch.mask, batch.place), np.asarray(batch.mask)
    d = memory_scores(*args)
    with np.errstate(all="ignore"):  # recover s* and u from their ratios to d
        s = np.where(m, d / memory_scores(*args, normalise="ratio", eps=EPS) - EPS, 0)
        u_of = {sg: np.where(m, d / memory_scores(*args, normalise="local", kp=batch.xy,
                                                  sigma=sg, eps=EPS) - EPS, 0)
                for sg in (32, 64)}  # fmt: skip
    for name, score in forms(d, s, u_of).items():
        for rule, over in (("off", ["nuisance=off"]), ("soft", [])):
            rcfg = compose_config([*base, *over])
            scored = nuisance._replace(
                anomaly=jnp.asarray(np.where(m, score, 0).astype(np.float32)),
                nuisance=nuisance.anomaly if rcfg.nuisance.enabled else None,
            )
            ranked = ranking.order(scored, Rule.of_config(rcfg.nuisance), batch.mask)
            r = evaluate_queries(batch, ranked)["metrics"]
            print(f"{city} {name:24s} {rule:4s} rank {r['mean_rank']:6.1f} AP {r['mean_ap']:.3f} "
                  f"AUROC {r['mean_auroc']:.3f} r@1 {r['recall@1']:.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
