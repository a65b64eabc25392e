"""Paired comparisons of runs: which runs answered which queries, and by how much A beats B.

:func:`find_runs` reads every finished run below some folders; :func:`pool_rows` pools each
distinct config's runs into one :class:`Row`; :func:`compare` pairs two rows on the queries both
ran: the gain ``1 - mean(A)/mean(B)`` (rank; the other way round for AP / AUROC) with a 95 %
bootstrap CI stratified by query group (city / seed / split), the per-query win share and a
Wilcoxon signed-rank p; :func:`build_report` compares every row with a reference and adds what
:func:`summary_metrics` pools from the runs' ``summary.json`` (recall@10 by kind of change, the
top-10's share on known nuisances, the chance AP). A config's name is its ``row=`` override and
its other method overrides (not the settings that do not change results:
:func:`_is_result_neutral`); the seed-like keys and any ``dataset.*`` name the queries' group.
``placechange-report`` and the studies under ``experiments/`` call it (``docs/design.md`` §3
"Comparisons").
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from placechange_jax.errors import ReportError
from placechange_jax.names import KIND_RECALL, NUISANCE_SHARE
from placechange_jax.outputs.sweep import kind_key
from placechange_jax.outputs.writers import QueriesCsvError, read_queries_csv

__all__ = [
    "LOWER_IS_BETTER",
    "N_BOOT",
    "SEED_KEYS",
    "Row",
    "RunDir",
    "bootstrap_sums",
    "build_report",
    "compare",
    "config_name",
    "find_runs",
    "group_key",
    "keep_repeats_apart",
    "pool_rows",
    "read_queries",
    "row_metrics",
    "summary_metrics",
    "wilcoxon_p",
]

SEED_KEYS = ("seed", "dataset.city_seed", "dataset.experience_seed")
# the paired metrics; the top 10's share on known nuisances pairs the queries whose frame marks
# any (a queries.csv written before the column has none: nothing to pair)
LOWER_IS_BETTER = {"rank": True, "ap": False, "auroc": False, "recall@1": False,
                   NUISANCE_SHARE: True}  # fmt: skip
N_BOOT = 10_000


class RunDir(NamedTuple):
    path: Path  # the run folder
    row: str  # the config's name
    group: str  # city / seed of its queries
    summary: dict[str, Any]
    queries: dict[str, np.ndarray]  # column -> (Q,) values (frame, rank, miss, ap, auroc ...)


class Row(NamedTuple):
    name: str
    keys: np.ndarray  # (Q,) str "group|frame", unique
    group: np.ndarray  # (Q,) str
    values: dict[str, np.ndarray]  # "rank", "miss", "ap", "auroc", the share -> (Q,) float64
    pixel_f1: list[float]  # the runs' pooled pixel F1, where they have one
    n_runs: int
    runs: tuple[RunDir, ...] = ()  # the runs pooled (their summary.json: summary_metrics)


# ----------------------------------------------------------------------------- reading runs


def _overrides(run: Path) -> list[str] | None:
    path = run / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return None
    import yaml

    try:
        items = yaml.safe_load(path.read_text()) or []
    except yaml.YAMLError as e:
        raise ReportError(f"{path}: not a YAML list of overrides ({e})") from e
    if not isinstance(items, list):
        raise ReportError(f"{path}: expected a YAML list of overrides, got {type(items).__name__}")
    return [str(o) for o in items]


def _split(override: str) -> tuple[str, str]:
    key, _, value = override.partition("=")
    return key.lstrip("+~"), value


def _is_group_key(key: str) -> bool:
    """Keys that say *which queries* a run answered (its city, seed, dataset): never part of
    the row's name (the sequence name and the seed-like values form the query's group)."""
    return key in SEED_KEYS or key == "dataset" or key.startswith("dataset.")


# Settings that never change a run's results: where files go, how it is computed (threads,
# devices, memory budget: banks bit-identical), whether figures and pages are drawn.
RESULT_NEUTRAL_PREFIXES = ("paths.", "hydra.", "compute.")
RESULT_NEUTRAL_KEYS = ("paths", "compute", "experiment.figures", "features.workers",
                       "features.progress")  # fmt: skip


def _is_result_neutral(key: str) -> bool:
    """Keys that change where or how a run is computed, never what it finds."""
    return key.startswith(RESULT_NEUTRAL_PREFIXES) or key in RESULT_NEUTRAL_KEYS


def _is_name_key(key: str) -> bool:
    return not (_is_group_key(key) or key == "experiment" or _is_result_neutral(key))


def config_name(overrides: list[str] | None, fallback: str) -> str:
    """The row a run belongs to: its ``row=`` choice, then its other method overrides
    (everything but the group keys, ``experiment`` and the result-neutral settings), sorted;
    ``fallback`` (the run folder's name) for a run with no ``.hydra/`` overrides."""
    if overrides is None:
        return fallback
    pairs = [_split(o) for o in overrides]
    row = [v for k, v in pairs if k == "row"]
    kept = sorted(f"{k}={v}" for k, v in pairs if k != "row" and _is_name_key(k))
    return " ".join(row + kept) or "default"


def group_key(overrides: list[str] | None, summary: dict) -> str:
    """The dataset's sequence name (it names the images, so a PCD split or another size is
    another sequence) and the seed-like values (summary first, then overrides).

    The experience city counts only where it is not the city's own (``city_seed + 100``): a run
    that loads no experience (unmatched positives, nuisance off) answers the same queries as
    one that loads the default experience, and the two must pair.
    """
    given = dict(_split(o) for o in overrides or [])
    data = summary.get("dataset", {})
    found = {
        "seed": summary.get("settings", {}).get("seed"),
        "dataset.city_seed": data.get("city_seed"),
        "dataset.experience_seed": data.get("experience_seed"),
    }
    value = {k: found[k] if found[k] is not None else given.get(k) for k in SEED_KEYS}
    city, experience = value["dataset.city_seed"], value["dataset.experience_seed"]
    if city is not None and experience is not None and int(experience) == int(city) + 100:
        value["dataset.experience_seed"] = None  # the city's own experience: implied by city
    parts = [str(data.get("sequence", ""))]
    parts += [f"{k}={value[k]}" for k in SEED_KEYS if value[k] is not None]
    return ",".join(parts)


def read_queries(path: Path) -> dict[str, np.ndarray]:
    """``queries.csv`` -> column arrays (:func:`~placechange_jax.outputs.writers.read_queries_csv`);
    ``ap``/``auroc``/``pixel_f1`` NaN where empty/absent; ``frame``/``rank``/``miss`` required."""
    try:
        return read_queries_csv(path, required=("frame", "rank", "miss"))
    except QueriesCsvError as e:
        raise ReportError(str(e)) from None


def _natural(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path))]


