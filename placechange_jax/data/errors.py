"""The data layer's one exception class, importable by every data module without a cycle."""

from __future__ import annotations

from placechange_jax.errors import PlacechangeError

__all__ = ["DatasetError"]


class DatasetError(PlacechangeError, ValueError):
    """Bad dataset input; the message names the file, row, column or frame."""
