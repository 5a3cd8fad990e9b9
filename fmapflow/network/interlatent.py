"""Initial maps between latent spaces for the multi-level algorithm (paper section 3.2).

For shapes S_i in the sub-collection S_k and S_j in S_l, the map between them factors
through the latent spaces of their groups, eq. (11) of Huang, Wang, Guibas 2014::

    X_ij = Y_{j,l}^+ Xbar_kl Y_{i,k}

and the initial inter-latent map is the robust fit (12) over sampled shape pairs::

    Xbar_kl^init = argmin_X  sum_p || A_p X B_p - D_p ||_{2,1}

with, for the pair p = (i, j): ``A_p = Y_{j,l}^+`` (K x L_l), ``B_p = Y_{i,k} C_ij``
(L_k x m) and ``D_p = D_ij`` (K x m); ``||.||_{2,1}`` is the sum of the column 2-norms and
X is L_l x L_k (maps L_k -> L_l, the convention of :mod:`fmapflow.conventions`).  The paper
uses 60 random pairs per ordered group pair.  All-zero columns of C/D (dropped
correspondences) add a constant zero and are harmless.

Two solvers share one entry point, :func:`interlatent_map`:

``"irls"`` (default, :mod:`~fmapflow.network.interlatent_irls`)
    Iteratively reweighted least squares in numpy: weights ``1 / max(||r_pc||, eps)``
    with ``eps`` annealed (majorize-minimize steps of the Huber-smoothed objective), the
    normal equations grouped by distinct A_p and solved by Cholesky or matrix-free PCG
    (``linear_solver``), and a stop on a certified duality gap; 6-10 iterations at
    tol = 1e-6 on the problems of a multi-level run (timings: benchmarks/README.md,
    "Inter-latent problem").
``"cvxpy"`` (:mod:`~fmapflow.network.interlatent_reference`)
    The reference: (12) in CVXPY with auxiliary variables, solved by Clarabel (interior
    point, accurate) or SCS.  Seconds to minutes: small problems only.

Degenerate data
    If some direction of X is seen by no term (for instance a latent dimension of L_k that
    no B_p excites, or a dimension of L_l outside the range of every A_p), (12) has a
    whole affine set of minimizers.  The IRLS steps carry a tiny proximal ridge
    ``delta ||X - X_prev||_F^2`` (``delta`` = ``ridge`` times the mean diagonal of the
    system, 1e-12 by default): it does not move the fixed points, keeps every solve
    positive definite, and leaves the unseen components at their values in ``x0`` (zero
    by default).  ``"cvxpy"`` ignores ``x0`` and ``ridge``: its interior-point solution
    lies in the relative interior of the optimal set, so it may differ from the IRLS one
    there (the objective values agree).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import InputError
from .interlatent_irls import _Normal, _solve_irls
from .interlatent_reference import _solve_cvxpy
from .linalg import col_norms

__all__ = [
    "InterlatentResult",
    "interlatent_map",
    "interlatent_objective",
    "interlatent_problem",
]

log = logging.getLogger("fmapflow.network")

Method = Literal["irls", "cvxpy"]
LinearSolver = Literal["auto", "cholesky", "cg"]

#: Default ``tol`` of the irls solver (relative objective change and certified gap).
DEFAULT_TOL = 1e-6


@dataclass(frozen=True)
class InterlatentResult:
    """Output of :func:`interlatent_map`.

    Attributes
    ----------
    X : ndarray, shape (L_l, L_k)
        The inter-latent map Xbar_kl^init : L_k -> L_l of (12).
    objective : float
        Value of (12) at ``X`` (exact, not smoothed).
    iterations : int
        IRLS iterations, or interior-point/ADMM iterations of the conic solver.
    converged : bool
        True iff the stopping rule was met before ``max_iter``.
    method : str
        ``"irls"`` or ``"cvxpy"``.
    seconds : float
        Wall time (set-up included).
    gap : float
        irls: the relative duality gap at the end (a certified bound
        ``(objective - optimum) / objective <= gap`` up to the tiny ridge residual); NaN for
        cvxpy.
    cg_iterations : int
        irls: total PCG iterations (IRLS steps with the CG linear solver, and the tangent
        certificate, which always uses PCG); 0 for cvxpy.
    groups : int
        Number of distinct A's the solver worked with (J).
    """

    X: np.ndarray
    objective: float
    iterations: int
    converged: bool
    method: str
    seconds: float
    gap: float = math.nan
    cg_iterations: int = 0
    groups: int = 0


# --------------------------------------------------------------------------------------
# Problem helpers
# --------------------------------------------------------------------------------------


def interlatent_problem(
    Y_pinv_dst: np.ndarray, Y_src: np.ndarray, C: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack the data (A, B, D) of problem (12) from per-pair latent maps.

    Parameters
    ----------
    Y_pinv_dst : ndarray, shape (P, K, L_l)
        ``Y_{j,l}^+`` of the target shape j of every sampled pair p = (i, j).
    Y_src : ndarray, shape (P, L_k, K)
        ``Y_{i,k}`` of the source shape i.
    C : ndarray, shape (P, K, m)
        Functional correspondences C_ij on the source shapes.
    D : ndarray, shape (P, K, m)
        Functional correspondences D_ij on the target shapes.

    Returns
    -------
    A : ndarray, shape (P, K, L_l)
        ``A_p = Y_{j,l}^+``.
    B : ndarray, shape (P, L_k, m)
        ``B_p = Y_{i,k} C_ij``.
    D : ndarray, shape (P, K, m)
        ``D_p = D_ij``.
    """
    A = _as_stack(Y_pinv_dst, "Y_pinv_dst")
    Ys = _as_stack(Y_src, "Y_src")
    C = _as_stack(C, "C")
    D = _as_stack(D, "D")
    P = A.shape[0]
    for name, arr in (("Y_src", Ys), ("C", C), ("D", D)):
        if arr.shape[0] != P:
            raise InputError(f"{name} has {arr.shape[0]} pairs, Y_pinv_dst has {P}")
    if Ys.shape[2] != C.shape[1]:
        raise InputError(
            f"Y_src is (P, L_k, K) = {Ys.shape} but C is (P, K, m) = {C.shape}: K differs"
        )
    if D.shape[1] != A.shape[1] or D.shape[2] != C.shape[2]:
        raise InputError(
            f"D must be (P, K, m) = {(P, A.shape[1], C.shape[2])} to match Y_pinv_dst "
            f"{A.shape} and C {C.shape}, got {D.shape}"
        )
    return A, Ys @ C, D


