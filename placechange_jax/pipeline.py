"""``run(cfg)``: the change-detection pipeline composed from its stages (docs/design.md §2).

dataset -> loop-closing queries -> features (cached) -> places (UPD) -> nuisance bank ->
anomaly bank -> query stage (place selection, nuisance filter, anomaly ranking) -> reports.

Each stage is a plain function over arrays; this module only wires them, times them and writes
the run directory (``summary.json``, ``queries.csv``, ``bank/``, figures). What each setting
recomputes: ``dataset.*``/``features.*`` -> everything (features are cached by extractor config,
so a rerun only reloads them); ``upd.*`` -> places and both banks; ``nuisance.tn`` -> the query
stage only (``experiment.tn_sweep`` evaluates several Tn on one pair of banks); ``selection.*``
-> the query stage only; ``anomaly.*``/``classifier.*`` -> the banks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import resource
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from rich.console import Console

from placechange_jax import bank as bank_dir
from placechange_jax import ranking
from placechange_jax.bank import ClassifierBank
from placechange_jax.config import ClassifierConfig, Config, ConfigError, resolve_paths, validate
from placechange_jax.data import experience_seed, load_dataset
from placechange_jax.data.queries import Queries, select_queries
from placechange_jax.data.sequence import Sequence
from placechange_jax.errors import PipelineError
from placechange_jax.evaluation import QueryBatch, evaluate_queries, query_batch
from placechange_jax.features import (
    LCFGrid,
    SiftFeatures,
    extract_lcf,
    extract_sift,
    n_workers,
)
from placechange_jax.features.store import cache_key, read_cached
from placechange_jax.names import PLACED
from placechange_jax.outputs.provenance import provenance
from placechange_jax.outputs.writers import print_summary, write_queries_csv
from placechange_jax.places import PlaceTable, make_places
from placechange_jax.predictors import sets as S
from placechange_jax.predictors.families import ClassifierFamily, family_from
from placechange_jax.predictors.memory import (
    PlaceMemory,
    build_memory,
    full_self_novelty,
    with_self_novelty,
)
from placechange_jax.predictors.projection import match_pairs, train_projection
from placechange_jax.predictors.train import (
    train_sets,
)
from placechange_jax.ranking import Head, Rule, Scorer, absent
from placechange_jax.ranking.rule import ignored_settings
from placechange_jax.ranking.select import reference_places
from placechange_jax.runtime.compile_cache import use_compile_cache
from placechange_jax.runtime.files import atomic_write, write_json
from placechange_jax.runtime.progress import track
from placechange_jax.runtime.shard import initialize_distributed, use_sharding

__all__ = [
    "PipelineError",
    "make_family",
    "run",
    "train_stages",
    "with_output_dir",
    "with_places",
]

console = Console(stderr=True)
log = logging.getLogger("placechange")


def with_output_dir(cfg: Config, output_dir: str | Path) -> Config:
    return dataclasses.replace(cfg, output_dir=str(output_dir))


def _peak_rss_mib() -> dict[str, float]:
    """High-water resident set so far (MiB): this process, and its largest finished child."""
    unit = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, KiB elsewhere
    return {
        who: round(resource.getrusage(res).ru_maxrss * unit / 2**20, 1)
        for who, res in (("self", resource.RUSAGE_SELF), ("children", resource.RUSAGE_CHILDREN))
    }


class _Timer:
    """Wall seconds per stage, and the peak RSS reached by the end of each stage.

    The peak is a high-water mark (it never falls), so a stage's own peak is its value when it
    rose over the stage before; ``children`` covers extraction workers and generator processes.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.peak_rss_mib: dict[str, dict[str, float]] = {}

    @contextlib.contextmanager
    def __call__(self, stage: str):
        console.log(f"[bold]{stage}[/bold] …")
        t0 = time.perf_counter()
        yield
        self.seconds[stage] = round(time.perf_counter() - t0, 3)
        self.peak_rss_mib[stage] = _peak_rss_mib()
        console.log(f"[bold]{stage}[/bold] done in {self.seconds[stage]:.1f} s")


