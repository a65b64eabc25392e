"""What a run writes besides the bank and the figures: ``queries.csv`` and the console summary.

:data:`QUERY_COLUMNS` is the one list of ``queries.csv``'s columns: the pipeline writes them
here (:func:`write_queries_csv`), ``placechange-report`` and the experiments read them back by
these names (:func:`read_queries_csv`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from placechange_jax.errors import QueriesCsvError
from placechange_jax.names import NUISANCE_SHARE
from placechange_jax.runtime.files import atomic_write

__all__ = [
    "QUERY_COLUMNS",
    "QueriesCsvError",
    "nuisance_rule",
    "plural",
    "print_summary",
    "read_queries_csv",
    "scorer_text",
    "write_queries_csv",
]

QUERY_COLUMNS = ("frame", "image", "reference", "place", "n_features", "n_survivors", "rank",
                 "miss", "ap", "auroc", "pixel_f1", NUISANCE_SHARE)  # fmt: skip

TEXT_COLUMNS = ("image",)  # every other column of QUERY_COLUMNS holds a number

console = Console(stderr=True)


def write_queries_csv(path: Path, images, batch, result: dict) -> None:
    """One row per query; ``ap`` / ``auroc`` / ``pixel_f1`` are empty where undefined, the top
    10's share on known nuisances where the frame marks none.

    Written whole or not at all (:func:`~placechange_jax.runtime.files.atomic_write`): a run
    killed while writing it leaves no partial ``queries.csv`` for ``placechange-report``.
    """
    nq = len(batch.frames)
    ap = result.get("ap", np.full(nq, np.nan))
    auroc = result.get("auroc", np.full(nq, np.nan))
    pf1 = result.get("pixel_f1", np.full(nq, np.nan))
    share = result.get(NUISANCE_SHARE, np.full(nq, np.nan))

    def num(v) -> str:
        return f"{float(v):.6g}" if np.isfinite(v) else ""

    def write(f) -> None:
        w = csv.writer(f)
        w.writerow(QUERY_COLUMNS)
        for i, q in enumerate(batch.frames):
            w.writerow([
                int(q), images[int(q)], int(batch.refs[i]), int(batch.place[i]),
                int(batch.mask[i].sum()), int(result["n_kept"][i]), int(result["rank"][i]),
                int(result["miss"][i]), num(ap[i]), num(auroc[i]), num(pf1[i]), num(share[i]),
            ])  # fmt: skip

    atomic_write(path, write, text=True)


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


def plural(n: int, word: str, many: str | None = None) -> str:
    """``1 miss``, ``2 misses``: ``n`` and the word in the number it takes."""
    return f"{n} {word if n == 1 else many or word + 's'}"


def rule_text(rule) -> str:
    """A nuisance rule (``ranking.Rule``) in words: ``decision (score > 0[, at most X %])``,
    ``soft (ranked by change - W x nuisance, nothing dropped)`` or ``top Tn %``."""
    if rule.drop == "soft":
        return f"soft (ranked by change - {rule.weight:g} x nuisance, nothing dropped)"
    if rule.drop == "decision":  # Tn plays no part
        cap = rule.max_drop
        return "decision (score > 0" + ("" if cap >= 1 else f", at most {100 * cap:g} %") + ")"
    return f"top {rule.tn:g} %"


def nuisance_rule(s: Mapping) -> str:
    """The nuisance filter a run's queries went through, from its summary: ``off`` (the stage
    off, or no nuisance bank trained), else :func:`rule_text` of the rule its settings name
    (read by ``ranking.Rule.of_manifest``, where a summary's missing key gets its default)."""
    from placechange_jax.ranking.rule import Rule  # the rule's home; JAX only when asked

    n = s["settings"]["nuisance"]
    if not n["enabled"] or s.get("nuisance_matched_fraction") is None:
        return "off"
    return rule_text(Rule.of_manifest(n))


def head_text(settings: Mapping) -> str:
    """How each query's head was re-ordered (by support, and by the absence where it reads it)
    and the rest blended (``off`` for a summary written before either existed)."""
    h = settings.get("head") or {}
    parts = []
    if h.get("size"):
        others = "the others' mean, " if h.get("form") == "neighbours" else ""
        parts.append(f"the best {h['size']} by their support ({others}{h.get('sigma', 32.0):g} px)")
        if h.get("absent_weight"):
            parts[-1] += (f" and what the query no longer shows ({h['absent_weight']:g} at "
                          f"{h.get('absent_sigma', 32.0):g} px, gate {h.get('absent_gate', 0.06):g})")  # fmt: skip
            if h.get("absent_size") and h["absent_size"] != h["size"]:
                parts[-1] += f", the best {h['absent_size']} where it reads it"
    if h.get("rest_weight"):
        parts.append(f"the rest blended with their neighbours ({h['rest_weight']:g} at "
                     f"{h.get('rest_sigma', 16.0):g} px)")  # fmt: skip
    return "; ".join(parts) or "off"


def scorer_text(settings: Mapping) -> str:
    """The change scorer of a run's settings: ``memory (...)`` (``memory, learned metric`` with
    ``anomaly.projection=learned``), ``svm (...)`` or ``fused: svm (...) + memory (...)``, with
    the settings that shape it (those the summary holds)."""
    a, c = settings.get("anomaly", {}), settings.get("classifier", {})
    scorer = a.get("scorer", "svm")  # a summary written before the memory scorer: the SVMs

    def named(name: str, pairs) -> str:
        shown = ", ".join(f"{k} {v}" for k, v in pairs if v is not None and v != "none")
        return f"{name} ({shown})" if shown else name

    learned = ", learned metric" if a.get("projection") == "learned" else ""
    memory = named(f"memory{learned}", [(k, a.get(k)) for k in ("k", "coreset", "scope",
                                                                "normalise", "geometry")])  # fmt: skip
    svm = named("svm", [("mining", a.get("mining")), ("family", c.get("family")),
                        ("scaling", c.get("scaling"))])  # fmt: skip
    return {"memory": memory, "svm": svm, "fused": f"fused: {svm} + {memory}"}.get(scorer, scorer)


def _survivors(s: dict) -> str:
    """The share of query features the nuisance filter kept, and how many queries kept none."""
    share = s.get("mean_survivor_share")
    if share is None:
        return "all"
    none = plural(s.get("no_survivors", 0), "query", "queries")
    return f"{100 * share:.1f} % of features kept; {none} kept none"


def _no_positive(s: dict) -> str:
    """``, 1 query with no feature in a change`` (ranked as a miss, counted apart), or nothing."""
    n = s.get("n_no_positive") or 0
    return f", {plural(n, 'query', 'queries')} with no feature in a change" if n else ""


def print_summary(s: dict) -> None:
    t = Table(title=f"placechange — {s['dataset']['sequence']}", show_header=False)
    t.add_column("key", style="bold")
    t.add_column("value")
    upd = s["settings"]["upd"]
    rows = [
        ("places (UPD)", f"{s['n_places']} ({upd.get('upd')}" + _ts(upd.get("threshold")) + ")"),
        ("nuisance", nuisance_rule(s)),
        ("change scorer", scorer_text(s["settings"])),
        ("head, rest", head_text(s["settings"])),
        ("selection", s["settings"]["selection"]["name"]),
        ("queries", str(s["n_queries"])),
        (
            "mean rank",
            f"{s['mean_rank']:.2f} ({plural(s['misses'], 'miss', 'misses')}{_no_positive(s)}; "
            "a miss ranks all features + 1)",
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
