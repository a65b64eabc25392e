"""The place axis sharded over devices: each device trains and scores its own share of places.

A bank's places are independent, so with several devices (GPUs, or CPU devices made with
``XLA_FLAGS=--xla_force_host_platform_device_count=N``) the place axis is cut over a 1-D
``Mesh`` named ``places`` (:func:`place_mesh`). :func:`shard_places` pads the inputs to a multiple
of the device count with empty places (no valid point: untrained, dropped after), lays them out
as ``NamedSharding(mesh, P("places"))`` and runs the one-device kernel on every device's places
under ``jax.shard_map``; :func:`score_sharded` scores queries with a bank spread the same way.
With ``jax.distributed`` (:func:`initialize_distributed`) the mesh spans every process's devices
and each process gets the whole result back. On a CPU-only machine :func:`one_cpu_device_per_core`
(called before JAX starts) makes one device per core, so the same path can spread a bank over the
cores of one process. ``compute.shard`` picks it (:func:`use_sharding`); the banks
(``predictors.train.train_bank_sharded``), the memory's coreset (``predictors.memory``) and
``bank.score_queries`` use it. How to run on many devices and hosts: ``docs/scaling.md``.
"""

from __future__ import annotations

import functools
import os
import socket
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from placechange_jax.errors import DistributedError
from placechange_jax.names import SHARD_MODES
from placechange_jax.ops.select import score_selected_jit

AXIS = "places"

__all__ = [
    "AXIS",
    "SHARD_MODES",
    "DistributedError",
    "initialize_distributed",
    "one_cpu_device_per_core",
    "pad_places",
    "place_mesh",
    "score_sharded",
    "shard_places",
    "use_sharding",
]


def one_cpu_device_per_core() -> int | None:
    """Gives JAX one CPU device per core before its backend starts; returns the count it set.

    With several devices ``compute.shard=auto`` cuts a bank's places over them: one
    ``shard_map`` call in which each device solves its own share, one process on every core
    (the benchmarks call this first; ``placechange`` does not: on the 2-core VM the threads were
    as fast on the pipeline's banks and faster on larger ones, ``docs/benchmarks.md``). Left alone (returns
    None): a count the user chose (``JAX_NUM_CPU_DEVICES``, or
    ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``) and a backend already started.
    Accelerators are unaffected: the CPU devices are only JAX's default where there is no other.
    """
    if os.environ.get("JAX_NUM_CPU_DEVICES") or "device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    from jax._src import xla_bridge  # no public "has the backend started" yet

    if xla_bridge.backends_are_initialized():
        return None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cores = max(1, cores or 1)
    jax.config.update("jax_num_cpu_devices", cores)
    return cores


def use_sharding(mode: str, n_devices: int | None = None) -> bool:
    """Whether ``compute.shard=mode`` shards: ``on``, or ``auto`` with more than one device.

    Args:
      mode: ``"auto"`` | ``"on"`` | ``"off"``.
      n_devices: devices to count (default: every visible device, ``jax.device_count()``).
    """
    if mode not in SHARD_MODES:
        raise ValueError(f"compute.shard={mode!r}: expected auto | on | off")
    if mode != "auto":
        return mode == "on"
    return (jax.device_count() if n_devices is None else n_devices) > 1