def make_family(cfg: ClassifierConfig, family: str | None = None) -> ClassifierFamily:
    """The classifier family ``cfg`` names (or ``family``, e.g. ``nuisance.family``)."""
    name = family or cfg.family
    try:
        return family_from(name, loss=cfg.loss, hidden=cfg.hidden)
    except ValueError as err:
        raise ConfigError(f"classifier.{err}") from err


def novelty_sample(a) -> int | None:
    """Rows per place whose self-novelty is measured: ``anomaly.novelty_rows`` under
    ``normalise=local`` (a map over the image needs a sample of positions); every row for the
    forms that read the nearest rows' own novelty (ratio, diff, lof, both)."""
    return a.novelty_rows if a.normalise == "local" else None


def cached_self_novelty(
    seq: Sequence, sift: SiftFeatures, places: Places, cfg: Config
) -> tuple[np.ndarray, np.ndarray]:
    """Every map row's self-novelty and reach (:func:`~placechange_jax.predictors.memory.
    full_self_novelty`), cached beside the features: a function of the SIFT arrays, the places,
    the scaling, ``anomaly.gap`` and ``anomaly.k`` alone, so a sweep over the nuisance rule,
    ``anomaly.sigma`` / ``alpha`` / ``normalise`` or the coreset measures it once."""
    a = cfg.anomaly
    sample = novelty_sample(a)
    spec = {"sift": dataclasses.asdict(cfg.features.sift), "scaling": cfg.classifier.scaling,
            "gap": a.gap, "k": a.k, "places": _places_key(places)}  # fmt: skip
    if sample is not None:  # every row's entry keeps its key from before samples existed
        spec |= {"sample": sample, "seed": a.seed, "reach": "nan where sampled"}
    name = f"novelty-{cache_key(seq, 'self_novelty', spec, sift.extractor)}.npz"
    path = Path(cfg.paths.cache_dir) / name
    n_rows = int(sum(len(r) for r in S.rows_by_place(np.asarray(sift.offsets), places.of_frame,
                                                     places.table.n_places)))  # fmt: skip

    def read(path):
        with np.load(path) as z:
            return z["novelty"], z["reach"]

    out = read_cached(path, read)
    if out is not None and all(v.shape == (n_rows,) and v.dtype == np.float32 for v in out):
        return out
    out = full_self_novelty(sift.descriptors, sift.offsets, places.of_frame, places.table.n_places,
                            scaling=cfg.classifier.scaling, gap=a.gap, k=a.k,
                            max_bytes=cfg.compute.max_bytes, sample=sample, seed=a.seed)  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: np.savez(f, novelty=out[0], reach=out[1]))
    return out


def cached_neighbour_distances(
    seq: Sequence, sift: SiftFeatures, places: Places, memory: PlaceMemory, cfg: Config
) -> np.ndarray:
    """The memory rows' neighbour distances (:func:`~placechange_jax.ranking.absent.
    neighbour_distances`, what the head's absence subtracts), cached beside the features: a
    function of the SIFT arrays, the places, the scaling and the coreset alone, so a sweep over
    the head, the rule or the scorer's other settings measures them once."""
    spec = {"sift": dataclasses.asdict(cfg.features.sift), "scaling": cfg.classifier.scaling,
            "coreset": cfg.anomaly.coreset, "frames": absent.FRAMES,
            "places": _places_key(places)}  # fmt: skip
    path = (
        Path(cfg.paths.cache_dir)
        / f"near-{cache_key(seq, 'neighbour_distances', spec, sift.extractor)}.npy"
    )
    return _cached_array(
        path, lambda a: a.shape == (len(memory.rows),) and a.dtype == np.float32,
        lambda: absent.neighbour_distances(memory, cfg.classifier.scaling),
    )  # fmt: skip


def _places_key(places: Places) -> str:
    """A short hash of the map's cut into places (what the place-wise caches depend on)."""
    return hashlib.sha256(np.asarray(places.of_frame, np.int64).tobytes()).hexdigest()[:16]


def _cached_array(path: Path, ok, compute) -> np.ndarray:
    """The array cached at ``path`` beside the features where it is there and ``ok``; else
    ``compute()``, written whole (a reader never sees half a file) and returned."""
    a = read_cached(path, np.load)
    if a is not None and ok(a):
        return a
    a = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: np.save(f, a))
    return a


