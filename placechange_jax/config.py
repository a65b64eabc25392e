"""Typed, read-only configuration: the schema of every Hydra config group.

Each group under ``conf/`` (``dataset/``, ``features/``, ``upd/`` ...) is validated against one
frozen dataclass here, registered in Hydra's ``ConfigStore`` (:func:`register_configs`).
``apps.main`` converts the composed config to a :class:`Config` with ``OmegaConf.to_object`` at
the boundary, and everything downstream reads these plain frozen dataclasses (never a
``DictConfig``). Derived values live in locals, never written back. Range checks that a type
cannot express (``Tn`` in [0, 100), ``Ts`` > 0 ...) are done by :func:`validate`, which names
the offending setting.

The dataclass defaults are what ``conf/config.yaml`` composes, the validated defaults
(:class:`Config`); ``conf/experiment/paper.yaml`` is the one place that pins the paper's settings
(:func:`paper_config`). ``names.py`` holds every setting's choices.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from placechange_jax.errors import ConfigError
from placechange_jax.names import CHOICES, FAMILIES, SIZES

__all__ = [
    "CONF_DIR",
    "AnomalyConfig",
    "ClassifierConfig",
    "ComputeConfig",
    "Config",
    "ConfigError",
    "DatasetConfig",
    "ExperimentConfig",
    "FeaturesConfig",
    "LCFConfig",
    "NuisanceConfig",
    "PathsConfig",
    "SelectionConfig",
    "SiftConfig",
    "UPDConfig",
    "compose_config",
    "paper_config",
    "register_configs",
    "resolve_paths",
    "validate",
]


@dataclass(frozen=True)
class PathsConfig:
    # Root of everything that outlives a run. Default: the user's cache directory.
    root: str = "${oc.env:PLACECHANGE_HOME,${oc.env:HOME}/.cache/placechange_jax}"
    data_dir: str = "${.root}/data"  # generated datasets (synthetic city)
    cache_dir: str = "${.root}/features"  # feature arrays, keyed by dataset + extractor config
    compile_cache: str | None = "${.root}/jax"  # JAX's compiled programs for later runs (null: off)


@dataclass(frozen=True)
class DatasetConfig:
    name: str = "synthetic"  # synthetic | folder | malaga | pcd
    # synthetic (pcd: the size / experience_seed of its synthetic experience city)
    size: str = "default"  # tiny | default | malaga
    city_seed: int = 0  # the map's city; the visual experience uses experience_seed
    experience_seed: int | None = None  # None: city_seed + 100 (each city its own experience)
    # folder / malaga / pcd
    root: str | None = None
    experience: str | None = None  # folder dataset or plain folder of images
    changes: str | None = None  # malaga: user-made changes.csv (default: ROOT/changes.csv)
    camera: str = "left"  # malaga: left | right
    # pcd: each pair's map is `crops` crops of t0, `crop_width` of its width; t1 is the query
    crops: int = 10
    crop_width: float = 0.3
    pairs: str | None = None  # pcd: "start:stop" or "0,3,7" (pair indices); None = all
    # loop-closing queries (docs/design.md §3)
    min_travel_m: float = 400.0
    max_ref_dist_m: float = 10.0
    n_queries: int = 109
    query_seed: int = 0


@dataclass(frozen=True)
class SiftConfig:
    nfeatures: int = 0  # 0 = keep all (OpenCV's convention)
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    image_scale: float = (
        1.0  # resize factor applied before detection; keypoints are reported in original pixels
    )


@dataclass(frozen=True)
class LCFConfig:
    extractor: str = "dense_sift"  # dense_sift (training-free) | vgg16 (needs weights)
    weights: str | None = None  # local .npz of VGG16 conv weights (see README); never downloaded
    # Frames are resized to this before the trunk / grid; 0 = the frame's own size (Malaga's
    # 1024x768 then gives the paper's 31x23 grid).
    image_width: int = 0
    image_height: int = 0
    grid_step: int = (
        32  # dense_sift: stride of the grid in resized pixels (32 -> 31x23 at 1024x768)
    )
    # dense_sift: keypoint size; OpenCV describes a window ~6x as wide (12 -> 72 px cells that overlap
    # their neighbours a little, like a deep conv cell; 32 would be 192 px and ~10x slower).
    patch_size: float = 12.0
    dtype: str = "float16"  # storage dtype of the grid


@dataclass(frozen=True)
class FeaturesConfig:
    sift: SiftConfig = field(default_factory=SiftConfig)
    lcf: LCFConfig = field(default_factory=LCFConfig)
    workers: int = 0  # extraction processes; 0 = number of cores
    chunk_size: int = 64  # frames per resumable chunk
    progress: bool = True


@dataclass(frozen=True)
class UPDConfig:
    name: str = "baseline"  # baseline | time | appearance (the paper: experiment=paper)
    chunk: int = 10  # baseline: frames per place
    num_places: int | None = None  # time cue: K
    threshold: float | None = None  # appearance cue: Ts
    target_places: int | None = None  # appearance cue: pick Ts to give this many places
    # appearance/time fallback when neither a count nor a threshold is given: K = round(F * frames);
    # 0.038 is the paper's Ts=100 density (657 places for 17,310 frames).
    places_per_frame: float | None = 0.038
    normalized: bool = True  # NBNN mean over the query grid instead of sum (labelled in results)
    band: int = 16  # appearance cue: frames after a keyframe compared per compiled call


@dataclass(frozen=True)
class ClassifierConfig:
    family: str = "linear_svm"  # linear_svm | mlp
    loss: str = "hinge"  # hinge | squared_hinge
    c: float | None = None  # None = SVMlight's default 1 / mean(x.x)
    # C as a per-point weight: a place trained on n points gets C * c_points / n, so every
    # place's hinge term weighs the same against its regulariser whatever its size (None: off).
    c_points: int | None = None
    scaling: str = "l2"  # l2 | rootsift | none
    steps: int = 300
    tol: float = 1e-4
    hidden: int = 64  # mlp only
    learning_rate: float = 1e-2  # mlp only
    place_chunk: int = 256  # places trained per compiled call (bounded memory)
    threads: int = 0  # slices of places trained at once, one thread each; 0 = one per core
    max_points: int = 2048  # per-place cap on training points (subsample beyond it)
    # How both predictors' sets are subsampled beyond their caps (max_points, anomaly.ratio,
    # nuisance.max_negatives / max_experience): seeded = keyed by `seed` (the paper's runs) |
    # strided = evenly spaced rows in frame order, the same sets whatever the seed.
    sampling: str = "strided"


@dataclass(frozen=True)
class NuisanceConfig:
    enabled: bool = True
    tn: float = 30.0  # percent of query features dropped as nuisance, in [0, 100)
    # Query-time rule: percent = drop the top Tn % (the paper) | decision = drop score > 0 |
    # soft = drop nothing, rank by the standardised change score less `weight` x the
    # standardised nuisance score (docs/design.md §3.17; chosen on the validation cities and
    # TSUNAMI pairs 0-49, README "The place memory").
    drop: str = "soft"
    # decision only: never drop more than this share of a query's features (1 = no cap; 0.7 was
    # chosen on the validation cities, README "The place memory").
    max_drop: float = 0.7
    weight: float = 0.5  # soft only: the nuisance score's weight against the change score's
    # Non-nuisance (matched) features: mutual = mutual NN of successive frames (the paper) |
    # ratio = mutual NN + Lowe's test on both sides at `ratio` | track = on a chain of mutual
    # matches spanning >= `min_track` successive frames.
    matcher: str = "ratio"
    ratio: float = 0.8  # matcher=ratio: nearest / second-nearest L2 distance must be below it
    min_track: int = 3  # matcher=track: frames a chain of matches must span
    ratio_test: float | None = None  # mutual/track: optional Lowe ratio, a->b side only
    # Pseudo-positives: farthest_experience = farthest experience feature of each negative (the
    # paper) | unmatched = the place's own features matched in neither neighbour frame |
    # random_experience = a uniform sample of the experience, as many as the negatives.
    positives: str = "unmatched"
    # The nuisance predictor's classifier family (linear_svm | mlp); null = classifier.family.
    # Every other training setting comes from `classifier`.
    family: str | None = None
    max_experience: int = 20_000  # features of the visual experience searched (sampled)
    max_negatives: int = 1024  # per place: matched features kept as negatives (sampled)


@dataclass(frozen=True)
class AnomalyConfig:
    # What scores a query feature's change: svm = each place's anomaly predictor (the paper) |
    # memory = the distance to the place's own features (no training; docs/design.md §7) |
    # fused = the two standardised per query and summed.
    scorer: str = "memory"
    mining: str = "other_places"  # svm: other_places | farthest
    ratio: float = 1.0  # svm: anomalies per normal
    seed: int = 0
    coreset: float = 1.0  # memory: share of a place's features kept (k-centre); 1 = all
    k: int = 1  # memory: nearest memory rows averaged
    scope: str = "place"  # memory: place | neighbours (with the places before and after it)
    # memory: none = the scaled descriptors' distance | learned = through one small network
    # trained on the map's successive-frame matches (predictors/projection.py)
    projection: str = "none"
    projection_dim: int = 32  # learned: output dimension
    projection_steps: int = 500  # learned: Adam steps (512 match pairs each)
    # memory: the distance as is (none) or against the novelty the place shows of itself: each
    # memory row's self-novelty is its distance to the place's rows from frames at least `gap`
    # frames away; lof = LOF's reachability ratio over the k nearest rows | ratio = distance over
    # the nearest rows' self-novelty | diff = distance less it | local = distance over the rows'
    # self-novelty where the feature stands in the image (a Gaussian of `sigma` px) | both = over
    # the geometric mean of ratio's and local's (docs/design.md §7); local chosen on validation
    # (docs/results.md, "Issue 30"), the default scorer's (conf/anomaly/memory_local.yaml)
    normalise: str = "local"
    gap: int = 1  # validation city 100 (docs/notes/self-novelty.md: 1 > 2 > 5); for `local`, 2
    # loses both real validation sets (docs/results.md, the fourteenth pass)
    # ratio / local / both: distance / (their self-novelty + eps) ** alpha (alpha < 1 keeps part
    # of the distance's own scale; conf/anomaly/memory.yaml keeps alpha 1 for the plain memory's
    # options); lof: eps in the reachability density's denominator
    eps: float = 0.05
    alpha: float = 0.5
    sigma: float = 64.0  # local / both: pixels
    # local: each place's self-novelty measured on at most this many of its rows (a seeded draw,
    # weighted by the inverse sampling rate; null: every row) — the map over the image needs a
    # sample of positions, not every row; 1024 tied every row on the three validation sets at
    # ~1/8 of the cost (docs/results.md, "Real walks and the sampled self-novelty")
    novelty_rows: int | None = 1024
    # memory: none | homography | fundamental — only map rows whose keypoint the query's model to
    # its reference frame maps within `radius` px of the feature count as "seen here"
    geometry: str = "none"
    radius: float = 24.0
    # the score: plain + geometry_weight x (placed - plain); 1 = the placed distance alone
    geometry_weight: float = 1.0


@dataclass(frozen=True)
class HeadConfig:
    # after the nuisance rule, each query's best `size` survivors re-ordered by their support:
    # the Gaussian-weighted (`sigma` px) mean ranking score of the survivors around each
    # (ranking/head.py); 0 = off. form: mean = itself included | neighbours = of the others, itself
    # left out, shrunk to the query's median survivor score by `prior` pseudo-counts (a lone
    # feature gets the median; at size 20 it raises AP and recall@10 but doubles the top-10's
    # share on foliage). Chosen on validation (docs/results.md, "Issue 30"): 10 alone, 20 with
    # the absence below (the ninth pass; 20 without it loses the cities' recall@1)
    size: int = 20
    sigma: float = 32.0
    form: str = "mean"
    prior: float = 2.0
    # the survivors past the head ranked by their change score blended with the Gaussian-weighted
    # (`rest_sigma` px) mean change score of the query's features around each:
    # (1 - rest_weight) x own + rest_weight x the mean, then the nuisance rule; the head stays
    # first (ranking/head.py). 0 = off. It raises AP and AUROC and leaves the head alone;
    # larger weights lose the mean rank. Chosen on validation (docs/results.md, "Issue 30")
    rest_weight: float = 0.25
    rest_sigma: float = 16.0
    # inside the head, the order key gains absent_weight x what the query no longer shows of its
    # reference map frame around each feature (ranking/absent.py: each reference row's distance to
    # the query less its distance to the place's other frames, spread by a Gaussian of
    # `absent_sigma` px, z-scored); a query whose reference frame's median absence is
    # `absent_gate` or more (most of the frame not found at all) takes none. 0 = off. Chosen on
    # validation (docs/results.md, "Ninth pass"; the weight 1.5 in the "Tenth pass": fewer
    # known nuisances in the top 10, every other measure tied)
    absent_weight: float = 1.5
    absent_sigma: float = 32.0
    absent_gate: float = 0.06
    # a query that takes the absence re-orders its `absent_size` best survivors instead (0 =
    # `size`). 40 lowers the synthetic cities' mean rank and the top 10's known nuisances, and
    # loses the real walk's mean rank, so it is not the default (docs/results.md, "Thirteenth
    # pass")
    absent_size: int = 0


@dataclass(frozen=True)
class SelectionConfig:
    name: str = "pose"  # pose | random
    seed: int = 0


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "main"
    figures: bool = True
    tn_sweep: tuple[float, ...] = ()  # extra Tn values evaluated on the trained banks (no retrain)
    # extra nuisance.max_drop values (drop=decision) evaluated on the trained banks
    max_drop_sweep: tuple[float, ...] = ()
    # extra nuisance.weight values (drop=soft) evaluated on the trained banks
    weight_sweep: tuple[float, ...] = ()


@dataclass(frozen=True)
class ComputeConfig:
    # The place axis of training, the memory's coreset and scoring sharded over every visible
    # device (a 1-D mesh named `places`): auto = when more than one device is visible | on | off.
    shard: str = "auto"
    # jax.distributed.initialize at the start of the run (several hosts); the three settings
    # below are passed on, null = detected from the cluster (SLURM, Open MPI).
    distributed: bool = False
    coordinator_address: str | None = None  # "host:port" of process 0
    num_processes: int | None = None
    process_id: int | None = None
    # Working-set bound of the chunked stages (bank training, frame matching), in bytes;
    # null = a quarter of the memory available when the run starts (placechange_jax.runtime.budget).
    max_bytes: int | None = None


@dataclass(frozen=True)
class Config:
    """The whole configuration, one field per group.

    The defaults are what ``conf/config.yaml`` composes (``tests/test_config.py`` holds them
    equal): the validated defaults — 10-frame places, the place memory as the change scorer, the
    nuisance stage on unmatched positives with the ratio matcher and the soft rule, strided sets.
    """

    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    upd: UPDConfig = field(default_factory=UPDConfig)
    nuisance: NuisanceConfig = field(default_factory=NuisanceConfig)
    anomaly: AnomalyConfig = field(default_factory=AnomalyConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    compute: ComputeConfig = field(default_factory=ComputeConfig)
    seed: int = 0
    output_dir: str | None = None  # filled from Hydra's runtime.output_dir by the CLI


_GROUPS: dict[str, type] = {
    "dataset": DatasetConfig,
    "features": FeaturesConfig,
    "upd": UPDConfig,
    "nuisance": NuisanceConfig,
    "anomaly": AnomalyConfig,
    "head": HeadConfig,
    "classifier": ClassifierConfig,
    "selection": SelectionConfig,
    "paths": PathsConfig,
    "experiment": ExperimentConfig,
    "compute": ComputeConfig,
}


def register_configs() -> None:
    """Registers the schema of the top-level config and of every group with Hydra, so that a
    wrong key or type fails at start with Hydra's own message."""
    cs = ConfigStore.instance()
    cs.store(name="config_schema", node=_schema(Config))
    for group, node in _GROUPS.items():
        cs.store(group=group, name=f"{group}_schema", node=_schema(node))


