"""Shared timing helpers for the benchmark scripts: medians of timed runs, interleaved A/B rounds."""

from __future__ import annotations

import contextlib
import resource
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def block(x: Any) -> Any:
    """Waits for every JAX array in ``x`` (a pytree) to be computed."""
    import jax

    return jax.block_until_ready(x)


def time_median(fn: Callable[[], Any], repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time in seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs.

    ``fn`` must return its result; JAX results are blocked on before the clock stops.
    """
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_interleaved(
    fns: dict[str, Callable[[], Any]],
    repeats: int = 5,
    warmups: dict[str, Callable[[], Any]] | None = None,
) -> tuple[dict[str, list[float]], dict[str, Any]]:
    """Wall times in seconds of each ``fns[k]()`` over ``repeats`` rounds, the functions interleaved.

    Each round runs every function once; the order reverses every other round. On a VM whose
    speed drifts by tens of percent within minutes, timing one side's repeats after the
    other's puts the drift into the ratio; interleaving gives both sides the same conditions.
    ``warmups[k]`` (default: ``fns[k]``) runs once before the rounds. An even ``repeats``
    gives every function each position equally often.

    Returns:
      ``(times, results)``: ``times[k]`` the ``repeats`` wall times, ``results[k]`` the value
      of ``fns[k]()``'s last timed run (so callers need not run it again for its output).
    """
    for k, fn in fns.items():
        block((warmups or {}).get(k, fn)())
    times: dict[str, list[float]] = {k: [] for k in fns}
    results: dict[str, Any] = {}
    order = list(fns)
    for r in range(repeats):
        for k in order if r % 2 == 0 else order[::-1]:
            t0 = time.perf_counter()
            results[k] = block(fns[k]())
            times[k].append(time.perf_counter() - t0)
    return times, results


def matmul_gflops(n: int = 2048, repeats: int = 5) -> float:
    """Measured float32 matmul rate of this machine with JAX (GFLOP/s): the arithmetic floor's divisor."""
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), np.float32))
    f = jax.jit(lambda x: x @ x)
    t = time_median(lambda: f(a), repeats=repeats)
    return 2 * n**3 / t / 1e9


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@contextlib.contextmanager
def recording_train_sets():
    """``pipeline.train_sets`` records its ``(args, kwargs)`` while the stage functions call it
    (the banks' training sets, to replay them in a benchmark)."""
    from placechange_jax import pipeline as P

    calls, real = [], P.train_sets

    def record(*args, **kwargs):
        calls.append((args, kwargs))
        return real(*args, **kwargs)

    P.train_sets = record
    try:
        yield calls
    finally:
        P.train_sets = real