# ----------------------------------------------------------------------------- stages


def check_places(sift: SiftFeatures, place_of_frame: np.ndarray, table: PlaceTable) -> None:
    """Every place must own at least one SIFT feature: an empty place cannot be modelled."""
    per_place = np.bincount(
        place_of_frame[place_of_frame >= 0],
        weights=sift.counts()[place_of_frame >= 0],
        minlength=table.n_places,
    )
    empty = np.flatnonzero(per_place == 0)
    if len(empty):
        p = int(empty[0])
        raise PipelineError(
            f"{len(empty)} place(s) have no SIFT features, e.g. place {p} "
            f"(frames {int(table.first[p])}..{int(table.last[p])} of the map): "
            "check those images, lower features.sift.contrast_threshold, or use fewer places"
        )


PROJECTION_PAIRS = 100_000  # anomaly.projection=learned: match pairs sampled from the map


def cached_matches(
    seq: Sequence, sift: SiftFeatures, map_frames: np.ndarray, cfg: Config
) -> np.ndarray:
    """Non-nuisance rows of the map under ``nuisance.matcher`` -> (F,) bool.

    The mutual-NN links of successive map frames are cached beside the features: they depend
    only on the SIFT arrays, the map frames and the ratio test — not on the places or on
    ``nuisance.min_track`` — so every job of a sweep over UPD / Tn / selection / track length
    reuses one computation; the matched rows are derived from them in a moment.
    """
    n = cfg.nuisance
    return S.matched_from_links(cached_links(seq, sift, map_frames, cfg), n.matcher, n.min_track)


def cached_links(
    seq: Sequence, sift: SiftFeatures, map_frames: np.ndarray, cfg: Config
) -> np.ndarray:
    """(F,) row of each map row's match in the next map frame (-1: none), under the
    ``nuisance.matcher``'s ratio test; cached beside the features (:func:`cached_matches`)."""
    n = cfg.nuisance
    ratio = n.ratio if n.matcher == "ratio" else n.ratio_test
    spec = {"sift": dataclasses.asdict(cfg.features.sift), "ratio": ratio,
            "symmetric": n.matcher == "ratio",
            "map": hashlib.sha256(map_frames.tobytes()).hexdigest()[:16]}  # fmt: skip
    path = (
        Path(cfg.paths.cache_dir)
        / f"links-{cache_key(seq, 'match_links', spec, sift.extractor)}.npy"
    )
    return _cached_array(
        path, lambda a: a.shape == (sift.n_features,) and a.dtype.kind == "i",
        lambda: S.match_links(sift.descriptors, sift.offsets, map_frames, ratio=ratio,
                              symmetric=n.matcher == "ratio", max_bytes=cfg.compute.max_bytes),
    )  # fmt: skip


# ----------------------------------------------------------------------------- stages


class Inputs(NamedTuple):
    """The dataset stage's output."""

    seq: Sequence  # the map sequence (and its query frames)
    experience: Sequence | None  # the visual experience (another sequence); None if unused
    queries: Queries | None  # the loop-closing queries and their reference frames (None: not asked)
    map_frames: np.ndarray  # (M,) frames of ``seq`` that make the map


class Features(NamedTuple):
    """The features stage's output (arrays cached on disk by extractor config)."""

    sift: SiftFeatures  # SIFT of ``seq`` (CSR over frames)
    experience: SiftFeatures | None  # SIFT of the visual experience; None without nuisance stage
    lcf: LCFGrid | None  # LCF grids of ``seq``; None unless the appearance cue needs them


class Places(NamedTuple):
    """The places stage's output (UPD)."""

    table: PlaceTable  # the places of the map
    info: dict[str, Any]  # what UPD did (cue, threshold ...), recorded in the summary
    of_frame: np.ndarray  # (N,) place of every frame of ``seq``; -1 for frames not in the map


class Banks(NamedTuple):
    """What scores every place's query features: its predictors and its memory."""

    anomaly: ClassifierBank | None  # None under the memory scorer alone
    nuisance: ClassifierBank | None  # None when the nuisance stage is off
    memory: PlaceMemory | None = None  # anomaly.scorer=memory | fused


