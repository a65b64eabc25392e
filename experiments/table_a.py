"""Table A, Table B and Fig. E of the paper on synthetic cities, paired against the baseline.

    python -m experiments.table_a [--cities 0,1,2,3,4] [--out experiments/results/table_a] [--collect DIR]
        [--pair-with SWEEP]

About 25 min on 2 cores for 11 rows x 5 cities once each city's features are cached (a cold
city adds ~2 min of generation and extraction, and its first job ~1 min of matching). Runs one
Hydra multirun over the rows (``experiment=table_a row=...``, see ``conf/row/``; every row starts
from ``experiment=paper``) and the cities (``dataset.city_seed``, each with its own experience
city ``city_seed + 100``), then compares the rows through ``placechange-report`` — paired by
query against the baseline, 95 % bootstrap CI of the mean-rank gain resampling queries within
each city, Wilcoxon p — into ``table_a.md`` / ``table_a.csv`` / ``table_a.json`` beside the
paper's numbers, and plots ``fig_e.png`` (a: mean rank vs Tn with the baseline as a line;
b: Tn x Ts curves; each point the mean over every city's queries). ``--collect DIR`` only
re-collects an existing sweep directory; ``--pair-with SWEEP`` also pairs each row with the same
row of another sweep (``paired.md``: e.g. the memory's rows against the SVM's). Tn in {10..50} is evaluated inside each job on its own
banks (``experiment.tn_sweep``), which is how Fig. E is drawn without retraining.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from placechange_jax.evaluation import compare

ROWS = [
    # (row config, label as in the paper, paper's mean rank, paper's # SVMs)
    ("baseline", "baseline", 50.15, 1731),
    ("random_ref", "random ref", 63.85, None),
    ("tn30_ts100", "Tn=30 Ts=100", 38.77, 657),
    ("tn30", "Tn=30", 44.51, 1731),
    ("ts80", "Ts=80", 51.43, 413),
    ("time80", "(time cue)", 61.38, 413),
    ("ts100", "Ts=100", 46.61, 657),
    ("time100", "(time cue)", 54.97, 657),
    ("ts120", "Ts=120", 48.06, 947),
    ("time120", "(time cue)", 48.78, 947),
    ("tn30_time100", "Tn=30 + time cue at Ts=100's count (extra)", None, 657),
]
TNS = [10, 20, 30, 40, 50]
PAPER_BASE = 50.15


def run_sweep(size: str, cities: list[int], sweep_dir: Path, extra: list[str]) -> None:
    rows = ",".join(r[0] for r in ROWS)
    cmd = [
        sys.executable, "-m", "placechange_jax.apps.main", "-m", "experiment=table_a",
        f"dataset.city_seed={','.join(map(str, cities))}", f"row={rows}",  # a city at a time
        f"dataset.size={size}", f"hydra.sweep.dir={sweep_dir}", *extra,
    ]  # fmt: skip
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def collect(sweep_dir: Path) -> dict[str, list[dict]]:
    """Row -> the summaries of its jobs (one per city)."""
    out: dict[str, list[dict]] = {}
    for summary in sorted(sweep_dir.glob("*/summary.json")):
        overrides = (summary.parent / ".hydra" / "overrides.yaml").read_text()
        row = re.search(r"row=(\w+)", overrides).group(1)
        out.setdefault(row, []).append(json.loads(summary.read_text()))
    missing = [r for r, *_ in ROWS if r not in out]
    if missing:
        raise SystemExit(f"{sweep_dir}: no summary.json for rows {missing} (did a job fail?)")
    return out


def pooled(jobs: list[dict], get) -> float:
    """A per-job mean pooled over every job's queries (jobs weighted by their query count)."""
    n = np.array([j["n_queries"] for j in jobs], float)
    return float(np.sum(n * np.array([get(j) for j in jobs])) / n.sum())


