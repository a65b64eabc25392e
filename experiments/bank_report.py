"""Issue 16's bank figures: keyframe (NBNN) place recognition, and retrain-all vs one at a time.

    .venv/bin/python -m experiments.bank_report --run RUN_DIR [--skip-retrain]
    # default synthetic city (14 places, 91 queries): about 1.5 min on the shared 2-core box

For a finished run (``bank/``, ``queries.csv``; the map's features from the cache) each query's
place is selected by the pose prior (the run's ``place`` column), by the bank's keyframe NBNN
(``query.keyframe_places`` on grids extracted as ``placechange-query`` does; also without the
place holding the query frame itself) and at random (seeded). Reported per selection: agreement
with the pose prior (exact, within one place), the own-place share, the share with a map pose
within ``max_ref_dist_m``, and the rank metric with the run's banks. Then retraining every place
of both banks in one ``train.train_sets`` call is timed against a loop of one-place calls
(warm), the parameters compared, and bank bytes per place given. Output: ``RUN/bank_report.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from omegaconf import OmegaConf

from experiments.benchutil import recording_train_sets
from placechange_jax import bank as B
from placechange_jax import pipeline as P
from placechange_jax import ranking
from placechange_jax.bank.info import info as bank_info
from placechange_jax.config import Config, _schema, validate
from placechange_jax.data.queries import Queries
from placechange_jax.evaluation import evaluate_queries
from placechange_jax.outputs import writers
from placechange_jax.predictors.sets import TrainingSets
from placechange_jax.ranking import Rule, Scorer
from placechange_jax.ranking.images import extract, extractors
from placechange_jax.ranking.select import keyframe_places, pose_places, reference_places

# ----------------------------------------------------------------------------- pure helpers


def read_queries_csv(path: Path) -> dict[str, np.ndarray]:
    """A run's ``queries.csv`` -> ``frame``, ``reference``, ``place``, ``rank`` (Q,) int64, ``image``."""
    ints = ("frame", "reference", "place", "rank")
    q = writers.read_queries_csv(path, required=ints)
    if not len(q["frame"]):
        raise ValueError(f"{path}: no queries")
    return {**{k: q[k].astype(np.int64) for k in ints}, "image": q["image"]}


def recognition(chosen: np.ndarray, truth: np.ndarray, own: np.ndarray | None = None) -> dict:
    """Place-recognition shares of ``chosen`` against ``truth`` (both (Q,) place ids).

    ``within_one``: ``|chosen - truth| <= 1`` (UPD's places are consecutive runs of frames, so
    id +-1 is a neighbouring place). ``own_place``: the share choosing ``own`` (the place that
    holds the query frame itself, where the map contains it).
    """
    chosen, truth = np.asarray(chosen).reshape(-1), np.asarray(truth).reshape(-1)
    if chosen.shape != truth.shape or chosen.size == 0:
        raise ValueError(f"chosen {chosen.shape} and truth {truth.shape}: need equal, non-empty")
    out = {"accuracy": float(np.mean(chosen == truth)),
           "within_one": float(np.mean(np.abs(chosen - truth) <= 1))}  # fmt: skip
    if own is not None:
        out["own_place"] = float(np.mean(chosen == np.asarray(own).reshape(-1)))
    return out


def near(chosen: np.ndarray, qxy: np.ndarray, xy: np.ndarray, place: np.ndarray, r: float):
    """(Q,) bool: the chosen place holds a map pose within ``r`` metres of the query's position.

    Args:
      chosen: (Q,) chosen place per query.
      qxy: (Q, 2) query positions.
      xy: (N, 2) map poses; place: (N,) their places.
      r: radius in metres (the loop-closing ``max_ref_dist_m``).
    """
    d = np.linalg.norm(qxy[:, None, :] - xy[None, :, :], axis=-1)  # (Q, N)
    return np.any((d <= r) & (place[None, :] == np.asarray(chosen)[:, None]), axis=1)


def one_place(sets: TrainingSets, p: int) -> TrainingSets:
    """Place ``p``'s training set as a one-place TrainingSets (same padded width)."""
    return TrainingSets(sets.rows[p : p + 1], sets.y[p : p + 1], sets.mask[p : p + 1])


def stack_places(params: list[Any]) -> Any:
    """Per-place params pytrees (each leaf (1, ...)) -> one pytree (P, ...)."""
    return jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves), *params)


def max_abs_diff(a: Any, b: Any) -> float:
    """Largest absolute difference over every leaf of two pytrees of the same structure."""
    diffs = jax.tree_util.tree_map(lambda x, y: float(np.max(np.abs(np.subtract(x, y)))), a, b)
    return max(jax.tree_util.tree_leaves(diffs), default=0.0)


