"""Evaluation (docs/design.md §3): ground truth and the metrics — rank / AP / AUROC, pixel F1.

Queries are batched: ``Q`` queries padded to ``F`` features and ``B`` change boxes, with masks.
Ground truth reaches the metrics as ``inside (Q, F) bool`` ("keypoint inside a change"), made
from boxes (:func:`inside_boxes`) or from a change mask (:func:`inside_mask`).

Ties are broken as docs/design.md §3.17–§3.19 state, identically in the tests' references: the
nuisance rules (``ranking.keep``) keep the lower index among equal scores, :func:`query_ranks`
puts the lower index first, and :func:`ap_auroc` averages ties, the dropped features tied last
at ``-inf``. NaN scores are not supported.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.data.readers import mask_hits

__all__ = [
    "anomaly_metrics",
    "ap_auroc",
    "change_map",
    "inside_boxes",
    "inside_mask",
    "pixel_f1",
    "query_ranks",
    "rank_metrics",
    "ranks_from_inside",
]


# ----------------------------------------------------------------------------------------------
# Rank metric.


def _inside_one(xy, boxes, box_mask):
    """One query. (F, 2), (B, 4), (B,) bool -> (F,) bool keypoint inside any valid box."""
    x, y = xy[:, 0:1], xy[:, 1:2]  # (F, 1)
    x0, y0, x1, y1 = (boxes[None, :, c] for c in range(4))  # (1, B) each
    inside = (x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1) & box_mask[None, :]  # (F, B)
    return inside.any(-1)


def _rank_one(scores, keep, inside, valid):
    """One query. (F,), (F,) bool, (F,) bool, (F,) bool -> rank, miss, n_kept."""
    f = scores.shape[0]
    idx = jnp.arange(f)
    hit = keep & inside  # (F,) surviving features inside a change
    n_kept = keep.sum().astype(jnp.int32)
    # The first hit in (score desc, index asc) order: the best hit score, then its lowest index.
    s_hit = jnp.max(jnp.where(hit, scores, -jnp.inf))
    h = jnp.argmax(hit & (scores == s_hit))  # first index with that score
    # Its 1-based position among the survivors = 1 + survivors ordered before it.
    before = keep & ((scores > s_hit) | ((scores == s_hit) & (idx < h)))
    miss = ~hit.any()
    # A miss costs every feature of the query plus one, whatever the filter dropped: a filter
    # that drops more can never make a miss cheaper (docs/design.md §3.18).
    n_features = (valid | keep).sum().astype(jnp.int32)
    rank = jnp.where(miss, n_features + 1, before.sum().astype(jnp.int32) + 1)
    return rank.astype(jnp.int32), miss, n_kept


_inside_batched = jax.jit(jax.vmap(_inside_one))
_ranks_batched = jax.jit(jax.vmap(_rank_one))


def _check_shapes(expect: dict) -> None:
    for name, (arr, shape) in expect.items():
        if arr.shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")


def inside_boxes(kp_xy, boxes, box_mask) -> jax.Array:
    """Keypoints inside any valid change box (inclusive edges) -> (Q, F) bool.

    Args:
      kp_xy: (Q, F, 2) keypoint ``x, y`` in pixels.
      boxes: (Q, B, 4) change boxes ``x0, y0, x1, y1``.
      box_mask: (Q, B) bool valid boxes.
    """
    kp_xy = jnp.asarray(kp_xy, jnp.float32)
    boxes = jnp.asarray(boxes, jnp.float32)
    box_mask = jnp.asarray(box_mask, bool)
    if kp_xy.ndim != 3:
        raise ValueError(f"kp_xy: expected (Q, F, 2), got shape {kp_xy.shape}")
    q, f = kp_xy.shape[:2]
    b = boxes.shape[1] if boxes.ndim == 3 else -1
    _check_shapes({"kp_xy": (kp_xy, (q, f, 2)), "boxes": (boxes, (q, b, 4)),
                   "box_mask": (box_mask, (q, b))})  # fmt: skip
    return _inside_batched(kp_xy, boxes, box_mask)


def inside_mask(kp_xy: np.ndarray, valid: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """One query on the host: the change-mask pixel under each keypoint -> (F,) bool.

    ``inside = mask[clip(rint(y)), clip(rint(x))]`` (``rint``: round half to even), the dataset's
    own rule (:func:`placechange_jax.data.readers.mask_hits`); False for padded features.

    Args:
      kp_xy: (F, 2) keypoint ``x, y`` in original-image pixels.
      valid: (F,) bool real (not padded) features.
      mask: (H, W) change mask (non-zero = changed).
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected an (H, W) change mask, got shape {mask.shape}")
    xy = np.nan_to_num(np.asarray(kp_xy, np.float64))  # padded slots may hold anything
    return mask_hits(mask != 0, xy) & np.asarray(valid, bool)


