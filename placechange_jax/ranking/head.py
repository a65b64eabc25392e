"""The head of each query's ranking re-ordered by spatial support (``head.size``, ``head.sigma``).

A change is an object: several of its features are novel together, while a static feature that
scores high by chance (a corner seen from a new angle, content entering at the frame's edge)
stands alone. After the nuisance rule, each query's ``size`` best survivors are re-ordered among
themselves by their Gaussian-weighted spatial support, keeping the head's values
(:func:`head_order`); past the head the survivors are ranked by their change score blended with
its neighbourhood's, since a change is a region (:func:`rest_scores`, :func:`below_head`); and
:func:`absent_order` re-orders the head by what the query no longer shows (:mod:`.absent`).
Chosen on validation (``docs/results.md``, "Issue 30"); ``docs/design.md`` §3.17 states the rule.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.config import check_head
from placechange_jax.errors import ConfigError
from placechange_jax.ops.spatial import gaussian_sums
from placechange_jax.ranking.keep import survivor_order

__all__ = ["OFF", "Head", "absent_order", "below_head", "head_order", "rest_scores"]


class Head(NamedTuple):
    """The re-ordering of a run or a bank (``head.size`` survivors, ``head.sigma`` px,
    ``head.form``, ``head.prior``; past the head ``head.rest_weight`` and ``head.rest_sigma``;
    inside it what the query no longer shows, ``head.absent_weight``, ``head.absent_sigma``,
    ``head.absent_gate``, and the head's length where it is read, ``head.absent_size``). The
    defaults here are what a bank written before a setting existed used (no head; then the
    ``mean`` form; no blend past the head; no absence; the head's own length); a run's defaults
    are ``HeadConfig``'s."""

    size: int = 0
    sigma: float = 32.0
    form: str = "mean"
    prior: float = 2.0
    rest_weight: float = 0.0
    rest_sigma: float = 16.0
    absent_weight: float = 0.0
    absent_sigma: float = 32.0
    absent_gate: float = 0.06
    absent_size: int = 0

    @property
    def reads_absence(self) -> bool:
        """Whether the order reads what the query no longer shows (:mod:`.absent`)."""
        return self.size > 0 and self.absent_weight > 0

    @property
    def absent_length(self) -> int:
        """The head's length for a query that takes the absence (``absent_size``; 0: ``size``)."""
        return self.absent_size or self.size

    @classmethod
    def of_config(cls, h: Any) -> Head:
        return cls(int(h.size), float(h.sigma), str(h.form), float(h.prior),
                   float(h.rest_weight), float(h.rest_sigma), float(h.absent_weight),
                   float(h.absent_sigma), float(h.absent_gate),
                   int(h.absent_size)).checked()  # fmt: skip

    @classmethod
    def of_manifest(cls, entry: dict | None, **overrides: Any) -> Head:
        """A bank's re-ordering (its manifest's ``head`` entry; banks written before it existed
        rank without one), each setting overridable (None = the bank's)."""
        read = {**cls._field_defaults, **(entry or {})}
        read |= {k: v for k, v in overrides.items() if v is not None}
        return cls(int(read["size"]), float(read["sigma"]), str(read["form"]),
                   float(read["prior"]), float(read["rest_weight"]), float(read["rest_sigma"]),
                   float(read["absent_weight"]), float(read["absent_sigma"]),
                   float(read["absent_gate"]), int(read["absent_size"])).checked()  # fmt: skip

    def checked(self) -> Head:
        """``self``, or a ConfigError naming the setting that is out of range (the run's own
        check, ``config.check_head``)."""
        check_head(*self)
        return self


OFF = Head()  # the rule's own order


def _one(score, keep, xy, *, size: int, sigma: float, form: str, prior: float):
    """One query: (F,) scores, (F,) bool survivors, (F, 2) keypoints -> (F,) scores."""
    s = jnp.where(keep, score, -jnp.inf)
    head = jnp.argsort(-s, stable=True)[:size]  # (K,) survivors first, best first
    n = jnp.minimum(keep.sum(), size)  # a query with fewer survivors than K
    d2 = ((xy[head][:, None, :] - xy[None, :, :]) ** 2).sum(-1)  # (K, F)
    w = jnp.where(keep[None, :], jnp.exp(-d2 / (2.0 * sigma * sigma)), 0.0)
    r = jnp.where(keep, score, 0.0)
    if form == "neighbours":  # the others around it, shrunk to the median survivor
        w = w.at[jnp.arange(size), head].set(0.0)
        median = jnp.nanmedian(jnp.where(keep, score, jnp.nan))  # NaN only with no survivor
        support = (w @ r + prior * median) / jnp.maximum(w.sum(1) + prior, 1e-30)
    else:
        support = (w @ r) / jnp.maximum(w.sum(1), 1e-30)  # (K,)
    slot = jnp.arange(size)
    perm = jnp.argsort(-jnp.where(slot < n, support, -jnp.inf), stable=True)  # best supported
    # the head's values, best first (s[head] descends), to its features by support; the slots
    # past the survivors (their -inf) keep their own score
    values = jnp.where(slot < n, s[head], score[head[perm]])
    return score.at[head[perm]].set(values.astype(score.dtype))


@functools.partial(jax.jit, static_argnames=("size", "sigma", "form", "prior"))
def _batched(score, keep, xy, *, size: int, sigma: float, form: str, prior: float):
    one = functools.partial(_one, size=size, sigma=sigma, form=form, prior=prior)
    return jax.vmap(one)(score, keep, xy)


def _keypoints(setting: str, value, xy) -> jax.Array:
    """(Q, F, 2) float32 keypoints (x, y; padded NaN as 0), or a ConfigError naming ``setting``
    when the caller passed none."""
    if xy is None:
        raise ConfigError(
            f"{setting}={value} reads where the features stand, and the caller passed no "
            f"keypoints (ranking.order(..., kp=batch.xy)); or set {setting}=0"
        )
    return jnp.asarray(np.nan_to_num(np.asarray(xy, np.float32)[..., :2]))


def head_order(head: Head, score, keep, xy) -> np.ndarray:
    """(Q, F) the ranking scores with each query's head re-ordered (``score`` itself when off).

    Each query's ``size`` best survivors are re-ordered by their *support*, the Gaussian-weighted
    (``sigma`` px) mean ranking score of the query's survivors around each one, itself included
    (``form="mean"``), or of the others only, shrunk to the query's median survivor score by
    ``prior`` pseudo-counts (``"neighbours"``: a feature with no neighbours gets the median, not
    its own score). The head keeps its own score values: the best value goes to the
    best-supported feature, the second to the next, and so on, so the head stays the head and
    every other feature keeps its score and rank (only the order inside the head moves, hence
    AUROC hardly can). ``size`` 0 is the rule's order, bit for bit.

    Args:
      head: the re-ordering.
      score: (Q, F) what the survivors are ranked by (``rule.ranking_scores``).
      keep: (Q, F) bool the rule's survivors.
      xy: (Q, F, 2+) the features' keypoints in pixels (x, y first).
    """
    score = np.asarray(score)
    if head.size == 0 or score.size == 0:
        return score
    xy = _keypoints("head.size", head.size, xy)
    size = min(int(head.size), score.shape[1])
    return np.asarray(_batched(jnp.asarray(score), jnp.asarray(keep, bool), xy, size=size,
                               sigma=float(head.sigma), form=head.form,
                               prior=float(head.prior)))  # fmt: skip


def _blend_one(a, valid, xy, sigma, weight):
    """One query: (F,) change scores, (F,) bool valid, (F, 2) keypoints -> (F,) blended."""
    mean = neighbourhood_mean(a, valid, xy, sigma)
    return jnp.where(valid, (1.0 - weight) * a + weight * mean, a)


def neighbourhood_mean(a, valid, xy, sigma):
    """One query's (F,) Gaussian-weighted (``sigma`` px) mean of its valid features' scores
    ``a`` around each feature, itself included (the blend past the head reads it).

    By :func:`~placechange_jax.ops.spatial.gaussian_sums`, whose tiles stop at the query's last
    valid feature, so a batch's padding costs nothing: a real walk pads its queries to the
    largest frame's features (the Gardens Point walk: 7,936 for a mean of 2,408). Past the tile
    that holds its last valid feature a row's mean is 0 (the blend keeps ``a`` there)."""
    xy = jnp.where(valid[:, None], xy, 0.0)  # padded keypoints may hold anything
    centre = xy.sum(0) / jnp.maximum(valid.sum(), 1)
    xy = jnp.where(valid[:, None], xy - centre, 0.0)  # centred: less cancellation
    # the scores and the valid features, summed together by one product per tile
    rhs = jnp.stack([jnp.where(valid, a, 0.0), valid.astype(a.dtype)], axis=1)
    sums = gaussian_sums(xy, xy, rhs, sigma, valid, valid)
    return sums[:, 0] / jnp.maximum(sums[:, 1], 1e-30)  # itself included


@jax.jit
def _blended(a, valid, xy, sigma, weight):
    # one query at a time: each holds an (F, F) weight matrix; sigma and weight are traced, so a
    # sweep over them compiles once
    return jax.lax.map(lambda q: _blend_one(*q, sigma, weight), (a, valid, xy))


def rest_scores(head: Head, anomaly, mask, xy) -> np.ndarray:
    """(Q, F) each valid feature's change score blended with its neighbourhood's:
    ``(1 − rest_weight) · a + rest_weight · ā``, ``ā`` the Gaussian-weighted (``rest_sigma`` px)
    mean change score of the query's valid features around it, itself included; ``anomaly``
    itself when off. The nuisance rule's ranking score is then computed from it as before. A
    change is a region, so the bulk of the ranking (what AP and AUROC read) gains from its
    neighbours' evidence, while the head — where a lone strong feature decides the first place —
    is left as it was (:func:`below_head` keeps the head's values and order and shifts the
    rest's scores below its lowest).

    Args:
      head: the ranking's shape (``rest_weight``, ``rest_sigma``).
      anomaly: (Q, F) change scores.
      mask: (Q, F) bool valid features (the mean runs over these).
      xy: (Q, F, 2+) the features' keypoints in pixels (x, y first).
    """
    anomaly = np.asarray(anomaly, np.float32)
    if head.rest_weight == 0 or anomaly.size == 0:
        return anomaly
    xy = _keypoints("head.rest_weight", head.rest_weight, xy)
    return np.asarray(_blended(jnp.asarray(anomaly), jnp.asarray(mask, bool), xy,
                               jnp.float32(head.rest_sigma), jnp.float32(head.rest_weight)))  # fmt: skip


def _head_of(score, keep, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Each query's head: its ``size`` best survivors by ``score`` (:func:`.keep.survivor_order`,
    ties to the lower index) as (Q, K) feature indices, and (Q, K) bool which of those slots hold
    a survivor (a query with fewer survivors than K)."""
    size = min(int(size), score.shape[1])
    head = survivor_order(score, keep)[:, :size]
    return head, np.arange(size)[None] < np.minimum(keep.sum(1), size)[:, None]


def absent_order(score, z, keep, size: int, weight: float) -> np.ndarray:
    """(Q, F) ``score`` with each query's ``size`` best survivors (by ``score``, ties to the
    lower index) re-ordered among themselves by ``score + weight · z`` (``z`` (Q, F): what the
    query no longer shows of its reference frame around each feature, :mod:`.absent`), keeping
    the head's values: the best value to the best key, and so on. Every other feature keeps its
    score and rank."""
    score, keep = np.asarray(score), np.asarray(keep, bool)
    if size == 0 or weight == 0 or score.size == 0:
        return score
    head, in_head = _head_of(score, keep, size)
    values = np.take_along_axis(score, head, 1)  # (Q, K) descending where in_head
    key = np.where(in_head, values + weight * np.take_along_axis(np.asarray(z), head, 1), -np.inf)
    moved = np.take_along_axis(head, np.argsort(-key, axis=1, kind="stable"), 1)  # new order
    rows = np.broadcast_to(np.arange(score.shape[0])[:, None], head.shape)
    out = score.copy()
    out[rows[in_head], moved[in_head]] = values[in_head]  # past the survivors: untouched
    return out


def below_head(score, rest, keep, size: int) -> np.ndarray:
    """(Q, F) ``score`` for each query's ``size`` best survivors (by ``score``, ties to the lower
    index) and, for its other survivors, ``rest`` shifted by one constant so that their best lies
    1 below the head's lowest value: the head first in its own order, the others after it in
    ``rest``'s. Non-survivors keep ``score``."""
    score, rest, keep = np.asarray(score), np.asarray(rest, score.dtype), np.asarray(keep, bool)
    head = np.zeros(keep.shape, bool)
    if size > 0 and score.size:
        idx, in_head = _head_of(score, keep, size)
        np.put_along_axis(head, idx, in_head, axis=1)
    others = keep & ~head
    top = np.max(np.where(others, rest, -np.inf), axis=1, keepdims=True)  # (Q, 1)
    floor = np.min(np.where(head, score, np.inf), axis=1, keepdims=True)
    shift = np.where(np.isfinite(top) & np.isfinite(floor), floor - 1 - top, 0)
    return np.where(others, rest + shift.astype(score.dtype), score)
