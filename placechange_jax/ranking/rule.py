"""The query-time nuisance rule: which features survive and the score the survivors are ranked by.

``nuisance.drop`` names the rule (``docs/design.md`` §3.17): ``percent`` drops the top ``tn`` %
of a query's features by nuisance score (the paper), ``decision`` drops those the predictor calls
nuisance (score > 0), at most ``max_drop`` of them, and ``soft`` drops nothing and ranks by the
standardised change score less ``weight`` x the standardised nuisance score. A :class:`Rule` is
read once — from the run's config (:meth:`Rule.of_config`) or from a bank's manifest
(:meth:`Rule.of_manifest`, the one place where an older bank's missing keys get their values) —
and :func:`survivors` / :func:`ranking_scores` apply it.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from placechange_jax.config import NuisanceConfig
from placechange_jax.errors import ConfigError
from placechange_jax.names import DROP_RULES
from placechange_jax.ranking.keep import nuisance_keep, nuisance_keep_decision

__all__ = ["USES", "Rule", "ranking_scores", "standardise", "survivors"]

# The settings each rule reads; the others are ignored under it (``Rule.ignored``).
USES = {"percent": ("tn",), "decision": ("max_drop",), "soft": ("weight",)}


class Rule(NamedTuple):
    """The nuisance rule of a run or a bank (``nuisance.drop``, ``.tn``, ``.max_drop``, ``.weight``).

    ``tn`` is the effective Tn: 0 where the run has no nuisance stage.
    """

    drop: str
    tn: float
    max_drop: float
    weight: float

    @classmethod
    def of_config(cls, n: NuisanceConfig) -> Rule:
        """The run's rule; ``nuisance.enabled=false`` keeps every feature (Tn 0)."""
        return cls(n.drop, float(n.tn) if n.enabled else 0.0, float(n.max_drop), float(n.weight))

    @classmethod
    def of_manifest(cls, entry: dict, **overrides: Any) -> Rule:
        """A bank's rule (its manifest's ``nuisance`` entry), each setting overridable (None = the
        bank's). Banks written before the decision rule's cap existed drop without one (1.0);
        banks written before the soft rule existed never read a weight (the config's default)."""
        given = {k: v for k, v in overrides.items() if v is not None}
        read = {"drop": entry["drop"], "tn": entry["tn"], "max_drop": entry.get("max_drop", 1.0),
                "weight": entry.get("weight", NuisanceConfig.weight), **given}  # fmt: skip
        rule = cls(str(read["drop"]), float(read["tn"]), float(read["max_drop"]),
                   float(read["weight"]))  # fmt: skip
        return rule.checked()

    def checked(self) -> Rule:
        """``self``, or a ConfigError naming the setting that is out of range."""
        if self.drop not in DROP_RULES:
            raise ConfigError(f"drop={self.drop!r}: expected {' | '.join(DROP_RULES)}")
        if not 0 <= self.tn < 100:
            raise ConfigError(f"tn={self.tn}: Tn is a percentage in [0, 100)")
        if not 0 < self.max_drop <= 1:
            raise ConfigError(f"max_drop={self.max_drop}: a share of the features in (0, 1]")
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ConfigError(f"weight={self.weight}: the nuisance weight must be finite and >= 0")
        return self

    def ignored(self, given: dict[str, Any]) -> list[str]:
        """The settings of ``given`` (name -> value set by the user) that this rule never reads."""
        return [k for k in ("tn", "max_drop", "weight") if k in given and k not in USES[self.drop]]

    def describe(self) -> str:
        """``soft (weight 0.5)`` / ``percent (Tn 30)`` / ``decision (max_drop 0.7)``."""
        (key,) = USES[self.drop]
        name = {"tn": "Tn", "max_drop": "max_drop", "weight": "weight"}[key]
        return f"{self.drop} ({name} {getattr(self, key):g})"


def standardise(scores, mask) -> np.ndarray:
    """Each query's scores less their mean over its real features, over their std (1 if 0)."""
    s = np.asarray(scores, np.float64)
    m = np.asarray(mask, bool)
    n = np.maximum(m.sum(1, keepdims=True), 1)
    mean = np.where(m, s, 0).sum(1, keepdims=True) / n
    var = np.where(m, (s - mean) ** 2, 0).sum(1, keepdims=True) / n
    std = np.sqrt(var)
    return np.where(m, (s - mean) / np.where(std > 0, std, 1.0), 0.0).astype(np.float32)


def survivors(rule: Rule, nuisance, mask):
    """(Q, F) bool: the features the rule keeps (every real one without a nuisance predictor,
    under the soft rule, and under the percent rule at Tn 0)."""
    mask = jnp.asarray(mask)
    if rule.drop not in DROP_RULES:
        raise ConfigError(f"nuisance.drop={rule.drop!r}: expected {' | '.join(DROP_RULES)}")
    if nuisance is None or rule.drop == "soft":
        return mask
    if rule.drop == "decision":
        return nuisance_keep_decision(nuisance, mask, rule.max_drop)
    return mask if rule.tn == 0 else nuisance_keep(nuisance, mask, rule.tn)


def ranking_scores(rule: Rule, anomaly, nuisance, mask):
    """The scores survivors are ranked by: the change score, or under the soft rule the change
    score less ``weight`` x the nuisance score, each standardised over the query's real features
    (a likely nuisance moves down, nothing is dropped)."""
    if rule.drop != "soft" or nuisance is None:
        return anomaly
    return jnp.asarray(
        standardise(anomaly, mask) - np.float32(rule.weight) * standardise(nuisance, mask)
    )


def ignored_settings(n: NuisanceConfig, sweeps: dict[str, tuple[float, ...]]) -> list[str]:
    """One line for each setting the run's rule never reads that the user moved from its
    default, and for each sweep over such a setting (``experiment.tn_sweep`` under the soft rule
    evaluates the same ranking at every Tn)."""
    if not n.enabled:
        return []
    rule, default = Rule.of_config(n), NuisanceConfig()
    moved = {k: getattr(n, k) for k in ("tn", "max_drop", "weight")
             if getattr(n, k) != getattr(default, k)}  # fmt: skip
    lines = [f"nuisance.{k}={moved[k]:g} is ignored by nuisance.drop={rule.drop} (it reads "
             f"nuisance.{USES[rule.drop][0]})" for k in rule.ignored(moved)]  # fmt: skip
    swept = {k: v for k, v in sweeps.items() if v}
    lines += [f"experiment.{k}_sweep is ignored by nuisance.drop={rule.drop}: sweep "
              f"experiment.{USES[rule.drop][0]}_sweep instead" for k in rule.ignored(swept)]  # fmt: skip
    return lines
