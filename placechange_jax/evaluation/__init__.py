"""Evaluation: ground truth and metrics — rank / AP / AUROC, pixel F1 (``docs/design.md`` §3).

:mod:`.metrics` holds the jitted rules on padded arrays; :mod:`.queries` the query batch of a run
(its ground truth) and the summary of a ranked batch (``placechange_jax.ranking``).
"""

from placechange_jax.evaluation.metrics import (
    anomaly_metrics,
    ap_auroc,
    change_map,
    inside_boxes,
    inside_mask,
    pixel_f1,
    query_ranks,
    rank_metrics,
    ranks_from_inside,
)
from placechange_jax.evaluation.queries import (
    QueryBatch,
    evaluate_queries,
    query_batch,
)

__all__ = [
    "QueryBatch",
    "anomaly_metrics",
    "ap_auroc",
    "change_map",
    "evaluate_queries",
    "inside_boxes",
    "inside_mask",
    "pixel_f1",
    "query_batch",
    "query_ranks",
    "rank_metrics",
    "ranks_from_inside",
]
