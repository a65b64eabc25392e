"""Pure jitted kernels over padded arrays with masks (docs/design.md §3).

NBNN image-to-class distances, mutual-NN matching, farthest-point mining, place-memory k-NN
distances (and nearest pairs for the self-novelty) and k-centre coresets, batched RANSAC
(homography, fundamental matrix) and the position-aware memory distance, each query scored by
its place's classifier, and the hinge-loss SVM bank. Every kernel is compiled once per
shape; masked-out rows never win and never count. :mod:`.chunks` cuts a bank's places into
chunks inside one call; spreading them over threads or devices is ``runtime/``'s.
"""

from .geometry import GeometricDistances, geometric_distances
from .matching import farthest_points, mutual_nn, mutual_nn_batch, sq_l2_distances
from .memory import kcenter, kcenter_batch, knn_distances
from .nbnn import nbnn_distance, nbnn_distances, nbnn_min_distances
from .novelty import knn_pairs
from .ransac import RansacResult, matched_points, ransac
from .select import score_selected
from .svm import SVMParams, svm_objective, svm_scores, svm_scores_matrix, train_svm_bank

__all__ = [
    "nbnn_distance",
    "nbnn_distances",
    "nbnn_min_distances",
    "mutual_nn",
    "mutual_nn_batch",
    "farthest_points",
    "knn_distances",
    "kcenter",
    "kcenter_batch",
    "sq_l2_distances",
    "SVMParams",
    "train_svm_bank",
    "svm_objective",
    "svm_scores",
    "svm_scores_matrix",
    "knn_pairs",
    "ransac",
    "RansacResult",
    "matched_points",
    "geometric_distances",
    "GeometricDistances",
    "score_selected",
]
