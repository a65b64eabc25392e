"""What a bank directory holds, as ``placechange-bank info`` prints it (a JSON-ready dict).

Places (per source map), bytes per place (the arrays of each part: predictors, memory, place
index; the memory's split into its rows and each per-row extra, such as the self-novelty, and
the share of rows that was measured on), versions, and the settings a query reads (the nuisance
rule, the change scorer, the classifier, the scaling, the extractors' identities).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from placechange_jax.bank.model import scorer_entry
from placechange_jax.bank.store import current_version, load, versions
from placechange_jax.predictors.memory import PER_ROW

__all__ = ["info"]


def info(root: str | Path) -> dict[str, Any]:
    """Places, bytes per place, versions and settings of a bank directory."""
    bank = load(root)
    m = bank.manifest
    return {
        "bank": str(Path(root).absolute()),
        "version": current_version(root),
        "n_places": bank.n_places,
        "places_per_source": {
            s["name"]: int((bank.places.source == i).sum()) for i, s in enumerate(m["sources"])
        },  # fmt: skip
        "bytes_per_place": bank.bytes_per_place(),
        "nuisance": m["nuisance"] if bank.nuisance is not None else None,
        "anomaly": scorer_entry(m),
        "memory_rows_per_place": None if bank.memory is None else float(bank.memory.sizes().mean()),
        # the memory's bytes per place by part: its rows and each per-row extra it carries
        "memory_bytes_per_place": _memory_parts(bank.memory, bank.n_places),
        # rows whose self-novelty was measured (anomaly.novelty_rows samples them for local)
        "memory_novelty_measured": _measured(bank.memory),
        "classifier": m["classifier"],
        "scaling": m["scaling"],
        "extractor": {k: v["identity"] for k, v in m["extractor"].items()},
        "versions": versions(root),
    }


def _memory_parts(memory, n_places: int) -> dict[str, float] | None:
    """Bytes per place of the memory's rows (with their offsets), of each per-row extra it
    carries (frames, keypoints, self-novelty, reachability, neighbour distances) and of a
    learned projection; they sum to ``bytes_per_place["memory"]``. None: the bank has no
    memory."""
    if memory is None:
        return None
    k = max(n_places, 1)
    parts = {"rows": memory.rows.nbytes + memory.offsets.nbytes}
    parts |= {f: getattr(memory, f).nbytes for f in PER_ROW if getattr(memory, f) is not None}
    if memory.projection:
        parts["projection"] = sum(v.nbytes for v in memory.projection.values())
    return {part: v / k for part, v in parts.items()}


def _measured(memory) -> float | None:
    """The share of a memory's rows whose self-novelty was measured (None: it has none)."""
    if memory is None or memory.novelty is None:
        return None
    return float(np.isfinite(memory.novelty).mean()) if len(memory.novelty) else 1.0
