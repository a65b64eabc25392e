"""Shared timing helpers for the benchmark scripts (median of timed runs after a warm-up)."""

from __future__ import annotations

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
