"""The name registries: every setting that takes one of a fixed set of names, defined once.

``config.validate`` checks each choice against the tuple here and names the setting on a miss;
the modules that act on a name (the families, the scorers, the nuisance rules, the shard modes)
import the same tuple, so a new choice is added in one line here and in its one implementation.
Importing this module loads nothing but Python.
"""

from __future__ import annotations

__all__ = ["CHOICES"]

# the head of a query's ranking that per-kind recall and the nuisance share read, and their keys
# in summary.json, the report and the page (evaluation.kinds measures them)
TOP_K = 10
KIND_RECALL = f"recall@{TOP_K}"
NUISANCE_SHARE = f"top{TOP_K}_nuisance_share"

DATASETS = ("synthetic", "folder", "malaga", "pcd")
SIZES = ("tiny", "default", "malaga")  # the synthetic city's and PCD's sizes
CAMERAS = ("left", "right")
LCF_EXTRACTORS = ("dense_sift", "vgg16")
CUES = ("baseline", "time", "appearance")  # upd.name: how the map is cut into places
DROP_RULES = ("percent", "decision", "soft")  # nuisance.drop: the query-time rules
MATCHERS = ("mutual", "ratio", "track")
POSITIVES = ("farthest_experience", "unmatched", "random_experience")
FAMILIES = ("linear_svm", "mlp")  # classifier.family
LOSSES = ("hinge", "squared_hinge")
SCALINGS = ("l2", "rootsift", "none")
SAMPLINGS = ("seeded", "strided")
MINING = ("other_places", "farthest")
SCORERS = ("svm", "memory", "fused")  # anomaly.scorer: the change scorers
SCOPES = ("place", "neighbours")  # anomaly.scope: which places' memory a query searches
PROJECTIONS = ("none", "learned")
# anomaly.normalise: against the self-novelty the place shows of itself
NORMALISE = ("none", "lof", "ratio", "diff", "local", "both")
PLACED = ("local", "both")  # the normalisations that read the features' keypoints
GEOMETRY = ("none", "homography", "fundamental")  # anomaly.geometry: "seen here", not anywhere
SELECTIONS = ("pose", "random")  # selection.name: the run's place selection
POSE_MODES = ("frame", "mean", "keyframe")  # placechange-query's pose prior
SHARD_MODES = ("auto", "on", "off")  # compute.shard
HEAD_FORMS = ("mean", "neighbours")  # head.form: the support, itself included or the others'

# setting -> its names, for the checks that have nothing else to say than "expected ..."
CHOICES: dict[str, tuple[str, ...]] = {
    "dataset.name": DATASETS,
    "dataset.camera": CAMERAS,
    "features.lcf.extractor": LCF_EXTRACTORS,
    "upd.name": CUES,
    "nuisance.drop": DROP_RULES,
    "nuisance.matcher": MATCHERS,
    "nuisance.positives": POSITIVES,
    "classifier.family": FAMILIES,
    "classifier.loss": LOSSES,
    "classifier.scaling": SCALINGS,
    "classifier.sampling": SAMPLINGS,
    "anomaly.mining": MINING,
    "anomaly.scorer": SCORERS,
    "anomaly.scope": SCOPES,
    "anomaly.projection": PROJECTIONS,
    "anomaly.normalise": NORMALISE,
    "anomaly.geometry": GEOMETRY,
    "selection.name": SELECTIONS,
    "compute.shard": SHARD_MODES,
    "head.form": HEAD_FORMS,
}