def _schema(node: type) -> Any:
    """A typed OmegaConf node for ``node``; writable so that Hydra can compose into it.

    OmegaConf marks frozen dataclasses read-only, which would stop Hydra from merging the YAML
    groups; the frozen-ness is restored at the boundary by ``OmegaConf.to_object``.
    """
    conf = OmegaConf.structured(node)
    _writable(conf)
    return conf


def _writable(conf: Any) -> None:
    OmegaConf.set_readonly(conf, None)
    for key in conf:
        child = conf._get_node(key)
        if OmegaConf.is_config(child):
            _writable(child)


def _fail(setting: str, value: Any, why: str) -> None:
    raise ConfigError(f"{setting}={value!r}: {why}")


def _choice(setting: str, value: Any) -> None:
    """Fails unless ``value`` is one of the names ``names.CHOICES`` lists for ``setting``."""
    if value not in CHOICES[setting]:
        _fail(setting, value, f"expected {' | '.join(CHOICES[setting])}")


def validate(cfg: Config) -> Config:
    """Checks the ranges a type cannot express; returns ``cfg`` unchanged or raises ConfigError."""

    d, u, n, c, a, s = (
        cfg.dataset,
        cfg.upd,
        cfg.nuisance,
        cfg.classifier,
        cfg.anomaly,
        cfg.selection,
    )
    _choice("dataset.name", d.name)
    if d.name in ("synthetic", "pcd") and d.size not in SIZES:
        _fail("dataset.size", d.size, f"expected {' | '.join(SIZES)}")
    if d.name in ("folder", "malaga", "pcd") and not d.root:
        _fail("dataset.root", d.root, f"dataset={d.name} needs dataset.root=PATH")
    _choice("dataset.camera", d.camera)
    if d.name == "pcd" and d.crops < 1:
        _fail("dataset.crops", d.crops, "must be >= 1")
    if d.name == "pcd" and not 0 < d.crop_width <= 1:
        _fail("dataset.crop_width", d.crop_width, "a fraction of the panorama width, in (0, 1]")
    if d.min_travel_m <= 0:
        _fail("dataset.min_travel_m", d.min_travel_m, "must be > 0")
    if d.max_ref_dist_m <= 0:
        _fail("dataset.max_ref_dist_m", d.max_ref_dist_m, "must be > 0")
    if d.n_queries < 1:
        _fail("dataset.n_queries", d.n_queries, "must be >= 1")
    _choice("features.lcf.extractor", cfg.features.lcf.extractor)
    if cfg.features.lcf.extractor == "vgg16" and not cfg.features.lcf.weights:
        _fail("features.lcf.weights", None, "the vgg16 extractor needs a local .npz weights file")
    if cfg.features.sift.image_scale <= 0:
        _fail("features.sift.image_scale", cfg.features.sift.image_scale, "must be > 0")
    if cfg.features.workers < 0:
        _fail("features.workers", cfg.features.workers, "must be >= 0 (0 = number of cores)")
    if cfg.features.chunk_size < 1:
        _fail("features.chunk_size", cfg.features.chunk_size, "must be >= 1")
    _choice("upd.name", u.name)
    if u.chunk < 1:
        _fail("upd.chunk", u.chunk, "must be >= 1")
    if u.num_places is not None and u.num_places < 1:
        _fail("upd.num_places", u.num_places, "must be >= 1")
    if u.threshold is not None and not u.threshold > 0:
        _fail("upd.threshold", u.threshold, "Ts must be > 0")
    if u.target_places is not None and u.target_places < 1:
        _fail("upd.target_places", u.target_places, "must be >= 1")
    if u.places_per_frame is not None and not 0 < u.places_per_frame <= 1:
        _fail("upd.places_per_frame", u.places_per_frame, "must be in (0, 1]")
    if u.band < 1:
        _fail("upd.band", u.band, "must be >= 1")
    if not 0 <= n.tn < 100:
        _fail("nuisance.tn", n.tn, "Tn is a percentage in [0, 100)")
    _validate_nuisance(n)
    _choice("classifier.family", c.family)
    if cfg.nuisance.family not in (None, *FAMILIES):
        _fail("nuisance.family", cfg.nuisance.family, f"expected {' | '.join(FAMILIES)} (or null)")
    _choice("classifier.loss", c.loss)
    if c.c is not None and not c.c > 0:
        _fail("classifier.c", c.c, "C must be > 0 (or null for SVMlight's default)")
    _choice("classifier.scaling", c.scaling)
    if c.steps < 1:
        _fail("classifier.steps", c.steps, "must be >= 1")
    if c.threads < 0:
        _fail("classifier.threads", c.threads, "must be >= 0 (0 = one per core)")
    if c.c_points is not None and c.c_points < 1:
        _fail("classifier.c_points", c.c_points, "expected null or a number of points >= 1")
    _choice("classifier.sampling", c.sampling)
    if c.place_chunk < 1 or c.max_points < 2:
        _fail(
            "classifier.place_chunk/max_points",
            (c.place_chunk, c.max_points),
            "must be >= 1 / >= 2",
        )
    _choice("anomaly.mining", a.mining)
    _choice("anomaly.scorer", a.scorer)
    if not 0 < a.coreset <= 1:
        _fail("anomaly.coreset", a.coreset, "a share of each place's features, in (0, 1]")
    if a.k < 1:
        _fail("anomaly.k", a.k, "must be >= 1")
    _choice("anomaly.scope", a.scope)
    _choice("anomaly.projection", a.projection)
    _choice("anomaly.normalise", a.normalise)
    _choice("anomaly.geometry", a.geometry)
    if not (math.isfinite(a.eps) and a.eps > 0):
        _fail("anomaly.eps", a.eps, "the self-novelty's offset: > 0 and finite")
    if not (math.isfinite(a.alpha) and 0 < a.alpha <= 1):
        _fail("anomaly.alpha", a.alpha, "the ratio's exponent, in (0, 1]")
    if not (math.isfinite(a.sigma) and a.sigma > 0):
        _fail(
            "anomaly.sigma", a.sigma, "the local self-novelty's Gaussian in pixels, > 0 and finite"
        )
    if a.novelty_rows is not None and a.novelty_rows < 1:
        _fail("anomaly.novelty_rows", a.novelty_rows, "rows per place: >= 1, or null (all)")
    if a.gap < 1:
        _fail(
            "anomaly.gap", a.gap, "frames between a memory row and the rows it is compared to: >= 1"
        )
    if not (math.isfinite(a.geometry_weight) and 0 <= a.geometry_weight <= 1):
        _fail("anomaly.geometry_weight", a.geometry_weight, "a blend weight in [0, 1]")
    if not (math.isfinite(a.radius) and a.radius > 0):
        _fail("anomaly.radius", a.radius, "a distance in pixels, > 0 and finite")
    if a.projection_dim < 1 or a.projection_steps < 1:
        _fail(
            "anomaly.projection_dim/projection_steps",
            (a.projection_dim, a.projection_steps),
            "must be >= 1 / >= 1",
        )
    if not a.ratio > 0:
        _fail("anomaly.ratio", a.ratio, "must be > 0")
    _choice("selection.name", s.name)
    _validate_sweeps(cfg.experiment)
    _validate_compute(cfg.compute)
    h = cfg.head
    check_head(h.size, h.sigma, h.form, h.prior, h.rest_weight, h.rest_sigma, h.absent_weight,
               h.absent_sigma, h.absent_gate, h.absent_size)  # fmt: skip
    return cfg


