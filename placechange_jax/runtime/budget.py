"""The memory budget of one run: how many places or frame pairs a chunk may hold.

``compute.max_bytes`` bounds the working set of the stages that gather training sets or pad
frames (bank training, successive-frame matching). ``None`` (the default) takes a quarter of the
memory the system reports available when each stage starts, so a run on a 24 GiB machine and one
on a laptop each get a chunk size that fits. A chunk never holds fewer than one place or pair, so
a tiny budget makes a run slow, never wrong: matching and the linear SVM bank are bit-identical
however they are chunked.
"""

from __future__ import annotations

import os

__all__ = ["available_bytes", "budget_bytes", "per_chunk"]

DEFAULT_FRACTION = 0.25


def available_bytes() -> int:
    """Memory available to new allocations (``MemAvailable``; physical pages where absent)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def budget_bytes(max_bytes: int | None) -> int:
    """``max_bytes`` if set, else :data:`DEFAULT_FRACTION` of :func:`available_bytes`."""
    if max_bytes is not None:
        return int(max_bytes)
    return int(DEFAULT_FRACTION * available_bytes())


def per_chunk(item_bytes: int, max_bytes: int | None, cap: int) -> int:
    """How many items of ``item_bytes`` each fit in the budget: in ``[1, cap]``."""
    fit = budget_bytes(max_bytes) // max(int(item_bytes), 1)
    return int(max(1, min(cap, fit)))