def find_runs(dirs: Sequence[str | Path]) -> list[RunDir]:
    """Every complete run (``summary.json`` beside a whole ``queries.csv``: single runs, Hydra
    runs and multiruns alike) below ``dirs``, in natural path order.

    A folder holding one of the two files without a complete other (a run killed while writing
    its outputs: no ``summary.json`` yet, or no / a partial ``queries.csv``) is skipped with one
    line on stderr naming it. Runs of one config that answered the same queries (two folders
    of one command) are kept apart, each row labelled by its folder (:func:`keep_repeats_apart`).
    """
    seen: dict[Path, Path] = {}  # run folder -> the DIR it was found under
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise ReportError(f"{d}: not a folder")
        for name in ("summary.json", "queries.csv"):
            for f in d.rglob(name):
                seen.setdefault(f.parent.resolve(), d)
    runs = []
    for run in sorted(seen, key=_natural):
        if not (run / "summary.json").is_file():
            _skip(run, "queries.csv but no summary.json (the run did not finish)")
            continue
        try:
            summary = json.loads((run / "summary.json").read_text())
        except json.JSONDecodeError as e:
            raise ReportError(f"{run / 'summary.json'}: not JSON ({e})") from e
        why = _incomplete(run / "queries.csv", summary)
        if why:
            _skip(run, why)
            continue
        overrides = _overrides(run)
        runs.append(RunDir(run, config_name(overrides, run.name), group_key(overrides, summary),
                           summary, read_queries(run / "queries.csv")))  # fmt: skip
    if not runs:
        raise ReportError(f"{', '.join(map(str, dirs))}: no run (summary.json + queries.csv) found")
    return keep_repeats_apart(runs)


def _skip(run: Path, why: str) -> None:
    print(f"placechange-report: skipped {run}: {why}", file=sys.stderr)


