"""Chunks of a bank's places inside one compiled call: bounded memory, one compile.

Places are independent, so a bank of P places can be cut anywhere along its leading axis.
:func:`map_place_chunks` (traceable) ``lax.map``s over chunks of at most ``place_chunk`` places;
every chunk has one size, the last one aligned to the end (overlapping its neighbour) instead of
padding P, so the function compiles once and the inputs are never copied whole. Host-level
slicing over threads and devices is :mod:`placechange_jax.runtime`'s.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def end_aligned_starts(n: int, size: int, count: int) -> list[int]:
    """Starts of ``count`` pieces of ``size`` over ``range(n)``, the last aligned to the end.

    ``min(k * size, n - size)``: every piece has one size (one compile), none is padded, and the
    last overlaps its neighbour instead. The one rule behind every cut of the place axis.
    """
    return [min(k * size, n - size) for k in range(count)]


def owner_offsets(n: int, size: int, starts) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``n`` items, the piece that owns it and its offset there -> (n,), (n,)."""
    p = np.arange(n)
    owner = np.minimum(p // size, len(starts) - 1)
    return owner, p - np.asarray(starts)[owner]


def _balanced_chunk(n_places: int, place_chunk: int, multiple: int = 1) -> int:
    """Chunk size for ``n_places``: at most ``place_chunk``, as even as the chunk count allows.

    ``ceil(P / ceil(P / place_chunk))``, rounded up to a multiple of ``multiple`` when that stays
    within ``place_chunk`` (so chunks split into whole inner blocks). With P = 866 and
    ``place_chunk`` 256 this gives four chunks of 224 instead of four of 256 whose last one
    repeats 158 places.
    """
    chunk = max(1, min(int(place_chunk), n_places))
    even = -(-n_places // -(-n_places // chunk))
    rounded = -(-even // multiple) * multiple
    return min(n_places, rounded if rounded <= chunk else even)


def map_place_chunks(
    fn: Callable[..., Any], args: tuple, n_places: int, place_chunk: int, multiple: int = 1
) -> Any:
    """Applies ``fn`` to chunks of at most ``place_chunk`` places with ``lax.map``; bounded memory.

    Chunks are as even as their count allows (:func:`_balanced_chunk`), and their starts are
    ``min(k·chunk, P − chunk)``: the last chunk is aligned to the end (overlapping its neighbour
    by less than one chunk's rounding) instead of padding ``P``, so the inputs are never copied
    whole. Each place's output is gathered from the chunk that owns it. ``fn`` must treat places
    independently (a place's result may not depend on the other places in its chunk).

    Args:
      fn: ``fn(start, *chunk_args) -> pytree`` with a leading (chunk,) axis on every leaf;
        ``start`` is the (traced) index of the chunk's first place.
      args: pytree of arrays with a leading (P,) axis.
      n_places: P.
      place_chunk: most places per chunk (clipped to P).
      multiple: round the chunk size up to a multiple of this when it stays <= place_chunk.

    Returns:
      ``fn``'s pytree with a leading (P,) axis.
    """
    chunk = _balanced_chunk(n_places, place_chunk, multiple)
    n_chunks = -(-n_places // chunk)
    first = end_aligned_starts(n_places, chunk, n_chunks)
    starts = jnp.asarray(first)  # (K,)
    if n_chunks == 1:
        return fn(jnp.int32(0), *args)

    def one(start):
        sl = jax.tree.map(lambda a: lax.dynamic_slice_in_dim(a, start, chunk, axis=0), args)
        return fn(start, *sl)

    outs = lax.map(one, starts)  # leaves (K, chunk, ...)
    owner, off = owner_offsets(n_places, chunk, first)
    return jax.tree.map(lambda o: o[owner, off], outs)
