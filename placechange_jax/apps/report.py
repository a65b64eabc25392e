"""``placechange-report DIR...``: paired comparisons of runs (docs/design.md §3 "Comparisons").

Reads every finished run below the given folders, pools each distinct config's runs into one
row and compares every row with a reference row (``--ref``) on the queries both ran: the gain,
its stratified 95 % bootstrap CI, the per-query win share and a Wilcoxon signed-rank p
(docs/design.md §3.21, :mod:`placechange_jax.evaluation.compare`). A second table gives each
row's recall@10 by kind of change and its top-10's share on known nuisances. Writes
``report.md``, ``report.csv`` and ``report.png``, and with ``--html`` a ``sweep_report.html``
(:func:`main`).

A row's name is its ``row=`` override and its other method overrides (with no ``.hydra/``, the
run folder's name); the dataset's sequence and the seed-like values name each query's group
(:func:`~placechange_jax.evaluation.compare.config_name`, ``group_key``).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from placechange_jax.errors import script_boundary
from placechange_jax.evaluation.compare import (
    LOWER_IS_BETTER,
    build_report,
    find_runs,
)
from placechange_jax.outputs.sweep import (
    COLUMNS,
    KIND_TITLE,
    SWEEP_PAGE,
    _cell,
    default_out,
    kind_table,
    write_html,
    write_report,
)

__all__ = ["main"]


def _print(table: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"placechange report (paired vs {table[0]['ref']}, {table[0]['metric']})")
    for _, h in COLUMNS:
        t.add_column(h)
    for e in table:
        t.add_row(*(_cell(e, k) for k, _ in COLUMNS))
    console = Console()
    console.width = max(console.width, 210)  # 17 columns: never squash them into 80
    console.print(t)
    heads, cells = kind_table(table)
    kinds = Table(title=f"{KIND_TITLE}: recall by kind of change (boxes), on known nuisances "
                  "(queries)")  # fmt: skip
    for h in heads:
        kinds.add_column(h)
    for row in cells:
        kinds.add_row(*row)
    console.print(kinds)


@script_boundary("placechange-report")
def main(argv: Sequence[str] | None = None) -> int:
    """The command; ``argv`` as on the command line (None: ``sys.argv[1:]``) -> exit status 0.

    A finished run is a ``summary.json`` beside a whole ``queries.csv`` (single runs, Hydra runs
    and multiruns alike); a run killed mid-write is skipped with one line, and runs that
    answered the same queries twice are kept apart, labelled by folder (``find_runs``). Each row
    gives its mean rank, median, misses, recall@1/10/100, mean AP beside the chance AP (a random
    ranking's, from the runs' ``summary.json``), AUROC and pixel F1; the second table's recall@10
    of each kind of change's boxes (added, moved, moved_from, removed ...: those the runs record)
    is pooled over the runs by their boxes, the top-10's nuisance share by the queries that mark
    any, and "—" stands for runs written before they were measured. ``report.md`` holds both
    tables, ``report.csv`` one line per row with every figure (``chance_ap``,
    ``recall@10.KIND`` / ``n_boxes.KIND``, ``top10_nuisance_share`` / ``n_nuisance_queries``
    after the paired columns), ``report.png`` each row's mean rank and its gain, with CIs; they
    go into ``--out`` (default: the one DIR, else the folder holding them all). ``--html``'s
    ``sweep_report.html`` links each row to its runs' pages and never replaces a run's own
    ``report.html``.
    """
    p = argparse.ArgumentParser(prog="placechange-report", description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+", type=Path, help="run or Hydra multirun folders")
    p.add_argument("--ref", default=None, help="reference row (default: baseline, or the first)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: the one DIR, else the folder holding them all)")  # fmt: skip
    p.add_argument("--metric", default="rank", choices=sorted(LOWER_IS_BETTER))
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--html", action="store_true",
                   help=f"also write {SWEEP_PAGE}: the table, the plot, links to each run's page")  # fmt: skip
    args = p.parse_args(argv)
    runs = find_runs(args.dirs)
    table = build_report(runs, args.ref, args.metric, seed=args.seed)
    out = args.out or default_out(args.dirs)
    paths = write_report(table, out)
    if args.html:
        paths.append(write_html(table, runs, out))
    _print(table)
    print("wrote " + ", ".join(map(str, paths)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
