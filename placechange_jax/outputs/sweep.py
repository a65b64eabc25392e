"""A sweep's report on disk: ``report.md`` / ``.csv``, its forest plot and ``sweep_report.html``.

:func:`write_report` writes the table of :func:`placechange_jax.evaluation.compare.build_report`
as Markdown and CSV and draws each row's mean rank and gain with their CIs (``report.png``);
the Markdown, the page and the console give it as two tables: :data:`COLUMNS` (ranks, AP beside
its chance level, the paired comparison) and :func:`kind_table` (recall@10 by kind of change, the
top-10 on known nuisances); the CSV has every key of both in one row per config.
:func:`write_html` a page whose rows link to their runs' own ``report.html`` (never replacing
one: the sweep page is :data:`SWEEP_PAGE`); :func:`default_out` where they go without ``--out``.
"""

from __future__ import annotations

import csv
import html
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from placechange_jax.errors import ReportError
from placechange_jax.names import KIND_RECALL, NUISANCE_SHARE, TOP_K

__all__ = [
    "COLUMNS",
    "KIND_NOTE",
    "KIND_TITLE",
    "SWEEP_PAGE",
    "default_out",
    "forest_figure",
    "kind_key",
    "kind_table",
    "markdown",
    "report_kinds",
    "write_html",
    "write_report",
]

SWEEP_PAGE = "sweep_report.html"  # --html's page: a name no run writes (a run's is report.html)


COLUMNS = [
    ("row", "row"), ("n_queries", "n"), ("mean_rank", "mean rank"), ("median_rank", "median"),
    ("misses", "misses"), ("recall@1", "R@1"), ("recall@10", "R@10"), ("recall@100", "R@100"),
    ("mean_ap", "AP"), ("chance_ap", "chance AP"), ("mean_auroc", "AUROC"),
    ("pixel_f1", "pixel F1"),
    ("n_paired", "paired"), ("gain", "gain"), ("ci", "95 % CI"), ("wlt", "win/tie/loss"),
    ("wilcoxon_p", "Wilcoxon p"),
]  # fmt: skip


# The HTML table's cell classes (page.CSS): the row's name wraps anywhere, the two-number cells
# between their numbers, every other cell is one number that never wraps.
CELL_CLASS = {"row": "name", "ci": "num wrap", "wlt": "num wrap"}


def _cell(entry: dict, key: str) -> str:
    v = entry.get(key)
    if key == "ci":
        lo, hi = entry.get("ci_low"), entry.get("ci_high")
        return "" if lo is None else f"{lo:+.1%} … {hi:+.1%}"
    if key == "wlt":
        w = entry.get("win")
        return "" if w is None else f"{w:.0%} / {entry['tie']:.0%} / {entry['loss']:.0%}"
    if v is None:
        return "—" if key in ("mean_ap", "chance_ap", "mean_auroc", "pixel_f1") else ""
    if key == "gain":
        return f"{v:+.1%}"
    if key == "wilcoxon_p":
        return f"{v:.2g}"
    if isinstance(v, float):
        return f"{v:.3f}" if key.startswith(("recall", "mean_a", "chance", "pixel")) else f"{v:.2f}"
    return str(v)


def kind_key(kind: str, what: str = KIND_RECALL) -> str:
    """The report's key of one kind of change's figure: ``recall@10.added``, ``n_boxes.added``."""
    return f"{what}.{kind}"


def report_kinds(table: Sequence[dict]) -> list[str]:
    """The kinds of change that a report's rows have a recall for (:func:`kind_key`), sorted."""
    prefix = kind_key("")
    return sorted({k[len(prefix) :] for e in table for k in e if k.startswith(prefix)})


KIND_TITLE = f"Where the top {TOP_K} lands"  # the second table's title
KIND_NOTE = (f"By kind of change: recall@{TOP_K} of each kind's boxes (a box is found when one "
             f"of its query's top-{TOP_K} survivors lies inside it; in brackets the boxes), "
             f"pooled over the row's runs by their boxes; top-{TOP_K} on nuisances: the mean "
             f"share of a query's top-{TOP_K} on known nuisances over the queries that mark any "
             "(in brackets). — where no run records it.")  # fmt: skip


