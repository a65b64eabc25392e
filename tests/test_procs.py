"""Worker processes (ops.procs) and the process-sliced SVM bank: results, errors, pinning."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from placechange_jax.ops import svm
from placechange_jax.runtime import procs
from placechange_jax.runtime.spread import process_place_slices, slice_args

pytestmark = pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity"), reason="worker pinning needs Linux sched_setaffinity"
)


def affine_rows(a, b, *, scale):
    """A worker function: per-item results, plus the worker's pid and the slice length."""
    n = a.shape[0]
    return np.asarray(a) * scale + np.asarray(b)[:, None], np.full(n, os.getpid()), np.full(n, n)


def fails_on_negative(a):
    if np.any(np.asarray(a) < 0):
        raise ValueError("negative item in this slice")
    return np.asarray(a) + 1


def xla_threads(a):
    """The worker's affinity and its number of XLA intra-op (Eigen) threads, per item."""
    jnp.ones(4).block_until_ready()  # the XLA client exists
    names = [
        open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")
    ]
    n = a.shape[0]
    return (
        np.full(n, len(os.sched_getaffinity(0))),
        np.full(n, sum(name == "tf_XLAEigen" for name in names)),
        np.full(n, min(os.sched_getaffinity(0))),
    )


def test_map_slices_stitches_every_item_and_uses_every_worker():
    pool = procs.pool(2)
    rng = np.random.default_rng(0)
    n = 37  # 8 slices of 5 (multiple=5), the last aligned to the end
    a = rng.standard_normal((n, 3)).astype(np.float32)
    b = jnp.asarray(rng.standard_normal(n).astype(np.float32))  # a jax array goes too
    out, pids, lengths = pool.map_slices(affine_rows, (a, b), n, {"scale": 2.0}, multiple=5)
    np.testing.assert_allclose(out, 2.0 * a + np.asarray(b)[:, None], rtol=1e-6)
    assert set(pids.tolist()) == set(pool.pids)  # each worker got a first slice
    assert set(lengths.tolist()) == {5}
    # A second call of another size reuses the workers and grows the shared files.
    a2 = rng.standard_normal((90, 3)).astype(np.float32)
    out2, pids2, _ = pool.map_slices(affine_rows, (a2, np.zeros(90)), 90, {"scale": -1.0})
    np.testing.assert_allclose(out2, -a2, rtol=1e-6)
    assert set(pids2.tolist()) <= set(pool.pids)


def test_workers_are_pinned_with_a_one_thread_xla_pool():
    pool = procs.pool(2)
    ncores, eigen, core = pool.map_slices(xla_threads, (np.zeros(2),), 2, slices=2)
    assert ncores.tolist() == [1, 1]  # each worker runs on one core...
    assert eigen.tolist() == [1, 1]  # ...so XLA gave it a one-thread intra-op pool
    cores = procs.usable_cores()
    if len(cores) >= 2:
        assert sorted(core.tolist()) == cores[:2]  # and the two workers on different cores


def test_worker_error_names_the_slice_and_the_pool_survives():
    pool = procs.pool(2)
    a = np.arange(20.0)
    a[13] = -1.0
    with pytest.raises(procs.WorkerError, match=r"items 10\.\.14 of 20[\s\S]*negative item"):
        pool.map_slices(fails_on_negative, (a,), 20, slices=4)
    assert not pool.closed
    np.testing.assert_array_equal(
        pool.map_slices(fails_on_negative, (np.arange(6.0),), 6), np.arange(1.0, 7.0)
    )


def test_dead_worker_is_reported_and_the_pool_replaced():
    pool = procs.pool(2)
    pool.map_slices(fails_on_negative, (np.arange(4.0),), 4)  # started and answering
    os.kill(pool.pids[0], signal.SIGKILL)
    pool._workers[0].proc.wait()
    with pytest.raises(procs.WorkerError, match="died"):
        pool.map_slices(fails_on_negative, (np.arange(4.0),), 4)
    assert pool.closed
    fresh = procs.pool(2)
    assert fresh is not pool and set(fresh.pids).isdisjoint(pool.pids)
    np.testing.assert_array_equal(
        fresh.map_slices(fails_on_negative, (np.arange(3.0),), 3), [1, 2, 3]
    )