def interlatent_objective(
    X: np.ndarray, A: np.ndarray, B: np.ndarray, D: np.ndarray,
    target: np.ndarray | None = None,
) -> float:
    """Evaluate (12): ``sum_p ||A_p X B_p - D_p||_{2,1}``.

    Parameters
    ----------
    X : ndarray, shape (L_l, L_k)
    A : ndarray, shape (P, K, L_l), or (J, K, L_l) with ``target``
    B : ndarray, shape (P, L_k, m)
    D : ndarray, shape (P, K, m)
    target : array of int, shape (P,), optional
        Pair p uses ``A[target[p]]`` (see :func:`interlatent_map`).

    Returns
    -------
    float
    """
    Au, t, B, D = _check_grouped(A, B, D, np.arange(len(B)) if target is None else target)
    X = _check_x(X, Au.shape[2], B.shape[1], "X")
    return float(col_norms((Au @ X)[t] @ B - D).sum())


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------


def interlatent_map(
    A: np.ndarray,
    B: np.ndarray,
    D: np.ndarray,
    *,
    method: Method = "irls",
    tol: float | None = None,
    max_iter: int | None = None,
    x0: np.ndarray | None = None,
    ridge: float = 1e-12,
    solver: str = "CLARABEL",
    verbose: bool = False,
    target: np.ndarray | None = None,
    linear_solver: LinearSolver = "auto",
) -> InterlatentResult:
    """Solve problem (12): the initial map between two latent spaces.

    Parameters
    ----------
    A : ndarray, shape (P, K, L_l), or (J, K, L_l) with ``target``
        ``A_p = Y_{j,l}^+`` for the sampled pairs p = (i in S_k, j in S_l).  Stacked
        (P, ...) A's that are exactly equal (the same target shape j) are detected and
        grouped automatically.
    B : ndarray, shape (P, L_k, m)
        ``B_p = Y_{i,k} C_ij``.
    D : ndarray, shape (P, K, m)
        ``D_p = D_ij``.  See :func:`interlatent_problem` to build (A, B, D).
    method : {"irls", "cvxpy"}
        Solver (see the module docstring).
    tol : float, optional
        irls (default ``DEFAULT_TOL`` = 1e-6): stop when the relative change of the
        objective over the last iteration and the certified relative duality gap are both
        below ``tol``.  The dual points (``G_pc = w_pc r_pc``, weights of the step and
        residuals after it, or the unit residual directions) are corrected onto the dual
        equality ``sum_p A_p^T G_p B_p^T = 0`` and scaled into the unit balls, so
        ``(objective - dual) / objective`` bounds the relative suboptimality (reported as
        ``InterlatentResult.gap``; the residual of the correction's linear solve is
        charged to it to first order).  cvxpy
        (default 1e-9): the solver's gap/feasibility tolerances.
    max_iter : int, optional
        Iteration cap (irls 500, cvxpy: Clarabel 200, SCS 100000).  Reaching it sets
        ``converged=False`` (and logs a warning).
    x0 : ndarray, shape (L_l, L_k), optional
        Warm start of the IRLS (e.g. the solution for a neighbouring sample of pairs); also
        the anchor of the components of X that the data do not determine (see the module
        docstring).  Default: the least-squares solution (its unseen components zero).
    ridge : float
        irls: relative weight ``delta / mean(diag H)`` of the proximal tie-break ridge (see
        the module docstring), >= 0.  A singular system raises it automatically.  Ignored
        by cvxpy.
    solver : {"CLARABEL", "SCS"}
        cvxpy only: the conic solver.
    verbose : bool
        Log progress at INFO instead of DEBUG (logger ``fmapflow.network``).
    target : array of int, shape (P,), optional
        With A of shape (J, K, L_l): pair p uses ``A[target[p]]`` (the distinct target
        shapes' pseudo-inverses, stored once).  Given explicitly, no automatic grouping is
        attempted (``target=np.arange(P)`` with stacked A turns it off).
    linear_solver : {"auto", "cholesky", "cg"}
        irls: how each weighted least-squares step (and the dual projection of the
        certificate) is solved -- Cholesky of the dense (L_l L_k)^2 normal matrix, or
        matrix-free PCG on X (see :mod:`~fmapflow.network.interlatent_irls`).  "auto": "cg" when
        ``L_l L_k > 400``.  Ignored by cvxpy.

    Returns
    -------
    InterlatentResult

    Raises
    ------
    InputError
        Inconsistent shapes, non-finite values, unknown method or solver, bad options.
    SolverError
        The conic solver failed (cvxpy).
    """
    Au, t, B, D = _check_grouped(A, B, D, target)
    Ll, Lk = Au.shape[2], B.shape[1]
    if linear_solver not in ("auto", "cholesky", "cg"):
        raise InputError(
            f"unknown linear_solver {linear_solver!r}: use 'auto', 'cholesky' or 'cg'"
        )
    mode = linear_solver if linear_solver != "auto" else ("cg" if Ll * Lk > 400 else "cholesky")
    if x0 is not None:
        x0 = _check_x(x0, Ll, Lk, "x0")
    if not (ridge >= 0 and math.isfinite(ridge)):
        raise InputError(f"ridge must be a finite number >= 0, got {ridge}")
    if tol is not None and not (tol > 0 and math.isfinite(tol)):
        raise InputError(f"tol must be positive, got {tol}")
    if max_iter is not None and (int(max_iter) != max_iter or max_iter < 1):
        raise InputError(f"max_iter must be a positive integer, got {max_iter}")
    level = logging.INFO if verbose else logging.DEBUG
    t0 = time.perf_counter()
    nrm = _Normal(Au, t, B, D)
    cg_iters = 0
    if method == "irls":
        X, iters, conv, gap, cg_iters = _solve_irls(
            nrm, tol=DEFAULT_TOL if tol is None else float(tol), max_iter=max_iter or 500,
            x0=x0, ridge=ridge, level=level, mode=mode,
        )
    elif method == "cvxpy":
        X, iters, conv = _solve_cvxpy(
            Au[t], B, D, tol=1e-9 if tol is None else float(tol), max_iter=max_iter,
            solver=solver, level=level,
        )
        gap = math.nan
    else:
        raise InputError(f"unknown method {method!r}: use 'irls' or 'cvxpy'")
    obj = float(col_norms(nrm.residual(X)).sum())
    seconds = time.perf_counter() - t0
    log.log(
        level, "interlatent_map[%s]: P=%d (J=%d distinct A) L=%dx%d m=%d -> objective %.10g "
        "in %d iterations (%d CG), %.3f s (converged=%s)", method, B.shape[0], Au.shape[0],
        Ll, Lk, B.shape[2], obj, iters, cg_iters, seconds, conv,
    )
    return InterlatentResult(
        X=X, objective=obj, iterations=iters, converged=conv, method=method,
        seconds=seconds, gap=gap, cg_iterations=cg_iters, groups=int(Au.shape[0]),
    )


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------


