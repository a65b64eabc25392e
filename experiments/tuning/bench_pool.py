"""Run: ``python -m experiments.tuning.bench_pool`` (about 1 minute; several at ``--places 1731``).

Worker-pool settings for the SVM bank, side by side: polling vs blocking workers, slice counts::

    .venv/bin/python -m experiments.tuning.bench_pool                      # 256 x 2,048, ~1 min
    .venv/bin/python -m experiments.tuning.bench_pool --places 1731 --points 1000 --slices 8,16

The figures in ``docs/notes/worker-pool.md`` (``procs.SPIN_S``, ``procs.SLICES_PER_WORKER``) come
from this script. Each row is one ``WorkerPool``; all pools exist at once (an idle pool's workers
sleep) and the rows are timed in interleaved rounds, the order alternating
(``benchutil.time_interleaved``), on the same SIFT-like places as ``bench_svm``. ``ratio`` is the
median over rounds of a row's time over the first row's time in that round.

Rows: one and two workers, blocking in ``recv`` (``spin_s=0``) and polling (the default), with
the default slices; or, with ``--slices``, two polling workers with each of those slice counts.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchutil import time_interleaved
from experiments.tuning.bench_svm import make_places
from placechange_jax.ops.svm import DCD_BLOCK, _train_slice, slice_args, svmlight_c
from placechange_jax.runtime import procs


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=int, default=256)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--slices", default="", help="comma list of slice counts for 2 workers")
    args = ap.parse_args(argv)

    p, n = args.places, args.points
    x, y = make_places(jax.random.PRNGKey(0), p, n, 128)
    mask = jnp.ones((p, n), bool)
    inputs = slice_args(x, y, mask, svmlight_c(x, mask))
    kwargs = {"key": procs.portable_key(jax.random.PRNGKey(0)), "kwargs": ()}

    rows: dict[str, tuple[procs.WorkerPool, int | None]] = {}
    counts = [int(v) for v in args.slices.split(",") if v.strip()]
    for s in counts:
        rows[f"2 workers, polling, {s} slices"] = (procs.WorkerPool(2), s)
    for workers in () if counts else (1, 2):
        rows[f"{workers} worker(s), blocking"] = (procs.WorkerPool(workers, spin_s=0.0), None)
        rows[f"{workers} worker(s), polling"] = (procs.WorkerPool(workers), None)

    def run(pool: procs.WorkerPool, slices: int | None):
        return pool.map_slices(_train_slice, inputs, p, kwargs, slices=slices, multiple=DCD_BLOCK).w

    try:
        fns = {name: (lambda pl=pl, s=s: run(pl, s)) for name, (pl, s) in rows.items()}
        times, results = time_interleaved(fns, repeats=args.rounds)  # warm-up compiles each
        first = next(iter(rows))
        same = all(np.array_equal(results[k], results[first]) for k in rows)
        print(
            f"P={p} N={n} D=128, {args.rounds} interleaved rounds; same weights in every row: {same}"
        )
        print("| pool | median s | min s | max s | ratio to first row |")
        print("|---|---:|---:|---:|---:|")
        base = np.asarray(times[first])
        for name, t in times.items():
            t = np.asarray(t)
            print(
                f"| {name} | {np.median(t):.3f} | {t.min():.3f} | {t.max():.3f} | "
                f"{np.median(t / base):.3f} |"
            )
    finally:
        for pool, _ in rows.values():
            pool.close()


if __name__ == "__main__":
    main()