class QueryStage(NamedTuple):
    """The query stage's output: scores, the filter at the run's Tn, and the Tn sweep."""

    batch: QueryBatch
    anomaly: jax.Array  # (Q, F) anomaly scores of the query features
    nuisance: jax.Array | None  # (Q, F) nuisance scores; None without nuisance stage
    tn: float  # the Tn the run reports (0 when the nuisance stage is off)
    result: dict[str, Any]  # ``evaluate_queries`` at ``tn``
    sweep: dict[str, dict[str, Any]]  # metrics at every ``experiment.tn_sweep`` value
    # metrics at every ``experiment.max_drop_sweep`` value (the decision rule's cap)
    max_drop_sweep: dict[str, dict[str, Any]] = {}
    # metrics at every ``experiment.weight_sweep`` value (the soft rule's nuisance weight)
    weight_sweep: dict[str, dict[str, Any]] = {}
    # queries whose ``anomaly.geometry`` fit failed (the plain distance scored them); None: off
    geometry_fallbacks: int | None = None
    # queries whose head read what they no longer show of their reference frame; None: off
    absent_queries: int | None = None


def uses_nuisance(cfg: Config) -> bool:
    """Whether the run trains a nuisance bank: on, and a rule that uses it runs (decision, soft,
    or percent at some Tn > 0)."""
    n = cfg.nuisance
    return n.enabled and (n.drop != "percent" or n.tn > 0 or any(cfg.experiment.tn_sweep))


def uses_experience(cfg: Config) -> bool:
    """Whether the run reads the visual experience: the nuisance stage's positives come from it
    (``nuisance.positives=unmatched`` mines the place's own features instead)."""
    return uses_nuisance(cfg) and cfg.nuisance.positives != "unmatched"


def load_inputs(cfg: Config, *, queries: bool = True) -> Inputs:
    """Dataset stage: the sequence, its visual experience (where used), the loop-closing queries.

    ``queries=False``: none are selected (``Inputs.queries`` is None): a sequence that only adds
    places to a bank (``placechange-bank add``) need not revisit itself.
    """
    seq, experience = load_dataset(
        cfg.dataset, cfg.paths, workers=n_workers(cfg.features), experience=uses_experience(cfg)
    )
    d = cfg.dataset
    chosen = None
    if queries:
        chosen = select_queries(
            seq, min_travel_m=d.min_travel_m, max_ref_dist_m=d.max_ref_dist_m,
            n_queries=d.n_queries, seed=d.query_seed,
        )  # fmt: skip
    return Inputs(seq, experience, chosen, np.flatnonzero(seq.map_mask))


def extract_features(cfg: Config, inputs: Inputs) -> Features:
    """Features stage: SIFT of the map (and of the experience), LCF for the appearance cue."""
    cache = cfg.paths.cache_dir
    # Memory-mapped: the uint8 rows stay on disk and every later stage reads the rows it needs.
    sift = extract_sift(inputs.seq, cfg.features, cache, mmap_mode="r")
    experience = (
        extract_sift(inputs.experience, cfg.features, cache, mmap_mode="r")
        if inputs.experience is not None
        else None
    )
    lcf = extract_lcf(inputs.seq, cfg.features, cache) if cfg.upd.name == "appearance" else None
    empty = _frames_without_features(inputs.seq, sift)
    if empty["n"]:
        console.log(
            f"{empty['n']} of {len(inputs.seq)} frames have no SIFT features (kept, with none): "
            + ", ".join(empty["images"])
            + (" …" if empty["n"] > len(empty["images"]) else "")
        )
    return Features(sift, experience, lcf)


def _frames_without_features(seq: Sequence, sift: SiftFeatures, show: int = 10) -> dict[str, Any]:
    """Frames whose image gave no SIFT feature: kept in the map, counted in ``summary.json``."""
    frames = np.flatnonzero(np.diff(np.asarray(sift.offsets)) == 0)
    return {"n": int(len(frames)), "images": [str(seq.images[i]) for i in frames[:show]]}


