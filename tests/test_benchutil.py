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
