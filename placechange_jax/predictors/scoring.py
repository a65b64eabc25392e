"""The one scoring path: a query batch's change and nuisance scores, in the run and in the app.

``pipeline.run_queries`` and ``placechange-query`` both score here, so a scorer lands once:
:func:`score_queries` applies each query's place classifier (a :class:`ClassifierBank`, over
the devices with ``shard``), :func:`anomaly_scores` the configured change scorer (``anomaly.scorer``:
the anomaly predictor ``svm``, the place ``memory``, or the two ``fused`` — each standardised
over the query's features, then summed).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.names import SCORERS
from placechange_jax.ops.select import score_selected_jit
from placechange_jax.predictors.families import ClassifierFamily
from placechange_jax.predictors.memory import PlaceMemory, memory_scores
from placechange_jax.predictors.train import ClassifierBank
from placechange_jax.runtime.shard import score_sharded

__all__ = ["SCORERS", "Scorer", "anomaly_scores", "score_queries", "standardise"]


class Scorer(NamedTuple):
    """How query features are scored for change (``anomaly.scorer``, ``.k``, ``.scope``)."""

    name: str = "svm"
    k: int = 1
    scope: str = "place"

    @classmethod
    def of(cls, settings: Any) -> Scorer:
        """From ``cfg.anomaly`` or a bank manifest's ``anomaly`` entry (older banks: ``svm``)."""
        get = settings.get if isinstance(settings, dict) else lambda k, d: getattr(settings, k, d)
        return cls(get("scorer", "svm"), int(get("k", 1)), get("scope", "place"))

    @property
    def uses_memory(self) -> bool:
        return self.name in ("memory", "fused")

    @property
    def uses_predictor(self) -> bool:
        return self.name in ("svm", "fused")


def score_queries(
    family: ClassifierFamily,
    bank: ClassifierBank,
    x: jax.Array,
    place: jax.Array,
    *,
    shard: bool = False,
) -> jax.Array:
    """Scores each query's features with the predictor of its selected place.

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


def standardise(scores, mask) -> np.ndarray:
    """Each query's scores less their mean over its real features, over their std (1 if 0)."""
    s = np.asarray(scores, np.float64)
    m = np.asarray(mask, bool)
    n = np.maximum(m.sum(1, keepdims=True), 1)
    mean = np.where(m, s, 0).sum(1, keepdims=True) / n
    var = np.where(m, (s - mean) ** 2, 0).sum(1, keepdims=True) / n
    std = np.sqrt(var)
    return np.where(m, (s - mean) / np.where(std > 0, std, 1.0), 0.0).astype(np.float32)


def anomaly_scores(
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
) -> jax.Array:
    """(Q, F) change scores of the queries' features under ``scorer`` (higher = change).

    ``svm`` needs ``family`` and ``bank`` (the anomaly predictors), ``memory`` the place memory,
    ``fused`` both; ``scaling`` is the descriptor scaling of ``x`` (the memory is scaled alike),
    ``source`` the map of each place where a bank joins several.
    """
    if scorer.name not in SCORERS:
        raise ValueError(f"anomaly.scorer={scorer.name!r}: expected {' | '.join(SCORERS)}")
    learned = remembered = None
    if scorer.uses_predictor:
        learned = score_queries(family, bank, x, place, shard=shard)
    if scorer.uses_memory:
        remembered = memory_scores(memory, x, mask, place, k=scorer.k, scope=scorer.scope,
                                   scaling=scaling, source=source)  # fmt: skip
    if scorer.name == "svm":
        return learned
    if scorer.name == "memory":
        return jnp.asarray(remembered)
    return jnp.asarray(standardise(learned, mask) + standardise(remembered, mask))