def discover_places(cfg: Config, inputs: Inputs, feats: Features) -> Places:
    """Places stage (UPD) over the map frames; every place must own SIFT features."""
    map_frames = inputs.map_frames
    grid = None if feats.lcf is None else np.asarray(feats.lcf.grid)[map_frames]
    table, info = make_places(cfg.upd, len(map_frames), inputs.seq.xy[map_frames], grid)
    of_frame = np.full(len(inputs.seq), -1, np.int64)
    of_frame[map_frames] = table.place
    check_places(feats.sift, of_frame, table)
    return Places(table, info, of_frame)


def train_nuisance_bank(
    cfg: Config,
    family: ClassifierFamily,
    inputs: Inputs,
    feats: Features,
    places: Places,
    key: jax.Array,
) -> ClassifierBank:
    """Nuisance stage: matched map features (-1) against pseudo-nuisances (+1).

    The positives are ``nuisance.positives``: the farthest experience feature of each negative
    (the paper), a random experience sample, or the place's own unmatched features.
    """
    sift, n, sampling = feats.sift, cfg.nuisance, cfg.classifier.sampling
    matched = cached_matches(inputs.seq, sift, inputs.map_frames, cfg)
    experience = None
    if feats.experience is not None:
        rows = S.experience_rows(
            len(feats.experience.descriptors), n.max_experience, sampling=sampling, seed=cfg.seed
        )
        experience = feats.experience.descriptors[rows]
    nsets, npool = S.nuisance_sets(
        sift.descriptors, sift.offsets, places.of_frame, places.table.n_places, matched,
        experience, max_negatives=n.max_negatives, scaling=cfg.classifier.scaling,
        seed=cfg.seed, positives=n.positives, sampling=sampling,
    )  # fmt: skip
    shard = use_sharding(cfg.compute.shard)
    bank = train_sets(
        family, npool, nsets, cfg.classifier, key, "nuisance", shard, cfg.compute.max_bytes
    )
    map_rows = np.repeat(places.of_frame >= 0, sift.counts())  # (F,) bool: 1 byte per row
    bank.meta["matched_fraction"] = float(matched[map_rows].mean())
    return bank


def train_anomaly_bank(
    cfg: Config,
    family: ClassifierFamily,
    inputs: Inputs,
    feats: Features,
    places: Places,
    key: jax.Array,
) -> ClassifierBank:
    """Anomaly stage: each place's features (-1) against features mined outside it (+1)."""
    sift, seq, d, ccfg = feats.sift, inputs.seq, cfg.dataset, cfg.classifier
    asets, apool = S.anomaly_sets(
        sift.descriptors, sift.offsets, places.of_frame, places.table.n_places, seq.xy,
        seq.travelled, max_points=ccfg.max_points, ratio=cfg.anomaly.ratio,
        mining=cfg.anomaly.mining, max_ref_dist_m=d.max_ref_dist_m, min_travel_m=d.min_travel_m,
        scaling=ccfg.scaling, seed=cfg.anomaly.seed, sampling=ccfg.sampling,
    )  # fmt: skip
    shard = use_sharding(cfg.compute.shard)
    return train_sets(family, apool, asets, ccfg, key, "anomaly", shard, cfg.compute.max_bytes)


def memory_keypoints(cfg: Config) -> bool:
    """Whether the place memory keeps its rows' keypoints: the geometry, the local self-novelty
    and the head's absence read where each row stands."""
    a = cfg.anomaly
    return a.geometry != "none" or a.normalise in PLACED or Head.of_config(cfg.head).reads_absence


