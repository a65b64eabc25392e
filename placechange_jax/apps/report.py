"""``placechange-report DIR...``: paired comparisons of runs (docs/design.md §3 "Comparisons").

Reads every finished run below the given folders (a ``summary.json`` beside a whole
``queries.csv``: single runs, Hydra runs and multiruns alike; a run killed mid-write is skipped
with one line), pools each distinct config's runs into one row (runs that answered the same
queries twice are kept apart, labelled by folder), and compares every row with a reference row
on the queries both ran: the mean-rank gain ``1 - mean(A)/mean(B)`` with a stratified 95 %
bootstrap CI, the per-query win share and a Wilcoxon signed-rank p. Writes ``report.md``,
``report.csv`` and ``report.png`` (each row's mean rank and its gain, with CIs) into ``--out``
(default: the one DIR, else the folder holding them all), and with ``--html`` a
``sweep_report.html`` whose rows link to their runs' pages (never a run's own ``report.html``).

A config's name is its ``row=`` override (if any) followed by its other method overrides —
every override but the group keys, ``experiment`` and the settings that do not change results
(:func:`_is_result_neutral`: ``paths.*``, ``hydra.*``, ``compute.*``, ``experiment.figures``,
``features.workers`` / ``progress``) — or, with no ``.hydra/``, the run folder's name. The group keys (the seed-like :data:`SEED_KEYS` and any ``dataset.*``)
name the queries: the dataset's sequence name and the seed-like values form the query's
*group* (its city / seed / split); queries are paired by (group, query frame) and resampled
within their group.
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
    SWEEP_PAGE,
    _cell,
    default_out,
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
    console.width = max(console.width, 200)  # 16 columns: never squash them into 80
    console.print(t)


@script_boundary("placechange-report")
def main(argv: Sequence[str] | None = None) -> int:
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
