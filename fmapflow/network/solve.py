"""The single-level algorithm (paper section 3.1): recovery (7), then extraction (8)-(9)."""

from __future__ import annotations

import time
from collections.abc import Sequence

from ..log import get_logger
from .data import PairCorrespondences
from .latent import extract_latent
from .mapnet import MapNetwork
from .recovery import recover_maps

__all__ = ["solve_network"]

log = get_logger("fmapflow.network")


def solve_network(
    corr: PairCorrespondences,
    *,
    lam: float | None = None,
    method: str = "admm",
    sigma_cut: float = 0.1,
    mu: float = 100.0,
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
    t0 = time.perf_counter()
    rec = recover_maps(corr, lam=lam, method=method)
    t1 = time.perf_counter()
    log.info(
        "recovery (%s): %d iterations, converged=%s, %.2f s", method, rec.iterations,
        rec.converged, t1 - t0,
    )
    lat = extract_latent(rec.X, corr.basis_sizes, sigma_cut=sigma_cut, mu=mu)
    t2 = time.perf_counter()
    log.info(
        "extraction: latent dimension %d, %d iterations, %.2f s", lat.latent_dim,
        lat.iterations, t2 - t1,
    )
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
    net = MapNetwork(
        Y=lat.Y, Y_pinv=lat.Y_pinv, basis_sizes=corr.basis_sizes,
        shape_ids=list(shape_ids) if shape_ids is not None else None,
        meta={"method": method, "lambda": float(rec.lam), "sigma_cut": sigma_cut, "mu": mu},
    )
    return net, report
