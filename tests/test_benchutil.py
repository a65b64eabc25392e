"""The benchmark timing helper: interleaved rounds, alternating order, warm-ups run first."""

from experiments.benchutil import time_interleaved


def test_time_interleaved_alternates_the_order_and_warms_up_first():
    calls = []
    fns = {k: (lambda k=k: calls.append(k) or len(calls)) for k in "ab"}  # returns its call
    times, results = time_interleaved(fns, repeats=4, warmups={"b": lambda: calls.append("wb")})
    assert calls == ["a", "wb", "a", "b", "b", "a", "a", "b", "b", "a"]
    assert {k: len(v) for k, v in times.items()} == {"a": 4, "b": 4}
    assert results == {"a": 10, "b": 9}  # the last timed run's value
    assert all(t >= 0.0 for v in times.values() for t in v)


def test_bench_scale_fits_growth_exponents_and_meters_a_stage():
    """The scale benchmark's exponent fit recovers known slopes, and its StageMeter reports."""
    import numpy as np

    from experiments.bench_scale import STAGES, StageMeter, exponents

    frames = [1000, 2000, 4000, 8000]
    results = [
        {"frames": n, "stages": {s: {"seconds": (n / 1000) ** (1 + (s == "matching"))}
                                 for s in STAGES}}
        for n in frames
    ]  # fmt: skip
    slopes = exponents(results)
    assert abs(slopes["matching"] - 2.0) < 1e-9 and abs(slopes["queries"] - 1.0) < 1e-9
    meter = StageMeter()
    out = meter("alloc", lambda: np.ones(2**24, np.uint8).sum())  # 16 MiB touched
    assert out == 2**24 and meter.rows["alloc"]["peak_rss_mib"] >= 16