def build_place_memory(cfg: Config, inputs: Inputs, feats: Features, places: Places) -> PlaceMemory:
    """Memory stage: every place's own features, or their k-centre coreset (``anomaly.coreset``),
    with each row's self-novelty (``anomaly.normalise``), keypoint (``anomaly.geometry``) and
    the learned metric trained on the map's successive-frame matches
    (``anomaly.projection=learned``)."""
    sift, a = feats.sift, cfg.anomaly
    # the map rows' self-novelty, cached beside the features (the learned metric measures it
    # after training, below)
    novel = a.normalise != "none" and a.projection == "none"
    memory = build_memory(
        sift.descriptors, sift.offsets, places.of_frame, places.table.n_places,
        coreset=a.coreset, scaling=cfg.classifier.scaling, max_bytes=cfg.compute.max_bytes,
        # what the options read, only when they do: rows' keypoints, self-novelty
        keypoints=sift.keypoints if memory_keypoints(cfg) else None,
        gap=None if a.normalise == "none" else a.gap, k=a.k,
        full_novelty=cached_self_novelty(inputs.seq, sift, places, cfg) if novel else None,
        shard=use_sharding(cfg.compute.shard),
    )  # fmt: skip
    if Head.of_config(cfg.head).reads_absence:  # stored in the bank: a query need not measure it
        near = cached_neighbour_distances(inputs.seq, sift, places, memory, cfg)
        memory = memory._replace(near=near, near_frames=absent.FRAMES)
    if a.projection == "none":
        return memory
    links = cached_links(inputs.seq, sift, inputs.map_frames, cfg)
    pairs = match_pairs(links, sift.offsets, places.of_frame, PROJECTION_PAIRS, seed=cfg.seed)
    params, _ = train_projection(sift.descriptors, pairs, scaling=cfg.classifier.scaling,
                                 dim=a.projection_dim, steps=a.projection_steps, seed=cfg.seed)  # fmt: skip
    memory = memory._replace(projection=params)
    if a.normalise == "none":
        return memory
    # the self-novelty measured in the metric the queries are scored in
    return with_self_novelty(memory, gap=a.gap, k=a.k, scaling=cfg.classifier.scaling,
                             max_bytes=cfg.compute.max_bytes)  # fmt: skip


def run_queries(
    cfg: Config,
    family: ClassifierFamily,
    inputs: Inputs,
    feats: Features,
    places: Places,
    banks: Banks,
    nuisance_family: ClassifierFamily | None = None,
) -> QueryStage:
    """Query stage: select each query's place, then ``ranking.rank`` (score, nuisance rule,
    order) and the metrics; the sweeps re-order the same scores under other settings of the rule.

    ``nuisance_family`` scores the nuisance bank (``nuisance.family``; default ``family``).
    """
    place = reference_places(inputs.queries.refs, places.of_frame, places.table.n_places,
                             cfg.selection.name, cfg.selection.seed)  # fmt: skip
    batch = query_batch(inputs.seq, feats.sift, inputs.queries, np.asarray(place),
                        cfg.classifier.scaling)  # fmt: skip
    predictors = ranking.Predictors(cfg.classifier.scaling, family, banks.anomaly, banks.memory,
                                    nuisance_family or family, banks.nuisance)  # fmt: skip
    rule, head = Rule.of_config(cfg.nuisance), Head.of_config(cfg.head)
    scores = ranking.score(Scorer.of(cfg.anomaly), predictors, batch.x, batch.mask, batch.place,
                           kp=batch.xy, shard=use_sharding(cfg.compute.shard), head=head,
                           ref=batch.refs)  # fmt: skip

    def metrics_at(**change: float) -> dict[str, Any]:
        ranked = ranking.order(scores, rule._replace(**change), batch.mask, head, batch.xy)
        return evaluate_queries(batch, ranked)

    result = metrics_at()
    e, n = cfg.experiment, len(batch.frames)
    sweep = {f"{t:g}": metrics_at(tn=t)["metrics"] for t in track(e.tn_sweep, f"{n} queries at each Tn")}  # fmt: skip
    shares = {f"{s:g}": metrics_at(max_drop=s)["metrics"]
              for s in track(e.max_drop_sweep, "queries at each max_drop")}  # fmt: skip
    weights = {f"{w:g}": metrics_at(weight=w)["metrics"]
               for w in track(e.weight_sweep, "queries at each weight")}  # fmt: skip
    return QueryStage(batch, scores.anomaly, scores.nuisance, rule.tn, result, sweep, shares,
                      weights, scores.geometry_fallbacks,
                      None if scores.absent is None else int(scores.absent.on.sum()))  # fmt: skip