def _as_stack(a, name: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} is not a numeric array: {exc}") from None
    if arr.ndim != 3:
        raise InputError(f"{name} must be a stacked 3-d array (P, rows, cols), got {arr.shape}")
    if arr.shape[0] == 0 or 0 in arr.shape[1:]:
        raise InputError(f"{name} is empty: shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name} has NaN or infinite entries")
    return arr


def _check_problem(A, B, D) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A = _as_stack(A, "A")
    B = _as_stack(B, "B")
    D = _as_stack(D, "D")
    P, K, Ll = A.shape
    if B.shape[0] != P or D.shape[0] != P:
        raise InputError(
            f"A, B, D must have the same number of pairs, got {P}, {B.shape[0]}, {D.shape[0]}"
        )
    m = B.shape[2]
    if D.shape != (P, K, m):
        raise InputError(
            f"D must be (P, K, m) = {(P, K, m)} to match A {A.shape} (P, K, L_l) and "
            f"B {B.shape} (P, L_k, m), got {D.shape}"
        )
    return A, B, D


def _check_grouped(A, B, D, target) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate (A, B, D[, target]) -> distinct A's (J, K, L_l), target (P,), B, D."""
    if target is None:
        A, B, D = _check_problem(A, B, D)
        Au, t = _group_rows(A)
        return Au, t, B, D
    Au = _as_stack(A, "A")
    B = _as_stack(B, "B")
    D = _as_stack(D, "D")
    P = B.shape[0]
    t_raw = np.asarray(target)
    if t_raw.shape != (P,) or not np.issubdtype(t_raw.dtype, np.integer):
        raise InputError(
            f"target must be an integer array of shape (P,) = ({P},), got "
            f"{t_raw.dtype} {t_raw.shape}"
        )
    t = t_raw.astype(np.intp)
    if (t < 0).any() or (t >= Au.shape[0]).any():
        raise InputError(f"target entries must lie in [0, {Au.shape[0]}) (the rows of A)")
    _check_problem(Au[t], B, D)
    return Au, t, B, D


def _group_rows(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exactly equal A_p's -> distinct A's (J, K, L_l) and the index (P,) of each."""
    P = A.shape[0]
    first: dict[bytes, int] = {}
    t = np.empty(P, dtype=np.intp)
    keep = []
    for p in range(P):
        key = np.ascontiguousarray(A[p]).tobytes()
        j = first.get(key)
        if j is None:
            j = first[key] = len(keep)
            keep.append(p)
        t[p] = j
    return (A if len(keep) == P else A[keep]), t


def _check_x(X, Ll: int, Lk: int, name: str) -> np.ndarray:
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} is not a numeric array: {exc}") from None
    if X.shape != (Ll, Lk):
        raise InputError(f"{name} must be (L_l, L_k) = {(Ll, Lk)}, got {X.shape}")
    if not np.isfinite(X).all():
        raise InputError(f"{name} has NaN or infinite entries")
    return X
