"""The reference solver of (12), in CVXPY.

(12) with auxiliary variables ``U_p = A_p X`` or ``Z_p = X B_p`` (whichever is smaller),
so that each second-order cone touches L_k or L_l unknowns instead of all L_l L_k, solved
by Clarabel (interior point, accurate) or SCS.  Seconds for a few pairs at L = K = 30,
up to minutes at 10 pairs: small problems only (benchmarks/README.md, "Inter-latent
problem").
"""

from __future__ import annotations

import logging

import numpy as np

from ..errors import InputError, SolverError


def _solve_cvxpy(
    A: np.ndarray,
    B: np.ndarray,
    D: np.ndarray,
    *,
    tol: float,
    max_iter: int | None,
    solver: str,
    level: int,
) -> tuple[np.ndarray, int, bool]:
    """(12) in CVXPY with auxiliary variables; one vectorized column-norm over all pairs.

    Written directly, every column's cone touches all L_l L_k unknowns (Clarabel: minutes
    for 3 pairs).  With ``U_p = A_p X`` (P K L_k unknowns) or ``Z_p = X B_p`` (P L_l m),
    whichever is smaller, each cone touches only L_k or L_l of them (~10x faster).
    """
    import cvxpy as cp  # local: slow to import, and only this reference solver needs it

    P, K, Ll = A.shape
    Lk, m = B.shape[1], B.shape[2]
    name = str(solver).upper()
    if name not in ("CLARABEL", "SCS"):
        raise InputError(f"unknown cvxpy solver {solver!r}: use 'CLARABEL' or 'SCS'")
    X = cp.Variable((Ll, Lk))
    Dcat = np.concatenate(list(D), axis=1)  # (K, P m)
    if K * Lk <= Ll * m:
        U = cp.Variable((P * K, Lk))
        cons = [U == np.concatenate(list(A), axis=0) @ X]
        res = cp.hstack([U[p * K : (p + 1) * K] @ B[p] for p in range(P)]) - Dcat
    else:
        Z = cp.Variable((Ll, P * m))
        cons = [Z == X @ np.concatenate(list(B), axis=1)]
        res = cp.hstack([A[p] @ Z[:, p * m : (p + 1) * m] for p in range(P)]) - Dcat
    obj = cp.sum(cp.norm(res, 2, axis=0))
    prob = cp.Problem(cp.Minimize(obj), cons)
    verbose = level == logging.INFO
    try:
        if name == "CLARABEL":
            prob.solve(
                solver=cp.CLARABEL, max_iter=max_iter or 200, tol_gap_abs=tol,
                tol_gap_rel=tol, tol_feas=tol, verbose=verbose,
            )
        else:
            prob.solve(
                solver=cp.SCS, eps_abs=tol, eps_rel=tol, max_iters=max_iter or 100000,
                verbose=verbose,
            )
    except cp.SolverError as exc:
        raise SolverError(f"cvxpy/{name} could not solve (12): {exc}") from exc
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or X.value is None:
        raise SolverError(f"cvxpy/{name} returned status {prob.status} for (12)")
    stats = prob.solver_stats
    iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
    return np.asarray(X.value, dtype=np.float64), iters, prob.status == cp.OPTIMAL
