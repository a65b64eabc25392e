"""The head of each query's ranking re-ordered by spatial support (``head.size``, ``head.sigma``).

A change is an object: several of its features are novel together, while a static feature that
scores high by chance (a corner seen from a new angle, content entering at the frame's edge)
stands alone. After the nuisance rule, each query's ``size`` best survivors are re-ordered by
their *support*, the Gaussian-weighted (``sigma`` px) mean ranking score of the query's
survivors around each one, itself included (``form="mean"``), or of the others only, shrunk to
the query's median survivor score by ``prior`` pseudo-counts (``"neighbours"``: a feature with
no neighbours gets the median, not its own score). The head keeps its own score values: the
best value goes to the best-supported feature, the second to the next, and so on, so the head
stays the head and every other feature keeps its score and rank (only the order inside the head
moves, hence AUROC hardly can). ``size`` 0 is the rule's order, bit for bit. Chosen on validation
(``docs/results.md``, "Issue 30"); ``docs/design.md`` §3.17 states the rule.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from placechange_jax.config import check_head
from placechange_jax.errors import ConfigError

__all__ = ["OFF", "Head", "head_order"]


class Head(NamedTuple):
    """The re-ordering of a run or a bank (``head.size`` survivors, ``head.sigma`` px,
    ``head.form``, ``head.prior``). The defaults here are what a bank written before a setting
    existed used (no head; then the ``mean`` form); a run's defaults are ``HeadConfig``'s."""

    size: int = 0
    sigma: float = 32.0
    form: str = "mean"
    prior: float = 2.0

    @classmethod
    def of_config(cls, h: Any) -> Head:
        return cls(int(h.size), float(h.sigma), str(h.form), float(h.prior)).checked()

    @classmethod
    def of_manifest(cls, entry: dict | None, **overrides: Any) -> Head:
        """A bank's re-ordering (its manifest's ``head`` entry; banks written before it existed
        rank without one), each setting overridable (None = the bank's)."""
        read = {**cls._field_defaults, **(entry or {})}
        read |= {k: v for k, v in overrides.items() if v is not None}
        return cls(int(read["size"]), float(read["sigma"]), str(read["form"]),
                   float(read["prior"])).checked()  # fmt: skip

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


def head_order(head: Head, score, keep, xy) -> np.ndarray:
    """(Q, F) the ranking scores with each query's head re-ordered (``score`` itself when off).

    Args:
      head: the re-ordering.
      score: (Q, F) what the survivors are ranked by (``rule.ranking_scores``).
      keep: (Q, F) bool the rule's survivors.
      xy: (Q, F, 2+) the features' keypoints in pixels (x, y first).
    """
    score = np.asarray(score)
    if head.size == 0 or score.size == 0:
        return score
    if xy is None:
        raise ConfigError(
            f"head.size={head.size} re-orders by where the features stand, and the caller passed "
            "no keypoints (ranking.order(..., kp=batch.xy)); or set head.size=0"
        )
    size = min(int(head.size), score.shape[1])
    xy = jnp.asarray(np.asarray(xy, np.float32)[..., :2])
    return np.asarray(_batched(jnp.asarray(score), jnp.asarray(keep, bool), xy, size=size,
                               sigma=float(head.sigma), form=head.form,
                               prior=float(head.prior)))  # fmt: skip