def write_outputs(
    cfg: Config, out: Path, inputs: Inputs, places: Places, banks: Banks, stage: QueryStage
) -> list[str]:
    """Outputs stage: the self-contained ``bank/`` (version 1), ``queries.csv`` and the figures."""
    bank_dir.save(out / "bank", with_places(cfg, inputs, places, banks), op="train")
    write_queries_csv(out / "queries.csv", inputs.seq.images, stage.batch, stage.result)
    if not cfg.experiment.figures:
        return []
    from placechange_jax.outputs import figures as F

    ranked = stage.result["score"]  # what the survivors were ranked by (soft: less nuisance)
    figures = F.run_figures(
        out, inputs.seq, places.table, stage.batch, ranked, stage.nuisance, stage.result,
        rule=Rule.of_config(cfg.nuisance), change=stage.anomaly,
    )  # fmt: skip
    return [str(Path(f).relative_to(out)) for f in figures]


def write_page(
    out: Path, summary: dict[str, Any], inputs: Inputs, places: Places, stage: QueryStage
) -> str:
    """Page stage: ``report.html`` over the summary, the figures and every query (read only)."""
    from placechange_jax.outputs.page import write_run_page

    page = write_run_page(out, summary, inputs.seq, places.of_frame, stage.batch,
                          stage.result["score"], stage.result)  # fmt: skip
    return str(page.relative_to(out))


def summarize(
    cfg: Config,
    inputs: Inputs,
    feats: Features,
    places: Places,
    banks: Banks,
    stage: QueryStage,
) -> dict[str, Any]:
    """The run's ``summary.json`` (less the stage timings and figures, which ``run`` adds)."""
    nb = banks.nuisance
    return {
        "dataset": _dataset_summary(cfg, inputs),
        "settings": _settings_summary(cfg, places, stage.tn),
        "extractor": {
            "sift": feats.sift.extractor,
            "lcf": None if feats.lcf is None else feats.lcf.extractor,
        },
        "n_places": int(places.table.n_places),
        "frames_without_features": _frames_without_features(inputs.seq, feats.sift),
        "geometry_fallbacks": stage.geometry_fallbacks,
        "absent_queries": stage.absent_queries,
        **stage.result["metrics"],
        "tn_sweep": stage.sweep,
        "max_drop_sweep": stage.max_drop_sweep,
        "weight_sweep": stage.weight_sweep,
        "bank_bytes": {
            "anomaly": 0 if banks.anomaly is None else banks.anomaly.nbytes(),
            "nuisance": 0 if nb is None else nb.nbytes(),
            "memory": 0 if banks.memory is None else banks.memory.nbytes(),
        },
        "untrained_places": {
            "anomaly": 0 if banks.anomaly is None else banks.anomaly.meta["n_untrained"],
            "nuisance": 0 if nb is None else nb.meta["n_untrained"],
        },
        "nuisance_matched_fraction": None if nb is None else nb.meta["matched_fraction"],
    }


def _dataset_summary(cfg: Config, inputs: Inputs) -> dict[str, Any]:
    seq = inputs.seq
    return {
        "name": cfg.dataset.name,
        "sequence": seq.name,
        "size": cfg.dataset.size if cfg.dataset.name == "synthetic" else None,
        "root": str(seq.root),
        "n_frames": len(seq),
        "n_map_frames": len(inputs.map_frames),
        "experience": None if inputs.experience is None else inputs.experience.name,
        "city_seed": cfg.dataset.city_seed if cfg.dataset.name == "synthetic" else None,
        "experience_seed": (
            experience_seed(cfg.dataset)
            if inputs.experience is not None and not cfg.dataset.experience
            else None
        ),
    }


def _settings_summary(cfg: Config, places: Places, tn: float) -> dict[str, Any]:
    d = cfg.dataset
    return {
        "upd": places.info,
        "nuisance": {
            **dataclasses.asdict(cfg.nuisance),
            "enabled": bool(cfg.nuisance.enabled),
            "tn": tn,
        },
        "anomaly": dataclasses.asdict(cfg.anomaly),
        "head": dataclasses.asdict(cfg.head),
        "selection": dataclasses.asdict(cfg.selection),
        "classifier": dataclasses.asdict(cfg.classifier),
        "loop_closing": {"min_travel_m": d.min_travel_m, "max_ref_dist_m": d.max_ref_dist_m},
        "seed": cfg.seed,
    }