def _incomplete(path: Path, summary: dict) -> str | None:
    """Why ``queries.csv`` at ``path`` is not a finished run's (None: it is): missing, cut
    mid-line, or fewer / more rows than the ``n_queries`` its ``summary.json`` counts."""
    if not path.is_file():
        return "summary.json but no queries.csv (the run stopped before writing it)"
    text = path.read_text()
    if not text.endswith("\n"):
        return "queries.csv ends mid-line (a partial write)"
    n = summary.get("n_queries")
    if n is not None:
        rows = sum(1 for _ in csv.reader(text.splitlines())) - 1  # less the header
        if rows != n:
            return f"queries.csv has {rows} queries, summary.json {n} (a partial write)"
    return None


def keep_repeats_apart(runs: Sequence[RunDir]) -> list[RunDir]:
    """Runs of one row that answered the same queries (the same group twice: one command run
    into two folders) renamed ``ROW [FOLDER]``, so no row silently drops a run's queries; one
    line on stderr says so. ``FOLDER`` is each run's first folder below the folder the repeated
    runs share (its path below it where that is not enough), so seeds under one folder still
    pool."""
    by_row: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        by_row.setdefault(r.row, []).append(i)
    out = list(runs)
    for name, idx in by_row.items():
        if len({runs[i].group for i in idx}) == len(idx):
            continue  # every run answered its own queries (seeds, cities): they pool
        common = Path(os.path.commonpath([str(runs[i].path) for i in idx]))
        rel = {i: runs[i].path.relative_to(common) for i in idx}
        label = {i: rel[i].parts[0] if rel[i].parts else runs[i].path.name for i in idx}
        if len({(label[i], runs[i].group) for i in idx}) < len(idx):
            label = {i: rel[i].as_posix() for i in idx}
        for i in idx:
            out[i] = runs[i]._replace(row=f"{name} [{label[i]}]")
        kept = ", ".join(dict.fromkeys(f"'{out[i].row}'" for i in idx))
        print(f"placechange-report: the runs of '{name}' answered the same queries in several "
              f"folders: kept apart as {kept}", file=sys.stderr)  # fmt: skip
    return out


def pool_rows(runs: Sequence[RunDir]) -> dict[str, Row]:
    """Runs of one config pooled into a row; a repeated (group, frame) keeps its first run."""
    by_name: dict[str, list[RunDir]] = {}
    for r in runs:
        by_name.setdefault(r.row, []).append(r)
    rows = {}
    for name, rs in by_name.items():
        keys = np.concatenate(
            [
                np.array([f"{r.group}|{int(f)}" for f in r.queries["frame"]], dtype=object)
                for r in rs
            ]
        )
        group = np.concatenate([np.full(len(r.queries["frame"]), r.group, object) for r in rs])
        _, first = np.unique(keys, return_index=True)
        first = np.sort(first)
        values = {c: np.concatenate([r.queries[c] for r in rs])[first]
                  for c in ("rank", "miss", "ap", "auroc", NUISANCE_SHARE)}  # fmt: skip
        # 1 where the query's first survivor is a change (a miss never is)
        values["recall@1"] = ((values["rank"] == 1) & ~values["miss"].astype(bool)).astype(float)
        pf1 = [float(r.summary["pixel_f1"]) for r in rs if r.summary.get("pixel_f1") is not None]
        rows[name] = Row(name, keys[first], group[first], values, pf1, len(rs), tuple(rs))
    return rows


# ----------------------------------------------------------------------------- statistics


def bootstrap_sums(arrays, groups, n_boot: int = N_BOOT, seed: int = 0) -> np.ndarray:
    """Stratified bootstrap: resampled sums of each array, queries drawn within their group.

    For every group in sorted order, ``rng.integers(0, n_g, size=(n_boot, n_g))`` draws the
    resamples of that group's ``n_g`` queries (``rng = np.random.default_rng(seed)``).

    Args:
      arrays: sequence of k (Q,) arrays aligned with ``groups``.
      groups: (Q,) group labels.

    Returns:
      (n_boot, k) float64 sums over each resample.
    """
    rng = np.random.default_rng(seed)
    groups = np.asarray(groups)
    vals = np.stack([np.asarray(a, np.float64) for a in arrays], 1)  # (Q, k)
    sums = np.zeros((n_boot, vals.shape[1]))
    for g in np.unique(groups):
        v = vals[groups == g]  # (n_g, k)
        draws = rng.integers(0, len(v), size=(n_boot, len(v)))  # (R, n_g)
        sums += v[draws].sum(1)  # (R, n_g, k) -> (R, k)
    return sums


