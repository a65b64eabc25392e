"""Each query scored by the classifier of its own place: the bank's one scoring kernel.

A bank stacks every place's params on a leading (P,) axis; a query batch names one place per
query. :func:`score_selected` gathers each query's params and ``vmap``s the family's ``apply``
over the queries; :data:`score_selected_jit` is it compiled once per family (``apply`` static).
The one-device path (``ranking.score``) and the sharded one (``runtime.shard``) both call it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

__all__ = ["score_selected", "score_selected_jit"]


def score_selected(apply: Callable, params: Any, x: jax.Array, place: jax.Array) -> jax.Array:
    """Each query's features scored by the classifier of its selected place (traceable).

    Args:
      apply: the family's ``apply(params, x (F, D)) -> (F,)``.
      params: params stacked on a leading (P,) place axis.
      x: (Q, F, D) scaled query features.
      place: (Q,) int selected place per query.

    Returns:
      (Q, F) scores, higher = positive class.
    """
    chosen = jax.tree.map(lambda leaf: leaf[place], params)  # (Q, ...) each query's place
    return jax.vmap(apply)(chosen, x)  # (Q, F)


score_selected_jit = jax.jit(score_selected, static_argnums=0)