def ranks_from_inside(anomaly_scores, keep, inside, valid):
    """Rank of the first surviving feature inside a change (see :func:`query_ranks`).

    Args:
      anomaly_scores: (Q, F) scores (higher = more likely a change).
      keep: (Q, F) bool surviving features (False for padding).
      inside: (Q, F) bool keypoint inside a change.
      valid: (Q, F) bool real (not padded) features: a miss ranks their count + 1.

    Returns:
      ``rank`` (Q,) int32, ``miss`` (Q,) bool, ``n_kept`` (Q,) int32.
    """
    scores = jnp.asarray(anomaly_scores, jnp.float32)
    if scores.ndim != 2:
        raise ValueError(f"anomaly_scores: expected (Q, F), got shape {scores.shape}")
    keep, inside, valid = (jnp.asarray(a, bool) for a in (keep, inside, valid))
    _check_shapes({"keep": (keep, scores.shape), "inside": (inside, scores.shape),
                   "valid": (valid, scores.shape)})  # fmt: skip
    return _ranks_batched(scores, keep, inside, valid)


def query_ranks(anomaly_scores, keep, kp_xy, boxes, box_mask, valid):
    """Rank of the first change feature of each query.

    Surviving features (``keep``) are sorted by anomaly score descending (ties: lower feature index
    first); the rank is the 1-based position of the first feature whose keypoint lies in any
    valid box (inclusive: ``x0 <= x <= x1`` and ``y0 <= y <= y1``). Without such a feature the
    query is a miss and ranks ``n_features + 1`` — all its valid features, the dropped ones
    included. Computed in O(F * B) per query (no sort).

    Args:
      anomaly_scores: (Q, F) scores (higher = more likely a change).
      keep: (Q, F) bool surviving features (False for padding).
      kp_xy: (Q, F, 2) keypoint ``x, y`` in pixels.
      boxes: (Q, B, 4) change boxes ``x0, y0, x1, y1``.
      box_mask: (Q, B) bool valid boxes.
      valid: (Q, F) bool real (not padded) features.

    Returns:
      ``rank`` (Q,) int32, ``miss`` (Q,) bool, ``n_kept`` (Q,) int32.
    """
    scores = jnp.asarray(anomaly_scores, jnp.float32)
    if scores.ndim != 2:
        raise ValueError(f"anomaly_scores: expected (Q, F), got shape {scores.shape}")
    kp_xy = jnp.asarray(kp_xy, jnp.float32)
    _check_shapes({"kp_xy": (kp_xy, (*scores.shape, 2))})
    return ranks_from_inside(scores, keep, inside_boxes(kp_xy, boxes, box_mask), valid)