def write_tables(sweep: Path, results: dict[str, list[dict]], out: Path) -> list[dict]:
    runs = compare.find_runs([sweep])
    # rows are named by their overrides: "tn30", or "tn30 anomaly.scorer=memory" with extra ones
    by_row = {r: next(n for n in {x.row for x in runs} if n.split()[0] == r) for r in results}
    entries = compare.build_report(runs, ref=by_row["baseline"])
    paired = {e["row"]: e for e in entries}
    table = []
    for row, label, paper, paper_svms in ROWS:
        e, jobs = paired[by_row[row]], results[row]
        table.append({
            "row": row, "method": label,
            **{k: e.get(k) for k in (
                "n_queries", "mean_rank", "median_rank", "misses", "recall@10", "mean_ap",
                "mean_auroc", "gain", "ci_low", "ci_high", "win", "loss", "wilcoxon_p")},
            "n_places": [j["n_places"] for j in jobs],
            "n_cities": len(jobs),
            "paper_rank": paper,
            "paper_gain": None if paper is None else round(1 - paper / PAPER_BASE, 4),
            "paper_svms": paper_svms,
        })  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "table_a.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    (out / "table_a.md").write_text("\n".join(_markdown(table, results)) + "\n")
    (out / "table_a.json").write_text(json.dumps({"table_a": table,
        "tn_sweep": {r: [j["tn_sweep"] for j in results[r]] for r in results}}, indent=2))  # fmt: skip
    return table


