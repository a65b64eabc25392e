"""The generic classifier bank trainer: every place's classifier in one compiled call.

``train_bank`` does not know which family it trains. It ``vmap``s a per-place optax loop
(``lax.scan`` over ``steps``) of ``family.loss`` over the places of a chunk and ``lax.map``s over
chunks of ``place_chunk`` places (:func:`placechange_jax.ops.chunks.map_place_chunks`), so memory
stays bounded. A family with an exact batched solver (``family.fit``, e.g. the linear SVM's dual
coordinate descent) is trained by it when ``solver="auto"``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from placechange_jax.ops.chunks import map_place_chunks
from placechange_jax.ops.svm import svmlight_c
from placechange_jax.predictors.families import ClassifierFamily
from placechange_jax.predictors.sets import TrainingSets, gather
from placechange_jax.runtime import shard
from placechange_jax.runtime.budget import per_chunk
from placechange_jax.runtime.progress import track
from placechange_jax.runtime.spread import slice_args, thread_place_slices

SOLVERS = ("auto", "optax")


# Bytes per gathered descriptor entry while a chunk trains: uint8 gather + float32 scaled +
# float32 masked copy + float32 device copy.
_GATHER_BYTES = 13


class ClassifierBank(NamedTuple):
    """One predictor of every place: a family's params stacked on a leading place axis."""

    family: str  # name of the classifier family, e.g. "linear_svm"
    params: Any  # pytree, every leaf (P, ...)
    trained: np.ndarray  # (P,) bool: False where a place had one class only (untrained result)
    scaling: str  # descriptor scaling used for training and required at query time
    meta: dict  # json-serialisable: settings, per-place sizes and objectives

    @property
    def n_places(self) -> int:
        return int(self.trained.shape[0])

    def nbytes(self) -> int:
        return int(sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(self.params)))


class BankFit(NamedTuple):
    """A trained bank.

    Attributes:
      params: the family's params pytree, every leaf stacked on a leading (P,) place axis.
      trained: (P,) bool, False where the place has one class or no valid point (its params
        are still finite: the optimum of the loss on what it has, or the family's default).
      objective: (P,) ``family.loss`` at the returned params.
    """

    params: Any
    trained: jax.Array
    objective: jax.Array


def _fit_one(family, x, y, mask, c, key, *, steps, tol, learning_rate):
    """Adam on ``family.loss`` for one place; returns the best params seen (hinge is non-smooth).

    A place stops moving once its gradient norm is <= ``tol`` (smooth losses reach it).
    """
    params = family.init(key, x.shape[-1])
    opt = optax.adam(learning_rate)
    loss_fn = lambda p: family.loss(p, x, y, mask, c)

    def step(carry, _):
        params, state, best, best_val, done = carry
        val, grad = jax.value_and_grad(loss_fn)(params)
        better = val < best_val
        best = jax.tree.map(lambda b, p: jnp.where(better, p, b), best, params)
        best_val = jnp.minimum(val, best_val)
        done = done | (optax.tree.norm(grad) <= tol)
        upd, new_state = opt.update(grad, state, params)
        new_params = optax.apply_updates(params, upd)
        params = jax.tree.map(lambda n, o: jnp.where(done, o, n), new_params, params)
        return (params, new_state, best, best_val, done), None

    init = (params, opt.init(params), params, jnp.asarray(jnp.inf), jnp.asarray(False))
    (params, _, best, best_val, _), _ = lax.scan(step, init, None, length=steps)
    last = loss_fn(params)
    return jax.tree.map(lambda b, p: jnp.where(last <= best_val, p, b), best, params)