def rank_metrics(rank, miss, n_features, n_kept=None, positive=None) -> dict:
    """Summary of per-query ranks; plain Python numbers (JSON-ready).

    ``mean_normalized_rank`` is the mean of ``rank / (n_features + 1)``: in ``(0, 1]``, 1 for a
    miss. ``recall@k`` is the fraction of queries with ``rank <= k`` that are not misses. With
    ``n_kept`` (survivors per query) also ``mean_survivor_share`` (the mean of
    ``n_kept / n_features``) and ``no_survivors`` (queries whose filter kept nothing). With
    ``positive`` ((Q,) bool: some real feature lies inside a change) ``misses`` counts only the
    queries that had one to find; a query with none still ranks as a miss (the miss rule) and is
    counted apart by :func:`anomaly_metrics` (``n_no_positive``).
    """
    rank = np.asarray(rank, np.float64).reshape(-1)
    miss = np.asarray(miss, bool).reshape(-1)
    n_features = np.asarray(n_features, np.float64).reshape(-1)
    if not rank.shape == miss.shape == n_features.shape:
        raise ValueError(
            f"rank/miss/n_features: shapes differ {rank.shape} {miss.shape} {n_features.shape}"
        )
    if rank.size == 0:
        raise ValueError("rank_metrics: no queries to summarise (0 ranks given)")
    found = ~miss
    out = {
        "n_queries": int(rank.size),
        "mean_rank": float(rank.mean()),
        "median_rank": float(np.median(rank)),
        "misses": int((miss if positive is None else miss & np.asarray(positive, bool)).sum()),
        "mean_normalized_rank": float(np.mean(rank / (n_features + 1.0))),
    }
    for k in (1, 10, 100):
        out[f"recall@{k}"] = float(np.mean(found & (rank <= k)))
    if n_kept is not None:
        n_kept = np.asarray(n_kept, np.float64).reshape(-1)
        share = np.divide(n_kept, n_features, out=np.zeros_like(n_kept), where=n_features > 0)
        out["mean_survivor_share"] = float(share.mean())
        out["no_survivors"] = int((n_kept == 0).sum())
    return out


# ----------------------------------------------------------------------------------------------
# Average precision and AUROC.


def _ap_auroc_one(scores, keep, valid, inside):
    """One query. (F,) x 4 -> AP, AUROC (NaN where undefined); ties averaged as scikit-learn.

    Valid features are sorted by score (dropped ones at ``-inf``) and cut into groups of equal
    score. AP = sum over positives of precision at the end of the positive's group / n_pos;
    AUROC = sum over positives of (negatives below + half the negatives tied) / (n_pos * n_neg).
    """
    f = scores.shape[0]
    w = jnp.where(keep, scores, -jnp.inf)
    order = jnp.lexsort((-w, ~valid))  # valid first (padding last), then score descending
    w_s, v_s = w[order], valid[order]
    pos_s = (inside & valid)[order].astype(jnp.float32)
    neg_s = (~inside & valid)[order].astype(jnp.float32)
    i = jnp.arange(f)
    start = jnp.concatenate([jnp.array([True]), (w_s[1:] != w_s[:-1]) | (v_s[1:] != v_s[:-1])])
    gid = jnp.cumsum(start) - 1  # (F,) group of each sorted feature
    g_end = jax.ops.segment_max(i, gid, num_segments=f)[gid]  # (F,) last index of the group
    g_start = jax.ops.segment_min(i, gid, num_segments=f)[gid]
    tp, fp = jnp.cumsum(pos_s), jnp.cumsum(neg_s)
    n_pos, n_neg = tp[-1], fp[-1]
    precision_end = tp[g_end] / (g_end + 1.0)  # valid features all precede padding
    ap = jnp.sum(pos_s * precision_end) / n_pos
    neg_tied = fp[g_end] - (fp[g_start] - neg_s[g_start])
    neg_below = n_neg - fp[g_end]
    auroc = jnp.sum(pos_s * (neg_below + 0.5 * neg_tied)) / (n_pos * n_neg)
    ap = jnp.where(n_pos > 0, ap, jnp.nan)
    auroc = jnp.where((n_pos > 0) & (n_neg > 0), auroc, jnp.nan)
    return ap, auroc


_ap_auroc_batched = jax.jit(jax.vmap(_ap_auroc_one))