def allclose_tree(a: Any, b: Any, rtol: float = 1e-4, atol: float = 1e-5) -> bool:
    """``np.allclose`` on every leaf pair of two pytrees of the same structure."""
    same = jax.tree_util.tree_map(lambda x, y: bool(np.allclose(x, y, rtol, atol)), a, b)
    return all(jax.tree_util.tree_leaves(same))


def dir_bytes(path: Path) -> int:
    """Bytes of every file under ``path``."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def side_by_side(rows: dict[str, dict[str, Any]], keys: list[str]) -> str:
    """A plain text table: one column per selection (``rows``), one line per metric key."""
    names = list(rows)
    width = max(14, *(len(n) for n in names))
    fmt = lambda v: "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)
    lines = ["".ljust(22) + "".join(n.rjust(width + 2) for n in names)]
    for k in keys:
        lines.append(k.ljust(22) + "".join(fmt(rows[n].get(k)).rjust(width + 2) for n in names))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the run


def run_config(bank: B.Bank) -> Config:
    """The config that made the bank (recorded whole in its manifest), typed and validated."""
    return validate(OmegaConf.to_object(OmegaConf.merge(_schema(Config), bank.manifest["config"])))


def query_grids(bank: B.Bank, paths: list[Path]) -> np.ndarray:
    """(Q, G, C) LCF grids of the query images, extracted as ``placechange-query`` does."""
    sift_cfg, lcf_cfg, size = extractors(bank)
    _, grids = extract(paths, sift_cfg, lcf_cfg, size, progress=False)
    return grids


def selections(bank: B.Bank, cfg: Config, qcsv: dict, grids: np.ndarray, own: np.ndarray):
    """(Q,) place per selection: pose prior, keyframe NBNN (all places, and all but the place
    holding the query frame itself, where the map contains it), seeded random.
    """
    normalized = bool(bank.manifest["config"]["upd"]["normalized"])
    nbnn = keyframe_places(bank, grids, normalized).place
    others = np.asarray([
        keyframe_places(bank, grids[i : i + 1], normalized,
                          np.setdiff1d(np.arange(bank.n_places), [own[i]])).place[0]
        for i in range(len(grids))
    ])  # fmt: skip
    rand = reference_places(qcsv["reference"], bank.track.place, bank.n_places, "random",
                                  cfg.selection.seed)  # fmt: skip
    return {"pose prior": qcsv["place"], "keyframe NBNN": nbnn, "NBNN not own": others,
            "random ref": rand}  # fmt: skip


def rank_rows(bank: B.Bank, inputs: P.Inputs, feats: P.Features, qcsv: dict, chosen: dict):
    """The rank metric of each selection with the run's banks and nuisance rule (``ranking``)."""
    predictors = ranking.Predictors.of_bank(bank)
    queries = Queries(qcsv["frame"], qcsv["reference"], np.zeros(len(qcsv["frame"])))
    batch = P.query_batch(inputs.seq, feats.sift, queries, qcsv["place"], predictors.scaling)
    scorer = Scorer.of(B.scorer_entry(bank.manifest))  # the SVM bank, the memory or both
    rule = Rule.of_manifest(bank.manifest["nuisance"])
    rows, ranks = {}, {}
    for name, place in chosen.items():
        b = batch._replace(place=np.asarray(place))
        ranked = ranking.rank(scorer, rule, predictors, b.x, b.mask, b.place, kp=b.xy)
        res = evaluate_queries(b, ranked)
        rows[name], ranks[name] = res["metrics"], np.asarray(res["rank"])
    return rows, ranks