def kind_table(table: list[dict]) -> tuple[list[str], list[list[str]]]:
    """The report's second table (headers, one row of cells per row): each kind of change's
    recall@10 with its boxes, and the top-10's share on known nuisances with its queries."""

    def cell(value, n, form: str) -> str:
        return "—" if value is None else f"{value:{form}} ({n})"

    kinds = report_kinds(table)
    head = ["row", *(f"{k} R@{TOP_K}" for k in kinds), f"top-{TOP_K} on nuisances"]
    body = [
        [e["row"],
         *(cell(e.get(kind_key(k)), e.get(kind_key(k, "n_boxes")), ".3f") for k in kinds),
         cell(e.get(NUISANCE_SHARE), e.get("n_nuisance_queries"), ".1%")]
        for e in table
    ]  # fmt: skip
    return head, body


def markdown(table: list[dict]) -> str:
    """The report as a markdown table (gain and its CI are against the first row)."""
    head = "| " + " | ".join(h for _, h in COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_cell(e, k) for k, _ in COLUMNS) + " |" for e in table]
    ref, metric = table[0]["ref"], table[0]["metric"]
    note = (f"Paired against `{ref}` on {metric} over the queries both rows ran (group, frame); "
            "gain CI: stratified bootstrap within each city/seed, "
            f"{table[0]['n_boot']:,} resamples. Chance AP: the AP of a random ranking "
            "(the mean share of a query's features inside a change).")  # fmt: skip
    kinds, cells = kind_table(table)
    second = ["| " + " | ".join(kinds) + " |", "|" + "|".join("---" for _ in kinds) + "|",
              *("| " + " | ".join(c) + " |" for c in cells)]  # fmt: skip
    return "\n".join([head, rule, *body, "", note, "", f"**{KIND_TITLE}**", "", *second, "",
                      KIND_NOTE, ""])  # fmt: skip


