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


def test_bench_ops_names_a_missing_peer_before_running_anything(monkeypatch, capsys):
    """A case whose peer is not installed stops the run at once with one line naming the case,
    the module and the extra that brings it (it once failed minutes in, losing the rows)."""
    import importlib.util

    import pytest

    from experiments import bench_ops

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "faiss" else real(name, *a))  # fmt: skip
    assert bench_ops.missing_peers(["nbnn", "memory", "far"]) == ["memory (faiss)", "far (faiss)"]
    monkeypatch.setattr(bench_ops, "matmul_gflops", lambda: pytest.fail("a case started"))
    with pytest.raises(SystemExit) as stop:
        bench_ops.main(["--cases", "nbnn,memory"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "no peer for memory (faiss)" in err and ".[bench]" in err and "nbnn" not in err
    assert set(bench_ops.PEERS) == set(bench_ops.CASES)  # every case names its peer
