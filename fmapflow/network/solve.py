"""The single-level algorithm (paper section 3.1): recovery (7), then extraction (8)-(9).

:func:`solve_single_level` is the one place that runs (7) then (8); the level-1 and
upper-level group tasks of the workflow, the oracle demo and :func:`solve_network` (the
``fmapflow solve`` command) all call it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..log import get_logger
from .data import PairCorrespondences
from .latent import MU, SIGMA_CUT, LatentResult, extract_latent
from .mapnet import MapNetwork
from .recovery import RecoveryResult, recover_maps

__all__ = ["SingleLevelResult", "solve_network", "solve_single_level"]

log = get_logger("fmapflow.network")


@dataclass(frozen=True)
class SingleLevelResult:
    """Output of :func:`solve_single_level`.

    Attributes
    ----------
    recovery : RecoveryResult
        The low-rank solution X* of (7).
    latent : LatentResult
        The latent bases of (8)-(9): ``Y`` (N, L, K), ``Y_pinv`` (N, K, L).
    report : dict
        Timings and solver statistics (JSON-serializable).
    """

    recovery: RecoveryResult
    latent: LatentResult
    report: dict[str, Any]

    @property
    def Y(self) -> np.ndarray:
        return self.latent.Y

    @property
    def Y_pinv(self) -> np.ndarray:
        return self.latent.Y_pinv


def solve_single_level(
    corr: PairCorrespondences,
    *,
    lam: float | None = None,
    method: str = "admm",
    tol: float | None = None,
    sigma_cut: float = SIGMA_CUT,
    mu: float = MU,
    extraction_tol: float | None = None,
    latent_rank: str = "cut",
) -> SingleLevelResult:
    """Low-rank recovery (7) of the network matrix, then its latent bases (8)-(9).

    Parameters
    ----------
    corr : PairCorrespondences
        (C_ij, D_ij) on a pair graph (complete or sparse).
    lam : float, optional
        Weight of the L2,1 term of (7); default 1/sqrt(mean degree) (paper).
    method : {"admm", "sdp", "cvxpy"}
        Solver of (7), see :func:`fmapflow.network.recovery.recover_maps`.
    tol : float, optional
        Stopping tolerance of (7) (default: the solver's).
    sigma_cut, mu : float
        Truncation of (9) and orthogonality weight of (8).
    extraction_tol : float, optional
        Stopping tolerance of (8) (default: :func:`~fmapflow.network.latent.extract_latent`'s).
    latent_rank : {"cut", "gap"}
        How (9) chooses the latent dimension: every singular value above the cut (the
        paper), or the largest spectral gap among them
        (:func:`~fmapflow.network.latent.gap_rank`).

    Returns
    -------
    SingleLevelResult
    """
    t0 = time.perf_counter()
    rec = recover_maps(corr, lam=lam, method=method, tol=tol)
    t1 = time.perf_counter()
    log.debug("recovery (%s): %d iterations, converged=%s, %.2f s", method, rec.iterations,
              rec.converged, t1 - t0)
    extra = {} if extraction_tol is None else {"tol": extraction_tol}
    lat = extract_latent(rec.X, corr.basis_sizes, sigma_cut=sigma_cut, mu=mu,
                         rank=latent_rank, **extra)
    t2 = time.perf_counter()
    log.debug("extraction: latent dimension %d, %d iterations, %.2f s", lat.latent_dim,
              lat.iterations, t2 - t1)
    report = {
        "n_shapes": corr.n_shapes,
        "n_pairs": corr.n_pairs,
        "basis_size": corr.K,
        "method": method,
        "lambda": float(rec.lam),
        "recovery_iterations": int(rec.iterations),
        "recovery_converged": bool(rec.converged),
        "recovery_objective": float(rec.objective),
        "recovery_seconds": t1 - t0,
        "latent_dim": int(lat.latent_dim),
        "extraction_iterations": int(lat.iterations),
        "extraction_seconds": t2 - t1,
    }
    return SingleLevelResult(recovery=rec, latent=lat, report=report)


def solve_network(
    corr: PairCorrespondences,
    *,
    lam: float | None = None,
    method: str = "admm",
    sigma_cut: float = SIGMA_CUT,
    mu: float = MU,
    shape_ids: Sequence[str] | None = None,
) -> tuple[MapNetwork, dict]:
    """Turn noisy functional correspondences into a cycle-consistent map network.

    Parameters
    ----------
    corr : PairCorrespondences
        (C_ij, D_ij) on a pair graph (complete or sparse).
    lam : float, optional
        Weight of the L2,1 term of (7); default 1/sqrt(mean degree) (paper).
    method : {"admm", "sdp", "cvxpy"}
        Solver of (7), see :func:`fmapflow.network.recovery.recover_maps`.
    sigma_cut, mu : float
        Truncation of (9) and orthogonality weight of (8).
    shape_ids : sequence of str, optional
        Names of the shapes 0..N-1, stored in the network.

    Returns
    -------
    network : MapNetwork
        X_ij = Y_j^+ Y_i for every pair (eq. 4-5).
    report : dict
        Timings and solver statistics (JSON-serializable).
    """
    res = solve_single_level(corr, lam=lam, method=method, sigma_cut=sigma_cut, mu=mu)
    r = res.report
    log.info("recovery (%s): %d iterations, converged=%s, %.2f s; extraction: latent "
             "dimension %d, %d iterations, %.2f s", method, r["recovery_iterations"],
             r["recovery_converged"], r["recovery_seconds"], r["latent_dim"],
             r["extraction_iterations"], r["extraction_seconds"])
    net = MapNetwork(
        Y=res.Y, Y_pinv=res.Y_pinv, basis_sizes=corr.basis_sizes,
        shape_ids=list(shape_ids) if shape_ids is not None else None,
        meta={"method": method, "lambda": float(res.recovery.lam), "sigma_cut": sigma_cut,
              "mu": mu},
    )
    return net, res.report