@functools.partial(jax.jit, static_argnames=("family", "steps", "place_chunk", "solver"))
def train_bank(
    family: ClassifierFamily,
    x: jax.Array,
    y: jax.Array,
    mask: jax.Array | None,
    c: jax.Array | float,
    key: jax.Array,
    *,
    steps: int = 300,
    tol: float = 1e-4,
    learning_rate: float = 1e-2,
    place_chunk: int = 256,
    solver: str = "auto",
    place_index: jax.Array | None = None,
) -> BankFit:
    """Trains one classifier of ``family`` per place, all places in one compiled call.

    Args:
      family: the classifier family (hashable; static).
      x: (P, N, D) padded points (any dtype; cast per chunk by the family).
      y: (P, N) labels, ``y > 0`` positive.
      mask: (P, N) bool valid points (None: all valid).
      c: scalar or (P,) cost of the loss (traced: vmap over it to sweep).
      key: PRNG key; place ``p`` initialises from ``fold_in(key, place_index[p])``
        (chunk-independent).
      steps: optax steps per place (generic loop).
      tol: generic loop: gradient-norm stop; exact solver: its tolerance (dcd ``gap_tol``).
      learning_rate: Adam step size (generic loop; traced).
      place_chunk: places per chunk.
      solver: ``"auto"`` (``family.fit`` when the family has one, else optax) or ``"optax"``.
      place_index: (P,) int each place's index in the whole bank (default ``arange(P)``): the
        host-level slicers pass the slice's own indices, so a place's init key, and with it
        its result, does not depend on how the bank was sliced.

    Returns:
      :class:`BankFit` with params stacked on the place axis.
    """
    if solver not in SOLVERS:
        raise ValueError(f"train_bank: solver={solver!r}: expected one of {SOLVERS}")
    x = jnp.asarray(x)
    if x.ndim != 3:
        raise ValueError(f"train_bank: x must be (P, N, D), got shape {x.shape}")
    y = jnp.asarray(y)
    mask = jnp.ones(y.shape, bool) if mask is None else jnp.asarray(mask, bool)
    if y.shape != x.shape[:2] or mask.shape != x.shape[:2]:
        raise ValueError(
            f"train_bank: y {y.shape} and mask {mask.shape} must be (P, N) = {x.shape[:2]}"
        )
    n_places = x.shape[0]
    c = jnp.broadcast_to(jnp.asarray(c, jnp.float32), (n_places,))
    trained = jnp.any(mask & (y > 0), axis=1) & jnp.any(mask & (y <= 0), axis=1)

    if solver == "auto" and family.fit is not None:
        params, trained = family.fit(x, y, mask, c, key, tol=tol, place_chunk=place_chunk)
    else:
        index = jnp.arange(n_places) if place_index is None else jnp.asarray(place_index)
        if index.shape != (n_places,):
            raise ValueError(
                f"train_bank: place_index must be (P,) = ({n_places},), got {index.shape}"
            )

        def chunk(start, xc, yc, mc, cc, ic):
            keys = jax.vmap(lambda p: jax.random.fold_in(key, p))(ic)
            fit = functools.partial(
                _fit_one, family, steps=steps, tol=tol, learning_rate=learning_rate
            )
            return jax.vmap(fit)(xc, yc, mc, cc, keys)

        params = map_place_chunks(chunk, (x, y, mask, c, index), n_places, place_chunk)

    objective = map_place_chunks(
        lambda start, p, xc, yc, mc, cc: jax.vmap(family.loss)(p, xc, yc, mc, cc),
        (params, x, y, mask, c),
        n_places,
        place_chunk,
    )
    return BankFit(params, trained, objective)


def train_bank_threaded(
    family: ClassifierFamily,
    x: jax.Array,
    y: jax.Array,
    mask: jax.Array | None,
    c: jax.Array | float,
    key: jax.Array,
    *,
    threads: int | None = None,
    first_place: int = 0,
    **kwargs: Any,
) -> BankFit:
    """:func:`train_bank` over ``threads`` slices of the place axis at once (default:
    ``runtime.spread.default_slices``).

    Each slice is one compiled call dispatched from its own thread (see
    ``runtime.spread.thread_place_slices``); all slices share ``key`` and each place keeps its index
    in the bank (``place_index``, counted from ``first_place``: a caller training a bank in
    chunks passes each chunk's first place), so the result is one :func:`train_bank` call's (up
    to the last bits of the compiled code). Host-level: inside ``jit`` or ``vmap`` (a C sweep) call
    :func:`train_bank` itself.
    """

    def fn(xs, ys, ms, cs, index):
        return train_bank(family, xs, ys, ms, cs, key, place_index=index, **kwargs)

    args = (*slice_args(x, y, mask, c), first_place + jnp.arange(x.shape[0]))
    return thread_place_slices(fn, args, x.shape[0], threads)