def _rankdata(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Average ranks (1-based) and the sizes of the tie groups."""
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    starts = np.cumsum(counts) - counts  # 0-based first position of each value
    return (starts + (counts + 1) / 2.0)[inv], counts


def wilcoxon_p(d) -> float | None:
    """Two-sided Wilcoxon signed-rank p of differences ``d`` (normal approximation).

    As ``scipy.stats.wilcoxon(d, zero_method="wilcox", correction=False, method="approx")``:
    zero differences are dropped, |d| ranked with ties averaged, the variance reduced by
    ``sum(t^3 - t) / 48`` over tie groups. None when no difference is non-zero.
    """
    d = np.asarray(d, np.float64)
    d = d[d != 0]
    n = d.size
    if n == 0:
        return None
    r, t = _rankdata(np.abs(d))
    r_plus = float(r[d > 0].sum())
    mean = n * (n + 1) / 4.0
    var = (n * (n + 1) * (2 * n + 1) - np.sum(t**3 - t) / 2.0) / 24.0
    if var <= 0:
        return None
    z = (r_plus - mean) / math.sqrt(var)
    return math.erfc(abs(z) / math.sqrt(2.0))


def _gain(sum_a, sum_b, lower_is_better: bool):
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.asarray(sum_a, np.float64) / np.asarray(sum_b, np.float64)
    return 1.0 - ratio if lower_is_better else ratio - 1.0


def _finite(x) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def compare(a: Row, b: Row, metric: str = "rank", n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Row ``a`` against reference ``b`` on the queries both have (paired by group and frame).

    ``gain`` is ``1 - mean(a)/mean(b)`` for rank and the top 10's nuisance share (lower is
    better), ``mean(a)/mean(b) - 1`` for
    AP / AUROC / recall@1 (the share of queries whose first survivor is a change); its 95 % CI is the percentile interval of :func:`bootstrap_sums`. ``win`` /
    ``tie`` / ``loss`` are the shares of paired queries where ``a`` is better / equal / worse.
    """
    lower = LOWER_IS_BETTER[metric]
    common, ia, ib = np.intersect1d(a.keys, b.keys, return_indices=True)
    va, vb = a.values[metric][ia], b.values[metric][ib]
    ok = np.isfinite(va) & np.isfinite(vb)  # AP / AUROC are undefined for some queries
    va, vb, groups = va[ok], vb[ok], a.group[ia][ok]
    out = {"n_paired": int(ok.sum()), "gain": None, "ci_low": None, "ci_high": None,
           "win": None, "tie": None, "loss": None, "wilcoxon_p": None}  # fmt: skip
    if va.size == 0:
        return out
    sums = bootstrap_sums([va, vb], groups, n_boot, seed)
    gains = _gain(sums[:, 0], sums[:, 1], lower)
    gains = gains[np.isfinite(gains)]
    better = va < vb if lower else va > vb
    worse = va > vb if lower else va < vb
    out.update(
        gain=_finite(_gain(va.sum(), vb.sum(), lower)),
        ci_low=float(np.percentile(gains, 2.5)) if gains.size else None,
        ci_high=float(np.percentile(gains, 97.5)) if gains.size else None,
        win=float(better.mean()),
        tie=float((va == vb).mean()),
        loss=float(worse.mean()),
        wilcoxon_p=wilcoxon_p(va - vb),
    )
    return out


def row_metrics(row: Row, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """The row's own numbers, with a stratified bootstrap 95 % CI of its mean rank."""
    rank, miss = row.values["rank"], row.values["miss"].astype(bool)
    sums = bootstrap_sums([rank], row.group, n_boot, seed)[:, 0] / len(rank)
    out = {
        "row": row.name,
        "n_runs": row.n_runs,
        "n_queries": len(rank),
        "mean_rank": float(rank.mean()),
        "mean_rank_ci_low": float(np.percentile(sums, 2.5)),
        "mean_rank_ci_high": float(np.percentile(sums, 97.5)),
        "median_rank": float(np.median(rank)),
        # a query with nothing inside a change (its AP undefined) ranks as a miss but is counted
        # apart, as the run's summary counts it
        "misses": int((miss & np.isfinite(row.values["ap"])).sum()),
        "n_no_positive": int((miss & ~np.isfinite(row.values["ap"])).sum()),
    }
    for k in (1, 10, 100):
        out[f"recall@{k}"] = float(np.mean(~miss & (rank <= k)))
    for m in ("ap", "auroc"):
        v = row.values[m][np.isfinite(row.values[m])]
        out[f"mean_{m}"] = float(v.mean()) if v.size else None
    out["pixel_f1"] = float(np.mean(row.pixel_f1)) if row.pixel_f1 else None
    return out


def _weighted_mean(pairs) -> float | None:
    """``sum(w * v) / sum(w)`` over the (value, weight) pairs with a finite value and a positive
    weight; None where none has one."""
    kept = [(float(v), float(w)) for v, w in pairs
            if v is not None and np.isfinite(v) and w is not None and w > 0]  # fmt: skip
    if not kept:
        return None
    v, w = np.array(kept).T  # (2, n)
    return float((v * w).sum() / w.sum())


def summary_metrics(runs: Sequence[RunDir], kinds: Sequence[str] = ()) -> dict:
    """What a row pools from its runs' ``summary.json``: the figures ``queries.csv`` lacks.

    - ``recall@10.KIND`` (:func:`kind_key`) for each kind in ``kinds`` or in a run's
      ``per_kind``: each run's recall@10 of that kind's boxes weighted by its number of them
      (``n_boxes``), so the share of all the row's boxes of that kind found; ``n_boxes.KIND``
      their number. None / 0 where no run has a box of that kind.
    - ``top10_nuisance_share``: each run's mean share of a query's top-10 on known nuisances
      weighted by its ``n_nuisance_queries`` (the queries it averages over: those that mark
      nuisances), so the mean over the row's marked queries; None where no run marks any.
      ``n_nuisance_queries``: their sum.
    - ``chance_ap``: each run's chance AP (the AP a random ranking expects: the mean share of a
      query's features inside a change) weighted by its queries with an AP, the queries both it
      and ``mean_ap`` average over.

    A run whose ``summary.json`` predates a key adds nothing to its figure; a row of such runs
    has None there (``n_nuisance_queries`` too), never NaN.
    """
    boxes: dict[str, list[tuple[Any, Any]]] = {kind: [] for kind in kinds}
    for r in runs:
        for kind, m in (r.summary.get("per_kind") or {}).items():
            boxes.setdefault(kind, []).append((m.get(KIND_RECALL), m.get("n_boxes")))
    out: dict[str, Any] = {}
    for kind in sorted(boxes):
        out[kind_key(kind)] = _weighted_mean(boxes[kind])
        out[kind_key(kind, "n_boxes")] = int(sum(n or 0 for _, n in boxes[kind]))
    marked = [r.summary.get("n_nuisance_queries") for r in runs]  # None: from before it
    out[NUISANCE_SHARE] = _weighted_mean(
        (r.summary.get(NUISANCE_SHARE), n) for r, n in zip(runs, marked, strict=True)
    )
    counted = [n for n in marked if n is not None]
    out["n_nuisance_queries"] = int(sum(counted)) if counted else None
    out["chance_ap"] = _weighted_mean(
        (r.summary.get("chance_ap"), int(np.isfinite(r.queries["ap"]).sum())) for r in runs
    )
    return out


def build_report(
    runs: Sequence[RunDir], ref: str | None = None, metric: str = "rank",
    n_boot: int = N_BOOT, seed: int = 0,
) -> list[dict]:  # fmt: skip
    """One dict per row (the reference first): :func:`row_metrics`, :func:`compare` vs ``ref``,
    then :func:`summary_metrics` (every row with a key for each kind of change any row has)."""
    if metric not in LOWER_IS_BETTER:
        raise ReportError(f"--metric {metric!r}: expected one of {sorted(LOWER_IS_BETTER)}")
    rows = pool_rows(runs)
    names = list(rows)
    if ref is None:
        ref = next((n for n in names if n == "baseline"), None)
        ref = ref or next((n for n in names if "baseline" in n), names[0])
    if ref not in rows:
        raise ReportError(f"--ref {ref!r}: no such row; the rows are {names}")
    kinds = sorted({k for r in runs for k in r.summary.get("per_kind") or {}})
    table = []
    for name in [ref] + [n for n in names if n != ref]:
        entry = {**row_metrics(rows[name], n_boot, seed), "ref": ref, "metric": metric,
                 "n_boot": n_boot}  # fmt: skip
        if name != ref:
            entry.update(compare(rows[name], rows[ref], metric, n_boot, seed))
        else:  # the reference row: the paired columns stay empty
            entry.update({k: None for k in compare(rows[ref], rows[ref], metric, 1, seed)})
        entry.update(summary_metrics(rows[name].runs, kinds))  # after the columns it always had
        table.append(entry)
    return table
