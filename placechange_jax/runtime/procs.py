"""A pool of worker processes, one pinned to each core, that run a function over slices of arrays.

The one idea: XLA:CPU shares a process's intra-op thread pool between the computations that
threads of the process dispatch, so two slices of a bank run from two threads keep trading
threads and cores. A worker here is a process pinned to one core *before* it imports JAX (XLA then
sizes its pool to one thread on that core); the pool copies a call's array arguments once into
shared memory (``/dev/shm``) and hands slices of their leading axis to the workers, the next one
to whichever answers first. During a call the workers poll for their next slice (a halted vCPU on
a VM comes back slow); between calls they sleep. Results equal one in-process call on all items
when the function treats items independently. Host-level: not traceable. Why and how much, with
the commands that measure it: ``docs/notes/worker-pool.md``; :mod:`placechange_jax.runtime.spread`
cuts banks over this pool.
"""

from __future__ import annotations

import atexit
import importlib
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection, wait
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import PlacechangeError
from placechange_jax.ops.chunks import end_aligned_starts, owner_offsets

_WORKER = (
    "import os, sys\n"
    "fd, core, arena, spin = int(sys.argv[1]), sys.argv[2], sys.argv[3], float(sys.argv[4])\n"
    "if core != '-':\n"
    "    os.sched_setaffinity(0, {int(core)})  # before JAX starts: a one-thread XLA pool\n"
    "from placechange_jax.runtime.procs import _serve\n"
    "_serve(fd, arena, spin)\n"
)


# map_slices' default slice count per worker: a core slowed by other load does not hold the
# others up (docs/notes/worker-pool.md: 16 against 8 no worse, sometimes better).
SLICES_PER_WORKER = 8

# During a call a worker polls its socket for the next slice for at most SPIN_S after its last
# message instead of blocking in recv: a vCPU that halts between slices came back at about half
# speed (docs/notes/worker-pool.md). _WAKE / _REST bound the polling to the call.
SPIN_S = 0.2
_WAKE = "wake"  # a call starts: poll while its first slice is being copied
_REST = "rest"  # the call is over: block until the next one


def portable_key(key: Any) -> np.ndarray:
    """A PRNG key as NumPy raw bits, which pickle (typed keys do not); ``fold_in`` and the
    samplers treat a default-impl key and its raw bits alike."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key)


def usable_cores() -> list[int]:
    """The cores this process may run on (its affinity), or ``range(cpu_count)`` where the OS
    has no affinity call."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


class WorkerError(PlacechangeError, RuntimeError):
    """A worker process failed a call (its traceback is in the message) or died."""


class _Arena:
    """Shared-memory files for call arguments, one per argument position, kept between calls.

    A file is replaced (under a new name) only when an argument outgrows it, so repeated calls
    of one size write into pages that already exist.
    """

    def __init__(self) -> None:
        base = "/dev/shm" if os.path.isdir("/dev/shm") else None
        self.dir = tempfile.mkdtemp(prefix="placechange_jax_", dir=base)
        self._slots: dict[int, tuple[str, np.memmap]] = {}
        self._made = 0

    def reserve(self, i: int, shape: tuple[int, ...], dtype: np.dtype) -> tuple[tuple, np.ndarray]:
        """A writable (shape, dtype) view of slot ``i``, and its (path, shape, dtype) spec."""
        nbytes = math.prod(shape) * dtype.itemsize
        slot = self._slots.get(i)
        if slot is None or slot[1].size < nbytes:
            if slot is not None:
                del self._slots[i]
                os.unlink(slot[0])
            self._made += 1
            path = os.path.join(self.dir, f"arg{i}_{self._made}")
            slot = (path, np.memmap(path, np.uint8, "w+", shape=(max(1, nbytes),)))
            self._slots[i] = slot
        return (slot[0], tuple(shape), dtype.str), np.ndarray(shape, dtype, buffer=slot[1])

    def close(self) -> None:
        self._slots.clear()
        shutil.rmtree(self.dir, ignore_errors=True)


class _Worker:
    def __init__(self, core: int | None, arena: str, spin_s: float) -> None:
        ours, theirs = socket.socketpair()
        self.core = core
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                _WORKER,
                str(theirs.fileno()),
                "-" if core is None else str(core),
                arena,
                repr(float(spin_s)),
            ],
            pass_fds=(theirs.fileno(),),
            env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)},
        )
        theirs.close()
        self.conn = Connection(ours.detach())

    def close(self, timeout: float = 5.0) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.conn.close()