def _validate_sweeps(e: ExperimentConfig) -> None:
    for tn in e.tn_sweep:
        if not 0 <= tn < 100:
            _fail("experiment.tn_sweep", tn, "every Tn is a percentage in [0, 100)")
    for share in e.max_drop_sweep:
        if not 0 < share <= 1:
            _fail("experiment.max_drop_sweep", share, "every share lies in (0, 1]")
    for w in e.weight_sweep:
        if not (math.isfinite(w) and w >= 0):
            _fail("experiment.weight_sweep", w, "every weight is finite and >= 0")


def check_head(
    size: Any, sigma: Any, form: Any, prior: Any, rest_weight: Any, rest_sigma: Any,
    absent_weight: Any, absent_sigma: Any, absent_gate: Any, absent_size: Any,
) -> None:  # fmt: skip
    """The head's settings, from a run's config or a bank's manifest (``ranking.Head.checked``):
    a ConfigError naming the first one out of range."""
    if isinstance(size, bool) or not isinstance(size, int) or size < 0:
        _fail("head.size", size, "the survivors re-ordered by their support: an int >= 0 (0: off)")
    if not (math.isfinite(sigma) and sigma > 0):
        _fail("head.sigma", sigma, "the support's Gaussian in pixels, > 0 and finite")
    _choice("head.form", form)
    if not (math.isfinite(prior) and prior >= 0):
        _fail("head.prior", prior, "pseudo-counts of the query's median survivor score, >= 0")
    if not (math.isfinite(rest_weight) and 0 <= rest_weight <= 1):
        _fail("head.rest_weight", rest_weight, "the neighbourhood's share past the head, in [0, 1]")
    if not (math.isfinite(rest_sigma) and rest_sigma > 0):
        _fail(
            "head.rest_sigma", rest_sigma, "the neighbourhood's Gaussian in pixels, > 0 and finite"
        )
    if not (math.isfinite(absent_weight) and absent_weight >= 0):
        _fail(
            "head.absent_weight", absent_weight, "the absence's weight in the head, >= 0 (0: off)"
        )
    if not (math.isfinite(absent_sigma) and absent_sigma > 0):
        _fail("head.absent_sigma", absent_sigma, "the absence's Gaussian in pixels, > 0 and finite")
    if math.isnan(absent_gate) or absent_gate <= 0:
        _fail("head.absent_gate", absent_gate,
              "the reference frame's median absence below which a query takes it, > 0 (inf: all)")  # fmt: skip
    if isinstance(absent_size, bool) or not isinstance(absent_size, int) or absent_size < 0:
        _fail("head.absent_size", absent_size,
              "the head's length for a query that takes the absence: an int >= 0 (0: head.size)")  # fmt: skip


