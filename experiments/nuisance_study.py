"""The options of issue 15, each against the baseline, on validation or report cities.

    python -m experiments.nuisance_study --cities 100,101,102,103,104 --out /tmp/study_val
    python -m experiments.nuisance_study --cities 0,1,2,3,4 --out /tmp/study_test
    python -m experiments.nuisance_study --cities 0 --out /tmp/study_tsunami -- dataset=pcd \\
        dataset.root=PATH 'dataset.pairs=0:50,50:100'

About 1 min per study row and city on 2 cores with warm features (each row is one Hydra
multirun over the cities; the first job of a city computes its successive-frame matches).
Every row starts from ``experiment=paper`` through a Table A row (``conf/row/``) and changes
one or two settings, so each option is compared with the paper's method and the 10-frame
baseline on the same queries; ``placechange-report`` then writes ``report.md`` / ``.csv`` /
``.png`` into ``--out`` with the paired 95 % CIs. Defaults are chosen from the validation cities
(``dataset.city_seed`` >= 100) or TSUNAMI's first half (``dataset.pairs=0:50``) and reported on
the others. ``--only`` runs a subset of the rows (by name); ``--collect`` only reports.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from placechange_jax.evaluation import compare
from placechange_jax.outputs import sweep

STRIDED = "classifier.sampling=strided"
DEFAULT = ["nuisance.positives=unmatched", STRIDED]
DEFAULT_RD = [*DEFAULT, "nuisance.matcher=ratio", "nuisance.drop=decision"]
# (name, Table A row it starts from, extra overrides)
STUDY = [
    ("baseline", "baseline", []),
    ("paper", "tn30_ts100", []),
    ("places_only", "ts100", []),
    ("unmatched", "tn30_ts100", ["nuisance.positives=unmatched"]),
    (
        "unmatched_decision",
        "tn30_ts100",
        ["nuisance.positives=unmatched", "nuisance.drop=decision"],
    ),
    ("decision", "tn30_ts100", ["nuisance.drop=decision"]),
    ("track", "tn30_ts100", ["nuisance.matcher=track"]),
    ("random_experience", "tn30_ts100", ["nuisance.positives=random_experience"]),
    ("c_points", "ts100", ["classifier.c_points=1024"]),
    ("c_points_all", "ts100", ["classifier.c_points=1024", "classifier.max_points=16384"]),
    ("strided", "tn30_ts100", ["classifier.sampling=strided"]),
    ("mlp_places", "ts100", ["classifier.family=mlp"]),
    ("mlp_baseline", "baseline", ["classifier.family=mlp"]),
    ("unmatched_baseline", "tn30", ["nuisance.positives=unmatched"]),
    ("unmatched_strided", "tn30_ts100", ["nuisance.positives=unmatched", STRIDED]),
    ("places_only_strided", "ts100", [STRIDED]),
    ("unmatched_baseline_strided", "tn30", ["nuisance.positives=unmatched", STRIDED]),
    ("baseline_strided", "baseline", [STRIDED]),
    ("ratio", "tn30_ts100", ["nuisance.matcher=ratio"]),
    # the options against the project's default (10-frame places, unmatched, strided; its
    # nuisance-off twin is baseline_strided)
    ("default_ratio", "tn30", [*DEFAULT, "nuisance.matcher=ratio"]),
    ("default_track", "tn30", [*DEFAULT, "nuisance.matcher=track"]),
    ("default_decision", "tn30", [*DEFAULT, "nuisance.drop=decision"]),
    ("default_mlp", "tn30", [*DEFAULT, "classifier.family=mlp"]),
    ("default_random_experience", "tn30", ["nuisance.positives=random_experience", STRIDED]),
    ("mlp_off", "baseline", [STRIDED, "classifier.family=mlp"]),
    # both predictors' regularisation on the default: SVMlight's C (1 for L2-normalised SIFT)
    # divided and multiplied by 10, and C as a per-point weight
    ("default_c0.1", "tn30", [*DEFAULT_RD, "classifier.c=0.1"]),
    ("default_c10", "tn30", [*DEFAULT_RD, "classifier.c=10"]),
    ("default_c_points", "tn30", [*DEFAULT_RD, "classifier.c_points=1024"]),
    # an MLP for one predictor of the default (ratio matcher, decision rule), the other linear
    ("default_mlp_nuisance", "tn30", [*DEFAULT_RD, "nuisance.family=mlp"]),
    (
        "default_mlp_anomaly",
        "tn30",
        [*DEFAULT_RD, "classifier.family=mlp", "nuisance.family=linear_svm"],
    ),
    (
        "default_ratio_decision",
        "tn30",
        [*DEFAULT, "nuisance.matcher=ratio", "nuisance.drop=decision"],
    ),
]


def run_row(name: str, row: str, extra: list[str], cities: str, out: Path, common: list[str]):
    cmd = [
        sys.executable, "-m", "placechange_jax.apps.main", "-m", "experiment=table_a",
        f"dataset.city_seed={cities}", f"row={row}", *extra, *common,
        # one folder per row and city set: a later run of the row on other cities adds jobs
        # instead of renumbering them over the first run's
        f"hydra.sweep.dir={out / 'sweep' / name / ('cities-' + cities.replace(',', '_'))}",
    ]  # fmt: skip
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cities", default="100,101,102,103,104", help="dataset.city_seed values")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", default=None, help="comma-separated study rows to run")
    ap.add_argument("--collect", action="store_true", help="only report what --out holds")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every row")
    args = ap.parse_args()
    other = [o for o in args.overrides if o.startswith("dataset=") and o != "dataset=synthetic"]
    if other and "," in args.cities:
        # city_seed only picks the synthetic experience there: several would repeat each query
        ap.error(f"{other[0]}: pass one --cities value (its experience city), not {args.cities}")
    out = args.out.absolute()
    only = None if args.only is None else set(args.only.split(","))
    if not args.collect:
        for name, row, extra in STUDY:
            if only is None or name in only:
                run_row(name, row, extra, args.cities, out, args.overrides)
    table = compare.build_report(compare.find_runs([out / "sweep"]), ref="baseline")
    sweep.write_report(table, out)
    print((out / "report.md").read_text())


if __name__ == "__main__":
    main()