def write_paired(sweep: Path, twin: Path, out: Path) -> Path:
    """Each row of ``sweep`` against the same row of the ``twin`` sweep (e.g. the SVM's), paired
    by query, in rank and AP -> ``out/paired.md``."""
    mine, theirs = (compare.pool_rows(compare.find_runs([d])) for d in (sweep, twin))
    lines = [
        f"# Table A: each row of `{sweep.parent.name}/{sweep.name}` against the same row of "
        f"`{twin.parent.name}/{twin.name}`",
        "",
        "Paired by query; gain = 1 − mean(row)/mean(twin) for rank, mean(row)/mean(twin) − 1 for",
        "AP, with its 95 % stratified bootstrap CI (queries resampled within each city).",
        "",
        "| row | twin rank | rank | rank gain [95 % CI] | twin AP | AP | AP gain [95 % CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for row, *_ in ROWS:
        a = next(r for n, r in mine.items() if n.split()[0] == row)
        b = next(r for n, r in theirs.items() if n.split()[0] == row)
        ma, mb = compare.row_metrics(a), compare.row_metrics(b)
        cells = []
        for metric in ("rank", "ap"):
            c = compare.compare(a, b, metric)
            ci = f" [{_pct(c['ci_low'])}, {_pct(c['ci_high'])}]" if c["ci_low"] is not None else ""
            cells.append(f"{_pct(c['gain']) or '—'}{ci}")
        ap = ["—" if m["mean_ap"] is None else f"{m['mean_ap']:.3f}" for m in (mb, ma)]
        lines.append(f"| {row} | {mb['mean_rank']:.2f} | {ma['mean_rank']:.2f} | {cells[0]} | "
                     f"{ap[0]} | {ap[1]} | {cells[1]} |")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    path = out / "paired.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _pct(v) -> str:
    return "" if v is None else f"{v:+.1%}"


def _markdown(table: list[dict], results: dict[str, list[dict]]) -> list[str]:
    s0 = results["baseline"][0]
    lines = [
        f"# Table A — {len(results['baseline'])} synthetic cities "
        f"({table[0]['n_queries']} loop-closing queries, {s0['dataset']['size']} size)",
        "",
        "Mean rank of the first true change feature (lower is better) over every city's queries;",
        "gain = 1 − mean(row)/mean(baseline), paired by query, with its 95 % bootstrap CI",
        "(queries resampled within each city) and the Wilcoxon signed-rank p. A row beats the",
        "baseline only where the CI lies above 0. Paper: Malaga, 109 queries, one run.",
        "",
        "| method | mean rank | median | misses | AP | AUROC | gain vs baseline | 95 % CI | "
        "win / loss | Wilcoxon p | # places (per city) | paper rank | paper gain | paper # SVMs |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in table:
        ci = "" if t["ci_low"] is None else f"{t['ci_low']:+.1%} … {t['ci_high']:+.1%}"
        wl = "" if t["win"] is None else f"{t['win']:.0%} / {t['loss']:.0%}"
        p = "" if t["wilcoxon_p"] is None else f"{t['wilcoxon_p']:.2g}"
        places = "–".join(str(x) for x in (min(t["n_places"]), max(t["n_places"])))
        lines.append(
            f"| {t['method']} | {t['mean_rank']:.2f} | {t['median_rank']:.1f} | {t['misses']} | "
            f"{t['mean_ap']:.3f} | {t['mean_auroc']:.3f} | {_pct(t['gain'])} | {ci} | {wl} | "
            f"{p} | {places} | {t['paper_rank'] or '—'} | {_pct(t['paper_gain']) or '—'} | "
            f"{t['paper_svms'] or '—'} |"
        )
    lines += [
        "",
        "# Fig. E data — mean rank vs Tn (pooled over the cities' queries)",
        "",
        "| row | Tn=0 | " + " | ".join(f"Tn={t}" for t in TNS) + " |",
        "|---|---|" + "---|" * len(TNS),
    ]
    for row in ("baseline", "ts80", "ts100", "ts120"):
        at0, sweep = _curve(results[row])
        lines.append(f"| {row} | " + " | ".join(f"{c:.2f}" for c in [at0, *sweep]) + " |")
    return lines


def _curve(jobs: list[dict]) -> tuple[float, list[float]]:
    """(mean rank at Tn=0, mean rank at each Tn of TNS), pooled over the jobs' queries."""
    at0 = pooled(jobs, lambda j: j["mean_rank"])
    return at0, [pooled(jobs, lambda j, t=t: j["tn_sweep"][str(t)]["mean_rank"]) for t in TNS]


def plot_fig_e(results: dict[str, list[dict]], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    base0, base = _curve(results["baseline"])
    a.plot(TNS, base, "o-", label="nuisance predictor (baseline places)")
    a.axhline(base0, color="k", ls="--", label="baseline (no nuisance)")
    a.set(xlabel="Tn [%]", ylabel="mean rank", title="(a) rank vs Tn")
    a.legend()
    rows = [("ts80", "Ts=80"), ("ts100", "Ts=100"), ("ts120", "Ts=120"), ("baseline", "Ts=∞")]
    for row, lab in rows:
        at0, sweep = _curve(results[row])
        b.plot([0, *TNS], [at0, *sweep], "o-", label=lab)
    b.set(xlabel="Tn [%]", ylabel="mean rank", title="(b) Tn x Ts")
    b.legend()
    fig.tight_layout()
    path = out / "fig_e.png"
    fig.savefig(path, dpi=110)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="default")
    ap.add_argument("--out", type=Path, default=Path("experiments/results/table_a"))
    ap.add_argument("--cities", default="0,1,2,3,4", help="dataset.city_seed values of the sweep")
    ap.add_argument("--collect", type=Path, default=None, help="only collect this sweep dir")
    ap.add_argument("--pair-with", type=Path, default=None,
                    help="another Table A sweep dir: pair each row with its twin there")  # fmt: skip
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every row")
    args = ap.parse_args()
    sweep = args.collect or (args.out / "sweep").absolute()
    if args.collect is None:
        run_sweep(args.size, [int(x) for x in args.cities.split(",")], sweep, args.overrides)
    results = collect(sweep)
    write_tables(sweep, results, args.out)
    plot_fig_e(results, args.out)
    print((args.out / "table_a.md").read_text())
    if args.pair_with is not None:
        print(write_paired(sweep, args.pair_with.absolute(), args.out).read_text())


if __name__ == "__main__":
    main()
