"""Table A, Table B and Fig. E of the paper on the synthetic city, beside the paper's numbers.

    python -m experiments.table_a [--size default] [--out experiments/results/table_a] [--collect DIR]

Runs one Hydra multirun over the rows (``experiment=table_a row=...``, see ``conf/row/``), then
collects every job's ``summary.json`` into ``table_a.md`` / ``table_a.csv`` / ``table_a.json``
and plots ``fig_e.png`` (a: mean rank vs Tn with the baseline as a line; b: Tn x Ts curves).
About 6-9 min on 2 cores once the features are cached (the first job extracts them, about
1-2 min more on a cold cache). ``--collect DIR`` only re-collects an existing sweep directory.

What each row recomputes: features are cached (never re-extracted); places and both banks are
retrained per row (rows differ in UPD); Tn in {10..50} is evaluated inside each job on its own
banks (``experiment.tn_sweep``), which is how Fig. E is drawn without retraining.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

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


def run_sweep(size: str, sweep_dir: Path, extra: list[str]) -> None:
    rows = ",".join(r[0] for r in ROWS)
    cmd = [
        sys.executable, "-m", "placechange_jax.cli", "-m", "experiment=table_a",
        f"row={rows}", f"dataset.size={size}", f"hydra.sweep.dir={sweep_dir}", *extra,
    ]  # fmt: skip
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def collect(sweep_dir: Path) -> dict[str, dict]:
    out = {}
    for summary in sorted(sweep_dir.glob("*/summary.json")):
        row = summary.parent.name.split("_", 1)[1]
        out[row] = json.loads(summary.read_text())
    missing = [r for r, *_ in ROWS if r not in out]
    if missing:
        raise SystemExit(f"{sweep_dir}: no summary.json for rows {missing} (did a job fail?)")
    return out


def write_tables(results: dict[str, dict], out: Path) -> list[dict]:
    base = results["baseline"]["mean_rank"]
    paper_base = 50.15
    table = []
    for row, label, paper, paper_svms in ROWS:
        s = results[row]
        table.append({
            "row": row,
            "method": label,
            "mean_rank": round(s["mean_rank"], 2),
            "vs_baseline": round(base - s["mean_rank"], 2),
            "median_rank": s["median_rank"],
            "misses": s["misses"],
            "recall@10": round(s["recall@10"], 3),
            "n_places": s["n_places"],
            "Ts": s["settings"]["upd"].get("threshold"),
            "paper_rank": paper,
            "paper_vs_baseline": None if paper is None else round(paper_base - paper, 2),
            "paper_svms": paper_svms,
            "n_queries": s["n_queries"],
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
        {"Ts_paper": lab, "Ts_ours": results[r]["settings"]["upd"].get("threshold"),
         "n_svms": results[r]["n_places"], "paper_svms": p}
        for r, lab, p in ts_rows
    ]  # fmt: skip
    s0 = results["baseline"]
    lines = [
        f"# Table A — {s0['dataset']['sequence']} ({s0['n_queries']} queries, {s0['dataset']['n_map_frames']} map frames)",
        "",
        "Mean rank of the first true change feature (lower is better); in brackets the gain over the",
        "baseline (positive = better), as in the paper. Paper: Malaga, 109 queries.",
        "",
        "| method | mean rank | (vs baseline) | median | misses | recall@10 | # places | paper rank | (paper vs baseline) | paper # SVMs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in table:
        pvb = "—" if t["paper_vs_baseline"] is None else f"({t['paper_vs_baseline']:+.2f})"
        lines.append(
            f"| {t['method']} | {t['mean_rank']:.2f} | ({t['vs_baseline']:+.2f}) | {t['median_rank']} | "
            f"{t['misses']} | {t['recall@10']:.2f} | {t['n_places']} | {t['paper_rank'] or '—'} | "
            f"{pvb} | {t['paper_svms'] or '—'} |"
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
        "# Fig. E data — mean rank vs Tn",
        "",
        "| row | " + " | ".join(f"Tn={t}" for t in TNS) + " |",
        "|---|" + "---|" * len(TNS),
    ]
    for row in ("baseline", "ts80", "ts100", "ts120"):
        sw = results[row]["tn_sweep"]
        lines.append(
            f"| {row} | " + " | ".join(f"{sw[str(t)]['mean_rank']:.2f}" for t in TNS) + " |"
        )
    (out / "table_a.md").write_text("\n".join(lines) + "\n")
    (out / "table_a.json").write_text(json.dumps({"table_a": table, "table_b": table_b,
        "tn_sweep": {r: results[r]["tn_sweep"] for r in results}}, indent=2))  # fmt: skip
    return table


def plot_fig_e(results: dict[str, dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    base = results["baseline"]
    a.plot(
        TNS,
        [base["tn_sweep"][str(t)]["mean_rank"] for t in TNS],
        "o-",
        label="nuisance predictor (baseline places)",
    )
    a.axhline(base["mean_rank"], color="k", ls="--", label="baseline (no nuisance)")
    a.set(xlabel="Tn [%]", ylabel="mean rank", title="(a) rank vs Tn")
    a.legend()
    for row, lab in (
        ("ts80", "Ts=80"),
        ("ts100", "Ts=100"),
        ("ts120", "Ts=120"),
        ("baseline", "Ts=∞ (baseline)"),
    ):
        r = results[row]
        b.plot(
            [0, *TNS],
            [r["mean_rank"], *(r["tn_sweep"][str(t)]["mean_rank"] for t in TNS)],
            "o-",
            label=lab,
        )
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
    ap.add_argument("--collect", type=Path, default=None, help="only collect this sweep dir")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every row")
    args = ap.parse_args()
    sweep = args.collect or (args.out / "sweep").absolute()
    if args.collect is None:
        run_sweep(args.size, sweep, args.overrides)
    results = collect(sweep)
    write_tables(results, args.out)
    plot_fig_e(results, args.out)
    print((args.out / "table_a.md").read_text())


if __name__ == "__main__":
    main()
