"""The query batch and its evaluation: padded query features, ground truth, metrics.

:func:`query_batch` pads a run's queries and computes on the host which keypoints lie inside a
change (a mask where the frame has one, else its boxes), its boxes by kind and its features on
known nuisances; :func:`evaluate_queries` summarises a ranked batch (``placechange_jax.ranking``)
— ranks, AP / AUROC, pixel F1, recall by kind and the nuisance share of the top — with the rules
of :mod:`.metrics` and :mod:`.kinds` (``docs/design.md`` §3).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from placechange_jax.data.queries import Queries
from placechange_jax.data.sequence import Sequence
from placechange_jax.evaluation import kinds as K
from placechange_jax.evaluation import metrics
from placechange_jax.features import SiftFeatures
from placechange_jax.names import NUISANCE_SHARE
from placechange_jax.ranking import Ranked, query_descriptors

__all__ = ["QueryBatch", "evaluate_queries", "query_batch"]


class QueryBatch(NamedTuple):
    frames: np.ndarray  # (Q,) query frames
    refs: np.ndarray  # (Q,) reference frames
    place: np.ndarray  # (Q,) selected place
    x: jax.Array  # (Q, F, D) scaled descriptors
    mask: np.ndarray  # (Q, F)
    xy: np.ndarray  # (Q, F, 2) keypoint positions
    boxes: np.ndarray  # (Q, B, 4)
    box_mask: np.ndarray  # (Q, B)
    inside: np.ndarray | None = None  # (Q, F) bool keypoint inside a change (mask, else boxes)
    sizes: np.ndarray | None = None  # (Q, F) keypoint sizes (diameters) in pixels
    gt_masks: tuple[np.ndarray | None, ...] = ()  # (Q,) of (H, W) bool change masks or None
    kinds: tuple[list, ...] = ()  # (Q,) of [(kind, (4,) box), ...] (evaluation.kinds)
    on_nuisance: np.ndarray | None = None  # (Q, F) bool feature on a known nuisance
    nuisance_marked: np.ndarray | None = None  # (Q,) bool the frame marks its known nuisances


def query_batch(
    seq: Sequence, sift: SiftFeatures, queries: Queries, place: np.ndarray, scaling: str
) -> QueryBatch:
    """Pads the queries' features and computes their ground truth ``inside`` on the host.

    A query whose frame has a change mask (``seq.mask_of``) takes "inside a change" from the mask
    pixel under each keypoint (:func:`metrics.inside_mask`); the others from the change boxes.
    """
    x, padded = query_descriptors(sift, queries.frames, scaling)
    per = [seq.boxes_of(int(q)) for q in queries.frames]
    bmax = max(1, max(len(b) for b in per))
    boxes = np.zeros((len(per), bmax, 4), np.float32)
    box_mask = np.zeros((len(per), bmax), bool)
    for i, b in enumerate(per):
        boxes[i, : len(b)], box_mask[i, : len(b)] = b, True
    xy = padded.keypoints[..., :2]
    inside = np.asarray(metrics.inside_boxes(xy, boxes, box_mask)) & padded.mask  # (Q, F)
    mask_of = getattr(seq, "mask_of", None)
    gt_masks = tuple(None if mask_of is None else mask_of(int(q)) for q in queries.frames)
    for i, m in enumerate(gt_masks):
        if m is not None:
            inside[i] = metrics.inside_mask(xy[i], padded.mask[i], m)
    kinds, on, marked = (), None, None
    if hasattr(seq, "kinds_of"):  # a data.Sequence (a stand-in may lack the kinds)
        kinds = tuple(K.kind_boxes(seq, int(q)) for q in queries.frames)
        on, marked = K.on_nuisance(seq, queries.frames, xy, padded.mask)
    return QueryBatch(
        queries.frames, queries.refs, place, x, padded.mask, xy, boxes, box_mask,
        inside, padded.keypoints[..., 2], gt_masks, kinds, on, marked,
    )  # fmt: skip


def _pixel_scores(batch: QueryBatch, anomaly: np.ndarray, keep: np.ndarray) -> dict[str, Any]:
    """Pixel F1 of the dense change maps over the queries with a change mask."""
    with_mask = [i for i, m in enumerate(batch.gt_masks) if m is not None]
    query_f1 = np.full(len(batch.frames), np.nan)
    if not with_mask:
        return {"metrics": {}, "query_f1": query_f1}
    maps = [
        metrics.change_map(batch.xy[i], batch.sizes[i], anomaly[i], keep[i],
                            batch.gt_masks[i].shape)
        for i in with_mask
    ]  # fmt: skip
    f1 = metrics.pixel_f1(maps, [batch.gt_masks[i] for i in with_mask])
    query_f1[with_mask] = f1["query_f1"]
    finite = query_f1[np.isfinite(query_f1)]
    pooled = {
        "pixel_f1": f1["pixel_f1"],
        "pixel_f1_threshold": f1["threshold"],
        "mean_query_pixel_f1": float(finite.mean()) if finite.size else None,
        "n_masked_queries": len(with_mask),
    }
    return {"metrics": pooled, "query_f1": query_f1}


def _chance_ap(inside, mask) -> float | None:
    """The AP a random ranking expects: the mean share of a query's real features inside a
    change, over the queries with one (those with an AP)."""
    inside, mask = np.asarray(inside, bool), np.asarray(mask, bool)
    n, hit = mask.sum(1), (inside & mask).sum(1)
    has = (n > 0) & (hit > 0)
    return float((hit[has] / n[has]).mean()) if has.any() else None


def evaluate_queries(batch: QueryBatch, ranked: Ranked) -> dict[str, Any]:
    """The metrics of a ranked query batch (:func:`placechange_jax.ranking.order`'s survivors and
    the scores they are ranked by) against the batch's ground truth.

    Returns per-query arrays (``keep``, ``score`` the survivors are ranked by, ``rank``,
    ``miss``, ``n_kept``, ``ap``, ``auroc``, ``pixel_f1``, ``top10_nuisance_share``: NaN where
    the frame marks no nuisance) and ``metrics``:
    :func:`metrics.rank_metrics`, :func:`metrics.anomaly_metrics` and, where queries have change
    masks, the pooled pixel F1 of their dense change maps.
    """
    keep, anomaly = ranked.keep, ranked.score
    inside = batch.inside
    if inside is None:  # a batch made without ground truth ``inside``: the box rule
        inside = metrics.inside_boxes(batch.xy, batch.boxes, batch.box_mask)
    ranks = metrics.ranks_from_inside(anomaly, keep, inside, batch.mask)
    rank, miss, n_kept = map(np.asarray, ranks)
    ap, auroc = map(np.asarray, metrics.ap_auroc(anomaly, keep, batch.mask, inside))
    keep = np.asarray(keep)
    pixel = _pixel_scores(batch, np.asarray(anomaly), keep)
    summary = {
        **metrics.rank_metrics(
            rank,
            miss,
            np.asarray(batch.mask).sum(1),
            n_kept,
            positive=(np.asarray(inside) & batch.mask).any(1),
        ),
        **metrics.anomaly_metrics(ap, auroc),
        "chance_ap": _chance_ap(inside, batch.mask),
        **pixel["metrics"],
    }
    share = np.full(len(rank), np.nan)  # each query's top-10 share on known nuisances
    if batch.kinds:  # by kind of change, and the head of the ranking on known nuisances
        summary.update(K.kind_metrics(list(batch.kinds), batch.xy, np.asarray(ranked.rank),
                                      batch.on_nuisance, batch.nuisance_marked))  # fmt: skip
        if batch.on_nuisance is not None and batch.nuisance_marked is not None:
            share = K.nuisance_shares(np.asarray(ranked.rank), batch.on_nuisance,
                                      batch.nuisance_marked)  # fmt: skip
    return {"keep": keep, "score": np.asarray(anomaly), "rank": rank, "miss": miss,
            "n_kept": n_kept, "ap": ap, "auroc": auroc, "pixel_f1": pixel["query_f1"],
            NUISANCE_SHARE: share, "metrics": summary}  # fmt: skip
