"""The place memory of issue 23 against the SVM, each option on the same queries, city by city.

    python -m experiments.memory_study --cities 100,101,102,103,104 --out /tmp/mem_val
    python -m experiments.memory_study --cities 0,1,2,3,4 --out /tmp/mem_test
    python -m experiments.memory_study --cities 0 --out /tmp/mem_tsu_val -- dataset=pcd \\
        dataset.root=PATH dataset.pairs=0:50
    placechange-report /tmp/mem_val --ref 'anomaly=memory nuisance=off' [--metric ap]

One pass per city through the pipeline's own stage functions (``pipeline.load_inputs`` …
``run_queries``' scorers and ``evaluation.evaluate_queries``), so a variant that only changes the
query stage (the change scorer's k and scope, the nuisance rule, Tn, the decision rule's cap)
reuses the city's features, places and banks instead of retraining them as a Hydra multirun
would. Each variant is written as a run directory ``OUT/<variant>/<city>/`` holding
``summary.json``, ``queries.csv`` and ``.hydra/overrides.yaml`` (its overrides against the
project's defaults), which ``placechange-report`` pairs like any Hydra run. About 3-5 min per
default city on 2 cores with warm features (the memory's k-NN search is most of it).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import numpy as np
from omegaconf import OmegaConf

from placechange_jax import pipeline as P
from placechange_jax import ranking
from placechange_jax.config import Config, compose_config, register_configs
from placechange_jax.evaluation import evaluate_queries, query_batch
from placechange_jax.outputs.writers import write_queries_csv
from placechange_jax.ranking import Head, Rule, Scorer
from placechange_jax.ranking.select import reference_places
from placechange_jax.runtime.files import write_json

# The memory's options (one anomaly-score computation each) and, for each, the nuisance rules
# evaluated on it: (overrides naming the scorer, [nuisance overrides ...]).
RULES = {
    "off": ["nuisance=off"],
    "default": [],  # the soft rule at nuisance.weight=0.5
    "soft0.25": ["nuisance.weight=0.25"],
    "soft1": ["nuisance.weight=1.0"],
    "decision": ["nuisance.drop=decision"],  # capped at nuisance.max_drop=0.7
    "cap0.3": ["nuisance.drop=decision", "nuisance.max_drop=0.3"],
    "cap0.5": ["nuisance.drop=decision", "nuisance.max_drop=0.5"],
    "tn10": ["nuisance.drop=percent", "nuisance.tn=10"],
    "tn30": ["nuisance.drop=percent", "nuisance.tn=30"],
    "tn50": ["nuisance.drop=percent", "nuisance.tn=50"],
    "absent3": ["head.absent_weight=3"],  # the tenth pass (below)
    "soft0.75": ["nuisance.weight=0.75", "head.absent_weight=1"],
}
# The heads: each row also runs as ``off_<row>``, the nuisance stage off (a real walk's).
HEADS = {
    # the rows below are the rankings they measured when written: no blend past the head, no
    # absence in the head, a head of 10
    "nohead": ["head.size=0", "head.rest_weight=0"],  # the rule's own order (ranking/head.py)
    # the fifth pass's candidate head: 20 survivors by the others' mean (docs/results.md)
    "neighbours20": [
        "head.size=20",
        "head.form=neighbours",
        "head.rest_weight=0",
        "head.absent_weight=0",
    ],
    # the default before the blend past the head (the seventh pass, docs/results.md)
    "norest": ["head.size=10", "head.rest_weight=0", "head.absent_weight=0"],
    # the default before the ninth pass (docs/results.md): a head of 10, no absence in it
    "noabsent": ["head.size=10", "head.absent_weight=0"],
    # the ninth pass's other candidates: the absence in a head of 10, a head of 20 without it
    "head10": ["head.size=10", "head.absent_weight=1"],
    "head20_noabsent": ["head.absent_weight=0"],
    # the tenth pass: the ninth pass's head (20, the absence at weight 1) against the top 10's
    # share on known nuisances (issue 30: at least halve issue 23's): a shorter head, the
    # absence lighter or heavier (the default now 1.5), the soft rule heavier (above)
    "absent1": ["head.absent_weight=1"],
    "head15": ["head.size=15", "head.absent_weight=1"],
    "absent0.5": ["head.absent_weight=0.5"],
    "absent1.5": ["head.absent_weight=1.5"],
    "absent2": ["head.absent_weight=2"],
    # the eleventh pass (docs/results.md): the absence's weight between 1.5 and 2, its Gaussian
    # narrower or wider (the nuisance score in the head, head.nuisance_weight, lived in ce64d29)
    "absent1.75": ["head.absent_weight=1.75"],
    **{f"asig{s}": [f"head.absent_sigma={s}"] for s in (16, 24, 48, 64)},
    # the support's Gaussian: a compact object's support against a wide stand of foliage's
    **{f"hsig{s}": [f"head.sigma={s}"] for s in (16, 24, 48)},
    # the thirteenth pass: a longer head for the queries that take the absence
    **{f"asize{n}": [f"head.absent_size={n}"] for n in (30, 40, 50)},
}
RULES |= {name: rule for head, rule in HEADS.items()
          for name, rule in ((head, rule), (f"off_{head}", ["nuisance=off", *rule]))}  # fmt: skip
SCORERS = {  # in the order they run: the cheapest and most telling first
    "memory": (["anomaly=memory"], list(RULES)),
    "svm": (["anomaly=other_places"], ["off", "default", "decision"]),
    "fused": (["anomaly=fused"], ["off", "default", "decision"]),
    "memory_k3": (["anomaly=memory", "anomaly.k=3"], ["off", "default", "decision"]),
    "memory_c10": (
        ["anomaly=memory", "anomaly.coreset=0.1"],
        ["off", "default", "decision"],
    ),
    "memory_nb": (
        ["anomaly=memory", "anomaly.scope=neighbours"],
        ["off", "default", "decision"],
    ),
    "memory_c25": (
        ["anomaly=memory", "anomaly.coreset=0.25"],
        ["off", "default", "decision"],
    ),
    "memory_learned": (
        ["anomaly=memory", "anomaly.projection=learned"],
        ["off", "default", "decision"],
    ),
    # issue 30: novelty against the novelty the place shows of itself (anomaly.normalise;
    # docs/notes/self-novelty.md: gap 1, k 1 chosen on city 100; alpha < 1 keeps some of d's scale)
    **{
        f"memory_{n}{tag}": (
            ["anomaly=memory", f"anomaly.normalise={n}", *extra],
            [
                "off",
                "default",
                "soft0.25",
                *(name for head in HEADS for name in (head, f"off_{head}")),
                "absent3",
                "soft0.75",
                "soft1",
            ],  # fmt: skip
        )
        for n, tag, extra in (
            ("ratio", "", []),
            ("ratio", "_a75", ["anomaly.alpha=0.75"]),
            ("ratio", "_a50", ["anomaly.alpha=0.5"]),
            ("diff", "", []),
            ("lof", "", []),
            ("ratio", "_g2", ["anomaly.gap=2"]),
            ("local", "", ["anomaly.sigma=32"]),  # notes/self-novelty.md: where it stands, alone
            ("local", "_a50", ["anomaly.sigma=32", "anomaly.alpha=0.5"]),
            ("local", "_s64_a50", ["anomaly.sigma=64", "anomaly.alpha=0.5"]),
            ("local", "_s96_a50", ["anomaly.sigma=96", "anomaly.alpha=0.5"]),
            # the self-novelty measured on a sample of each place's rows (issue 30's cost)
            *(
                (
                    "local",
                    f"_s64_a50_r{n}",
                    ["anomaly.sigma=64", "anomaly.alpha=0.5", f"anomaly.novelty_rows={n}"],
                )
                for n in (1024, 2048)
            ),
            # the eleventh pass: the default's scorer with more of the local normalisation
            *(
                (
                    "local",
                    f"_s64_a{tag}_r1024",
                    ["anomaly.sigma=64", f"anomaly.alpha={a}", "anomaly.novelty_rows=1024"],
                )
                for a, tag in ((0.625, "62"), (0.75, "75"))
            ),
            # the default's scorer with the places before and after the query's in its memory
            (
                "local",
                "_s64_a50_r1024_nb",
                [
                    "anomaly.sigma=64",
                    "anomaly.alpha=0.5",
                    "anomaly.novelty_rows=1024",
                    "anomaly.scope=neighbours",
                ],
            ),
            ("both", "", ["anomaly.sigma=32"]),  # as a descriptor and where it stands
            ("both", "_s64", ["anomaly.sigma=64"]),
        )  # fmt: skip
    },
    # issue 30 §2: seen here, not only seen (docs/notes/geometry-memory.md: a blend with the plain
    # distance, w 0.1-0.25, on city 100)
    **{
        f"memory_geo_w{int(w * 100)}": (
            ["anomaly=memory", "anomaly.geometry=homography", f"anomaly.geometry_weight={w}"],
            ["off", "default"],
        )
        for w in (0.1, 0.25, 0.5, 1.0)
    },
}
PAPER_BASELINE = ["experiment=paper", "row=baseline"]  # Table A's baseline (its own banks)


def _write(out: Path, overrides: list[str], cfg: Config, inputs, stage_batch, result) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / ".hydra").mkdir(exist_ok=True)
    (out / ".hydra" / "overrides.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(overrides)))
    summary = {
        "dataset": {"name": cfg.dataset.name, "sequence": inputs.seq.name,
                    "city_seed": cfg.dataset.city_seed if cfg.dataset.name == "synthetic" else None},
        "settings": {"seed": cfg.seed, "anomaly": dataclasses.asdict(cfg.anomaly),
                     "nuisance": dataclasses.asdict(cfg.nuisance)},
        **result["metrics"],
    }  # fmt: skip
    write_json(out / "summary.json", summary)
    write_queries_csv(out / "queries.csv", inputs.seq.images, stage_batch, result)


def _banks(cfg: Config, inputs, feats, places, key, nuisance=True):
    family = P.make_family(cfg.classifier)
    nb = None
    if nuisance and P.uses_nuisance(cfg):
        nfam = P.make_family(cfg.classifier, cfg.nuisance.family)
        nb = P.train_nuisance_bank(cfg, nfam, inputs, feats, places, jax.random.fold_in(key, 1))
    return family, nb


def study_city(city: int, extra: list[str], out: Path, only: set[str] | None) -> None:
    base = [f"dataset.city_seed={city}", *extra]
    cfg = compose_config(base)
    # A real walk's dataset turns the nuisance stage off by default: every rule but "off" then
    # names it (nuisance=on), so the rows say what ran and the stage is still measured.
    on = [] if cfg.nuisance.enabled else ["nuisance=on"]
    key = jax.random.key(cfg.seed)
    inputs = P.load_inputs(cfg)
    feats = P.extract_features(cfg, inputs)
    places = P.discover_places(cfg, inputs, feats)
    family, nb = _banks(compose_config([*base, *on]), inputs, feats, places, key)
    place = reference_places(inputs.queries.refs, places.of_frame, places.table.n_places,
                             cfg.selection.name, cfg.selection.seed)  # fmt: skip
    batch = query_batch(inputs.seq, feats.sift, inputs.queries, np.asarray(place),
                        cfg.classifier.scaling)  # fmt: skip
    scaling, nfam = cfg.classifier.scaling, P.make_family(cfg.classifier, cfg.nuisance.family)
    nuisance = ranking.score(
        Scorer("svm"), ranking.Predictors(scaling, nfam, nb), batch.x, batch.mask, batch.place
    ).anomaly  # the nuisance bank's own scores
    svm, memories, scores = None, {}, {}
    tag = f"{inputs.seq.name}-{city}"
    for name, (scorer_over, rules) in SCORERS.items():
        if only and name not in only:
            continue
        scfg = compose_config([*base, *scorer_over])
        scorer, a = Scorer.of(scfg.anomaly), scfg.anomaly
        if scorer.uses_predictor and svm is None:
            svm = P.train_anomaly_bank(
                scfg, family, inputs, feats, places, jax.random.fold_in(key, 2)
            )
        normalised = a.normalise != "none"  # a memory with its rows' self-novelty
        built = (a.coreset, a.projection, a.gap if normalised else None,
                 a.k if normalised else None,
                 P.memory_keypoints(scfg),  # rows' keypoints
                 P.novelty_sample(a))  # fmt: skip
        if scorer.uses_memory and built not in memories:
            memories[built] = P.build_place_memory(scfg, inputs, feats, places)
        skey = (scorer, built)
        if skey not in scores:  # one scoring per scorer and memory; every rule re-orders it
            predictors = ranking.Predictors(scaling, family, svm, memories.get(built))
            # the head's absence at the scorer's own head settings (the rules re-order with it)
            scores[skey] = ranking.score(scorer, predictors, batch.x, batch.mask, batch.place,
                                         kp=batch.xy, head=Head.of_config(scfg.head),
                                         ref=batch.refs)  # fmt: skip
        for rule_name in rules:
            rule = RULES[rule_name]  # a rule that turns the stage off needs no nuisance=on
            overrides = [*scorer_over, *([] if "nuisance=off" in rule else on), *rule]
            rcfg = compose_config([*base, *overrides])
            with_nuisance = scores[skey]._replace(
                nuisance=nuisance if rcfg.nuisance.enabled else None
            )
            h, scored = Head.of_config(rcfg.head), Head.of_config(scfg.head)
            spread = (h.absent_sigma, h.absent_gate)
            if h.reads_absence and not (
                scored.reads_absence and spread == (scored.absent_sigma, scored.absent_gate)
            ):  # a rule that reads, spreads or gates the absence otherwise: its own maps
                if (skey, spread) not in scores:
                    scores[skey, spread] = ranking.head_absence(
                        h, memories.get(built), batch.x, batch.mask, batch.xy, batch.place,
                        batch.refs, scaling)  # fmt: skip
                with_nuisance = with_nuisance._replace(absent=scores[skey, spread])
            ranked = ranking.order(with_nuisance, Rule.of_config(rcfg.nuisance), batch.mask, h,
                                   batch.xy)  # fmt: skip
            result = evaluate_queries(batch, ranked)
            label = "_".join([name, rule_name])
            _write(out / label / tag, [*overrides, *base], rcfg, inputs, batch, result)
            m = result["metrics"]
            print(f"{tag} {label:24s} rank {m['mean_rank']:7.1f} AP {m.get('mean_ap') or 0:.3f} "
                  f"AUROC {m.get('mean_auroc') or 0:.3f} r@1 {m['recall@1']:.2f} "
                  f"kept {m['mean_survivor_share']:.2f}", flush=True)  # fmt: skip
    if not only or "paper_baseline" in only:  # the paper's Table A baseline: its own SVM bank
        pcfg = compose_config([*base, *PAPER_BASELINE])
        pinputs = P.Inputs(inputs.seq, None, inputs.queries, inputs.map_frames)
        pplaces = P.discover_places(pcfg, pinputs, feats)
        pfam = P.make_family(pcfg.classifier)
        pbank = P.train_anomaly_bank(
            pcfg, pfam, pinputs, feats, pplaces, jax.random.fold_in(key, 2)
        )
        pplace = reference_places(inputs.queries.refs, pplaces.of_frame,
                                  pplaces.table.n_places, pcfg.selection.name,
                                  pcfg.selection.seed)  # fmt: skip
        pbatch = query_batch(inputs.seq, feats.sift, inputs.queries, np.asarray(pplace),
                             pcfg.classifier.scaling)  # fmt: skip
        ranked = ranking.rank(Scorer("svm"), Rule.of_config(pcfg.nuisance)._replace(tn=0.0),
                              ranking.Predictors(pcfg.classifier.scaling, pfam, pbank),
                              pbatch.x, pbatch.mask, pbatch.place, head=Head.of_config(pcfg.head),
                              kp=pbatch.xy)  # fmt: skip
        result = evaluate_queries(pbatch, ranked)
        _write(out / "paper_baseline" / tag, [*PAPER_BASELINE, *base], pcfg, inputs, pbatch, result)
        m = result["metrics"]
        print(f"{tag} {'paper_baseline':24s} rank {m['mean_rank']:7.1f} AP "
              f"{m.get('mean_ap') or 0:.3f} AUROC {m.get('mean_auroc') or 0:.3f}", flush=True)  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cities", default="100,101,102,103,104")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", default=None, help="scorers to run (comma-separated names)")
    ap.add_argument("extra", nargs="*", help="overrides for every run (after --)")
    args = ap.parse_args(argv)
    register_configs()
    only = set(args.only.split(",")) if args.only else None
    for city in (int(c) for c in args.cities.split(",")):
        study_city(city, args.extra, args.out, only)


if __name__ == "__main__":
    main()