def forest_figure(table: list[dict]):
    """The report's forest plot: each row's mean rank with its 95 % CI and, beside it, its gain
    against the reference with the paired 95 % CI (a matplotlib Figure).

    The figure is as wide as its longest row name needs, and every label fits inside it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    names = [e["row"] for e in table]
    mean = np.array([e["mean_rank"] for e in table])
    lo = mean - np.array([e["mean_rank_ci_low"] for e in table])
    hi = np.array([e["mean_rank_ci_high"] for e in table]) - mean
    gains = [i for i, e in enumerate(table) if e.get("gain") is not None]
    panels = 2 if gains else 1
    label_in = 0.3 + 0.085 * max(len(n) for n in names)  # tick labels at 10 pt: ~0.08 in a char
    fig, axes = plt.subplots(1, panels, sharey=True, squeeze=False,
                             figsize=(label_in + 3.4 * panels + 0.4, 0.4 * len(table) + 1.5))  # fmt: skip
    y = np.arange(len(table))[::-1]
    ax = axes[0, 0]
    ax.errorbar(mean, y, xerr=[lo, hi], fmt="o", capsize=3)
    ax.axvline(mean[0], color="grey", ls="--", lw=0.8)
    ax.set_yticks(y, names)
    ax.set_xlabel("mean rank, 95 % bootstrap CI\n(lower is better)")
    if gains:
        ref, metric = table[0]["ref"], table[0]["metric"]
        g = np.array([table[i]["gain"] for i in gains]) * 100
        glo = g - np.array([table[i]["ci_low"] for i in gains], float) * 100
        ghi = np.array([table[i]["ci_high"] for i in gains], float) * 100 - g
        ax = axes[0, 1]
        ax.errorbar(g, y[gains], xerr=[np.nan_to_num(glo), np.nan_to_num(ghi)], fmt="o",
                    capsize=3, color="C1")  # fmt: skip
        ax.axvline(0, color="grey", ls="--", lw=0.8)
        what = {"rank": "mean rank", "ap": "mean AP", "auroc": "mean AUROC"}.get(metric, metric)
        ax.set_xlabel(f"gain in {what} vs {ref} (%), paired 95 % CI\n(above 0: better)")
    for a in axes[0]:
        a.xaxis.set_major_locator(MaxNLocator(5))  # tick labels never run into each other
    fig.tight_layout()
    return fig


def write_report(table: list[dict], out: Path) -> list[Path]:
    """Writes ``report.md``, ``report.csv`` and ``report.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.md", out / "report.csv", out / "report.png"]
    paths[0].write_text(markdown(table))
    keys = list(dict.fromkeys(k for e in table for k in e))
    with open(paths[1], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows([{k: ("" if e.get(k) is None else e.get(k)) for k in keys} for e in table])
    fig = forest_figure(table)
    fig.savefig(paths[2], dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return paths


def write_html(table: list[dict], runs: Sequence[Any], out: Path) -> Path:
    """:data:`SWEEP_PAGE` in ``out``: the table and ``report.png``; each row links to the pages
    (``report.html``, else ``summary.json``) of the runs pooled into it. Its own name: it never
    replaces a run's ``report.html``, whatever folder ``out`` is."""
    from placechange_jax.outputs.page import write_table_page

    sortable = {"n_queries": "low", "mean_rank": "high", "median_rank": "high", "misses": "high",
                "recall@1": "low", "recall@10": "low", "recall@100": "low", "mean_ap": "low",
                "mean_auroc": "low", "pixel_f1": "low", "gain": "low", "wilcoxon_p": "high"}  # fmt: skip
    columns = [(h, k if k in sortable else None, sortable.get(k, "")) for k, h in COLUMNS]
    columns.append(("runs", None, ""))
    rows = []
    for e in table:
        links = []
        for r in (x for x in runs if x.row == e["row"]):
            target = r.path / "report.html"
            target = target if target.is_file() else r.path / "summary.json"
            href = Path(os.path.relpath(target, out.resolve())).as_posix()
            links.append(f'<a href="{html.escape(href)}" title="{html.escape(str(r.path))}">'
                         f"{html.escape(r.path.name)}</a>")  # fmt: skip
        cells = [(CELL_CLASS.get(k, "num"), html.escape(_cell(e, k))) for k, _ in COLUMNS]
        rows.append({"cells": [*cells, " ".join(links)],
                     "sort": {k: e.get(k) for k in sortable}})  # fmt: skip
    ref, metric = table[0]["ref"], table[0]["metric"]
    intro = (
        f"<p>Paired against <b>{html.escape(ref)}</b> on {html.escape(metric)} over the queries "
        "both rows ran (group, frame); gain CI: stratified bootstrap within each city/seed, "
        f"{table[0]['n_boot']:,} resamples. Chance AP: the AP of a random ranking. "
        "Click a header to sort; a row's runs link to their pages.</p>"
        '<p><a href="report.png"><img src="report.png" alt="forest plot" '
        'style="max-width:100%"></a></p>'
    )
    kinds, cells = kind_table(table)
    heads = "".join(f"<th>{html.escape(h)}</th>" for h in kinds)
    body = "".join(
        "<tr>" + "".join(f'<td class="{"name" if i == 0 else "num"}">{html.escape(c)}</td>'
                         for i, c in enumerate(row)) + "</tr>"
        for row in cells
    )  # fmt: skip
    after = (
        f'<h2>{KIND_TITLE}</h2><div class="wide"><table class="kinds"><thead>'
        f"<tr>{heads}</tr></thead><tbody>{body}</tbody></table></div>"
        f'<p class="small">{html.escape(KIND_NOTE)}</p>'
    )
    return write_table_page(out / SWEEP_PAGE, "placechange report", columns, rows, intro=intro,
                            after=after)  # fmt: skip


def default_out(dirs: Sequence[Path]) -> Path:
    """Where the report goes without ``--out``: the one DIR given (a sweep's folder), else the
    folder that holds every DIR (``runs/`` for ``runs/a runs/b``): beside the runs, never in
    the first one's folder."""
    if len(dirs) == 1:
        return Path(dirs[0])
    common = Path(os.path.commonpath([str(Path(d).resolve()) for d in dirs]))
    if common == Path(common.anchor):
        raise ReportError(f"{', '.join(map(str, dirs))}: no folder holds them all: give --out")
    return common