def place_recognition(run: Path) -> dict[str, Any]:
    """Part 1: the three selections side by side (accuracy, rank metric)."""
    bank = B.load(run / "bank")
    cfg = run_config(bank)
    qcsv = read_queries_csv(run / "queries.csv")
    inputs = P.load_inputs(cfg)
    if not np.array_equal(inputs.queries.frames, qcsv["frame"]):
        raise ValueError(f"{run}/queries.csv: its frames are not the run config's queries")
    feats = P.extract_features(cfg, inputs)
    t0 = time.perf_counter()
    grids = query_grids(bank, [Path(inputs.seq.path(int(f))) for f in qcsv["frame"]])
    t_extract = time.perf_counter() - t0
    own = np.full(len(inputs.seq), -1, np.int64)
    own[inputs.map_frames] = bank.track.place
    chosen = selections(bank, cfg, qcsv, grids, own[qcsv["frame"]])
    rows, ranks = rank_rows(bank, inputs, feats, qcsv, chosen)
    if not np.array_equal(ranks["pose prior"], qcsv["rank"]):
        raise ValueError(f"{run}: pose-prior ranks differ from queries.csv (another bank?)")
    qxy, r = inputs.seq.xy[qcsv["frame"]], cfg.dataset.max_ref_dist_m
    for name, place in chosen.items():
        at = near(place, qxy, bank.track.xy, bank.track.place, r)
        rows[name] = {**recognition(place, qcsv["place"], own[qcsv["frame"]]),
                      "near": float(at.mean()), **rows[name]}  # fmt: skip
    # placechange-query's own pose prior (positions given: the nearest map pose) on these queries
    query_pose = {m: recognition(pose_places(bank, inputs.seq.xy[qcsv["frame"]], m).place,
                                 qcsv["place"], own[qcsv["frame"]])
                  for m in ("frame", "mean", "keyframe")}  # fmt: skip
    grid_check = None
    if feats.lcf is not None:  # the appearance cue's cached grids: the same extractor?
        cached = np.asarray(feats.lcf.grid)[qcsv["frame"]].astype(np.float32)
        grid_check = float(np.max(np.abs(cached - grids.astype(np.float32))))
    return {"n_places": bank.n_places, "n_queries": len(qcsv["frame"]), "rows": rows,
            "chosen": {k: np.asarray(v).tolist() for k, v in chosen.items()},
            "query_extract_s": round(t_extract, 2), "grid_vs_cache_max_abs": grid_check,
            "query_pose_modes": query_pose,
            "cfg": cfg, "inputs": inputs, "feats": feats, "bank": bank}  # fmt: skip


# ----------------------------------------------------------------------------- retrain timing


def _timed(fn) -> tuple[Any, float]:
    """``fn()`` and its wall seconds (``train_sets`` returns host arrays: already finished)."""
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def time_one_bank(args: tuple, kwargs: dict, repeats: int = 3) -> dict[str, Any]:
    """One bank: all places in one ``train_sets`` call vs a loop of one-place calls.

    Warm (each shape compiled first); the median of ``repeats`` timings of each. The parameters
    can match only while every place is in ``train_sets``' first chunk (P <= place_chunk): a later
    chunk folds its start into the key, a one-place call always has start 0.
    """
    family, pool, sets, ccfg, key, what = args[:6]
    rest = args[6:]
    n = sets.rows.shape[0]
    all_fn = lambda: P.train_sets(family, pool, sets, ccfg, key, what, *rest, **kwargs)
    one_fn = lambda p: P.train_sets(family, pool, one_place(sets, p), ccfg, key, what, *rest,
                                    **kwargs)  # fmt: skip
    _timed(all_fn), _timed(lambda: one_fn(0))  # compile both shapes first
    t_all, t_loop = [], []
    for _ in range(repeats):
        fit_all, t = _timed(all_fn)
        singles, t1 = _timed(lambda: [one_fn(p) for p in range(n)])
        t_all.append(t), t_loop.append(t1)
    t_all, t_loop = float(np.median(t_all)), float(np.median(t_loop))
    loop_params = stack_places([s.params for s in singles])
    loop_trained = np.concatenate([s.trained for s in singles])
    return {"what": what, "n_places": n, "train_width": int(sets.rows.shape[1]),
            "repeats": repeats, "all_s": round(t_all, 3), "loop_s": round(t_loop, 3),
            "ratio_loop_over_all": round(t_loop / max(t_all, 1e-9), 2),
            "allclose": allclose_tree(fit_all.params, loop_params)
            and bool(np.array_equal(fit_all.trained, loop_trained)),
            "max_abs_diff": max_abs_diff(fit_all.params, loop_params),
            "params": fit_all.params}  # fmt: skip


