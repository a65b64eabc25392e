"""Where the ranking fails, by kind of change and on known nuisances (``docs/design.md`` §3).

A sequence may say what each change box is (``Sequence.kinds_of``: ``added`` / ``moved`` /
``unknown``), where a moved object stood before (``moved_from_of``), where a map object is gone
(``removed_of``) and which pixels are known nuisances (``nuisance_of``: trees, hedges — what is
re-drawn in every pass). :func:`kind_boxes` gathers a query's boxes by kind (``moved_from`` for
the old place of a moved object), :func:`on_nuisance` its features on known nuisances, and
:func:`kind_metrics` the recall@k of each kind's boxes (a box is found when one of the query's
top-k survivors lies inside it) and the share of each query's top-k on known nuisances.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from placechange_jax.evaluation import metrics
from placechange_jax.names import TOP_K

__all__ = ["TOP_K", "kind_boxes", "kind_metrics", "on_nuisance"]


def kind_boxes(seq: Any, frame: int) -> list[tuple[str, np.ndarray]]:
    """``(kind, (4,) box)`` of every box of frame ``frame``: its change boxes by kind, the old
    place of each moved object (``moved_from``, where in view) and the removed objects."""
    out = list(zip(seq.kinds_of(frame), seq.boxes_of(frame), strict=True))
    out += [("moved_from", b) for b in seq.moved_from_of(frame) if np.isfinite(b).all()]
    out += [("removed", b) for b in seq.removed_of(frame)]
    return out


def on_nuisance(seq: Any, frames, xy: np.ndarray, valid: np.ndarray):
    """(Q, F) bool features on a known nuisance and (Q,) bool queries whose frame marks any."""
    on = np.zeros(valid.shape, bool)
    marked = np.zeros(len(frames), bool)
    for i, f in enumerate(frames):
        m = seq.nuisance_of(int(f))
        if m is not None:
            on[i], marked[i] = metrics.inside_mask(xy[i], valid[i], m), True
    return on, marked


def _top(rank: np.ndarray, k: int) -> np.ndarray:
    """(Q, F) bool: the survivors ranked 1..k (``rank`` as in :func:`kind_metrics`)."""
    return (rank >= 1) & (rank <= k)


def _found(boxes: np.ndarray, query: np.ndarray, xy: np.ndarray, top: np.ndarray) -> np.ndarray:
    """(N,) bool: whether one of query ``query[n]``'s ``top`` features (bool (Q, F)) lies inside
    ``boxes[n]`` (``metrics.inside_boxes``' rule), every box in one call."""
    one = np.ones((len(boxes), 1), bool)
    inside = np.asarray(metrics.inside_boxes(xy[query], boxes[:, None], one))  # (N, F)
    return (inside & top[query]).any(1)


def kind_metrics(
    boxes: list[list[tuple[str, np.ndarray]]],
    xy: np.ndarray,
    rank: np.ndarray,
    on: np.ndarray | None = None,
    marked: np.ndarray | None = None,
    k: int = TOP_K,
) -> dict[str, Any]:
    """Per kind ``{"n_boxes", "recall@k"}`` and the mean share of a query's top-k survivors on
    known nuisances (over the queries that mark any; None where none does).

    Args:
      boxes: per query, its :func:`kind_boxes`.
      xy: (Q, F, 2) keypoint positions.
      rank: (Q, F) 1-based rank among the survivors, 0 where dropped or padded.
      on, marked: :func:`on_nuisance`'s output, or None.
      k: the head of the ranking read.
    """
    top = _top(rank, k)  # (Q, F)
    listed = [(kind, q, box) for q, per in enumerate(boxes) for kind, box in per]
    found: dict[str, list[bool]] = {}
    if listed:
        hit = _found(np.array([b for *_, b in listed], np.float32).reshape(-1, 4),
                     np.array([q for _, q, _ in listed]), xy, top)  # fmt: skip
        for (kind, _, _), h in zip(listed, hit, strict=True):
            found.setdefault(kind, []).append(bool(h))
    out: dict[str, Any] = {
        "per_kind": {
            kind: {"n_boxes": len(v), f"recall@{k}": float(np.mean(v))}
            for kind, v in sorted(found.items())
        },  # fmt: skip
        f"top{k}_nuisance_share": None,
        "n_nuisance_queries": 0 if marked is None else int(np.sum(marked)),
    }
    if on is not None and marked is not None and marked.any():
        out[f"top{k}_nuisance_share"] = float(np.nanmean(_shares(top, on, marked)))
    return out


def nuisance_shares(rank: np.ndarray, on: np.ndarray, marked: np.ndarray, k: int = TOP_K):
    """(Q,) each query's share of its top-k survivors on known nuisances (``rank`` as in
    :func:`kind_metrics`), NaN where the frame marks none."""
    return _shares(_top(rank, k), on, marked)


def _shares(top: np.ndarray, on, marked) -> np.ndarray:
    share = (np.asarray(on) & top).sum(1) / np.maximum(top.sum(1), 1)
    return np.where(np.asarray(marked), share, np.nan)
