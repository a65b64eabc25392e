"""Run: ``python -m experiments.tuning.bench_workers [--rounds 6]`` (about 5 minutes warm).

``classifier.workers=threads`` against ``=processes`` on the real banks, in one run (issue 22
§6: the pinned worker-process pool stays only if it is ≥ 1.3x faster on both workloads):

* **city**: the default synthetic city's two banks (nuisance, then anomaly) as ``placechange``
  trains them: the default config is composed from ``conf/`` (plus any ``overrides``), the
  pipeline's own stages build the inputs (``load_inputs`` -> ``extract_features`` ->
  ``discover_places``; features come from the cache under ``paths.root`` /
  ``$PLACECHANGE_HOME``), and the training sets the two bank stages hand to
  ``predictors.train.train_sets`` are captured and trained again with each ``workers`` value;
* **bench**: the 1,731-place bench bank (``bench_svm``'s 1,731 x 1,000 x 128 case,
  ``make_places``) through the same ``train_sets`` (``classifier.place_chunk`` places per
  compiled call, as the pipeline would train it);
* **bench, one call**: the same bank in one call of ``train_bank_threaded`` /
  ``train_bank_processes`` over all 1,731 places (how ``bench_svm`` and the earlier notes timed
  the pool).

After a warm-up call of every row (it starts the workers and compiles every shape on both
sides) the rows run in ``--rounds`` interleaved rounds, the order reversing every other round
(``benchutil.time_interleaved``). Printed: the median seconds of both sides per workload, the
median over rounds of ``threads_s / processes_s`` (> 1: processes faster) with its range, the
largest difference between the two sides' bank parameters, and the load average before and
after (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchutil import time_interleaved
from experiments.tuning.bench_svm import make_places
from placechange_jax import pipeline
from placechange_jax.config import Config, replace
from placechange_jax.ops.svm import svmlight_c
from placechange_jax.predictors import train as T
from placechange_jax.predictors.families import family_from
from placechange_jax.predictors.sets import TrainingSets

SIDES = ("threads", "processes")


def compose(overrides: list[str]) -> Config:
    """The config ``placechange`` runs (``conf/config.yaml``) with ``overrides``."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    from placechange_jax.apps.hydra_app import CONF_DIR
    from placechange_jax.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return OmegaConf.to_object(hydra_compose(config_name="config", overrides=overrides))


def city_calls(cfg: Config) -> list[tuple]:
    """The ``train_sets`` calls of both bank stages on ``cfg``'s city: their argument tuples."""
    inputs = pipeline.load_inputs(cfg)
    feats = pipeline.extract_features(cfg, inputs)
    places = pipeline.discover_places(cfg, inputs, feats)
    calls: list[tuple] = []

    def capture(*args):
        calls.append(args)
        return T.train_sets(*args)

    key = jax.random.key(cfg.seed)
    family = pipeline.make_family(cfg.classifier)
    original, pipeline.train_sets = pipeline.train_sets, capture
    try:
        if pipeline.uses_nuisance(cfg):
            nuisance_family = pipeline.make_family(cfg.classifier, cfg.nuisance.family)
            pipeline.train_nuisance_bank(
                cfg, nuisance_family, inputs, feats, places, jax.random.fold_in(key, 1)
            )
        pipeline.train_anomaly_bank(cfg, family, inputs, feats, places, jax.random.fold_in(key, 2))
    finally:
        pipeline.train_sets = original
    return calls


def bench_sets(p: int, n: int) -> tuple[np.ndarray, TrainingSets, np.ndarray]:
    """The bench bank as a pool and its sets (every place its own ``n`` rows), and its x."""
    x, y = make_places(jax.random.PRNGKey(0), p, n, 128)
    x = np.asarray(x)
    sets = TrainingSets(
        rows=np.arange(p * n, dtype=np.int64).reshape(p, n),
        y=np.asarray(y, np.float32),
        mask=np.ones((p, n), bool),
    )
    return x.reshape(p * n, 128), sets, x


def with_workers(call: tuple, workers: str) -> tuple:
    """A captured ``train_sets`` call with ``classifier.workers`` set to ``workers``."""
    family, pool, sets, ccfg, *rest = call
    return (family, pool, sets, replace(ccfg, workers=workers), *rest)


def max_diff(a: Any, b: Any) -> float:
    """The largest absolute difference between two banks' (or fits') parameter leaves."""
    pa = a.params if hasattr(a, "params") else a
    pb = b.params if hasattr(b, "params") else b
    leaves = zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True)
    return max(float(np.max(np.abs(np.asarray(u) - np.asarray(v)))) for u, v in leaves)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--places", type=int, default=1731, help="bench bank places")
    ap.add_argument("--points", type=int, default=1000, help="bench bank points per place")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the city's config")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()

    cfg = compose(["features.progress=false", *args.overrides])
    calls = city_calls(cfg)
    ccfg = cfg.classifier
    svm = family_from("linear_svm")
    pool, sets, x = bench_sets(args.places, args.points)
    bench_call = (svm, pool, sets, ccfg, jax.random.key(0), "bench", False, cfg.compute.max_bytes)
    xj, yj = jnp.asarray(x), jnp.asarray(sets.y)
    mj = jnp.ones(sets.y.shape, bool)
    c = float(svmlight_c(xj, mj))
    kw = {"steps": ccfg.steps, "tol": ccfg.tol, "learning_rate": ccfg.learning_rate}

    def city(side):
        return [T.train_sets(*with_workers(call, side)) for call in calls]

    def bench(side):
        return T.train_sets(*with_workers(bench_call, side))

    def bench_one_call(side):
        train = T.train_bank_threaded if side == "threads" else T.train_bank_processes
        return train(svm, xj, yj, mj, c, jax.random.key(0), **kw)

    workloads = {"city": city, "bench": bench, "bench, one call": bench_one_call}
    fns = {
        (w, side): (lambda f=f, side=side: f(side)) for w, f in workloads.items() for side in SIDES
    }
    named = {f"{w} / {side}": fn for (w, side), fn in fns.items()}
    times, results = time_interleaved(named, repeats=args.rounds)
    load1 = os.getloadavg()

    sizes = ", ".join(f"{c[5]} {c[2].rows.shape[0]} x {c[2].rows.shape[1]}" for c in calls)
    print(
        f"city: dataset.size={cfg.dataset.size} city_seed={cfg.dataset.city_seed}, banks {sizes} "
        f"(places x points), place_chunk={ccfg.place_chunk}; bench: {args.places} x {args.points} "
        f"x 128; {args.rounds} interleaved rounds after a warm-up of every row; "
        f"{os.cpu_count()} cores; load average {load0[0]:.2f} before, {load1[0]:.2f} after"
    )
    print(
        "| workload | threads_s | processes_s | threads_s / processes_s (min-max) | max param diff |"
    )
    print("|---|---:|---:|---:|---:|")
    for w in workloads:
        t = np.asarray(times[f"{w} / threads"])
        p = np.asarray(times[f"{w} / processes"])
        ratio = t / p
        a, b = results[f"{w} / threads"], results[f"{w} / processes"]
        pairs = zip(a, b, strict=True) if isinstance(a, list) else [(a, b)]
        diff = max(max_diff(u, v) for u, v in pairs)
        print(
            f"| {w} | {np.median(t):.3f} | {np.median(p):.3f} | {np.median(ratio):.2f} "
            f"({ratio.min():.2f}-{ratio.max():.2f}) | {diff:.2g} |"
        )
    print("per round (s): " + "; ".join(f"{k} {np.round(v, 3).tolist()}" for k, v in times.items()))


if __name__ == "__main__":
    main()