_KILLED_PARENT = """
import os, signal, sys
import numpy as np
from placechange_jax.runtime import procs
sys.path.insert(0, sys.argv[1])
from test_procs import fails_on_negative
pool = procs.pool(2)
pool.map_slices(fails_on_negative, (np.arange(8.0),), 8)
print(pool._arena.dir, *pool.pids, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_parent_killed_outright_leaves_no_shared_memory():
    here = os.path.dirname(os.path.abspath(__file__))
    run = subprocess.run(
        [sys.executable, "-c", _KILLED_PARENT, here], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == -signal.SIGKILL, run.stderr
    arena, *pids = run.stdout.split()
    assert os.path.basename(arena).startswith("placechange_jax_")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (os.path.exists(arena) or _alive(pids)):
        time.sleep(0.1)
    assert not os.path.exists(arena), "the workers left the shared-memory folder behind"
    assert not _alive(pids), "the workers outlived their parent"


def _alive(pids) -> bool:
    """Whether any of these processes still runs (an exited orphan is reaped by init)."""
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split()[2] != "Z":
                    return True
        except FileNotFoundError:
            pass
    return False


def voluntary_switches(a):
    """The worker's voluntary context switches so far (each blocking wait adds one)."""
    import resource

    return np.full(a.shape[0], resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw)


def test_workers_poll_between_slices_and_block_after_the_call(monkeypatch):
    polling, blocking = procs.WorkerPool(1), procs.WorkerPool(1, spin_s=0.0)
    send = procs.WorkerPool._send

    def slow_send(self, w, msg):
        # The parent takes 5 ms to hand out each slice, so a worker waits for every one
        # whatever else runs on the cores (on a loaded machine the parent can otherwise preempt
        # the worker it wakes and send before that worker reaches recv).
        if isinstance(msg, tuple):
            time.sleep(0.005)
        send(self, w, msg)

    monkeypatch.setattr(procs.WorkerPool, "_send", slow_send)
    try:
        spread = {}
        for name, pool in [("polling", polling), ("blocking", blocking)]:
            pool.map_slices(voluntary_switches, (np.zeros(8),), 8, slices=8)  # imported, warm
            counts = pool.map_slices(voluntary_switches, (np.zeros(8),), 8, slices=8)
            spread[name] = counts.max() - counts.min()
        # Polling (SPIN_S = 0.2 s), the worker spins through the 5 ms waits without sleeping;
        # blocking in recv adds at least one voluntary switch per slice.
        assert spread["polling"] <= 2 and spread["blocking"] >= 7, spread
        # After the call a polling worker blocks at once (_REST), instead of polling on.
        deadline = time.monotonic() + procs.SPIN_S / 2
        while time.monotonic() < deadline and _state(polling.pids[0]) != "S":
            time.sleep(0.005)
        assert _state(polling.pids[0]) == "S"
    finally:
        polling.close()
        blocking.close()


def _state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


def test_interrupted_call_closes_the_pool_and_the_next_one_is_fresh(monkeypatch):
    pool = procs.pool(2)
    np.testing.assert_array_equal(
        pool.map_slices(fails_on_negative, (np.arange(4.0),), 4), [1, 2, 3, 4]
    )

    def interrupted(conns):
        raise KeyboardInterrupt  # Ctrl-C while the slices are out

    monkeypatch.setattr(procs, "wait", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pool.map_slices(fails_on_negative, (np.arange(8.0),), 8)
    assert pool.closed
    monkeypatch.undo()
    fresh = procs.pool(2)
    assert fresh is not pool
    # No answer of the interrupted call reaches this one.
    np.testing.assert_array_equal(
        fresh.map_slices(fails_on_negative, (np.arange(10.0, 16.0),), 6), np.arange(11.0, 17.0)
    )


def test_map_slices_rejects_no_items():
    with pytest.raises(ValueError, match="n_items=0"):
        procs.pool(2).map_slices(fails_on_negative, (np.zeros(0),), 0)


def _places(seed, p=37, n=40, d=6):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((p, n, d)).astype(np.float32)
    y = np.where(x[..., 0] + 0.3 * rng.standard_normal((p, n)) > 0, 1.0, -1.0).astype(np.float32)
    mask = rng.random((p, n)) < 0.9
    y[3] = 1.0  # a one-class place: untrained, b = +1
    mask[5] = False  # an empty place: untrained, b = 0
    return x, y, mask


def _svm_slice(x, y, mask, c, *, key, **kwargs):
    """One slice of an SVM bank in a worker process (module-level: the worker imports it)."""
    return svm.train_svm_bank(x, y, mask, c, key, **kwargs)


def test_process_bank_equals_one_call():
    x, y, mask = _places(3)
    c = np.linspace(0.5, 2.0, x.shape[0]).astype(np.float32)  # per-place C travels with its slice
    key = jax.random.PRNGKey(7)
    one, info1 = svm.train_svm_bank(x, y, mask, c, key, dcd_block=4, return_info=True)
    got, info = process_place_slices(
        _svm_slice, slice_args(x, y, mask, c), x.shape[0],
        {"key": procs.portable_key(jax.random.key(7)), "dcd_block": 4, "return_info": True},
        processes=2, multiple=4,
    )  # fmt: skip  # slices of whole 4-place blocks: 8 of them, the last overlapping
    np.testing.assert_allclose(np.asarray(got.w), np.asarray(one.w), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(got.b), np.asarray(one.b), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(got.trained), np.asarray(one.trained))
    assert not bool(got.trained[3]) and float(got.b[3]) == 1.0 and float(got.b[5]) == 0.0
    np.testing.assert_array_equal(np.asarray(info.epochs), np.asarray(info1.epochs))
    assert isinstance(got.w, jax.Array)


def test_process_bank_follows_float64():
    x, y, mask = _places(4, p=9)
    with jax.enable_x64(True):
        one = svm.train_svm_bank(x, y, mask, 1.0, dtype=jnp.float64)
        got = process_place_slices(
            _svm_slice, slice_args(x, y, mask, 1.0), x.shape[0],
            {"key": procs.portable_key(jax.random.PRNGKey(0)), "dtype": jnp.float64}, processes=2,
        )  # fmt: skip
        assert got.w.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(got.w), np.asarray(one.w), rtol=1e-10, atol=1e-12)


