"""The numeric core: map recovery (7), latent bases (8)-(9), the map network.

Pure numpy/scipy/cvxpy on arrays: no Dask, no files (except MapNetwork.save/load and the
documented CORR.npz reader).
"""

from .data import PairCorrespondences, default_lambda, lambda_zero, load_correspondences
from .latent import LatentResult, extract_latent, latent_maps
from .mapnet import MapNetwork
from .recovery import TRACE_WEIGHT, RecoveryResult, objective, recover_maps
from .solve import solve_network

__all__ = [
    "TRACE_WEIGHT",
    "LatentResult",
    "MapNetwork",
    "PairCorrespondences",
    "RecoveryResult",
    "default_lambda",
    "extract_latent",
    "lambda_zero",
    "latent_maps",
    "load_correspondences",
    "objective",
    "recover_maps",
    "solve_network",
]