def retrain_timing(part1: dict, repeats: int = 3) -> dict[str, Any]:
    """Part 2: both banks, their sets built by the pipeline's own stage functions."""
    cfg, inputs, feats, bank = part1["cfg"], part1["inputs"], part1["feats"], part1["bank"]
    places = P.discover_places(cfg, inputs, feats)
    if not np.array_equal(places.of_frame[inputs.map_frames], bank.track.place):
        raise ValueError("place discovery now differs from the bank's places (other code?)")
    key = jax.random.key(cfg.seed)
    family = P.make_family(cfg.classifier)
    with recording_train_sets() as calls:
        t0 = time.perf_counter()
        if P.uses_nuisance(cfg):
            nfamily = P.make_family(cfg.classifier, cfg.nuisance.family)
            P.train_nuisance_bank(cfg, nfamily, inputs, feats, places, jax.random.fold_in(key, 1))
        t_n = time.perf_counter() - t0
        if Scorer.of(cfg.anomaly).uses_predictor:  # a memory bank has no anomaly predictor
            P.train_anomaly_bank(cfg, family, inputs, feats, places, jax.random.fold_in(key, 2))
        t_a = time.perf_counter() - t0 - t_n
    banks = {"nuisance": bank.nuisance, "anomaly": bank.anomaly}
    out = {"stage_cold_s": {"nuisance": round(t_n, 2), "anomaly": round(t_a, 2)}, "banks": {}}
    for args, kwargs in calls:
        r = time_one_bank(args, kwargs, repeats)
        r["equals_saved_bank"] = allclose_tree(r.pop("params"), banks[r["what"]].params)
        out["banks"][r["what"]] = r
    out["all_s"] = round(sum(r["all_s"] for r in out["banks"].values()), 3)
    out["loop_s"] = round(sum(r["loop_s"] for r in out["banks"].values()), 3)
    out["ratio_loop_over_all"] = round(out["loop_s"] / max(out["all_s"], 1e-9), 2)
    return out


def bank_bytes(run: Path) -> dict[str, Any]:
    """Bytes per place: ``placechange-bank info``'s (arrays) and the current version on disk."""
    root = run / "bank"
    n = B.current_version(root)
    folder = next(p for p in (root / "versions").iterdir() if p.name.isdigit() and int(p.name) == n)
    on_disk = dir_bytes(folder)
    per_place = bank_info(root)["bytes_per_place"]
    k = B.load(root).n_places
    return {"info": per_place, "on_disk_version": n, "on_disk_total": on_disk,
            "on_disk_per_place": on_disk / max(k, 1)}  # fmt: skip


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--run", type=Path, required=True, help="a finished run dir (bank/, queries.csv)"
    )
    ap.add_argument("--skip-retrain", action="store_true", help="part 1 only")
    ap.add_argument("--repeats", type=int, default=3, help="timings per trainer (median)")
    args = ap.parse_args(argv)
    run = args.run.absolute()
    part1 = place_recognition(run)
    keys = ["accuracy", "within_one", "own_place", "near", "mean_rank", "median_rank", "misses",
            "recall@10", "recall@100", "mean_normalized_rank"]  # fmt: skip
    print(f"{run}: {part1['n_places']} places, {part1['n_queries']} loop-closing queries")
    print(side_by_side(part1["rows"], keys))
    report = {k: part1[k] for k in ("n_places", "n_queries", "rows", "chosen", "query_extract_s",
                                    "grid_vs_cache_max_abs", "query_pose_modes")}  # fmt: skip
    print(
        f"query LCF grids extracted as placechange-query does in {part1['query_extract_s']} s; "
        f"max |grid - cached grid| = {part1['grid_vs_cache_max_abs']}"
    )
    for m, r in part1["query_pose_modes"].items():
        print(f"placechange-query pose={m} (query positions) vs the run's pose prior: {r}")
    report["bank_bytes"] = bank_bytes(run)
    print(f"bank bytes per place: {report['bank_bytes']}")
    if not args.skip_retrain:
        rt = retrain_timing(part1, args.repeats)
        report["retrain"] = rt
        report["machine"] = {"cpu_count": os.cpu_count(), "load_avg": os.getloadavg(),
                             "jax_devices": [str(d) for d in jax.devices()]}  # fmt: skip
        for what, r in rt["banks"].items():
            print(f"retrain {what}: {r['n_places']} places in one call {r['all_s']:.3f} s, one at "
                  f"a time {r['loop_s']:.3f} s ({r['ratio_loop_over_all']}x), allclose "
                  f"{r['allclose']} (max |diff| {r['max_abs_diff']:.2g}), equals saved bank "
                  f"{r['equals_saved_bank']}")  # fmt: skip
        print(
            f"retrain both banks: one call {rt['all_s']:.3f} s, one place at a time "
            f"{rt['loop_s']:.3f} s ({rt['ratio_loop_over_all']}x); load avg "
            f"{report['machine']['load_avg'][0]:.1f} on {os.cpu_count()} cores (shared)"
        )
    (run / "bank_report.json").write_text(json.dumps(report, indent=1, default=str))
    print(f"wrote {run / 'bank_report.json'}")
    return report


if __name__ == "__main__":
    main()