class WorkerPool:
    """``n`` worker processes, worker ``i`` pinned to the ``i``-th usable core (cycling).

    Args:
      n: number of workers (default: one per usable core).
      spin_s: how long a worker polls for its next message during a call (:data:`SPIN_S`;
        0 blocks in ``recv``, as a plain pool would).
    """

    def __init__(self, n: int | None = None, spin_s: float = SPIN_S) -> None:
        cores = usable_cores()
        self.n = max(1, int(n or len(cores)))
        pin = hasattr(os, "sched_setaffinity")
        self._arena = _Arena()
        self._workers = [
            _Worker(cores[i % len(cores)] if pin else None, self._arena.dir, spin_s)
            for i in range(self.n)
        ]
        self._lock = threading.Lock()  # one call at a time: the workers answer in order
        self.closed = False

    @property
    def pids(self) -> list[int]:
        return [w.proc.pid for w in self._workers]

    def peak_rss_mb(self) -> list[float]:
        """Each worker's peak resident memory so far (Linux ``VmHWM``), in MiB; NaN if unknown."""
        out = []
        for pid in self.pids:
            try:
                with open(f"/proc/{pid}/status") as f:
                    kb = next(int(ln.split()[1]) for ln in f if ln.startswith("VmHWM:"))
                out.append(kb / 1024)
            except (OSError, StopIteration, ValueError):
                out.append(float("nan"))
        return out

    def map_slices(
        self,
        fn: Callable[..., Any],
        args: tuple[Any, ...],
        n_items: int,
        kwargs: dict[str, Any] | None = None,
        *,
        slices: int | None = None,
        multiple: int = 1,
    ) -> Any:
        """``fn(*args_slice, **kwargs)`` over equal slices of the leading axis, spread on the workers.

        The slices (default: ``SLICES_PER_WORKER`` per worker) have one size, a multiple of
        ``multiple`` where the items allow (the last slice is aligned to the end, overlapping
        its neighbour), so each worker compiles ``fn`` once per shape. A worker that finishes a
        slice gets the next one: a core slowed by other load does not hold the others up. The
        arguments are copied once into shared memory, slice by slice in a background thread,
        and a slice is handed out as soon as it is written. ``fn`` must be a module-level
        function the workers can import, and must treat items independently; ``kwargs`` must
        pickle (they go whole to every slice). Returns ``fn``'s pytree with every leaf stitched
        back to a leading (n_items,) axis, as NumPy arrays.

        Raises:
          WorkerError: ``fn`` raised in a worker (its traceback is in the message; the other
            slices' answers are drained first, so the pool stays usable) or a worker died (the
            pool closes; the module-level :func:`pool` then starts a new one). A call
            interrupted while slices are out (``KeyboardInterrupt``) closes the pool too, so no
            late answer reaches the next call.
        """
        if self.closed:
            raise WorkerError("map_slices: this WorkerPool is closed")
        if n_items < 1:
            raise ValueError(f"map_slices: n_items={n_items}: need at least one item")
        target = f"{fn.__module__}:{fn.__qualname__}"
        m = max(1, min(int(slices or SLICES_PER_WORKER * self.n), n_items))
        size = -(-n_items // m)
        size = min(n_items, -(-size // multiple) * multiple)
        m = -(-n_items // size)
        starts = end_aligned_starts(n_items, size, m)
        config = {"jax_enable_x64": _x64_enabled()}
        arrays = [np.asarray(a) for a in args]  # zero-copy views of CPU jax arrays

        with self._lock:
            placed = [self._arena.reserve(i, a.shape, a.dtype) for i, a in enumerate(arrays)]
            specs = [spec for spec, _ in placed]
            ready = [threading.Event() for _ in range(m)]

            copy_error: list[BaseException] = []

            def copy() -> None:
                try:
                    for j, st in enumerate(starts):
                        for a, (_, view) in zip(arrays, placed, strict=True):
                            view[st : st + size] = a[st : st + size]
                        ready[j].set()
                except BaseException as err:  # noqa: BLE001 - re-raised in the calling thread
                    copy_error.append(err)
                    for event in ready:
                        event.set()  # nobody waits for a slice that will never come

            self._tell(_WAKE)
            copier = threading.Thread(target=copy, daemon=True)
            copier.start()
            results: list[Any] = [None] * m
            failure: tuple[int, str] | None = None
            pending: dict[Any, tuple[_Worker, int]] = {}
            todo = iter(range(m))

            def hand_out(w: _Worker) -> None:
                j = next(todo, None)
                if j is not None:
                    ready[j].wait()
                    if copy_error:
                        return  # answers still out are drained, then the error is raised
                    self._send(w, (target, specs, starts[j], size, kwargs or {}, config))
                    pending[w.conn] = (w, j)

            try:
                for w in self._workers:
                    hand_out(w)
                while pending:
                    for conn in wait(list(pending)):
                        w, j = pending.pop(conn)
                        ok, out = self._receive(w, starts[j], size)
                        if ok:
                            results[j] = out
                        elif failure is None:
                            failure = (starts[j], out)
                        if failure is None:
                            hand_out(w)
            except BaseException:
                if pending:  # interrupted (Ctrl-C): answers on their way would reach the next call
                    self.close()
                raise
            finally:
                copier.join()
                self._tell(_REST)
        if copy_error:
            raise copy_error[0]
        if failure is not None:
            start, tb = failure
            raise WorkerError(
                f"{target} failed in a worker process on items {start}..{start + size - 1} "
                f"of {n_items}:\n{tb}"
            )
        owner, off = owner_offsets(n_items, size, starts)
        return jax.tree.map(lambda *leaves: np.stack(leaves)[owner, off], *results)

    def _tell(self, note: str) -> None:
        """Sends ``_WAKE`` or ``_REST`` to every worker (no answer comes back)."""
        if self.closed:
            return
        for w in self._workers:
            try:
                w.conn.send(note)
            except OSError:
                pass  # a dead worker is reported when a slice is sent to it

    def _send(self, w: _Worker, msg: Any) -> None:
        try:
            w.conn.send(msg)
        except OSError as err:
            self._died(w, err)

    def _receive(self, w: _Worker, start: int, size: int) -> tuple[bool, Any]:
        try:
            status, out = w.conn.recv()
        except (EOFError, OSError) as err:
            self._died(w, err, start, size)
        return status == "ok", out

    def _died(self, w: _Worker, err: Exception, start: int = -1, size: int = 0) -> None:
        code = w.proc.poll()
        self.close()
        where = f" on items {start}..{start + size - 1}" if start >= 0 else ""
        raise WorkerError(
            f"worker process {w.proc.pid} (core {w.core}) died{where} (exit code {code}): "
            f"{err!r}; the pool is closed, the next call starts a new one"
        ) from err

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for w in self._workers:
            w.close()
        self._arena.close()


def _x64_enabled() -> bool:
    return jax.dtypes.canonicalize_dtype(np.float64) == np.float64


_POOLS: dict[int, WorkerPool] = {}
_POOLS_LOCK = threading.Lock()


def pool(n: int | None = None) -> WorkerPool:
    """The process-wide :class:`WorkerPool` of ``n`` workers (default one per usable core),
    started on first use and closed at exit; a closed one (a worker died) is replaced."""
    n = max(1, int(n or len(usable_cores())))
    with _POOLS_LOCK:
        p = _POOLS.get(n)
        if p is None or p.closed:
            p = _POOLS[n] = WorkerPool(n)
        return p


@atexit.register
def close_pools() -> None:
    """Closes every pool :func:`pool` started."""
    with _POOLS_LOCK:
        for p in _POOLS.values():
            p.close()
        _POOLS.clear()


def resolve(target: str) -> Callable[..., Any]:
    """The object named ``"module:qualified.name"`` (what workers call)."""
    module, _, name = target.partition(":")
    obj: Any = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _serve(fd: int, arena: str, spin_s: float = SPIN_S) -> None:
    """The worker's loop: answers calls on the socket ``fd`` until it receives None or EOF.

    None is the parent closing the pool (it removes the ``arena`` folder itself). EOF without
    it means the parent died (killed outright, no ``atexit``): the worker then removes the
    shared-memory folder, so ``/dev/shm`` does not keep the last call's arguments. From
    ``_WAKE`` and after each answer the worker polls for its next message for up to
    ``spin_s``; ``_REST`` ends the polling.
    """
    conn = Connection(fd)
    maps: dict[str, np.memmap] = {}
    spin_until = 0.0
    while True:
        try:
            while time.perf_counter() < spin_until and not conn.poll(0):
                pass  # keep the core busy until the parent hands out the next slice
            msg = conn.recv()
        except (EOFError, OSError):
            maps.clear()
            if os.path.basename(arena).startswith("placechange_jax_"):
                shutil.rmtree(arena, ignore_errors=True)
            return
        if msg is None:
            return
        if msg in (_WAKE, _REST):
            spin_until = time.perf_counter() + spin_s if msg == _WAKE else 0.0
            continue
        target, specs, start, size, kwargs, config = msg
        try:
            for name, value in config.items():
                jax.config.update(name, value)
            # Keep the mappings of this call's files; drop those the parent has replaced.
            maps = {
                path: maps[path] if path in maps else np.memmap(path, np.uint8, "r")
                for path, _, _ in specs
            }
            # device_put of an aligned read-only view aliases it: no copy into XLA's memory.
            args = [
                jax.device_put(
                    np.ndarray(shape, np.dtype(dt), buffer=maps[path])[start : start + size]
                )
                for path, shape, dt in specs
            ]
            out = jax.block_until_ready(resolve(target)(*args, **kwargs))
            del args
            conn.send(("ok", jax.tree.map(np.asarray, out)))
        except Exception:  # noqa: BLE001 - the parent re-raises it with the traceback
            conn.send(("error", traceback.format_exc()))
        spin_until = time.perf_counter() + spin_s
