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

``"irls"`` (default)
    Iteratively reweighted least squares in numpy.  Each iteration minimizes the weighted
    quadratic ``sum_p sum_c w_pc ||A_p X b_pc - d_pc||^2`` with
    ``w_pc = 1 / max(||r_pc||, eps)``; that is the majorize-minimize step of the
    Huber-smoothed objective, so the smoothed objective decreases monotonically.  ``eps``
    is annealed by 10 per iteration from the median residual down to a floor (1e-12 times
    the mean column norm of D).

    Shared targets.  In the multi-level run the P = 60 pairs come from 8 x 8 shapes and
    ``A_p = Y_j^+`` depends only on the target shape j: exactly equal A_p's are grouped
    (or given once, ``A`` of shape (J, K, L_l) with ``target``), so the normal operator
    is ``X -> sum_j G_j X M_j`` with ``G_j = A_j^T A_j`` and
    ``M_j = sum_{t(p)=j} B_p W_p B_p^T`` -- J ~ 8 terms instead of P.

    Linear solves (``linear_solver``).  "cholesky": the (L_l L_k)^2 normal matrix
    ``sum_j G_j (x) M_j`` is assembled and factored (the original path; ~0.1 s per
    factorization at L = 40).  "cg" (the "auto" choice when L_l L_k > 400):
    matrix-free preconditioned conjugate gradients on X, warm-started from the previous
    iterate, to relative residual 1e-13; the preconditioner is the nearest Kronecker
    product ``G* (x) M*`` of the operator (exact for J = 1), inverted by
    eigendecompositions; ~10-20 CG iterations of ~0.1 ms per IRLS step.

    Stopping.  Once the relative objective change is below ``tol`` the duality gap is
    certified (see :func:`interlatent_map`) with, cheapest first: the projection of
    ``W R`` onto the dual equality, the same with the exactly fitted columns freed, and
    the tangent dual of :func:`_tangent_gap` (unit residual directions corrected
    orthogonally to themselves, by a Newton-type PCG solve), whose gap is of the order of
    the true -- quadratic -- suboptimality instead of the linear stationarity residual;
    it certifies tol = 1e-6 several iterations earlier on real inter-latent problems,
    where no column fits exactly.  Every candidate is a feasible dual point up to the
    residual of its linear solve, which is charged to the gap (``||E||_F ||X||_F``).

    Measured (one core, OPENBLAS_NUM_THREADS=1): problems captured from a real 60-shape
    multi-level run (P = 60, K = 30, L = 30-36, 8 targets): the original code took
    1.0-2.7 s and 15-18 iterations (two of six stalled at gap ~5e-5), this one
    0.05-0.12 s and 6-10 iterations, all certified at tol = 1e-6; the run-structured
    planted benchmark at L = 40 (benchmarks/bench_interlatent.py): 0.04-0.08 s, against
    ~1 s for the dense path in the same run (12x noisy, 23x noise-free).  Slowly
    converging cases (no column fits exactly, tight tol) need ~25 iterations for
    tol = 1e-9.
``"cvxpy"``
    The reference: (12) in CVXPY with auxiliary variables ``U_p = A_p X`` or
    ``Z_p = X B_p`` (whichever is smaller), so that each second-order cone touches L_k or
    L_l unknowns instead of all L_l L_k, solved by Clarabel (interior point, accurate) or
    SCS.  About a second for a few small pairs, ~10 s for 3 pairs at L = K = 30, tens of
    seconds to minutes at 10 pairs.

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
import scipy.linalg as sla

from ..errors import InputError, SolverError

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
    return float(_col_norms((Au @ X)[t] @ B - D).sum())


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
        matrix-free PCG on X (see the module docstring).  "auto": "cg" when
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
    obj = float(_col_norms(nrm.residual(X)).sum())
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


def _col_norms(R: np.ndarray) -> np.ndarray:
    """Column 2-norms of stacked (P, K, m) matrices -> (P, m)."""
    return np.sqrt(np.einsum("pkm,pkm->pm", R, R))