def train_bank_sharded(
    family: ClassifierFamily,
    x: jax.Array,
    y: jax.Array,
    mask: jax.Array | None,
    c: jax.Array | float,
    key: jax.Array,
    *,
    mesh: Any = None,
    first_place: int = 0,
    **kwargs: Any,
) -> BankFit:
    """:func:`train_bank` with the place axis sharded over ``mesh`` (default: every device;
    ``runtime.shard.shard_places``).

    Each device trains its own P / devices places (padded with empty, untrained places that are
    dropped); all share ``key`` and each place keeps its index in the bank (``place_index``), so
    the result is one :func:`train_bank` call's. The fit comes back sharded as ``P("places")``.
    """
    static = (("family", family), ("kwargs", tuple(sorted(kwargs.items()))))
    args = (*slice_args(x, y, mask, c), first_place + jnp.arange(x.shape[0]))
    return shard.shard_places(
        _train_family_sharded, args, x.shape[0], shared=(key,), static=static, mesh=mesh
    )


def _train_family_sharded(x, y, mask, c, index, key, *, family, kwargs):
    """One device's places (inside ``shard_map``)."""
    return train_bank(family, x, y, mask, c, key, place_index=index, **dict(kwargs))


def score_bank(family: ClassifierFamily, params: Any, x: jax.Array) -> jax.Array:
    """Scores with every place's classifier.

    Args:
      family: the family the params belong to.
      params: params stacked on a leading (P,) axis.
      x: (P, N, D) each place's own points, or (N, D) shared points scored by every place.

    Returns:
      (P, N) scores, higher = positive class.
    """
    x = jnp.asarray(x)
    in_x = 0 if x.ndim == 3 else None
    return jax.vmap(family.apply, in_axes=(0, in_x))(params, x)


# ----------------------------------------------------------------------------- place sets


def train_sets(
    family: ClassifierFamily,
    pool: np.ndarray,
    sets: TrainingSets,
    cfg: Any,
    key: jax.Array,
    what: str,
    shard: bool = False,
    max_bytes: int | None = None,
) -> ClassifierBank:
    """Trains one predictor per place of ``sets``, in equal chunks of places (bounded memory).

    Every chunk has the same shape (the last one is padded with empty places), so the trainer
    compiles once whatever the number of places. A chunk holds at most ``classifier.place_chunk``
    places and no more than fit ``max_bytes`` (``compute.max_bytes``: the gathered uint8 rows,
    their float32 scaling and the device copy, ~13 bytes per descriptor entry). ``shard``: each
    chunk's places are spread over every device (``compute.shard``) instead of threads.
    """
    n_places = sets.rows.shape[0]
    place_bytes = _GATHER_BYTES * sets.rows.shape[1] * pool.shape[1]
    chunk = min(cfg.place_chunk, n_places, per_chunk(place_bytes, max_bytes, n_places))
    # One key for every chunk and each place keyed by its index in the bank: a place's result
    # does not depend on how the bank is chunked (the dual solver's sweeps follow the key alone).
    chunk_key = jax.random.fold_in(key, 0)
    fits = []
    for start in track(range(0, n_places, chunk), f"{what} bank: chunks of {chunk} places"):
        ids = np.arange(start, start + chunk)
        valid = ids < n_places
        x, y, mask = gather(pool, sets, np.minimum(ids, n_places - 1), cfg.scaling)
        mask = mask & valid[:, None]
        # SVMlight's default C is a property of each SVM's own training set: one per place.
        c = cfg.c if cfg.c is not None else svmlight_c(x, mask, per_place=True)
        if cfg.c_points is not None:  # (P,): the same weight per point in every place
            c = c * cfg.c_points / np.maximum(mask.sum(axis=1), 1)
        if shard:
            train, slices = train_bank_sharded, {}
        else:
            train, slices = train_bank_threaded, {"threads": cfg.threads}
        fit = train(
            family, jnp.asarray(x), jnp.asarray(y), jnp.asarray(mask), c,
            chunk_key, **slices, first_place=start,
            steps=cfg.steps, tol=cfg.tol, learning_rate=cfg.learning_rate, place_chunk=chunk,
        )  # fmt: skip
        n = int(valid.sum())
        fits.append(jax.tree_util.tree_map(lambda leaf, n=n: np.asarray(leaf)[:n], fit))
    params = jax.tree_util.tree_map(
        lambda *leaves: np.concatenate(leaves), *[f.params for f in fits]
    )
    trained = np.concatenate([np.asarray(f.trained) for f in fits])
    objective = np.concatenate([np.asarray(f.objective) for f in fits])
    meta = {
        "what": what,
        "dim": int(pool.shape[1]),
        "sizes": sets.sizes.tolist(),
        "objective": objective.tolist(),
        "n_untrained": int((~trained).sum()),
    }
    return ClassifierBank(family.name, params, trained, cfg.scaling, meta)
