"""The numeric core: map recovery (7), latent bases (8)-(9), the map network.

Pure numpy/scipy/cvxpy on arrays: no Dask, no files (except MapNetwork.save/load and the
documented CORR.npz reader).
"""

from .data import (
    PairCorrespondences,
    default_lambda,
    lambda_zero,
    load_correspondences,
    stack_pair_correspondences,
)
from .grouping import (
    group_descriptors,
    group_size_bounds,
    grouping_graph,
    knn_graph,
    latent_graph,
    levels_for,
    region_growing,
)
from .interlatent import (
    InterlatentResult,
    interlatent_map,
    interlatent_objective,
    interlatent_problem,
)
from .latent import LatentResult, extract_latent, latent_maps
from .mapnet import MapNetwork
from .recovery import TRACE_WEIGHT, RecoveryResult, objective, recover_maps
from .solve import SingleLevelResult, solve_network, solve_single_level

__all__ = [
    "TRACE_WEIGHT",
    "InterlatentResult",
    "LatentResult",
    "MapNetwork",
    "PairCorrespondences",
    "RecoveryResult",
    "SingleLevelResult",
    "default_lambda",
    "extract_latent",
    "interlatent_map",
    "interlatent_objective",
    "interlatent_problem",
    "lambda_zero",
    "latent_maps",
    "load_correspondences",
    "objective",
    "recover_maps",
    "solve_network",
    "solve_single_level",
    "stack_pair_correspondences",
    "group_descriptors",
    "group_size_bounds",
    "grouping_graph",
    "knn_graph",
    "latent_graph",
    "levels_for",
    "region_growing",
]
