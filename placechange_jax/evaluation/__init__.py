"""Evaluation: place selection, the nuisance filter, rank / AP / AUROC, pixel F1 (``docs/design.md`` §3).

:mod:`.metrics` holds the jitted rules on padded arrays; :mod:`.queries` the query batch of a run
and the one function that filters and scores it.
"""

from placechange_jax.evaluation.metrics import (
    anomaly_metrics,
    ap_auroc,
    change_map,
    inside_boxes,
    inside_mask,
    n_drop,
    nuisance_keep,
    nuisance_keep_decision,
    pixel_f1,
    query_ranks,
    rank_metrics,
    ranks_from_inside,
    select_places,
)
from placechange_jax.evaluation.queries import (
    QueryBatch,
    evaluate_queries,
    nuisance_filter,
    query_batch,
    query_descriptors,
    ranking_scores,
    survivor_order,
)

__all__ = [
    "QueryBatch",
    "anomaly_metrics",
    "ap_auroc",
    "change_map",
    "evaluate_queries",
    "inside_boxes",
    "inside_mask",
    "n_drop",
    "nuisance_filter",
    "nuisance_keep",
    "nuisance_keep_decision",
    "pixel_f1",
    "query_batch",
    "query_descriptors",
    "query_ranks",
    "rank_metrics",
    "ranking_scores",
    "ranks_from_inside",
    "select_places",
    "survivor_order",
]
