"""Pure jitted kernels over padded arrays with masks (docs/design.md §3).

NBNN image-to-class distances, mutual-NN matching, farthest-point mining and the hinge-loss SVM
bank. Every kernel is compiled once per shape; masked-out rows never win and never count.
``chunks`` cuts a bank's places into chunks inside one call; host-level slicing over threads and
devices is ``placechange_jax.runtime``'s.
"""

from .matching import farthest_points, mutual_nn, mutual_nn_batch, sq_l2_distances
from .nbnn import nbnn_distance, nbnn_distances, nbnn_min_distances
from .svm import SVMParams, svm_objective, svm_scores, svm_scores_matrix, train_svm_bank

__all__ = [
    "nbnn_distance",
    "nbnn_distances",
    "nbnn_min_distances",
    "mutual_nn",
    "mutual_nn_batch",
    "farthest_points",
    "sq_l2_distances",
    "SVMParams",
    "train_svm_bank",
    "svm_objective",
    "svm_scores",
    "svm_scores_matrix",
]
