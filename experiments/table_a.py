"""Table A, Table B and Fig. E of the paper on the synthetic city, beside the paper's numbers.

    python -m experiments.table_a [--size default] [--seeds 0,1,2] [--out experiments/results/table_a] [--collect DIR]

Runs one Hydra multirun over the rows (``experiment=table_a row=...``, see ``conf/row/``), then
collects every job's ``summary.json`` into ``table_a.md`` / ``table_a.csv`` / ``table_a.json``
and plots ``fig_e.png`` (a: mean rank vs Tn with the baseline as a line; b: Tn x Ts curves).
About 7 min on 2 cores for 3 seeds x 11 rows once the features are cached (the first job
computes the successive-frame matches, ~1 min, every later job reuses them; a cold cache adds the
extraction, ~2-3 min). Every row runs with every seed: the mean rank over ~90 queries of one
small city is heavy-tailed, so the table reports the mean and spread over seeds. ``--collect DIR`` only re-collects an existing sweep directory.

What each row recomputes: features are cached (never re-extracted); places and both banks are
retrained per row (rows differ in UPD); Tn in {10..50} is evaluated inside each job on its own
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


def run_sweep(size: str, seeds: list[int], sweep_dir: Path, extra: list[str]) -> None:
    rows = ",".join(r[0] for r in ROWS)
    cmd = [
        sys.executable, "-m", "placechange_jax.cli", "-m", "experiment=table_a",
        f"row={rows}", f"seed={','.join(map(str, seeds))}", f"dataset.size={size}",
        f"hydra.sweep.dir={sweep_dir}", *extra,
    ]  # fmt: skip
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def collect(sweep_dir: Path) -> dict[str, list[dict]]:
    """Row -> the summaries of its jobs (one per seed)."""
    out: dict[str, list[dict]] = {}
    for summary in sorted(sweep_dir.glob("*/summary.json")):
        overrides = (summary.parent / ".hydra" / "overrides.yaml").read_text()
        row = re.search(r"row=(\w+)", overrides).group(1)
        out.setdefault(row, []).append(json.loads(summary.read_text()))
    missing = [r for r, *_ in ROWS if r not in out]
    if missing:
        raise SystemExit(f"{sweep_dir}: no summary.json for rows {missing} (did a job fail?)")
    return out


def _mean(jobs: list[dict], get) -> float:
    return float(np.mean([get(j) for j in jobs]))


def _std(jobs: list[dict], get) -> float:
    return float(np.std([get(j) for j in jobs], ddof=1)) if len(jobs) > 1 else 0.0


def write_tables(results: dict[str, list[dict]], out: Path) -> list[dict]:
    def rank(j):
        return j["mean_rank"]

    base = _mean(results["baseline"], rank)
    paper_base = 50.15
    table = []
    for row, label, paper, paper_svms in ROWS:
        jobs = results[row]
        table.append({
            "row": row,
            "method": label,
            "mean_rank": round(_mean(jobs, rank), 2),
            "std_over_seeds": round(_std(jobs, rank), 2),
            "per_seed": [round(j["mean_rank"], 2) for j in jobs],
            "vs_baseline": round(base - _mean(jobs, rank), 2),
            "median_rank": round(_mean(jobs, lambda j: j["median_rank"]), 1),
            "misses": round(_mean(jobs, lambda j: j["misses"]), 1),
            "recall@10": round(_mean(jobs, lambda j: j["recall@10"]), 3),
            "n_places": jobs[0]["n_places"],
            "Ts": jobs[0]["settings"]["upd"].get("threshold"),
            "paper_rank": paper,
            "paper_vs_baseline": None if paper is None else round(paper_base - paper, 2),
            "paper_svms": paper_svms,
            "n_queries": jobs[0]["n_queries"],
            "n_seeds": len(jobs),
        })  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "table_a.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    ts_rows = [
        ("baseline", "∞ (baseline)", 1731),
        ("ts120", "120", 947),
        ("ts100", "100", 657),
        ("ts80", "80", 413),
    ]
    table_b = [
        {"Ts_paper": lab, "Ts_ours": results[r][0]["settings"]["upd"].get("threshold"),
         "n_svms": results[r][0]["n_places"], "paper_svms": p}
        for r, lab, p in ts_rows
    ]  # fmt: skip
    s0 = results["baseline"][0]
    lines = [
        f"# Table A — {s0['dataset']['sequence']} ({s0['n_queries']} queries, "
        f"{s0['dataset']['n_map_frames']} map frames, {len(results['baseline'])} seeds)",
        "",
        "Mean rank of the first true change feature (lower is better), averaged over seeds (± the",
        "standard deviation over seeds); in brackets the gain over the baseline (positive = better),",
        "as in the paper. Paper: Malaga, 109 queries, one run.",
        "",
        "| method | mean rank | ± seeds | (vs baseline) | median | misses | recall@10 | # places | paper rank | (paper vs baseline) | paper # SVMs |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in table:
        pvb = "—" if t["paper_vs_baseline"] is None else f"({t['paper_vs_baseline']:+.2f})"
        lines.append(
            f"| {t['method']} | {t['mean_rank']:.2f} | {t['std_over_seeds']:.2f} | ({t['vs_baseline']:+.2f}) | "
            f"{t['median_rank']} | {t['misses']} | {t['recall@10']:.2f} | {t['n_places']} | "
            f"{t['paper_rank'] or '—'} | {pvb} | {t['paper_svms'] or '—'} |"
        )
    lines += [
        "",
        "# Table B — number of places (SVMs) per Ts",
        "",
        "| Ts (paper) | Ts (ours, NBNN mean L1) | # SVMs | paper # SVMs |",
        "|---|---|---|---|",
    ]
    for b in table_b:
        ts = "—" if b["Ts_ours"] is None else f"{b['Ts_ours']:.4g}"
        lines.append(f"| {b['Ts_paper']} | {ts} | {b['n_svms']} | {b['paper_svms']} |")
    lines += [
        "",
        "# Fig. E data — mean rank vs Tn (mean over seeds)",
        "",
        "| row | Tn=0 | " + " | ".join(f"Tn={t}" for t in TNS) + " |",
        "|---|---|" + "---|" * len(TNS),
    ]
    for row in ("baseline", "ts80", "ts100", "ts120"):
        jobs = results[row]
        cells = [_mean(jobs, rank)] + [
            _mean(jobs, lambda j, t=t: j["tn_sweep"][str(t)]["mean_rank"]) for t in TNS
        ]
        lines.append(f"| {row} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")
    (out / "table_a.md").write_text("\n".join(lines) + "\n")
    (out / "table_a.json").write_text(json.dumps({"table_a": table, "table_b": table_b,
        "tn_sweep": {r: [j["tn_sweep"] for j in results[r]] for r in results}}, indent=2))  # fmt: skip
    return table


def _curve(jobs: list[dict]) -> tuple[float, list[float]]:
    """(mean rank at Tn=0, mean rank at each Tn of TNS), averaged over seeds."""
    at0 = _mean(jobs, lambda j: j["mean_rank"])
    return at0, [_mean(jobs, lambda j, t=t: j["tn_sweep"][str(t)]["mean_rank"]) for t in TNS]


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
    ap.add_argument(
        "--seeds", default="0,1,2", help="seeds of the sweep (training, sampling, random ref)"
    )
    ap.add_argument("--collect", type=Path, default=None, help="only collect this sweep dir")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every row")
    args = ap.parse_args()
    sweep = args.collect or (args.out / "sweep").absolute()
    if args.collect is None:
        run_sweep(args.size, [int(x) for x in args.seeds.split(",")], sweep, args.overrides)
    results = collect(sweep)
    write_tables(results, args.out)
    plot_fig_e(results, args.out)
    print((args.out / "table_a.md").read_text())


if __name__ == "__main__":
    main()
