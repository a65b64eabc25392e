"""Run: ``python -m experiments.tuning.top1_failures 100 101 [-- OVERRIDES]``.

What the default ranks first when it ranks a non-change first (issue 30's recall@1): for every
query of the given validation cities with a change, the top-ranked feature is a change, on a
known nuisance (the cities' trees) or static, and beside each group the medians of its keypoint
size, its distance to the image border, its plain memory distance, its normalised score, its
nuisance score and those scores' percentiles within the query; then the same for the first
true change of the queries whose top-1 is wrong. About 1 min per city warm. Never run on the
report cities.
"""

from __future__ import annotations

import argparse
import collections
import sys

import cv2
import numpy as np

from placechange_jax import pipeline as P
from placechange_jax import ranking
from placechange_jax.config import compose_config
from placechange_jax.evaluation import evaluate_queries, query_batch
from placechange_jax.predictors.memory import memory_scores
from placechange_jax.ranking import Head, Rule, Scorer
from placechange_jax.ranking.select import reference_places


def scored_city(city: int, extra: list[str]):
    """One validation city trained and its queries scored the pipeline's way: ``(cfg, inputs,
    banks, batch, scores)`` (the tuning scripts' common start)."""
    cfg, inputs, _, _, banks, b, scores = scored_city_stages(city, extra)
    return cfg, inputs, banks, b, scores


def scored_city_stages(city: int, extra: list[str]):
    """:func:`scored_city` with the features and places too: ``(cfg, inputs, features, places,
    banks, batch, scores)``."""
    cfg = compose_config([f"dataset.city_seed={city}", "experiment.figures=false", *extra])
    inputs, feats, places, banks = P.train_stages(cfg)
    family = P.make_family(cfg.classifier)
    place = reference_places(inputs.queries.refs, places.of_frame, places.table.n_places,
                             cfg.selection.name, cfg.selection.seed)  # fmt: skip
    b = query_batch(inputs.seq, feats.sift, inputs.queries, np.asarray(place),
                    cfg.classifier.scaling)  # fmt: skip
    preds = ranking.Predictors(cfg.classifier.scaling, family, banks.anomaly, banks.memory,
                               family, banks.nuisance)  # fmt: skip
    scores = ranking.score(Scorer.of(cfg.anomaly), preds, b.x, b.mask, b.place, kp=b.xy,
                           head=Head.of_config(cfg.head), ref=b.refs)  # fmt: skip
    return cfg, inputs, feats, places, banks, b, scores


def cities_and_overrides(ap: argparse.ArgumentParser) -> tuple[argparse.Namespace, list[str]]:
    """The tuning scripts' command line: ``CITIES [OPTIONS] [-- CONFIG OVERRIDES]`` (argparse
    alone would read the overrides as cities)."""
    ap.add_argument("cities", nargs="+", type=int)
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    return ap.parse_args(argv[:cut]), argv[cut + 1 :]


def border_px(inputs, b) -> np.ndarray:
    """(Q, F) each query feature's distance in pixels to its image's nearest edge (the batch's
    images share one size: the first query's)."""
    h, w = cv2.imread(str(inputs.seq.path(int(b.frames[0]))), cv2.IMREAD_GRAYSCALE).shape
    x, y = np.asarray(b.xy)[..., 0], np.asarray(b.xy)[..., 1]
    return np.minimum.reduce([x, y, w - x, h - y])


def _city(city: int, extra: list[str]) -> list[tuple[str, dict, dict]]:
    cfg, inputs, banks, b, scores = scored_city(city, extra)
    result = evaluate_queries(b, ranking.order(scores, Rule.of_config(cfg.nuisance), b.mask))
    final = np.where(b.mask, np.asarray(result["score"]), -np.inf)
    plain = np.asarray(memory_scores(banks.memory, b.x, b.mask, b.place))
    normalised = np.asarray(scores.anomaly)
    nuisance = np.zeros_like(plain) if scores.nuisance is None else np.asarray(scores.nuisance)
    border = border_px(inputs, b)
    arrays = {"plain d": plain, "normalised": normalised, "nuisance": nuisance}
    rows = []
    for i in range(len(b.frames)):
        inside = b.inside[i] & b.mask[i]
        if not inside.any():
            continue
        top = int(np.argmax(final[i]))
        first = int(np.argmax(np.where(inside, final[i], -np.inf)))
        on = b.on_nuisance is not None and bool(b.on_nuisance[i, top])
        kind = "change" if inside[top] else ("nuisance" if on else "static")
        rows.append((kind, _props(b, arrays, border, i, top), _props(b, arrays, border, i, first)))
    return rows


def _props(b, arrays: dict, border: np.ndarray, i: int, j: int) -> dict:
    """Feature ``j`` of query ``i``: its size, its distance to the border (``border_px``), each
    score and the share of the query's features below it."""
    m = b.mask[i]
    out = {"size px": float(b.sizes[i, j]), "border px": float(border[i, j])}
    for name, a in arrays.items():
        out[name] = float(a[i, j])
        out[f"{name} pct"] = float((a[i][m] < a[i, j]).mean())
    return out


def main() -> None:
    args, extra = cities_and_overrides(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    rows = [r for c in args.cities for r in _city(c, extra)]
    print("top-1:", dict(collections.Counter(r[0] for r in rows)), "of", len(rows), "queries")

    def medians(ps: list[dict]) -> str:
        return ", ".join(f"{k} {np.median([p[k] for p in ps]):.3g}" for k in ps[0])

    for kind in ("change", "static", "nuisance"):
        group = [r[1] for r in rows if r[0] == kind]
        if group:
            print(f"  top-1 {kind:8s} ({len(group):3d}): {medians(group)}")
    wrong = [r[2] for r in rows if r[0] != "change"]
    if wrong:
        print(f"  first true change where the top-1 is wrong ({len(wrong)}): {medians(wrong)}")


if __name__ == "__main__":
    main()