# --------------------------------------------------------------------------------------
# IRLS
# --------------------------------------------------------------------------------------


class _Normal:
    """Weighted normal equations of (12), grouped by distinct A.

    ``Au`` (J, K, L_l) are the distinct A's and ``t`` (P,) the index of each pair's, so
    that the normal operator is ``X -> sum_j G_j X M_j`` with ``G_j = Au_j^T Au_j`` and
    ``M_j = sum_{t(p) = j} B_p W_p B_p^T``.  In vec(X) (row-major, index a L_k + b) it is
    ``H = sum_j G_j (x) M_j``.
    """

    def __init__(self, Au: np.ndarray, t: np.ndarray, B: np.ndarray, D: np.ndarray):
        self.Au, self.t, self.B, self.D = Au, t, B, D
        self.J, _, self.Ll = Au.shape
        self.P, self.Lk = B.shape[0], B.shape[1]
        self.n = self.Ll * self.Lk
        self.G = Au.transpose(0, 2, 1) @ Au  # (J, L_l, L_l)
        self.Gflat = self.G.reshape(self.J, -1)
        self.Ggram = self.Gflat @ self.Gflat.T
        self.trG = np.trace(self.G, axis1=1, axis2=2)
        self.AtD = Au.transpose(0, 2, 1)[t] @ D  # (P, L_l, m)
        self.BT = np.ascontiguousarray(B.transpose(0, 2, 1))
        self.BTflat = self.BT.reshape(-1, self.Lk)  # (P m, L_k)
        self.Auflat = Au.reshape(-1, self.Ll)  # (J K, L_l)
        self.ind = np.zeros((self.J, self.P))
        self.ind[t, np.arange(self.P)] = 1.0
        # B concatenated group by group, (L_k, P m), for one syrk per M_j.
        self.perm = np.argsort(t, kind="stable")
        self.Bcat = np.ascontiguousarray(B[self.perm].transpose(1, 0, 2).reshape(self.Lk, -1))
        m = B.shape[2]
        ends = np.cumsum(np.bincount(t, minlength=self.J)) * m
        self.spans = list(zip(np.r_[0, ends[:-1]].tolist(), ends.tolist(), strict=True))
        self.AtDcat = np.ascontiguousarray(
            self.AtD[self.perm].transpose(1, 0, 2).reshape(self.Ll, -1)
        )
        self._prec_G: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- the weighted system -----------------------------------------------------------
    def terms(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``M_j`` (J, L_k, L_k) and rhs ``sum_p A_p^T D_p W_p B_p^T`` (L_l, L_k)."""
        sw = np.sqrt(w[self.perm].ravel())
        Bs = self.Bcat * sw
        Mj = np.empty((self.J, self.Lk, self.Lk))
        for j, (a, b) in enumerate(self.spans):
            Bj = Bs[:, a:b]
            Mj[j] = Bj @ Bj.T
        rhs = (self.AtDcat * sw) @ Bs.T
        return Mj, rhs

    def ridge_delta(self, Mj: np.ndarray, ridge: float) -> float:
        tr = float(self.trG @ np.trace(Mj, axis1=1, axis2=2))
        return ridge * max(tr / self.n, np.finfo(float).tiny)

    def dense(self, Mj: np.ndarray) -> np.ndarray:
        """H (n, n): ``H[(a, b), (c, d)] = sum_j G_j[a, c] M_j[b, d]``."""
        Ll, Lk = self.Ll, self.Lk
        return (self.Gflat.T @ Mj.reshape(self.J, -1)).reshape(Ll, Ll, Lk, Lk).transpose(
            0, 2, 1, 3
        ).reshape(self.n, self.n)

    def apply(self, X: np.ndarray, Mj: np.ndarray, delta: float) -> np.ndarray:
        return ((self.G @ X) @ Mj).sum(axis=0) + delta * X

    def solve(
        self, Mj: np.ndarray, rhs: np.ndarray, delta: float, X0: np.ndarray, mode: str,
        cg_tol: float, stats: dict,
    ) -> np.ndarray:
        """Solve ``sum_j G_j X M_j + delta X = rhs`` (Cholesky of H, or PCG from X0)."""
        if mode == "cholesky":
            H = self.dense(Mj)
            x = sla.cho_solve(_factor_spd(H, delta), rhs.ravel(), check_finite=False)
            return x.reshape(self.Ll, self.Lk)
        return _pcg(
            lambda X: self.apply(X, Mj, delta), rhs, X0, self.preconditioner(Mj, delta),
            cg_tol, stats,
        )

    def preconditioner(self, Mj: np.ndarray, delta: float):
        """Inverse of the nearest Kronecker product ``G* (x) M* + delta I`` of H.

        ``H = sum_j vec(G_j) vec(M_j)^T`` after the Van Loan-Pitsianis rearrangement, a
        rank-J matrix; ``G* = sum a_j G_j``, ``M* = sum b_j M_j`` is its best rank-1
        approximation (alternating least squares on the J x J Gram matrices), computed at
        the first call; later calls keep G* (and its eigendecomposition) and update
        ``M* = sum_j b_j M_j`` with the same b (the best M* for that G*).  One term
        (J = 1) is solved exactly; ``G* X M* + delta X = R`` costs one L_k x L_k
        eigendecomposition per system.
        """
        J = self.J
        if self._prec_G is not None:
            b, lam, Q = self._prec_G
        else:
            Mflat = Mj.reshape(J, -1)
            Mgram = Mflat @ Mflat.T
            a = np.ones(J)
            b = np.ones(J)
            for _ in range(4 if J > 1 else 1):
                b = self.Ggram @ a / max(float(a @ self.Ggram @ a), np.finfo(float).tiny)
                a = Mgram @ b / max(float(b @ Mgram @ b), np.finfo(float).tiny)
            lam, Q = np.linalg.eigh(np.tensordot(a, self.G, 1))
            # with G* fixed, the best M* for it is sum_j b_j M_j, b = Ggram a / a'Ggram a
            b = self.Ggram @ a / max(float(a @ self.Ggram @ a), np.finfo(float).tiny)
            self._prec_G = (b, lam, Q)
        sig, S = np.linalg.eigh(np.tensordot(b, Mj, 1))
        den = np.outer(np.maximum(lam, 0.0), np.maximum(sig, 0.0)) + delta
        den = np.maximum(den, 1e-14 * max(float(den.max()), np.finfo(float).tiny))
        QT, ST = Q.T, S.T

        def prec(R: np.ndarray) -> np.ndarray:
            return Q @ (((QT @ R) @ S) / den) @ ST

        return prec

    # -- residuals and the adjoint -----------------------------------------------------
    def residual(self, X: np.ndarray) -> np.ndarray:
        return self.apply_A(X) - self.D

    def apply_A(self, X: np.ndarray) -> np.ndarray:
        """``A_p X B_p`` for every p, (P, K, m)."""
        return (self.Au @ X)[self.t] @ self.B

    def adjoint(self, Gd: np.ndarray) -> np.ndarray:
        """``sum_p A_p^T Gd_p B_p^T`` (L_l, L_k)."""
        F = (self.ind @ (Gd @ self.BT).reshape(self.P, -1)).reshape(self.J, -1, self.Lk)
        return self.Auflat.T @ F.reshape(-1, self.Lk)


def _pcg(op, b: np.ndarray, x: np.ndarray, prec, tol: float, stats: dict) -> np.ndarray:
    """Preconditioned conjugate gradients on matrices, from x, to ``||r|| <= tol ||b||``.

    Stops early when the residual stagnates (no new minimum for 20 iterations) and
    returns the iterate of least residual; counts the iterations in ``stats["cg"]``.
    """
    bn = float(np.linalg.norm(b))
    if bn == 0.0:
        return np.zeros_like(b)
    r = b - op(x)
    rn = float(np.linalg.norm(r))
    best_x, best_rn, since = x, rn, 0
    maxit = 4 * b.size
    z = prec(r)
    p = z
    rz = float(np.vdot(r, z))
    k = 0
    while rn > tol * bn and k < maxit and since < 20 and rz > 0:
        k += 1
        q = op(p)
        pq = float(np.vdot(p, q))
        if not pq > 0:
            break
        alpha = rz / pq
        x = x + alpha * p
        r = r - alpha * q
        if k % 50 == 0:  # curb the drift of the recurrence
            r = b - op(x)
        rn = float(np.linalg.norm(r))
        if rn < best_rn:
            best_x, best_rn, since = x, rn, 0
        else:
            since += 1
        z = prec(r)
        rz_new = float(np.vdot(r, z))
        p = z + (rz_new / rz) * p
        rz = rz_new
    stats["cg"] = stats.get("cg", 0) + k
    return best_x


def _factor_spd(H: np.ndarray, delta: float):
    """Cholesky factor of ``H + delta I`` (H is overwritten), growing delta if needed."""
    n = H.shape[0]
    diag = np.arange(n)
    base = H[diag, diag].copy()
    scale = max(float(base.mean()), np.finfo(float).tiny)
    for _ in range(10):
        H[diag, diag] = base + delta
        try:
            return sla.cho_factor(H, lower=False, check_finite=False, overwrite_a=False)
        except np.linalg.LinAlgError:
            delta = max(delta * 100.0, 1e-14 * scale)
    raise SolverError("interlatent irls: the normal equations are not positive definite")


def _solve_irls(
    nrm: _Normal,
    *,
    tol: float,
    max_iter: int,
    x0: np.ndarray | None,
    ridge: float,
    level: int,
    mode: str,
    eps_decay: float = 0.1,
    eps_min_rel: float = 1e-12,
    cg_tol: float = 1e-13,
) -> tuple[np.ndarray, int, bool, float, int]:
    """IRLS with eps continuation and a duality-gap stop (see :func:`interlatent_map`).

    Step: ``X+ = argmin sum w_pc ||A_p X b_pc - d_pc||^2 + delta ||X - X_prev||^2`` with
    ``w = 1/max(||r||, eps)``, then ``eps <- max(eps_decay eps, eps_min)``; the step is
    solved by Cholesky of the dense normal matrix or by PCG warm-started at X_prev
    (``mode``), to relative residual ``cg_tol``.

    Stop: the gap of the dual point ``G = W R+`` (its residual in the dual equality
    accounted for, see :func:`_gap`), then -- once it, or eps reaching its floor, and the
    relative objective change are below ``tol`` -- the certified gap of
    :func:`_certified_gap` (normally once).  Three failed certifications at the eps floor
    stop the loop with ``converged=False``.  Returns (X, iterations, converged, gap, CG
    iterations).
    """
    Ll, Lk = nrm.Ll, nrm.Lk
    B, D = nrm.B, nrm.D
    P, m = B.shape[0], B.shape[2]
    stats: dict = {}
    dnorm = _col_norms(D)
    live = (dnorm > 0) | (_col_norms(B) > 0)
    nz = dnorm > 0
    # Scale of the data: mean norm of the non-zero columns of D (1 if D == 0).
    dscale = float(dnorm[nz].mean()) if nz.any() else 1.0
    eps_min = eps_min_rel * dscale
    tiny = np.finfo(float).tiny
    if x0 is None:
        # Least-squares start (unit weights); the ridge keeps unseen components at 0.
        Mj, rhs0 = nrm.terms(np.ones((P, m)))
        d0 = nrm.ridge_delta(Mj, ridge)
        X = nrm.solve(Mj, rhs0, d0, np.zeros((Ll, Lk)), mode, cg_tol, stats)
    else:
        X = x0.copy()
    R = nrm.residual(X)
    r = _col_norms(R)
    # Start eps at a typical residual of the live columns.
    eps = max(float(np.median(r[live])) if live.any() else 0.0, eps_min)
    f_prev = float(r.sum())
    gap = math.inf
    converged = False
    stalled = 0
    best = math.inf
    # Certify once the relative objective change is below ``trigger``; the (costlier)
    # tangent certificate once it is below ``tangent_trigger`` (it is typically ~30 times
    # the change, measured on real inter-latent problems).
    trigger, tangent_trigger = tol, tol / 20.0
    it = 0
    for it in range(1, max_iter + 1):
        w = 1.0 / np.maximum(r, eps)
        Mj, rhs = nrm.terms(w)
        delta = nrm.ridge_delta(Mj, ridge)
        X = nrm.solve(Mj, rhs + delta * X, delta, X, mode, cg_tol, stats)
        R = nrm.residual(X)
        r = _col_norms(R)
        f = float(r.sum())
        change = abs(f_prev - f) / max(f, tiny)
        f_prev = f
        if f <= 1e-13 * dscale * P * m:
            # Exact fit (consistent data): optimal, the relative gap is meaningless.
            converged, gap = True, 0.0
            break
        # Cheap gap (a trigger only): G = W R is dual feasible up to the ridge term and
        # the solve residual, which are ignored here.
        G = R * w[:, None, :]
        gap = _gap(nrm, f, G, None)
        if it == 1 or it % 10 == 0:
            log.log(
                level, "irls it %3d: objective %.12g gap %.2e change %.2e eps %.2e",
                it, f, gap, change, eps,
            )
        if change <= trigger:
            # Certified gaps (module docstring), cheapest first; each is a valid bound.
            gap = _certified_gap(nrm, f, G, X, np.ones((P, m), dtype=bool), ridge, mode, stats)
            if gap > tol:
                gap = min(
                    gap,
                    _certified_gap(nrm, f, G, X, live & (r <= eps), ridge, mode, stats),
                )
            stuck = eps <= eps_min and stalled >= 2  # before giving up, try it anyway
            if gap > tol and (change <= tangent_trigger or stuck):
                free = ~live | (r <= max(eps, 1e-8 * dscale))
                tgap = _tangent_gap(nrm, f, R, r, X, free, ridge, stats)
                gap = min(gap, tgap)
                # It shrinks like the objective change: retry once that has fallen by
                # tgap / tol.
                tangent_trigger = change * tol / max(tgap, tol)
            if gap <= tol:
                converged = True
                break
            # Stalled: at the eps floor without halving the certified gap.
            stalled = stalled + 1 if (eps <= eps_min and gap > 0.5 * best) else 0
            best = min(best, gap)
            if stalled >= 3 and stuck:
                break
        eps = max(eps * eps_decay, eps_min)
    if not converged:
        log.warning(
            "interlatent irls stopped after %d iterations (max_iter=%d) before "
            "convergence (gap %.2e, tol %.1e)", it, max_iter, gap, tol,
        )
    return X, it, converged, gap, stats.get("cg", 0)


def _gap(nrm: _Normal, f: float, G: np.ndarray, X: np.ndarray | None) -> float:
    """Relative duality gap of (12) at primal value f for the dual direction G.

    The dual of (12) is ``max -<G, D>`` over ``||g_pc|| <= 1`` and
    ``E(G) = sum_p A_p^T G_p B_p^T = 0``; G is scaled into the balls here.  Given X, a
    residual E != 0 (round-off, solve tolerance) enters the Lagrangian bound
    ``f(X*) >= -<G, D> + <E, X*>`` as ``-||E||_F ||X||_F`` (X* ~ X to first order);
    ``X=None`` ignores it.
    """
    s = max(1.0, float(_col_norms(G).max()))
    dual = -float(np.einsum("pkm,pkm->", G, nrm.D))
    if X is not None:
        dual -= float(np.linalg.norm(nrm.adjoint(G))) * float(np.linalg.norm(X))
    return max(f - dual / s, 0.0) / max(f, np.finfo(float).tiny)


def _certified_gap(
    nrm: _Normal, f: float, G: np.ndarray, X: np.ndarray, mask: np.ndarray, ridge: float,
    mode: str, stats: dict,
) -> float:
    """Relative gap of a dual point made feasible by a least-norm correction.

    The columns in ``mask`` are replaced by ``g_pc = (G_p - A_p Lam B_p)_c`` (masked
    columns of G first zeroed unless every column is masked), where Lam solves
    ``sum_{c in mask} (A_p^T A_p) Lam (b_pc b_pc^T) = sum_p A_p^T G_p B_p^T``, so that
    ``sum_p A_p^T G_p B_p^T = 0`` up to the solve residual, which :func:`_gap` accounts
    for; it then scales G into the unit balls.
    With every column masked this is the orthogonal projection of G onto the dual
    equality (right when eps is above round-off), with the columns in the quadratic
    region of the smoothing masked it recomputes their duals from the others (right when
    their residuals are at round-off and ``r / eps`` is noise).
    """
    if not mask.any():
        return math.inf
    Gm = G.copy()
    if not mask.all():
        Gm[np.broadcast_to(mask[:, None, :], G.shape)] = 0.0
    S = nrm.adjoint(Gm)
    Mj, _ = nrm.terms(mask.astype(float))
    delta = nrm.ridge_delta(Mj, ridge)
    Lam = nrm.solve(Mj, S, delta, np.zeros_like(S), mode, 1e-15, stats)
    Gm -= nrm.apply_A(Lam) * mask[:, None, :]
    return _gap(nrm, f, Gm, X)


def _tangent_gap(
    nrm: _Normal, f: float, R: np.ndarray, r: np.ndarray, X: np.ndarray, free: np.ndarray,
    ridge: float, stats: dict, cg_tol: float = 1e-11,
) -> float:
    """Relative gap of the dual point ``u_pc = r_pc / ||r_pc||`` corrected in the tangent
    spaces of the unit spheres.

    The columns not in ``free`` start at their unit residual directions ``u_pc`` (the
    subgradient of (12) at X), the ``free`` ones (residual ~ 0, dual anywhere in the ball)
    at 0.  The correction ``g_pc = u_pc - P_pc (A_p Lam B_p)_c`` with
    ``P_pc = I - u_pc u_pc^T`` (identity on free columns) makes
    ``sum_p A_p^T G_p B_p^T = 0``: Lam solves the Newton-type system
    ``sum_p A_p^T P_p(A_p Lam B_p) B_p^T = sum_p A_p^T U_p B_p^T`` by PCG (operator: the
    unit-weight Kronecker sum minus a term of rank one per column, through two
    (L, P m) products).  As the correction is orthogonal to u_pc,
    ``||g_pc||^2 = 1 + ||delta_pc||^2``: scaling into the balls costs only
    O(||delta||^2), so this gap is of the order of the (quadratic) suboptimality instead
    of the (linear) stationarity residual of :func:`_certified_gap`.
    """
    keep = ~free
    U = np.where(keep[:, None, :], R / np.where(keep, r, 1.0)[:, None, :], 0.0)
    # A_p^T U_p in the grouped column order of nrm.Bcat, (L_l, P m).
    Ut = (nrm.Au.transpose(0, 2, 1)[nrm.t] @ U)[nrm.perm]
    Ut = np.ascontiguousarray(Ut.transpose(1, 0, 2).reshape(nrm.Ll, -1))
    Bcat, BcatT = nrm.Bcat, nrm.Bcat.T
    Mj, _ = nrm.terms(np.ones_like(r))
    delta = nrm.ridge_delta(Mj, ridge)

    def op(V: np.ndarray) -> np.ndarray:
        sc = np.einsum("ac,ac->c", Ut, V @ Bcat)
        return nrm.apply(V, Mj, delta) - (Ut * sc) @ BcatT

    E = nrm.adjoint(U)
    Lam = _pcg(op, E, np.zeros_like(E), nrm.preconditioner(Mj, delta), cg_tol, stats)
    Y = nrm.apply_A(Lam)
    G = U - (Y - U * np.einsum("pkm,pkm->pm", U, Y)[:, None, :])
    return _gap(nrm, f, G, X)


# --------------------------------------------------------------------------------------
# CVXPY reference
# --------------------------------------------------------------------------------------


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
    import cvxpy as cp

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