def ap_auroc(anomaly_scores, keep, valid, inside):
    """Per-query average precision and AUROC of the anomaly ranking against "inside a change".

    All valid features are ranked: survivors by anomaly score, features dropped by the nuisance
    filter (``valid & ~keep``) last, at score ``-inf`` (tied with each other). Ties are averaged,
    as scikit-learn's ``average_precision_score`` and ``roc_auc_score`` do; padded features
    (``valid`` False) are left out. AP is NaN for a query with no positive, AUROC also for one
    with no negative (:func:`anomaly_metrics` leaves those out of its means and counts them).

    Args:
      anomaly_scores: (Q, F) scores (higher = more likely a change).
      keep: (Q, F) bool survivors of the nuisance filter.
      valid: (Q, F) bool real (not padded) features.
      inside: (Q, F) bool keypoint inside a change.

    Returns:
      ``ap`` (Q,) float32, ``auroc`` (Q,) float32.
    """
    scores = jnp.asarray(anomaly_scores, jnp.float32)
    if scores.ndim != 2:
        raise ValueError(f"anomaly_scores: expected (Q, F), got shape {scores.shape}")
    arrs = {n: jnp.asarray(a, bool) for n, a in (("keep", keep), ("valid", valid),
                                                 ("inside", inside))}  # fmt: skip
    _check_shapes({n: (a, scores.shape) for n, a in arrs.items()})
    valid = arrs["valid"]
    return _ap_auroc_batched(scores, arrs["keep"] & valid, valid, arrs["inside"])


def _nan_mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def anomaly_metrics(ap, auroc) -> dict:
    """Means of per-query AP / AUROC over the queries where they are defined (JSON-ready).

    ``n_no_positive`` queries (no valid feature inside a change) have neither; ``n_no_negative``
    (every feature inside a change) have no AUROC. A mean over no query is ``None``, never NaN.
    """
    ap = np.asarray(ap, np.float64).reshape(-1)
    auroc = np.asarray(auroc, np.float64).reshape(-1)
    return {
        "mean_ap": _nan_mean(ap),
        "mean_auroc": _nan_mean(auroc),
        "n_no_positive": int(np.isnan(ap).sum()),
        "n_no_negative": int((np.isnan(auroc) & ~np.isnan(ap)).sum()),
    }


# ----------------------------------------------------------------------------------------------
# Dense change map and pixel F1.


