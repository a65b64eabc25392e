"""The query-time method in one home: select a place, score its features, apply the nuisance rule,
order them.

The run (``pipeline.run_queries``), ``placechange-query``, ``experiments/memory_study.py`` and
``experiments/bank_report.py`` all rank a query through :func:`rank` (or its two halves,
:func:`score` — the expensive part — then :func:`order`, so a study evaluates many rules on one
scoring). :mod:`.select` picks the place, :mod:`.score` holds the change scorers and the
classifier banks' scoring, :mod:`.rule` the nuisance rules (read from the config or a bank's
manifest), :mod:`.keep` their kernels, :mod:`.head` the re-ordering of each query's best
survivors by their spatial support and the blend of the rest with their neighbourhood, and
:mod:`.absent` what a query no longer shows of its reference map frame, which the head reads.
"""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.errors import ConfigError
from placechange_jax.features import SiftFeatures, pad_frames
from placechange_jax.predictors.families import ClassifierFamily
from placechange_jax.predictors.memory import PlaceMemory
from placechange_jax.predictors.scaling import scale_descriptors
from placechange_jax.predictors.train import ClassifierBank
from placechange_jax.ranking.absent import Absence, absence
from placechange_jax.ranking.head import (
    OFF,
    Head,
    absent_order,
    below_head,
    head_order,
    rest_scores,
)
from placechange_jax.ranking.keep import survivor_order
from placechange_jax.ranking.rule import Rule, ranking_scores, survivors
from placechange_jax.ranking.score import Scorer, change_scores, score_queries

__all__ = [
    "Head",
    "Predictors",
    "Ranked",
    "Rule",
    "Scorer",
    "Scores",
    "head_absence",
    "order",
    "query_descriptors",
    "rank",
    "score",
    "survivor_order",
    "survivor_ranks",
]

log = logging.getLogger(__name__)


class Predictors(NamedTuple):
    """What scores a query batch: the change scorer's parts and the nuisance predictor."""

    scaling: str  # the descriptor scaling the banks were trained with
    family: ClassifierFamily | None = None  # the anomaly predictor's family
    anomaly: ClassifierBank | None = None
    memory: PlaceMemory | None = None
    nuisance_family: ClassifierFamily | None = None
    nuisance: ClassifierBank | None = None
    source: np.ndarray | None = None  # (P,) map of each place (a bank joined from several)

    @classmethod
    def of_bank(cls, bank: Any) -> Predictors:
        """A carried bank's predictors (``bank.Bank``: its manifest names the families)."""
        from placechange_jax.bank.model import family_of

        m = bank.manifest
        return cls(m["scaling"], family_of(m), bank.anomaly, bank.memory,
                   family_of(m, "nuisance"), bank.nuisance, bank.places.source)  # fmt: skip


class Scores(NamedTuple):
    anomaly: jax.Array  # (Q, F) change scores, higher = change
    nuisance: jax.Array | None  # (Q, F) nuisance scores, or None without a nuisance predictor
    # queries whose ``anomaly.geometry`` fit failed (scored by the plain distance); None: off
    geometry_fallbacks: int | None = None
    # what each query no longer shows of its reference frame (the head's absence); None: off
    absent: Absence | None = None


class Ranked(NamedTuple):
    anomaly: jax.Array  # (Q, F) change scores
    nuisance: jax.Array | None  # (Q, F) nuisance scores or None
    keep: np.ndarray  # (Q, F) bool survivors of the rule
    score: np.ndarray  # (Q, F) what the survivors are ranked by
    rank: np.ndarray  # (Q, F) 1-based rank among the survivors, 0 where dropped or padded


def query_descriptors(sift: SiftFeatures, frames: np.ndarray, scaling: str):
    """The frames' features padded to a multiple of 128 and scaled as the banks were trained.

    Returns:
      ``x`` (Q, F, D) float32 scaled descriptors (0 where padded) and the padded frames
      (:func:`placechange_jax.features.pad_frames`: descriptors, keypoints, mask).
    """
    padded = pad_frames(sift, frames, multiple=128)
    # padded slots hold 0, and every scaling keeps a zero row zero
    return jnp.asarray(scale_descriptors(padded.descriptors, scaling)), padded


def score(
    scorer: Scorer,
    predictors: Predictors,
    x,
    mask,
    place,
    *,
    kp=None,
    shard: bool = False,
    head: Head = OFF,
    ref=None,
) -> Scores:
    """The change scores of the queries' features and, with a nuisance bank, their nuisance
    scores; ``place`` (Q,) is each query's selected place, ``kp`` (Q, F, 2) the features'
    keypoints (what ``anomaly.geometry`` and the head read). Where ``head`` reads what a query no
    longer shows (``head.absent_weight``), ``ref`` (Q,) is each query's reference map frame (−1:
    none) and the scores carry each query's :class:`.absent.Absence`."""
    p = predictors
    anomaly, fallbacks = change_scores(scorer, x, mask, place, family=p.family, bank=p.anomaly,
                                       memory=p.memory, scaling=p.scaling, source=p.source,
                                       kp=kp, shard=shard)  # fmt: skip
    nuisance = None
    if p.nuisance is not None:
        nuisance = score_queries(p.nuisance_family or p.family, p.nuisance, x, place, shard=shard)
    return Scores(anomaly, nuisance, fallbacks, head_absence(head, p.memory, x, mask, kp, place,
                                                             ref, p.scaling))  # fmt: skip