def train_stages(
    cfg: Config, timer: _Timer | None = None, *, queries: bool = True
) -> tuple[Inputs, Features, Places, Banks]:
    """The training stages in order: dataset -> features -> places -> nuisance bank -> anomaly
    bank and / or place memory (``anomaly.scorer``), each timed under its name by ``timer``.

    What ``run`` does before its query stage, and what ``placechange-bank add`` / ``retrain``
    do on a new sequence (``queries=False``: no loop-closing queries are selected).
    """
    timer, cfg = timer or _Timer(), resolve_paths(cfg)
    key = jax.random.key(cfg.seed)
    family = make_family(cfg.classifier)
    nuisance_family = make_family(cfg.classifier, cfg.nuisance.family)
    with timer("dataset"):
        inputs = load_inputs(cfg, queries=queries)
    with timer("features"):
        feats = extract_features(cfg, inputs)
    with timer("places"):
        places = discover_places(cfg, inputs, feats)
    nuisance = None
    if uses_nuisance(cfg):
        with timer("nuisance"):
            nuisance = train_nuisance_bank(
                cfg, nuisance_family, inputs, feats, places, jax.random.fold_in(key, 1)
            )
    scorer = Scorer.of(cfg.anomaly)
    anomaly = memory = None
    if scorer.uses_predictor:
        with timer("anomaly"):
            key_a = jax.random.fold_in(key, 2)
            anomaly = train_anomaly_bank(cfg, family, inputs, feats, places, key_a)
    if scorer.uses_memory:
        with timer("memory"):
            memory = build_place_memory(cfg, inputs, feats, places)
    return inputs, feats, places, Banks(anomaly, nuisance, memory)


# ----------------------------------------------------------------------------- run


def run(cfg: Config) -> dict[str, Any]:
    """Runs the whole pipeline for one configuration; returns (and writes) the summary.

    Stages: dataset -> features -> places -> nuisance bank -> anomaly bank / place memory ->
    query -> outputs (-> page: ``report.html``, with ``experiment.figures``), each timed under its
    name in ``summary["seconds"]``, with the peak RSS reached by its end in
    ``summary["peak_rss_mib"]``.
    """
    cfg = resolve_paths(validate(cfg))
    use_compile_cache(cfg.paths.compile_cache)  # before anything compiles: a warm run reuses them
    e = cfg.experiment
    for line in ignored_settings(cfg.nuisance, {"tn": e.tn_sweep, "max_drop": e.max_drop_sweep,
                                                "weight": e.weight_sweep}):  # fmt: skip
        log.warning(line)
    initialize_distributed(cfg.compute)  # before any JAX computation; no-op unless configured
    out = Path(cfg.output_dir or "outputs/run").absolute()
    # Every process of a multi-host run computes the whole run; only process 0 writes it.
    writer = jax.process_index() == 0
    if writer:
        out.mkdir(parents=True, exist_ok=True)
    timer = _Timer()
    inputs, feats, places, banks = train_stages(cfg, timer)
    family = make_family(cfg.classifier)
    nuisance_family = make_family(cfg.classifier, cfg.nuisance.family)
    with timer("query"):
        stage = run_queries(cfg, family, inputs, feats, places, banks, nuisance_family)
    with timer("outputs"):
        figures = write_outputs(cfg, out, inputs, places, banks, stage) if writer else []

    summary = {
        **summarize(cfg, inputs, feats, places, banks, stage),
        "seconds": timer.seconds,
        "peak_rss_mib": timer.peak_rss_mib,
        "figures": figures,
        "output_dir": str(out),
        "provenance": provenance(),
    }
    if writer and cfg.experiment.figures:  # after the summary it shows; timed as its own stage
        with timer("page"):
            summary["page"] = write_page(out, summary, inputs, places, stage)
    # Written last and renamed into place: a run killed here leaves no half summary.json for
    # placechange-report to trip on.
    if writer:
        write_json(out / "summary.json", summary)
        print_summary(summary)
    return summary


def with_places(cfg: Config, inputs: Inputs, places: Places, banks: Banks) -> bank_dir.Bank:
    """Both predictors with the place index and extractor settings: what ``bank/`` holds."""
    return bank_dir.from_run(
        cfg,
        inputs.seq,
        inputs.map_frames,
        places.table,
        banks.anomaly,
        banks.nuisance,
        banks.memory,
    )
