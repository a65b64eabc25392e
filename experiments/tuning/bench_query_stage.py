"""Run: ``python -m experiments.tuning.bench_query_stage [--rounds 3] [--base OLD/ops/memory.py]
[--base-tree OLD] [OVERRIDES]``.

Where the default city's query stage spends its time (issue 31), about 3-5 minutes warm: the
training stages run once (``pipeline.train_stages``), then ``--rounds`` rounds each time the
stage's pieces as ``pipeline.run_queries`` calls them (the query batch, the place memory's k-NN
kernel on the batch ``predictors.memory.memory_scores`` builds, the nuisance scores, the
ordering with and without the head's re-ordering, the metrics) and the whole stage. With a
normalised memory it also times what issue 30 adds: the rows' self-novelty at bank build
(``anomaly.novelty_rows``; ``--full-novelty`` every row too) and the local map ``u(p)`` at query
time, and the head's absence (what a query no longer shows of its reference frame), with the
rows' neighbour distances the bank stores for it and without them (as an older bank). Printed
beside them: the batch's shapes (padded and valid), the matmul floor of the valid
(feature, memory row) pairs and of the padded shape, at the float32 matmul rate measured in the
same round, and the load average (the CPU is shared).
``--base`` also times another version's ``knn_distances`` (a path to its ``ops/memory.py``) on
the same batch, interleaved with ours, and checks both give the same bits. ``--base-tree`` (an
older checkout's root, e.g. ``git worktree add OLD 65e6d77``) does the same for its head's
absence (``ranking/absent.py``), its blend past the head (``ranking/head.py``) and, where the
queries have change masks, its pixel F1 (``evaluation/metrics.py``), printing the largest
difference from ours.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time

import numpy as np


def _load_base(path: str, package: str = "placechange_jax.ops"):
    """Another version's module at ``path``, as a module of ``package`` (its relative and
    absolute imports from this tree)."""
    name = f"{package}._base_{os.path.splitext(os.path.basename(path))[0]}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = package
    spec.loader.exec_module(mod)
    return mod


def _largest_difference(a, b) -> str:
    """``same bits`` or the largest absolute difference of two arrays (NaN where both are)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if np.array_equal(a, b, equal_nan=True):
        return "same bits"
    return f"largest difference {np.nanmax(np.abs(a - b)):.1e}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--base", default=None, help="another ops/memory.py to time beside ours")
    ap.add_argument("--base-tree", default=None,
                    help="an older checkout whose absence, blend and pixel F1 to time beside ours")  # fmt: skip
    ap.add_argument(
        "--full-novelty",
        action="store_true",
        help="also time the self-novelty of every row (anomaly.novelty_rows=null)",
    )
    ap.add_argument("overrides", nargs="*", default=[])
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp

    from experiments.benchutil import matmul_gflops
    from placechange_jax import pipeline as P
    from placechange_jax import ranking
    from placechange_jax.config import compose_config
    from placechange_jax.evaluation import evaluate_queries, metrics, query_batch
    from placechange_jax.predictors import memory as M
    from placechange_jax.ranking import Head, Rule, Scorer
    from placechange_jax.ranking import absent as A
    from placechange_jax.ranking import head as H
    from placechange_jax.ranking.absent import absence, neighbour_distances
    from placechange_jax.ranking.score import score_queries
    from placechange_jax.ranking.select import reference_places
    from placechange_jax.runtime.shard import use_sharding

    cfg = compose_config(["experiment.figures=false", *args.overrides])
    inputs, feats, places, banks = P.train_stages(cfg)
    family = P.make_family(cfg.classifier)
    base = _load_base(args.base).knn_distances if args.base else None
    old = {}  # module name -> the base tree's version of it
    if args.base_tree:
        tree = os.path.join(args.base_tree, "placechange_jax")
        old = {n: _load_base(os.path.join(tree, *n.split(".")) + ".py", "placechange_jax." + n.split(".")[0])
               for n in ("ranking.absent", "ranking.head", "evaluation.metrics")}  # fmt: skip
    shard = use_sharding(cfg.compute.shard)
    a, m_chunk = cfg.anomaly, 1024  # memory_scores' default chunk

    def one_round(r: int) -> None:
        load0, gflops, t = os.getloadavg()[0], matmul_gflops(), {}

        def tick(name, fn):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn())
            t[name] = time.perf_counter() - t0
            return out

        place = reference_places(inputs.queries.refs, places.of_frame, places.table.n_places,
                                 cfg.selection.name, cfg.selection.seed)  # fmt: skip
        batch = tick("query_batch", lambda: query_batch(
            inputs.seq, feats.sift, inputs.queries, np.asarray(place), cfg.classifier.scaling))  # fmt: skip
        mem = banks.memory
        groups = M._query_places(np.asarray(batch.place, np.int64), mem.n_places, a.scope, None)
        needed = np.unique(np.concatenate(groups))
        local = mem.take(needed)
        rows = M.scale_descriptors(local.rows, cfg.classifier.scaling)
        idx, valid = M._rows_of_queries(local, needed, groups, m_chunk)
        kargs = tuple(map(jnp.asarray, (batch.x, batch.mask, rows, idx, valid)))
        kernels = {"knn_distances": M.knn_distances}
        if base is not None:
            kernels["knn_distances (base)"] = base
        names = list(kernels) if r % 2 == 0 else list(kernels)[::-1]
        got = {
            n: tick(n, lambda n=n: kernels[n](*kargs, k=int(a.k), m_chunk=m_chunk)) for n in names
        }
        if a.normalise != "none":  # issue 30's cost: what the bank build and the query add
            sift, sample = feats.sift, P.novelty_sample(a)
            for label, n in [(f"self-novelty ({sample or 'all'} rows/place)", sample),
                             *([("self-novelty (all rows)", None)] if args.full_novelty and sample else [])]:  # fmt: skip
                tick(label, lambda n=n: M.full_self_novelty(
                    sift.descriptors, sift.offsets, places.of_frame, places.table.n_places,
                    scaling=cfg.classifier.scaling, gap=a.gap, k=a.k, sample=n, seed=a.seed))  # fmt: skip
        if a.normalise in ("local", "both"):
            tick("local map u(p)", lambda: M._local_novelty(
                local, batch.xy, batch.mask, idx, valid, a.sigma, a.normalise))  # fmt: skip
        preds = ranking.Predictors(cfg.classifier.scaling, family, banks.anomaly, banks.memory,
                                   family, banks.nuisance)  # fmt: skip
        head = Head.of_config(cfg.head)
        if head.reads_absence:  # the ninth pass's cost: what the head's absence adds
            tick("the rows' neighbour distances (bank build, once per map)", lambda:
                 neighbour_distances(banks.memory, cfg.classifier.scaling))  # fmt: skip
            measuring = banks.memory._replace(near=None, near_frames=0)
            for label, m in [("the head's absence, the bank's stored distances", banks.memory),
                             ("the head's absence, measuring them (an older bank)", measuring)]:  # fmt: skip
                tick(label, lambda m=m: absence(
                    m, batch.x, batch.mask, batch.xy, batch.place, batch.refs,
                    scaling=cfg.classifier.scaling, sigma=head.absent_sigma,
                    gate=head.absent_gate).z)  # fmt: skip
        if old:  # the base tree's pieces beside ours, interleaved (order flips every round)
            kw = {"scaling": cfg.classifier.scaling, "sigma": head.absent_sigma,
                  "gate": head.absent_gate}  # fmt: skip
            an = np.asarray(M.memory_scores(banks.memory, batch.x, batch.mask, batch.place,
                                            scaling=cfg.classifier.scaling))  # fmt: skip
            calls = {  # label -> (the piece's call on a module, ours, the base tree's)
                "the head's absence": (lambda mod: mod.absence(
                    banks.memory, batch.x, batch.mask, batch.xy, batch.place, batch.refs, **kw).z,
                    A, old["ranking.absent"]),
                "the blend past the head": (lambda mod: mod.rest_scores(
                    head, an, batch.mask, batch.xy), H, old["ranking.head"]),
            }  # fmt: skip
            masked = [i for i, m in enumerate(batch.gt_masks) if m is not None]
            if masked:
                maps = [metrics.change_map(batch.xy[i], batch.sizes[i], an[i], batch.mask[i],
                                           batch.gt_masks[i].shape) for i in masked]  # fmt: skip
                gts = [batch.gt_masks[i] for i in masked]
                calls["the pixel F1"] = (lambda mod: mod.pixel_f1(maps, gts)["query_f1"], metrics,
                                         old["evaluation.metrics"])  # fmt: skip
            for label, (call, ours, theirs) in calls.items():
                sides = [(label, ours), (label + " (base tree)", theirs)]
                out = [tick(n, lambda call=call, mod=mod: call(mod))
                       for n, mod in (sides if r % 2 == 0 else sides[::-1])]  # fmt: skip
                print(f"  {label}: the base tree's against ours, {_largest_difference(*out)}")
        scores = tick("ranking.score (memory + nuisance + the head's absence)", lambda: ranking.score(
            Scorer.of(a), preds, batch.x, batch.mask, batch.place, kp=batch.xy, shard=shard,
            head=head, ref=batch.refs))  # fmt: skip
        if banks.nuisance is not None:
            tick("  nuisance scores", lambda: score_queries(
                family, banks.nuisance, batch.x, batch.place, shard=shard))  # fmt: skip
        rule, head = Rule.of_config(cfg.nuisance), Head.of_config(cfg.head)
        tick("order (head off)", lambda: ranking.order(scores, rule, batch.mask))
        tick(f"order (head {head.size})", lambda: ranking.order(scores, rule, batch.mask, head,
                                                                batch.xy))  # fmt: skip
        tick("order + metrics", lambda: evaluate_queries(
            batch, ranking.order(scores, rule, batch.mask, head, batch.xy)))  # fmt: skip
        tick("run_queries (the stage)", lambda: P.run_queries(
            cfg, family, inputs, feats, places, banks))  # fmt: skip
        fv, mv = np.asarray(batch.mask).sum(1), np.asarray(valid).sum(1)
        q, f, d = np.asarray(batch.x).shape
        floor = 2.0 * float((fv * mv).sum()) * d / (gflops * 1e9)
        padded = 2.0 * q * f * idx.shape[1] * d / (gflops * 1e9)
        same = (
            ""
            if base is None
            else f"; base bit-identical {bool(np.array_equal(*map(np.asarray, got.values())))}"
        )
        print(f"round {r}: load {load0:.1f} -> {os.getloadavg()[0]:.1f}, matmul {gflops:.1f} GFLOP/s; "
              f"Q={q} F {f} (valid mean {fv.mean():.0f}) M {idx.shape[1]} (valid mean {mv.mean():.0f}); "
              f"floor: valid pairs {floor:.2f} s, padded shape {padded:.2f} s{same}", flush=True)  # fmt: skip
        for name, sec in t.items():
            print(f"  {name:36s} {sec:8.3f} s  ({sec / floor:.2f}x the valid floor)", flush=True)

    for r in range(args.rounds):
        one_round(r)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
