"""What a run writes besides the bank and the figures: ``queries.csv`` and the console summary.

:data:`QUERY_COLUMNS` is the one list of ``queries.csv``'s columns: the pipeline writes them
here (:func:`write_queries_csv`), ``placechange-report`` and the experiments read them back by
these names (:func:`read_queries_csv`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from placechange_jax.errors import QueriesCsvError

__all__ = [
    "QUERY_COLUMNS",
    "QueriesCsvError",
    "nuisance_rule",
    "print_summary",
    "read_queries_csv",
    "write_queries_csv",
]

QUERY_COLUMNS = ("frame", "image", "reference", "place", "n_features", "n_survivors", "rank",
                 "miss", "ap", "auroc", "pixel_f1")  # fmt: skip

TEXT_COLUMNS = ("image",)  # every other column of QUERY_COLUMNS holds a number

console = Console(stderr=True)


def write_queries_csv(path: Path, images, batch, result: dict) -> None:
    """One row per query; ``ap`` / ``auroc`` / ``pixel_f1`` are empty where undefined."""
    nq = len(batch.frames)
    ap = result.get("ap", np.full(nq, np.nan))
    auroc = result.get("auroc", np.full(nq, np.nan))
    pf1 = result.get("pixel_f1", np.full(nq, np.nan))

    def num(v) -> str:
        return f"{float(v):.6g}" if np.isfinite(v) else ""

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(QUERY_COLUMNS)
        for i, q in enumerate(batch.frames):
            w.writerow([
                int(q), images[int(q)], int(batch.refs[i]), int(batch.place[i]),
                int(batch.mask[i].sum()), int(result["n_kept"][i]), int(result["rank"][i]),
                int(result["miss"][i]), num(ap[i]), num(auroc[i]), num(pf1[i]),
            ])  # fmt: skip


def read_queries_csv(path: Path, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """``queries.csv`` -> one (Q,) array per column of :data:`QUERY_COLUMNS` the file holds.

    ``image`` is text; every other column float64, NaN where a cell is empty (``ap`` / ``auroc``
    / ``pixel_f1`` where undefined) or the column absent (a file written before it existed).

    Args:
      path: the file.
      required: columns that must be present and filled on every line (names of QUERY_COLUMNS).

    Raises:
      QueriesCsvError: a required column missing or empty, a number column that is not a number.
    """
    unknown = [c for c in required if c not in QUERY_COLUMNS]
    if unknown:
        raise ValueError(f"not columns of queries.csv: {unknown} (QUERY_COLUMNS)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    header = rows[0].keys() if rows else []
    missing = [c for c in required if c not in header]
    if rows and missing:
        raise QueriesCsvError(f"{path}: missing column(s) {missing}")
    out = {}
    for col in QUERY_COLUMNS:
        if col in TEXT_COLUMNS:
            out[col] = np.asarray([r.get(col, "") for r in rows], str)
            continue
        out[col] = np.array([_number(path, i + 2, col, r.get(col)) for i, r in enumerate(rows)],
                            np.float64)  # fmt: skip
    for col in required:
        if col not in TEXT_COLUMNS and np.isnan(out[col]).any():
            i = int(np.flatnonzero(np.isnan(out[col]))[0])
            raise QueriesCsvError(f"{path}: line {i + 2}: column {col!r} is empty")
    return out


def _number(path: Path, line: int, col: str, text: str | None) -> float:
    if text is None or text.strip() == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise QueriesCsvError(
            f"{path}: line {line}: column {col!r} is not a number: {text!r}"
        ) from None


def _ts(threshold: float | None) -> str:
    return "" if threshold is None else f", Ts={threshold:.4g}"


def nuisance_rule(s: dict) -> str:
    """The nuisance filter a run's queries went through, from its summary: ``off`` (the stage
    off, or no nuisance bank trained), ``decision (score > 0[, at most X %])``, ``soft (...)``
    or ``top Tn %``."""
    n = s["settings"]["nuisance"]
    if not n["enabled"] or s.get("nuisance_matched_fraction") is None:
        return "off"
    if n["drop"] == "soft":
        return f"soft (ranked by change - {n.get('weight', 0.5):g} x nuisance, nothing dropped)"
    if n["drop"] == "decision":  # Tn plays no part
        cap = n.get("max_drop", 1.0)
        return "decision (score > 0" + ("" if cap >= 1 else f", at most {100 * cap:g} %") + ")"
    return f"top {n['tn']:g} %"


def _survivors(s: dict) -> str:
    """The share of query features the nuisance filter kept, and how many queries kept none."""
    share = s.get("mean_survivor_share")
    if share is None:
        return "all"
    return f"{100 * share:.1f} % of features kept; {s.get('no_survivors', 0)} queries kept none"


def print_summary(s: dict) -> None:
    t = Table(title=f"placechange — {s['dataset']['sequence']}", show_header=False)
    t.add_column("key", style="bold")
    t.add_column("value")
    upd = s["settings"]["upd"]
    rows = [
        ("places (UPD)", f"{s['n_places']} ({upd.get('upd')}" + _ts(upd.get("threshold")) + ")"),
        ("nuisance", nuisance_rule(s)),
        ("selection", s["settings"]["selection"]["name"]),
        ("queries", str(s["n_queries"])),
        (
            "mean rank",
            f"{s['mean_rank']:.2f} ({s['misses']} misses; a miss ranks all features + 1)",
        ),
        ("survivors", _survivors(s)),
        ("median rank", f"{s['median_rank']:.1f}"),
        ("misses", str(s["misses"])),
        ("recall@1/10/100", f"{s['recall@1']:.2f} / {s['recall@10']:.2f} / {s['recall@100']:.2f}"),
        ("seconds", ", ".join(f"{k} {v:.1f}" for k, v in s["seconds"].items())),
        ("peak RSS", f"{max(v['self'] for v in s['peak_rss_mib'].values()) / 1024:.2f} GiB"),
        ("output", s["output_dir"]),
    ]
    for k, v in rows:
        t.add_row(k, v)
    console.print(t)
