"""Run: ``python -m experiments.tuning.bench_city_banks [--rounds 6]`` (about 2-4 minutes warm).

The default synthetic city's two SVM banks (city 0: the nuisance bank and, with
``anomaly.scorer=svm``, the anomaly bank; 36 places each), trained the way ``placechange``
trains them, two ways in one process (issue 31): ``compute.shard=on`` (the places sharded over
one CPU device per core: ``runtime.shard.one_cpu_device_per_core`` runs first, as in the console
script) and ``compute.shard=off`` (the threaded slices, what the pipeline did before). The
training sets are captured from the pipeline's own stages (``pipeline.train_stages``: the
``train_sets`` calls are recorded, then replayed), so both sides train exactly the pipeline's
banks. A warm-up call of each side compiles every shape; then ``--rounds`` rounds, both sides
in each, the order reversing every other round (``benchutil.time_interleaved``). Prints the
seconds per side, the per-round ratio and whether both gave the same parameters, with the load
average before and after (the CPU is shared).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from placechange_jax.runtime.shard import one_cpu_device_per_core


def _captured_sets(overrides: list[str]) -> list[tuple]:
    """The ``train_sets`` calls of the pipeline's training stages (args, kwargs), in order."""
    from experiments.benchutil import recording_train_sets
    from placechange_jax import pipeline as P
    from placechange_jax.config import compose_config

    with recording_train_sets() as calls:
        P.train_stages(compose_config(overrides), queries=False)
    return calls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("overrides", nargs="*", default=["anomaly.scorer=svm"])
    args = ap.parse_args()
    one_cpu_device_per_core()
    import jax

    from experiments.benchutil import time_interleaved
    from placechange_jax.predictors.train import train_sets

    calls = _captured_sets(list(args.overrides))

    def train(shard: bool):
        def run():
            banks = []
            for a, kw in calls:
                a = list(a)
                a[6] = shard  # train_sets(family, pool, sets, cfg, key, what, shard, max_bytes)
                banks.append(train_sets(*a, **kw))
            return banks

        return run

    load0 = os.getloadavg()
    fns = {"sharded": train(True), "threads": train(False)}
    times, results = time_interleaved(fns, repeats=args.rounds)
    load1 = os.getloadavg()
    same = all(
        all(np.array_equal(np.asarray(x), np.asarray(y))
            for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True))
        for a, b in zip(results["sharded"], results["threads"], strict=True)
    )  # fmt: skip
    ratio = np.asarray(times["threads"]) / np.asarray(times["sharded"])
    out = {
        "banks": [f"{a[5]}: {a[2].rows.shape[0]} places" for a, _ in calls],
        "devices": jax.device_count(),
        "sharded_s": float(np.median(times["sharded"])),
        "threads_s": float(np.median(times["threads"])),
        "threads_over_sharded_per_round": {
            "median": float(np.median(ratio)), "min": float(ratio.min()), "max": float(ratio.max())
        },
        "same_params": bool(same),
        "load_avg_before": load0,
        "load_avg_after": load1,
    }  # fmt: skip
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
