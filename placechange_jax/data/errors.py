"""The data layer's one exception class, importable by every data module without a cycle."""

from __future__ import annotations

__all__ = ["DatasetError"]


class DatasetError(ValueError):
    """Bad dataset input; the message names the file, row, column or frame."""