def head_absence(head: Head, memory, x, mask, kp, place, ref, scaling: str) -> Absence | None:
    """What each query no longer shows of its reference frame, as ``head`` spreads and gates it
    (:func:`.absent.absence`); None where ``head`` does not read it, nothing taken where the
    change scorer keeps no memory (:func:`score`'s arguments)."""
    if not head.reads_absence:
        return None
    if ref is None or kp is None:
        raise ConfigError(
            f"head.absent_weight={head.absent_weight:g} reads what each query no longer shows of "
            f"its reference map frame, and the caller passed no reference frames or keypoints "
            f"(ranking.score(..., kp=batch.xy, ref=batch.refs)); or set head.absent_weight=0"
        )
    if memory is None:  # the SVM scorer: no map rows to look back at
        q = len(np.asarray(place))
        log.info("head.absent_weight: the change scorer keeps no memory; no query takes it")
        return Absence(np.zeros(np.shape(mask), np.float32), np.full(q, np.nan), np.zeros(q, bool))
    return absence(memory, x, mask, kp, place, ref, scaling=scaling, sigma=head.absent_sigma,
                   gate=head.absent_gate)  # fmt: skip


def survivor_ranks(score: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(Q, F) 1-based rank of each survivor by ``score`` (:func:`survivor_order`), 0 elsewhere."""
    idx = survivor_order(score, keep)  # (Q, F) survivors first, best first
    rank = np.zeros(score.shape, np.int64)
    np.put_along_axis(rank, idx, np.arange(1, score.shape[1] + 1)[None], axis=1)
    return np.where(keep, rank, 0)


def order(scores: Scores, rule: Rule, mask, head: Head = OFF, kp=None) -> Ranked:
    """The rule's survivors, the scores they are ranked by (each query's ``head`` re-ordered by
    its spatial support and the survivors past it ranked by their scores blended with their
    neighbourhood's, :mod:`.head`; a query that takes the absence re-orders its
    ``head.absent_length`` best; ``kp`` (Q, F, 2) the features' keypoints) and their ranks."""
    keep = np.asarray(survivors(rule, scores.nuisance, mask))
    base = np.asarray(ranking_scores(rule, scores.anomaly, scores.nuisance, mask))
    rest = None
    if head.rest_weight > 0:
        blended = rest_scores(head, scores.anomaly, mask, kp)
        rest = np.asarray(ranking_scores(rule, blended, scores.nuisance, mask))
    z = None
    if head.reads_absence:
        if scores.absent is None:
            raise ConfigError(
                f"head.absent_weight={head.absent_weight:g}: these scores carry no absence "
                f"(ranking.score(..., head=head, ref=...)); or set head.absent_weight=0"
            )
        z = scores.absent.z
    ranked = _ordered(head, head.size, base, rest, z, keep, kp)
    if z is not None and head.absent_length != head.size and np.any(scores.absent.on):
        # the queries that take the absence re-order a head of their own length
        longer = _ordered(head, head.absent_length, base, rest, z, keep, kp)
        ranked = np.where(np.asarray(scores.absent.on, bool)[:, None], longer, ranked)
    return Ranked(scores.anomaly, scores.nuisance, keep, ranked, survivor_ranks(ranked, keep))


def _ordered(head: Head, size: int, base, rest, z, keep, kp) -> np.ndarray:
    """(Q, F) ``base`` with a head of ``size`` re-ordered by its support, the survivors past it
    ranked by ``rest`` (None: no blend) and the head re-ordered by the absence ``z`` (None:
    off)."""
    ranked = head_order(head._replace(size=size), base, keep, kp)
    if rest is not None:
        ranked = below_head(ranked, rest, keep, size)
    if z is not None:
        ranked = absent_order(ranked, z, keep, size, head.absent_weight)
    return ranked


def rank(
    scorer: Scorer,
    rule: Rule,
    predictors: Predictors,
    x,
    mask,
    place,
    *,
    head: Head = OFF,
    kp=None,
    shard: bool = False,
    ref=None,
) -> Ranked:
    """The query-time method: score each query's features with its place's predictors, apply the
    nuisance rule, re-order each query's head, order the survivors (the run, ``placechange-query``
    and the studies call it)."""
    scores = score(scorer, predictors, x, mask, place, kp=kp, shard=shard, head=head, ref=ref)
    return order(scores, rule, mask, head, kp)