def test_a_failed_copy_raises_and_leaves_no_answer_behind(monkeypatch):
    pool = procs.pool(2)
    reserve = procs._Arena.reserve

    def read_only_after_first_slice(self, i, shape, dtype):
        spec, view = reserve(self, i, shape, dtype)
        return spec, _FailsAfter(view, 4)

    monkeypatch.setattr(procs._Arena, "reserve", read_only_after_first_slice)
    with pytest.raises(ValueError, match="copy refused"):
        pool.map_slices(fails_on_negative, (np.arange(16.0),), 16, slices=4)
    monkeypatch.undo()
    # The first slice went out before the copy failed; its answer was drained, so this call
    # gets its own answers.
    np.testing.assert_array_equal(
        pool.map_slices(fails_on_negative, (np.arange(5.0),), 5), np.arange(1.0, 6.0)
    )


class _FailsAfter:
    """A view that accepts writes to items below ``limit`` only."""

    def __init__(self, view, limit):
        self.view, self.limit = view, limit

    def __setitem__(self, key, value):
        if key.start >= self.limit:
            raise ValueError("copy refused")
        self.view[key] = value


def test_family_bank_in_processes_equals_one_call():
    from placechange_jax.predictors import families, train

    x, y, mask = _places(5, p=37)
    key = jax.random.key(2)
    svm_family = families.linear_svm()
    one = train.train_bank(svm_family, x, y, mask, 1.0, key)
    got = train.train_bank_processes(svm_family, x, y, mask, 1.0, key, processes=2)
    np.testing.assert_array_equal(np.asarray(got.trained), np.asarray(one.trained))
    np.testing.assert_allclose(np.asarray(got.objective), np.asarray(one.objective), rtol=1e-6)
    # Slices of one 16-place block compile to other code than 37 places in three blocks, so the
    # last bits differ after hundreds of sweeps (as for train_bank_threaded's test).
    np.testing.assert_allclose(np.asarray(got.params.w), np.asarray(one.params.w), atol=2e-5)
    np.testing.assert_allclose(np.asarray(got.params.b), np.asarray(one.params.b), atol=2e-5)
    # The MLP is rebuilt from its recipe in the workers, and each place keeps its bank index
    # for its init key: slices of 16 (the last, places 21-36, aligned to the end) give one
    # call's result. Up to compiled-code rounding, which can flip Adam's best-iterate pick of
    # a place or two (~1e-3 of the objective); keys by index within the slice (what the
    # slicers gave before) differ from one call by ~4 % on places 16-36.
    net = families.mlp(hidden=4)
    got = train.train_bank_processes(net, x, y, mask, 1.0, key, processes=2, steps=15)
    ref = train.train_bank(net, x, y, mask, 1.0, key, steps=15)
    rel = np.abs(np.asarray(got.objective) / np.asarray(ref.objective) - 1.0)
    assert rel.max() < 2e-3, rel.max()
    assert np.mean(rel < 1e-5) >= 0.9, np.sort(rel)


def test_family_without_recipe_cannot_go_to_processes():
    from placechange_jax.predictors import families, train

    handmade = families.linear_svm()._replace(recipe=None)
    x, y, mask = _places(6, p=8)
    with pytest.raises(ValueError, match="no recipe"):
        train.train_bank_processes(handmade, x, y, mask, 1.0, jax.random.key(0))


def test_bench_pool_rows_agree(capsys):
    from experiments.tuning import bench_pool

    bench_pool.main(["--places", "16", "--points", "64", "--rounds", "2"])
    out = capsys.readouterr().out
    assert "same weights in every row: True" in out
    assert (
        sum(
            line.startswith("| 1 worker") or line.startswith("| 2 worker")
            for line in out.splitlines()
        )
        == 4
    )