def place_mesh(devices: Any = None) -> Mesh:
    """A 1-D mesh named ``places`` over ``devices`` (default: all devices of all processes)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices).reshape(-1), (AXIS,))


def pad_places(tree: Any, multiple: int) -> Any:
    """Every leaf's leading (P,) axis zero-padded to a multiple of ``multiple``.

    A zero place has no valid point (mask False), no label and cost 0: every bank leaves it
    untrained (w = 0, b = 0, no epoch run), and the callers drop it after.
    """

    def pad(a):
        extra = -a.shape[0] % multiple
        if not extra:
            return a
        widths = [(0, extra)] + [(0, 0)] * (a.ndim - 1)
        return np.pad(a, widths) if isinstance(a, np.ndarray) else jnp.pad(a, widths)

    return jax.tree.map(pad, tree)


def _to_global(x: Any, sharding: NamedSharding) -> jax.Array:
    """``x`` laid out as ``sharding``; across processes every process must hold the same ``x``."""
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = _to_global(jax.random.key_data(x), sharding)
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _to_caller(tree: Any, n: int) -> Any:
    """The first ``n`` places of a sharded result; gathered to every process across hosts."""
    tree = jax.tree.map(lambda a: a if a.shape[0] == n else a[:n], tree)
    if jax.process_count() == 1:
        return tree  # jax arrays, still spread over the devices
    return multihost_utils.process_allgather(tree, tiled=True)


@functools.cache
def _sharded(fn: Callable, static: tuple, mesh: Mesh, n_args: int, n_shared: int) -> Callable:
    """``jit(shard_map(fn))``: place arguments split on ``places``, shared ones replicated.

    Cached on its (hashable) arguments, so a bank sharded again with the same settings reuses
    the compiled call.
    """
    body = functools.partial(fn, **dict(static))
    specs = (P(AXIS),) * n_args + (P(),) * n_shared
    # check_vma=False: the kernels' while loops carry per-place state that shard_map's
    # replication check cannot follow; every output is per place (P("places")) anyway.
    mapped = jax.shard_map(body, mesh=mesh, in_specs=specs, out_specs=P(AXIS), check_vma=False)
    return jax.jit(mapped)


def shard_places(
    fn: Callable[..., Any],
    args: tuple,
    n_places: int,
    *,
    shared: tuple = (),
    static: tuple = (),
    mesh: Mesh | None = None,
) -> Any:
    """``fn(*place_args, *shared, **dict(static))`` on every device's share of the places.

    Args:
      fn: a module-level function (hashable: its compiled call is cached) that treats places
        independently; its outputs all have a leading place axis.
      args: arrays (or pytrees of them) with a leading (P,) axis, split over the devices.
      n_places: P.
      shared: arrays every device gets whole (a PRNG key).
      static: ``((name, value), ...)`` hashable keyword arguments of ``fn``.
      mesh: default :func:`place_mesh` over every device.

    Returns:
      ``fn``'s pytree with a leading (P,) axis: arrays sharded as ``P("places")`` (the padding
      places dropped), or NumPy arrays on every process when there are several.
    """
    mesh = place_mesh() if mesh is None else mesh
    placed = NamedSharding(mesh, P(AXIS))
    args = jax.tree.map(lambda a: _to_global(a, placed), pad_places(args, mesh.size))
    shared = jax.tree.map(lambda a: _to_global(a, NamedSharding(mesh, P())), shared)
    out = _sharded(fn, tuple(static), mesh, len(args), len(shared))(*args, *shared)
    return _to_caller(out, n_places)


def score_sharded(
    apply: Callable, params: Any, x: jax.Array, place: jax.Array, *, mesh: Mesh | None = None
) -> jax.Array:
    """Each query's features scored by its place's classifier, bank and queries spread out.

    The bank's params are split on the place axis and the queries on theirs, over the same
    ``places`` mesh; XLA gathers each query's classifier (a (D,)-sized row per query).

    Args:
      apply: the family's ``apply(params, x (F, D)) -> (F,)``.
      params: params stacked on a leading (P,) axis.
      x: (Q, F, D) scaled query features.
      place: (Q,) int selected place per query.

    Returns:
      (Q, F) scores, sharded on the query axis (NumPy on every process when there are several).
    """
    mesh = place_mesh() if mesh is None else mesh
    placed = NamedSharding(mesh, P(AXIS))
    n_queries = x.shape[0]
    params = jax.tree.map(lambda a: _to_global(a, placed), pad_places(params, mesh.size))
    x, place = (_to_global(a, placed) for a in pad_places((x, place), mesh.size))
    return _to_caller(score_selected_jit(apply, params, x, place), n_queries)


def initialize_distributed(compute: Any) -> bool:
    """Starts ``jax.distributed`` once when ``compute.distributed``; returns whether it did.

    ``compute.coordinator_address`` / ``num_processes`` / ``process_id`` are passed on; left
    unset (None) JAX detects them from the cluster (SLURM, Open MPI, ...). Call it before any
    JAX computation (``pipeline.run`` calls it first).

    Raises:
      DistributedError: JAX refused (no cluster found, coordinator unreachable, backend already
        started), with the settings it was given.
    """
    if not compute.distributed or jax.distributed.is_initialized():
        return False
    settings = {
        "coordinator_address": compute.coordinator_address,
        "num_processes": compute.num_processes,
        "process_id": compute.process_id,
    }
    given = ", ".join(f"compute.{k}={v!r}" for k, v in settings.items())
    if compute.process_id == 0 and compute.coordinator_address:
        _check_coordinator_port(compute.coordinator_address, given)
    try:
        jax.distributed.initialize(**settings)
    except (RuntimeError, ValueError) as err:
        raise DistributedError(
            f"compute.distributed=true: jax.distributed.initialize failed ({given}): {err}"
        ) from err
    return True


def _check_coordinator_port(address: str, given: str) -> None:
    """Process 0 serves the coordinator on every interface at ``address``'s port: refuse a port
    that is taken before JAX tries (its service then fails, and at times crashes the process)."""
    if os.environ.get("JAX_COORDINATOR_BIND_ADDRESS"):
        return  # JAX binds there instead
    port = int(address.rpartition(":")[2])
    dual = socket.has_dualstack_ipv6()
    try:
        family = socket.AF_INET6 if dual else socket.AF_INET
        socket.create_server(("", port), family=family, dualstack_ipv6=dual).close()
    except (OSError, OverflowError) as err:  # taken, not allowed, or no such port
        why = getattr(err, "strerror", None) or err
        raise DistributedError(
            f"compute.distributed=true: process 0 cannot serve the coordinator on port {port} "
            f"({given}): {why}; pick a free port or stop what holds it"
        ) from err
