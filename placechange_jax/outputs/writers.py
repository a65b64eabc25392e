"""What a run writes besides the bank and the figures: ``queries.csv`` and the console summary.

:data:`QUERY_COLUMNS` is the one list of ``queries.csv``'s columns: the pipeline writes them
here, ``placechange-report`` and the experiments read them by these names.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

__all__ = ["QUERY_COLUMNS", "print_summary", "write_queries_csv"]

QUERY_COLUMNS = ("frame", "image", "reference", "place", "n_features", "n_survivors", "rank",
                 "miss", "ap", "auroc", "pixel_f1")  # fmt: skip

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


def _ts(threshold: float | None) -> str:
    return "" if threshold is None else f", Ts={threshold:.4g}"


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
        (
            "nuisance",
            f"Tn={s['settings']['nuisance']['tn']:g} %"
            if s["settings"]["nuisance"]["enabled"]
            else "off",
        ),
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