def change_map(kp_xy, sizes, scores, keep, shape, radius_scale: float = 1.0) -> np.ndarray:
    """One query's dense change map: survivors' scores splatted over discs -> (H, W) float32.

    Scores are min-max normalised over the survivors to ``[0, 1]`` (all equal -> 1) so that one
    threshold means the same in every query. Feature ``i`` covers the pixels ``(r, c)`` with
    ``(c - x_i)^2 + (r - y_i)^2 <= (radius_scale * size_i / 2)^2`` (OpenCV's keypoint size is a
    diameter; at least the keypoint's own pixel), overlapping discs keep the maximum, and pixels
    no survivor covers hold ``-1`` (never change at any threshold in ``[0, 1]``). Features the
    nuisance filter dropped (``keep`` False) contribute nothing.

    Args:
      kp_xy: (F, 2) keypoint ``x, y`` in original-image pixels.
      sizes: (F,) keypoint sizes (diameters) in pixels.
      scores: (F,) anomaly scores.
      keep: (F,) bool survivors (False for padding).
      shape: ``(H, W)`` of the image.
      radius_scale: disc radius in units of the keypoint's radius.
    """
    h, w = int(shape[0]), int(shape[1])
    out = np.full((h, w), -1.0, np.float32)
    keep = np.asarray(keep, bool)
    if not keep.any():
        return out
    xy = np.asarray(kp_xy, np.float64)[keep]
    s = np.asarray(scores, np.float64)[keep]
    lo, hi = s.min(), s.max()
    val = (s - lo) / (hi - lo) if hi > lo else np.ones_like(s)
    rad = np.maximum(radius_scale * np.asarray(sizes, np.float64)[keep] / 2.0, 0.0)
    # Discs grouped by their half-width k = ceil(r) + 1 around the rounded keypoint (room for
    # any pixel within r of it): one (n, 2k+1, 2k+1) window per group, the exact disc test on it,
    # then one unbuffered max-scatter of every covered pixel.
    half = np.ceil(rad).astype(np.int64) + 1
    for k in np.unique(half):
        sel = half == k
        d = np.arange(-k, k + 1)
        cx = np.rint(xy[sel, 0]).astype(np.int64)[:, None, None] + d[None, None, :]
        cy = np.rint(xy[sel, 1]).astype(np.int64)[:, None, None] + d[None, :, None]
        r2 = np.maximum(rad[sel] ** 2, 0.25)[:, None, None]
        inside = (cx - xy[sel, 0, None, None]) ** 2 + (cy - xy[sel, 1, None, None]) ** 2 <= r2
        inside &= (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        v = np.broadcast_to(val[sel, None, None], inside.shape)[inside]
        np.maximum.at(out.reshape(-1), (cy * w + cx)[inside], v.astype(np.float32))
    return out


def _value_counts(cmap: np.ndarray, mask: np.ndarray):
    """Distinct map values -> (values, pixels, changed pixels) per value, ascending.

    The pixels no feature covers (:func:`change_map`'s ``-1``, most of a real frame) are
    counted apart, so only the covered ones are sorted; the counts are integers either way."""
    flat, changed = cmap.reshape(-1), mask.reshape(-1) != 0
    covered = flat != -1
    vals, inv = np.unique(flat[covered], return_inverse=True)
    tot = np.bincount(inv, minlength=len(vals)).astype(np.float64)
    pos = np.bincount(inv, weights=changed[covered], minlength=len(vals)).astype(np.float64)
    n_off = flat.size - int(covered.sum())
    if n_off:  # -1 sorts below every covered value (>= 0 from change_map; any other map too)
        below = np.searchsorted(vals, -1.0)
        vals = np.insert(vals, below, np.asarray(-1.0, flat.dtype))
        tot = np.insert(tot, below, float(n_off))
        pos = np.insert(pos, below, float(changed[~covered].sum()))
    return vals, tot, pos


def pixel_f1(maps, masks) -> dict:
    """Pixel F1 of change maps against masks at the best single threshold over the whole set.

    The threshold ``t`` (predict change where ``map >= t``, over the map values ``>= 0``) is
    chosen on the F1 of all pixels of all queries pooled (one confusion matrix for the set), as
    published TSUNAMI F1s are; each query's F1 is then taken at that same ``t`` (NaN where the
    query has neither a changed nor a predicted pixel).

    Args:
      maps: sequence of (H_q, W_q) change maps (:func:`change_map`).
      masks: sequence of (H_q, W_q) change masks (non-zero = changed), same shapes.

    Returns:
      ``{"pixel_f1": float | None, "threshold": float | None, "query_f1": (Q,) float64}``.
    """
    if len(maps) != len(masks):
        raise ValueError(f"pixel_f1: {len(maps)} maps but {len(masks)} masks")
    counts = []
    for i, (m, gt) in enumerate(zip(maps, masks, strict=True)):
        if np.shape(m) != np.shape(gt):
            raise ValueError(f"pixel_f1: query {i}: map {np.shape(m)} vs mask {np.shape(gt)}")
        counts.append(_value_counts(np.asarray(m), np.asarray(gt)))
    if not counts:
        return {"pixel_f1": None, "threshold": None, "query_f1": np.zeros(0)}
    vals, inv = np.unique(np.concatenate([c[0] for c in counts]), return_inverse=True)
    tot = np.bincount(inv, np.concatenate([c[1] for c in counts]), minlength=len(vals))
    pos = np.bincount(inv, np.concatenate([c[2] for c in counts]), minlength=len(vals))
    # Predicting map >= vals[k]: cumulative sums from the top value down.
    tp, pp = np.cumsum(pos[::-1])[::-1], np.cumsum(tot[::-1])[::-1]
    n_pos = pos.sum()
    cand = vals >= 0
    if not cand.any() or n_pos == 0:
        return {"pixel_f1": None, "threshold": None, "query_f1": np.full(len(maps), np.nan)}
    f1 = np.where(cand, 2 * tp / np.maximum(pp + n_pos, 1), -1.0)
    k = int(np.argmax(f1))
    t = float(vals[k])
    query_f1 = np.empty(len(maps))
    for i, (m, gt) in enumerate(zip(maps, masks, strict=True)):
        pred, g = np.asarray(m) >= t, np.asarray(gt) != 0
        denom = pred.sum() + g.sum()
        query_f1[i] = 2 * (pred & g).sum() / denom if denom else np.nan
    return {"pixel_f1": float(f1[k]), "threshold": t, "query_f1": query_f1}
