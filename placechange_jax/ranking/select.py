"""Which place scores each query: the pose prior, a random place, or the nearest keyframe by NBNN.

The run knows each query's reference frame, so its pose prior is the place holding that frame
(:func:`reference_places`, ``selection.name=pose``; ``random`` is the seeded control of Table A).
A carried bank knows poses and keyframes only: :func:`pose_places` picks the place of the nearest
map pose, place mean or keyframe to a given position, and :func:`keyframe_places` (no position)
the keyframe whose LCF grid is nearest by NBNN (``docs/design.md`` §3).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import BankError, ConfigError
from placechange_jax.names import POSE_MODES, SELECTIONS
from placechange_jax.ops.nbnn import nbnn_distances

__all__ = ["Selection", "candidates", "keyframe_places", "pose_places", "reference_places"]


class Selection(NamedTuple):
    place: np.ndarray  # (Q,) selected place
    how: str  # pose:<mode> | keyframe-nbnn
    distance: np.ndarray  # (Q,) metres (pose) or NBNN distance (keyframe) to the chosen place
    # (Q,) int64 the reference map frame (the nearest map pose's, or the chosen keyframe) in its
    # source sequence, what the head's absence reads; -1 where none (pose=mean, an older bank)
    frame: np.ndarray | None = None


@functools.partial(jax.jit, static_argnames=("q",))
def _random_places(key, n_places, *, q):
    return jax.random.randint(key, (q,), 0, n_places)


def reference_places(ref_frames, place_of_frame, n_places: int, mode: str, seed: int) -> np.ndarray:
    """The place whose classifiers score each query of a run -> (Q,) int64.

    Args:
      ref_frames: (Q,) map frame index of each query's reference.
      place_of_frame: (N,) place id of each map frame.
      n_places: number of places K.
      mode: ``"pose"`` (the place holding the reference frame) or ``"random"`` (a seeded uniformly
        random place per query; the same ``seed`` gives the same places).
      seed: random seed for ``"random"``.
    """
    ref = np.asarray(ref_frames).reshape(-1)
    place = np.asarray(place_of_frame).reshape(-1)
    if int(n_places) < 1:
        raise ValueError(f"n_places={n_places}: need at least one place")
    if mode == "pose":
        if ref.size and (
            not np.issubdtype(ref.dtype, np.integer) or ref.min() < 0 or ref.max() >= place.size
        ):
            bad = ref[(ref < 0) | (ref >= place.size)] if ref.dtype.kind in "iu" else ref
            raise IndexError(
                f"ref_frames: reference frames must be map frame ids in [0, {place.size}); "
                f"got {bad[:5].tolist()}"
            )
        return place[ref].astype(np.int64)
    if mode == "random":
        if ref.size == 0:
            return np.zeros((0,), np.int64)
        key = jax.random.PRNGKey(int(seed))
        return np.asarray(_random_places(key, int(n_places), q=int(ref.size))).astype(np.int64)
    raise ConfigError(f"selection.name={mode!r}: expected {' | '.join(SELECTIONS)}")


def candidates(n_places: int, places: Any) -> np.ndarray:
    """The candidate place ids: all, or the given ones (checked against the bank's range)."""
    if places is None:
        return np.arange(n_places)
    ids = np.asarray(list(places), np.int64)
    if ids.size == 0 or ids.min() < 0 or ids.max() >= n_places:
        raise ConfigError(f"places={list(places)}: ids must lie in 0..{n_places - 1}")
    return ids


def pose_places(bank: Any, xy: np.ndarray, mode: str = "frame", places: Any = None) -> Selection:
    """The pose prior: each position's place by the nearest map pose / place mean / keyframe.

    ``bank`` is a carried bank (its ``track`` poses and ``places`` index); ``xy`` (Q, 2) metres.
    """
    cand = candidates(bank.n_places, places)
    if mode == "frame":
        rows = np.flatnonzero(np.isin(bank.track.place, cand))
        ref_xy, ref_place = bank.track.xy[rows], bank.track.place[rows]
        f = bank.track.frame
        ref_frame = np.full(len(rows), -1, np.int64) if f is None else np.asarray(f)[rows]
    elif mode in ("mean", "keyframe"):
        pos = bank.places.mean_xy if mode == "mean" else bank.places.keyframe_xy
        ref_xy, ref_place = pos[cand], cand
        ref_frame = (
            np.asarray(bank.places.frames)[cand, 1]
            if mode == "keyframe"
            else np.full(len(cand), -1)
        )
    else:
        raise ConfigError(f"pose={mode!r}: expected {' | '.join(POSE_MODES)}")
    d = np.linalg.norm(xy[:, None, :] - ref_xy[None, :, :], axis=-1)  # (Q, R)
    best = d.argmin(1)
    return Selection(ref_place[best].astype(np.int64), f"pose:{mode}", d[np.arange(len(xy)), best],
                     ref_frame[best].astype(np.int64))  # fmt: skip


def keyframe_places(
    bank: Any, grids: np.ndarray, normalized: bool = True, places: Any = None
) -> Selection:
    """NBNN image-to-class: each image's place is the keyframe nearest its LCF grid.

    Args:
      bank: the bank (its keyframe grids (K, G, C)).
      grids: (Q, G, C) the query images' LCF grids (the bank's extractor and size).
      normalized: NBNN mean instead of sum (the bank's ``upd.normalized``).
      places: optional candidate place ids.
    """
    cand = candidates(bank.n_places, places)
    keys = jnp.asarray(bank.places.keyframe_grid[cand])  # (K, G, C)
    if grids.shape[1:] != keys.shape[1:]:
        raise BankError(
            f"query LCF grids are {grids.shape[1:]}, the bank's keyframe grids {keys.shape[1:]}"
        )
    dist = np.stack([
        np.asarray(nbnn_distances(jnp.broadcast_to(jnp.asarray(g), keys.shape), keys,
                                  normalized=normalized))
        for g in grids
    ])  # fmt: skip  # (Q, K)
    best = dist.argmin(1)
    return Selection(
        cand[best].astype(np.int64),
        "keyframe-nbnn",
        dist[np.arange(len(grids)), best],
        np.asarray(bank.places.frames)[cand[best], 1].astype(np.int64),
    )
