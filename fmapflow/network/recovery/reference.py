"""The reference solver of (7): the problem written in CVXPY.

Solved by the interior-point solver Clarabel (SCS at tight tolerance as fallback).  Small
problems only (:data:`CVXPY_MAX_DIM`).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ...errors import InputError, SolverError
from ..data import PairCorrespondences
from .common import RecoveryResult, _valid_index, log, objective

__all__ = ["CVXPY_MAX_DIM"]

#: Largest dimension sum(K_i) of X that ``method="cvxpy"`` accepts: the conic form of (7)
#: has a PSD cone of size 2M and one second-order cone per correspondence.
CVXPY_MAX_DIM = 60


def _solve_cvxpy(
    corr: PairCorrespondences,
    lam: float,
    *,
    tol: float,
    max_iter: int,
    level: int,
    eps: float = 0.0,
    solver: str = "CLARABEL",
) -> RecoveryResult:
    """(7) written directly in CVXPY over the compact X (sum K_i square), padded after."""
    import cvxpy as cp  # local: slow to import, and only this reference solver needs it

    ks = corr.basis_sizes
    M = int(ks.sum())
    if M > CVXPY_MAX_DIM:
        raise SolverError(
            f"method='cvxpy' is a reference for small problems (sum K_i <= {CVXPY_MAX_DIM}); "
            f"this one has sum K_i = {M}: use method='admm'"
        )
    off = np.concatenate([[0], np.cumsum(ks)])
    Xv = cp.Variable((M, M))
    terms = []
    for p, (i, j) in enumerate(corr.pairs):
        Ki, Kj = int(ks[i]), int(ks[j])
        Cp, Dp = corr.C[p, :Ki], corr.D[p, :Kj]
        cols = np.flatnonzero(np.any(Cp != 0, axis=0) | np.any(Dp != 0, axis=0))
        if cols.size == 0:
            continue
        Xij = Xv[off[j] : off[j] + Kj, off[i] : off[i] + Ki]
        terms.append(cp.sum(cp.norm(Xij @ Cp[:, cols] - Dp[:, cols], 2, axis=0)))
    nuc = cp.normNuc(Xv) - eps * cp.trace(Xv) if eps else cp.normNuc(Xv)
    prob = cp.Problem(cp.Minimize(nuc + lam * cp.sum(cp.hstack(terms))))
    solver = solver.upper()
    attempts = [solver] + (["SCS"] if solver != "SCS" else [])
    last_exc: Exception | None = None
    for name in attempts:
        try:
            if name == "CLARABEL":
                prob.solve(
                    solver=cp.CLARABEL, max_iter=max_iter, tol_gap_abs=tol, tol_gap_rel=tol,
                    tol_feas=tol, verbose=level == logging.INFO,
                )
            elif name == "SCS":
                prob.solve(
                    solver=cp.SCS, eps_abs=tol, eps_rel=tol, max_iters=max(max_iter, 100000),
                    verbose=False,
                )
            else:
                raise InputError(f"unknown cvxpy solver {name!r}: use 'CLARABEL' or 'SCS'")
        except cp.SolverError as exc:
            last_exc = exc
            log.warning("cvxpy solver %s failed (%s)", name, exc)
            continue
        if prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            break
        log.warning("cvxpy solver %s returned status %s", name, prob.status)
    else:
        raise SolverError(f"cvxpy could not solve (7): {last_exc or prob.status}")
    Xc = np.asarray(Xv.value)
    N, K = corr.n_shapes, corr.K
    X = np.zeros((N * K, N * K))
    valid = _valid_index(corr)
    if valid is None:
        X[:] = Xc
    else:
        X[np.ix_(valid, valid)] = Xc
    stats = prob.solver_stats
    iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
    return RecoveryResult(
        X=X,
        objective=objective(X, corr, lam, trace_weight=eps),
        iterations=iters,
        converged=prob.status == cp.OPTIMAL,
        primal_residual=math.nan,
        dual_residual=math.nan,
        history={},
        time=0.0,
        method="cvxpy",
        lam=lam,
        basis_sizes=corr.basis_sizes.copy(),
    )