def _validate_compute(m: ComputeConfig) -> None:
    """Sharding mode and the jax.distributed settings (each optional: null = auto-detected)."""
    _choice("compute.shard", m.shard)
    if m.max_bytes is not None and m.max_bytes < 1:
        _fail(
            "compute.max_bytes", m.max_bytes, "must be >= 1 byte (or null for 1/4 of free memory)"
        )
    if m.num_processes is not None and m.num_processes < 1:
        _fail("compute.num_processes", m.num_processes, "must be >= 1 (or null to detect)")
    if m.process_id is not None and not 0 <= m.process_id < (m.num_processes or m.process_id + 1):
        _fail("compute.process_id", m.process_id, "must lie in [0, compute.num_processes)")
    if m.coordinator_address is not None:
        host, _, port = m.coordinator_address.rpartition(":")
        if not host or not port.isdigit():
            _fail("compute.coordinator_address", m.coordinator_address, "expected host:port")


def _validate_nuisance(n: NuisanceConfig) -> None:
    """The nuisance stage's choices (drop rule, matcher, positives) and their numbers."""
    _choice("nuisance.drop", n.drop)
    if not (math.isfinite(n.weight) and n.weight >= 0):
        _fail("nuisance.weight", n.weight, "the nuisance score's weight must be finite and >= 0")
    _choice("nuisance.matcher", n.matcher)
    if not 0 < n.max_drop <= 1:
        _fail("nuisance.max_drop", n.max_drop, "a share of a query's features, in (0, 1]")
    if not 0 < n.ratio <= 1:
        _fail("nuisance.ratio", n.ratio, "Lowe's ratio must lie in (0, 1]")
    if n.min_track < 2:
        _fail("nuisance.min_track", n.min_track, "a track spans >= 2 frames")
    if n.ratio_test is not None and not 0 < n.ratio_test <= 1:
        _fail("nuisance.ratio_test", n.ratio_test, "Lowe's ratio must lie in (0, 1] (or null)")
    if n.ratio_test is not None and n.matcher == "ratio":
        _fail("nuisance.ratio_test", n.ratio_test, "matcher=ratio uses nuisance.ratio instead")
    _choice("nuisance.positives", n.positives)
    if n.max_negatives < 1:
        _fail("nuisance.max_negatives", n.max_negatives, "must be >= 1")
    if n.max_experience < 1:
        _fail("nuisance.max_experience", n.max_experience, "must be >= 1")


