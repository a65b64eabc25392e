"""The data layer's one exception class, importable by every data module without a cycle."""

from __future__ import annotations

from placechange_jax.errors import DatasetError

__all__ = ["DatasetError"]
