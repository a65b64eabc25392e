"""The change scorers' one path: a query batch's change and nuisance scores (higher = more so).

``anomaly.scorer`` names the change scorer: ``svm`` applies each query's place anomaly predictor
(a :class:`ClassifierBank`), ``memory`` measures each feature's distance to what its place
remembers (``predictors.memory``), ``fused`` sums the two, each standardised over the query's
features (:func:`fuse`). :func:`score_queries` applies any bank of place classifiers — the
nuisance bank too — on one device or sharded over all of them (``compute.shard``).
"""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import ConfigError
from placechange_jax.names import SCORERS
from placechange_jax.ops.select import score_selected_jit
from placechange_jax.predictors.families import ClassifierFamily
from placechange_jax.predictors.memory import PlaceMemory, memory_scores
from placechange_jax.predictors.train import ClassifierBank
from placechange_jax.ranking.geometry import geometric_memory_scores
from placechange_jax.ranking.rule import standardise
from placechange_jax.runtime.shard import score_sharded

__all__ = ["Scorer", "anomaly_scores", "change_scores", "fuse", "score_queries"]

log = logging.getLogger(__name__)


class Scorer(NamedTuple):
    """How query features are scored for change (``anomaly.scorer``, ``.k``, ``.scope`` ...)."""

    name: str = "svm"
    k: int = 1
    scope: str = "place"
    normalise: str = "none"
    geometry: str = "none"
    radius: float = 24.0
    eps: float = 0.05
    alpha: float = 1.0
    geometry_weight: float = 1.0
    sigma: float = 64.0

    @classmethod
    def of(cls, settings: Any) -> Scorer:
        """From ``cfg.anomaly`` or a bank's ``bank.model.scorer_entry`` (which gives an older
        bank's missing keys their values)."""
        get = settings.__getitem__ if isinstance(settings, dict) else settings.__getattribute__
        return cls(get("scorer"), int(get("k")), get("scope"), get("normalise"),
                   get("geometry"), float(get("radius")), float(get("eps")),
                   float(get("alpha")), float(get("geometry_weight")), float(get("sigma")))  # fmt: skip

    @property
    def uses_memory(self) -> bool:
        return self.name in ("memory", "fused")

    @property
    def uses_predictor(self) -> bool:
        return self.name in ("svm", "fused")

    def describe(self) -> str:
        """``memory (k 1)`` / ``svm`` / ``fused (k 3, ratio)``: the scorer in a few words."""
        if not self.uses_memory:
            return self.name
        extra = [f"k {self.k}"] + [v for v in (self.normalise, self.geometry) if v != "none"]
        return f"{self.name} ({', '.join(extra)})"


def score_queries(
    family: ClassifierFamily,
    bank: ClassifierBank,
    x: jax.Array,
    place: jax.Array,
    *,
    shard: bool = False,
) -> jax.Array:
    """Scores each query's features with the classifier of its selected place.

    Args:
      family: the family the bank was trained with (its ``apply``).
      bank: the bank.
      x: (Q, F, D) scaled query features.
      place: (Q,) int selected place per query.
      shard: spread the bank's places and the queries over every device
        (``runtime.shard.score_sharded``; ``compute.shard``).
    Returns:
      (Q, F) scores, higher = positive class (nuisance / change).
    """
    if shard:
        return score_sharded(family.apply, bank.params, x, place)
    return score_selected_jit(family.apply, bank.params, x, jnp.asarray(place))


def fuse(learned, remembered, mask) -> jax.Array:
    """``anomaly.scorer=fused``: the predictor's and the memory's scores, each standardised over
    the query's real features, summed."""
    return jnp.asarray(standardise(learned, mask) + standardise(remembered, mask))


def check_k(scorer: Scorer, memory: PlaceMemory, place) -> None:
    """Refuses ``anomaly.k`` above every scored place's memory (nothing to average); warns when
    it exceeds some place's memory (those features average over fewer rows than k)."""
    sizes = memory.sizes()[np.unique(np.asarray(place, np.int64))]
    if sizes.size and scorer.k > sizes.max():
        raise ConfigError(
            f"anomaly.k={scorer.k}: the largest memory of the scored places holds {sizes.max()} "
            f"rows; k must be at most that"
        )
    if sizes.size and scorer.k > sizes.min():
        log.warning("anomaly.k=%d exceeds the memory of %d scored place(s) (smallest: %d rows)",
                    scorer.k, int((sizes < scorer.k).sum()), int(sizes.min()))  # fmt: skip


def change_scores(
    scorer: Scorer,
    x: jax.Array,
    mask,
    place,
    *,
    family: ClassifierFamily | None = None,
    bank: ClassifierBank | None = None,
    memory: PlaceMemory | None = None,
    scaling: str = "l2",
    source=None,
    shard: bool = False,
    kp=None,
) -> tuple[jax.Array, int | None]:
    """(Q, F) change scores of the queries' features under ``scorer`` (higher = change), and
    how many queries ``anomaly.geometry``'s fit failed for, which fall back to the plain distance
    (None when the geometry is off).

    ``svm`` needs ``family`` and ``bank`` (the anomaly predictors), ``memory`` the place memory,
    ``fused`` both; ``scaling`` is the descriptor scaling of ``x`` (the memory is scaled alike),
    ``source`` the map of each place where a bank joins several; ``kp`` (Q, F, 2+) the features'
    keypoints, which ``anomaly.geometry`` reads (:mod:`.geometry`).
    """
    if scorer.name not in SCORERS:
        raise ConfigError(f"anomaly.scorer={scorer.name!r}: expected {' | '.join(SCORERS)}")
    learned = remembered = fallbacks = None
    if scorer.uses_predictor:
        learned = score_queries(family, bank, x, place, shard=shard)
    if scorer.uses_memory:
        check_k(scorer, memory, place)
        extra = dict(normalise=scorer.normalise, eps=scorer.eps, alpha=scorer.alpha, kp=kp,
                     sigma=scorer.sigma)  # fmt: skip
        if scorer.geometry == "none":
            remembered = memory_scores(memory, x, mask, place, k=scorer.k, scope=scorer.scope,
                                       scaling=scaling, source=source, **extra)  # fmt: skip
        else:  # "seen here": the nearest row the query's fitted geometry places at the feature
            fitted = geometric_memory_scores(
                memory, x, mask, kp, place, kind=scorer.geometry, radius=scorer.radius,
                scaling=scaling, k=scorer.k, scope=scorer.scope, source=source,
                normalise=scorer.normalise, weight=scorer.geometry_weight,
            )  # fmt: skip
            remembered, fallbacks = fitted.scores, fitted.n_fallback
    if scorer.name == "svm":
        return learned, fallbacks
    if scorer.name == "memory":
        return jnp.asarray(remembered), fallbacks
    return fuse(learned, remembered, mask), fallbacks


def anomaly_scores(scorer: Scorer, x: jax.Array, mask, place, **kw: Any) -> jax.Array:
    """(Q, F) change scores of the queries' features under ``scorer``: :func:`change_scores`
    without the geometry's fallback count (the same keyword arguments)."""
    return change_scores(scorer, x, mask, place, **kw)[0]
