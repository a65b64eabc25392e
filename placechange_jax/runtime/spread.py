"""How a bank's places are spread over the cores: slices outside one compiled call.

Places are independent, so a bank of P places can be cut anywhere along its leading axis
(inside one call: :func:`placechange_jax.ops.chunks.map_place_chunks`); here
:func:`thread_place_slices` (host-level) runs one compiled call per slice, each dispatched from
its own Python thread.

Every cut has one size, the last piece aligned to the end (overlapping its neighbour) instead of
padding P, so each function compiles once and the inputs are never copied whole.
``predictors.train`` spreads every bank with it (the SVM's exact solver and the optax-trained
families alike) when ``compute.shard`` does not shard the places over devices instead
(``runtime.shard``). ``docs/notes/worker-pool.md`` has the measurements behind the thread count
and why the worker-process pool that once sat beside the threads was removed.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from placechange_jax.ops.chunks import end_aligned_starts, owner_offsets


def default_slices(n_places: int) -> int:
    """How many slices :func:`thread_place_slices` cuts P places into by default: one per core.

    (More slices than cores were 0.80-0.89x the time of two for 1,731 places only while each
    slice also cut its places into chunks, whose copies the extra threads overlapped; without
    the chunk level 8 slices and 2 take the same time.)
    """
    return max(1, min(n_places, os.cpu_count() or 1))


def thread_place_slices(
    fn: Callable[..., Any], args: tuple, n_places: int, threads: int | None = None
) -> Any:
    """Runs ``fn`` on ``threads`` equal slices of the place axis, each dispatched from its own thread.

    XLA:CPU runs one compiled coordinate-descent loop on one core; independent calls dispatched
    from separate Python threads run at the same time (2.6x for 256 places on this project's
    2-core machine). Slices have one size (the last is aligned to the end, overlapping its
    neighbour, as in :func:`map_place_chunks`), so ``fn`` compiles once. Host-level: not
    traceable — inside ``jit``/``vmap`` call the kernel itself.

    Args:
      fn: ``fn(*slice_args) -> pytree`` with a leading (slice,) axis on every leaf.
      args: pytree of arrays with a leading (P,) axis.
      n_places: P.
      threads: number of slices (clipped to P); 1 calls ``fn`` once; ``None`` or 0:
        :func:`default_slices`.

    Returns:
      ``fn``'s pytree with a leading (P,) axis.
    """
    k = max(1, min(int(threads or default_slices(n_places)), n_places))
    if k == 1:
        return fn(*args)
    size = -(-n_places // k)
    starts = end_aligned_starts(n_places, size, k)

    def one(start):
        sl = jax.tree.map(lambda a: a[start : start + size], args)
        return jax.block_until_ready(fn(*sl))

    with concurrent.futures.ThreadPoolExecutor(k) as pool:
        outs = list(pool.map(one, starts))
    owner, off = owner_offsets(n_places, size, starts)
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *outs)  # (k, size, ...)
    return jax.tree.map(lambda o: o[owner, off], stacked)


def slice_args(x, y, mask, c) -> tuple:
    """(x, y, mask, c) with the defaults filled in and ``c`` one per place, for the slicers."""
    mask = jnp.ones(jnp.shape(y), bool) if mask is None else mask
    return x, y, mask, jnp.broadcast_to(jnp.asarray(c, jnp.float32), (x.shape[0],))