def resolve_paths(cfg: Config) -> Config:
    """``cfg`` with ``paths.*`` resolved: interpolations (``${.root}``, ``${oc.env:...}``), ``~``
    and environment variables. Hydra resolves them when it composes; a :class:`Config` built in
    Python (``Config()``, ``dataclasses.replace``) still holds the templates, so ``pipeline.run``
    resolves them here, once, before any stage reads a path."""
    p = cfg.paths
    if any("${" in str(v) for v in dataclasses.asdict(p).values()):
        p = OmegaConf.to_object(OmegaConf.structured(p))
    expand = lambda v: os.path.expanduser(os.path.expandvars(v)) if isinstance(v, str) else v
    p = dataclasses.replace(
        p, **{f.name: expand(getattr(p, f.name)) for f in dataclasses.fields(p)}
    )
    return dataclasses.replace(cfg, paths=p)


def replace(cfg: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` that also takes dotted keys: ``replace(cfg, **{"upd.name": "time"})``."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    for head, sub in nested.items():
        flat[head] = replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)


# ----------------------------------------------------------------------------- composing


def _find_conf() -> Path:
    """The config tree: ``placechange_jax/conf`` where the package was installed from a wheel
    (``pip install .``; ``setup.py`` ships ``conf/`` as package data), else the checkout's
    ``conf/`` beside the package (an editable install). Neither there: the checkout's path,
    which the apps' bootstrap (``apps.hydra_app.hydra_main``) refuses in one line."""
    package = Path(__file__).resolve().parent
    for conf in (package / "conf", package.parent / "conf"):
        if (conf / "config.yaml").is_file():
            return conf
    return package.parent / "conf"


CONF_DIR = str(_find_conf())


def compose_config(overrides: Sequence[str] = (), config_name: str = "config") -> Any:
    """``conf/<config_name>.yaml`` composed with ``overrides``, as ``placechange OVERRIDES``
    would run it (a frozen :class:`~placechange_jax.config.Config`; ``output_dir`` None).

    For tests and experiments that want a configuration by its overrides; not inside a running
    Hydra app (Hydra is initialised there already).
    """
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        dcfg = compose(config_name=config_name, overrides=list(overrides))
    cfg = OmegaConf.to_object(dcfg)
    return dataclasses.replace(cfg, output_dir=None) if config_name == "config" else cfg


def paper_config(**changes: Any) -> Any:
    """The paper's configuration (``experiment=paper``, composed from ``conf/``: the one place
    that pins it — appearance places, the anomaly SVM, farthest-experience positives, mutual
    matcher, top Tn %, seeded sets), then ``changes`` as dotted keys (``config.replace``)."""
    return replace(compose_config(["experiment=paper"]), **changes)
