"""Low-rank recovery of the map-network matrix X (paper section 3.1, eq. 7).

Problem (7) of Huang, Wang, Guibas 2014::

    X* = argmin_X ||X||_* + lam * sum_{(i,j) in G} ||X_ij C_ij - D_ij||_{2,1}

X is the (N K) x (N K) block matrix of :mod:`fmapflow.conventions` (block row j, block column
i holds X_ij : F_i -> F_j, padded to K = max K_i, padded rows/columns fixed at zero).
``||A||_{2,1}`` is the sum of the column 2-norms of A.  Blocks outside the graph and the
diagonal blocks carry no data: only the nuclear norm acts on them.

Trace tie-break
    With free diagonal blocks (7) can have a whole face of minimizers: a latent function
    shared by exactly two shapes i, j gives the same nuclear norm whether X holds it as
    the consistent rank-1 term (diagonal blocks filled, X_ii = Y_i^+ Y_i, singular value 2)
    or as the rank-2 anti-diagonal pair (X_ii = 0, singular values 1, 1); for N = 2 every
    solution ties this way.  The solver then returns an arbitrary point of that face, which
    is not of the form (6), and the extraction (8)-(9) finds too many latent functions.  We
    therefore minimize ``||X||_* - eps tr(X) + lam * data`` with a small ``eps``
    (``trace_weight``, default :data:`TRACE_WEIGHT`): the linear term is bounded by the
    nuclear norm (``tr X <= ||X||_*``), so the problem stays convex and bounded for
    ``eps < 1``; it selects the consistent solution, whose network matrix is PSD when the
    latent rows are orthonormal (then ``tr X = ||X||_*``); and it also offsets part of the
    nuclear norm's shrinkage.  Measured with CVXPY on planted networks: N = 2 and networks
    with two-shape latent functions go from 5-96 % map error (eps = 0) to 1e-8 (eps = 0.1);
    eps = 0.01 is too weak to pin the face down within the solvers' tolerance.
    ``trace_weight=0`` gives the paper's (7) exactly.

Three solvers share one entry point, :func:`recover_maps`:

``"admm"`` (default)
    A two-block ADMM (Boyd et al. 2011) on the splitting ``X = Z`` (nuclear norm on Z) and
    ``E_p = X_p C_p - D_p`` (L2,1 on E).  The X-update is a batched K x K solve per pair, the
    E-update a column-wise group soft-threshold and the Z-update a singular value
    thresholding computed with a warm-started truncated SVD (one block subspace-iteration
    pass per iteration, growing the rank when needed).  The data constraints are
    equilibrated (per-column penalties), with over-relaxation and residual balancing of
    rho; stopping on Boyd's primal/dual residual tests.  About 35-45 iterations and 2.5 s
    at the paper's size (N = K = 30, one core).
``"sdp"``
    The paper's solver (Supplemental section 1): the alternating direction augmented
    Lagrangian method of Wen, Goldfarb, Yin 2010 on the dual of the SDP form of (7), with a
    full eigendecomposition of the 2M x 2M matrix per iteration.  Slow (about 35
    iterations of 3 s at the paper's size); the paper-faithful baseline.
``"cvxpy"``
    The reference: the problem written in CVXPY and solved by the interior-point solver
    Clarabel (SCS at tight tolerance as fallback).  Small problems only.
"""

from __future__ import annotations

import inspect
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg as sla

from ..errors import InputError, SolverError
from .data import PairCorrespondences, default_lambda

__all__ = [
    "AdmmState",
    "RecoveryResult",
    "CVXPY_MAX_DIM",
    "TRACE_WEIGHT",
    "recover_maps",
    "objective",
    "graph_blocks",
    "map_block",
    "embed_shapes",
]

log = logging.getLogger("fmapflow.network")

#: Largest dimension sum(K_i) of X that ``method="cvxpy"`` accepts: the conic form of (7)
#: has a PSD cone of size 2M and one second-order cone per correspondence.
CVXPY_MAX_DIM = 60

#: Default weight of the trace tie-break (see the module docstring).
TRACE_WEIGHT = 0.1

Method = Literal["admm", "sdp", "cvxpy"]


# --------------------------------------------------------------------------------------
# Results and state
# --------------------------------------------------------------------------------------


@dataclass
class AdmmState:
    """Everything needed to restart the ADMM where it stopped (see ``warm_start``).

    The E-side variables are stored as the solver keeps them: every column of ``E_p`` and
    of ``V_p`` is a multiple of the same column of ``R_p`` (the argument of the last
    group soft-threshold), ``E = R * a`` and ``V = R * b`` column-wise.

    Attributes
    ----------
    Z : ndarray, shape (N K, N K)
        The low-rank copy of X (the iterate that is returned as ``RecoveryResult.X``).
    U : ndarray, shape (N K, N K)
        Scaled dual of the constraint X = Z.
    R : ndarray, shape (P, K, m)
        Last argument of the E-update.
    a, b : ndarray, shape (P, m)
        Column coefficients of E and V on R.
    rho : float
        Penalty parameter the duals are scaled with.
    basis : ndarray, shape (M, k) or None
        Approximate right singular subspace of the last SVT argument (M = sum K_i), used to
        warm-start the truncated SVD.
    """

    Z: np.ndarray
    U: np.ndarray
    R: np.ndarray
    a: np.ndarray
    b: np.ndarray
    rho: float
    basis: np.ndarray | None = None

    @property
    def E(self) -> np.ndarray:
        """Residual copies ``E_p ~ X_p C_p - D_p``, shape (P, K, m)."""
        return self.R * self.a[:, None, :]

    @property
    def V(self) -> np.ndarray:
        """Scaled dual of the constraint ``X_p C_p - D_p = E_p``, shape (P, K, m)."""
        return self.R * self.b[:, None, :]


@dataclass
class RecoveryResult:
    """Output of :func:`recover_maps`.

    Attributes
    ----------
    X : ndarray, shape (N K, N K)
        The recovered map matrix (block row j, block column i = X_ij; padding is zero).
        For admm this is the low-rank iterate Z (exactly of rank ``rank``).
    objective : float
        Value of (7) at ``X`` (nuclear norm from singular values, exact).
    iterations : int
        Iterations used (interior-point iterations for ``"cvxpy"``).
    converged : bool
        True iff the stopping rule was met before ``max_iter``.
    primal_residual, dual_residual : float
        Final residuals of the method (see :func:`recover_maps`; NaN for ``"cvxpy"``).
    history : dict of str to ndarray
        Per-iteration traces (length ``iterations``): ``"objective"``,
        ``"primal_residual"``, ``"dual_residual"`` and method-specific ones (``"rho"``,
        ``"rank"`` for admm; ``"mu"``, ``"dual_objective"``, ``"inner_iterations"`` for
        sdp).  admm: the objective is the split one, ``||Z||_* + lam ||E||_{2,1}`` (free
        to evaluate), residuals are NaN between residual tests.  sdp: the objective is
        lam times the SDP primal value (an upper bound of (7) at X), the dual objective a
        lower bound when the dual is feasible.  Empty for cvxpy.
    time : float
        Wall time in seconds (set-up included).
    method : str
        ``"admm"``, ``"sdp"`` or ``"cvxpy"``.
    lam : float
        The data-term weight used.
    basis_sizes : ndarray of int, shape (N,)
        K_i per shape, to cut blocks (see :meth:`map`).
    rank : int or None
        Exact rank of ``X`` for admm (number of singular values kept by the last SVT).
    trace_weight : float
        ``eps`` of the trace tie-break the problem was solved with (``objective`` includes
        the ``- eps tr(X)`` term).
    state : AdmmState or None
        ADMM state for a warm restart (admm only).
    """

    X: np.ndarray
    objective: float
    iterations: int
    converged: bool
    primal_residual: float
    dual_residual: float
    history: dict[str, np.ndarray]
    time: float
    method: str
    lam: float
    basis_sizes: np.ndarray
    rank: int | None = None
    state: AdmmState | None = field(default=None, repr=False)
    trace_weight: float = 0.0

    def map(self, i: int, j: int) -> np.ndarray:
        """The recovered map X_ij : F_i -> F_j, shape (K_j, K_i)."""
        return _cut_block(self.X, self.basis_sizes, i, j)


# --------------------------------------------------------------------------------------
# Public helpers
# --------------------------------------------------------------------------------------


def graph_blocks(X: np.ndarray, corr: PairCorrespondences) -> np.ndarray:
    """The blocks X_ij of every pair of the graph, stacked.

    Parameters
    ----------
    X : ndarray, shape (N K, N K)
    corr : PairCorrespondences

    Returns
    -------
    ndarray, shape (P, K, K)
        ``out[p] = X_ij`` (padded) for ``(i, j) = corr.pairs[p]``.
    """
    N, K = corr.n_shapes, corr.K
    return X.reshape(N, K, N, K)[corr.pairs[:, 1], :, corr.pairs[:, 0], :]


def map_block(X: np.ndarray, basis_sizes: np.ndarray, i: int, j: int) -> np.ndarray:
    """The map X_ij : F_i -> F_j of a padded block matrix, cut to (K_j, K_i)."""
    return _cut_block(X, np.asarray(basis_sizes), i, j)


def embed_shapes(X_sub: np.ndarray, shapes: np.ndarray, n_shapes: int, K: int) -> np.ndarray:
    """Place the solution of a sub-network into a larger zero block matrix.

    Useful as a ``warm_start`` when shapes are added to a solved network.

    Parameters
    ----------
    X_sub : ndarray, shape (n K, n K)
        Block matrix of the sub-network (same padded K).
    shapes : array of int, shape (n,)
        ``shapes[a]`` is the index, in the large network, of shape a of the sub-network.
    n_shapes : int
        N of the large network.
    K : int
        Padded basis size.

    Returns
    -------
    ndarray, shape (N K, N K)
    """
    shapes = np.asarray(shapes, dtype=np.int64)
    n = shapes.size
    if X_sub.shape != (n * K, n * K):
        raise InputError(f"X_sub has shape {X_sub.shape}, expected {(n * K, n * K)}")
    out = np.zeros((n_shapes, K, n_shapes, K))
    out[np.ix_(shapes, np.arange(K), shapes, np.arange(K))] = X_sub.reshape(n, K, n, K)
    return out.reshape(n_shapes * K, n_shapes * K)


def objective(
    X: np.ndarray,
    corr: PairCorrespondences,
    lam: float | None = None,
    *,
    trace_weight: float = 0.0,
) -> float:
    """Evaluate (7) exactly: ``||X||_* - eps tr(X) + lam * sum_p ||X_p C_p - D_p||_{2,1}``.

    Parameters
    ----------
    X : ndarray, shape (N K, N K)
        Padded block matrix; entries in the padding (rows/columns beyond K_i) are ignored,
        i.e. (7) is evaluated on the matrix with its padding set to zero.
    corr : PairCorrespondences
    lam : float, optional
        Defaults to :func:`~fmapflow.network.data.default_lambda`.
    trace_weight : float
        ``eps`` of the trace tie-break (0: the paper's (7)).

    Returns
    -------
    float
    """
    lam = default_lambda(corr) if lam is None else float(lam)
    valid = _valid_index(corr)
    if valid is not None:
        Xz = np.zeros_like(X)
        Xz[np.ix_(valid, valid)] = X[np.ix_(valid, valid)]
        X = Xz
    nuc = float(np.linalg.svd(X, compute_uv=False).sum())
    nuc -= trace_weight * float(np.trace(X))
    return nuc + lam * _data_term(graph_blocks(X, corr), corr.C, corr.D)


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------


def recover_maps(
    corr: PairCorrespondences,
    *,
    lam: float | None = None,
    method: Method = "admm",
    tol: float | None = None,
    max_iter: int | None = None,
    warm_start: RecoveryResult | AdmmState | np.ndarray | None = None,
    rank_hint: int | None = None,
    trace_weight: float = TRACE_WEIGHT,
    verbose: bool = False,
    **options,
) -> RecoveryResult:
    """Solve the low-rank recovery problem (7) of the paper.

    Parameters
    ----------
    corr : PairCorrespondences
        Functional correspondences (C_p, D_p) of the P ordered pairs of the graph.
    lam : float, optional
        Weight of the L2,1 data term; default
        :func:`~fmapflow.network.data.default_lambda` (the paper's ``1/sqrt(mean degree)``).
    method : {"admm", "sdp", "cvxpy"}
        Solver (see the module docstring).
    tol : float, optional
        Relative tolerance of the stopping rule.  admm (default 1e-4): Boyd et al. 2011
        section 3.3.1 with ``eps_abs = atol`` (default ``1e-3 * tol``); measured at the
        paper's size, 1e-4 leaves the objective 1.6e-5 above the optimum and X 1.5e-5 away
        from the exact minimizer (35 iterations; 1e-5: 1.2e-6 and 6e-7, 45 iterations).
        sdp (default 1e-5): relative dual infeasibility and relative duality gap; cvxpy
        (default 1e-9): the interior-point gap/feasibility tolerances.
    max_iter : int, optional
        Iteration cap (admm 2000, sdp 500, cvxpy 200).  Reaching it sets
        ``converged=False``.
    warm_start : RecoveryResult, AdmmState or ndarray (N K, N K), optional
        admm only.  A previous result/state of the same problem restarts the iteration with
        its duals and rho; a bare matrix X (for instance :func:`embed_shapes` of a smaller
        problem's solution) starts from Z = X with zero duals.
    rank_hint : int, optional
        admm only: initial size of the truncated SVD (default K).  It grows when needed.
    trace_weight : float
        ``eps`` of the trace tie-break ``- eps tr(X)`` added to (7), in [0, 1) (default
        :data:`TRACE_WEIGHT`; 0 solves the paper's (7) exactly; see the module docstring).
    verbose : bool
        Log progress at INFO instead of DEBUG (logger ``fmapflow.network``).
    **options
        Method-specific options.  admm: ``rho`` (initial penalty, see ``_default_rho``),
        ``kappa`` (weight of the equilibrated data constraints, 1.0), ``alpha``
        (over-relaxation, 1.6), ``atol``, ``adapt_every`` (iterations between rho updates,
        20), ``balance`` (residual ratio that triggers one, 3.0), ``check_every``
        (iterations between residual tests, 5), ``svd`` ("auto" | "dense"), ``precision``
        ("double" | "single": float32 per-pair arrays, ~20 % faster at N = 30, accurate to
        ~1e-7 so usable down to tol ~1e-6), ``seed`` (of the random start subspace).
        sdp: ``mu0`` (0.1), ``mu_factor`` (1.1), ``mu_max`` (1.0), ``inner_max_iter`` (20),
        ``inner_tol`` (1e-8).  cvxpy: ``solver`` ("CLARABEL" | "SCS").

    Returns
    -------
    RecoveryResult

    Raises
    ------
    InputError
        Unknown method/options, or a warm start of the wrong shape.
    SolverError
        ``method="cvxpy"`` on a problem larger than :data:`CVXPY_MAX_DIM`, or a failing
        conic solver.
    """
    lam = default_lambda(corr) if lam is None else float(lam)
    if not lam > 0:
        raise InputError(f"lam must be positive, got {lam}")
    trace_weight = float(trace_weight)
    if not 0.0 <= trace_weight < 1.0:
        raise InputError(f"trace_weight must be in [0, 1), got {trace_weight}")
    if warm_start is not None and method != "admm":
        raise InputError(f"warm_start is supported by method='admm' only, not {method!r}")
    level = logging.INFO if verbose else logging.DEBUG
    solvers = {"admm": _solve_admm, "sdp": _solve_sdp, "cvxpy": _solve_cvxpy}
    if method not in solvers:
        raise InputError(f"unknown method {method!r}: use 'admm', 'sdp' or 'cvxpy'")
    _check_options(solvers[method], options, method)
    t0 = time.perf_counter()
    if method == "admm":
        res = _solve_admm(
            corr, lam, tol=1e-4 if tol is None else tol, max_iter=max_iter or 2000,
            warm_start=warm_start, rank_hint=rank_hint, level=level, eps=trace_weight,
            **options,
        )
    elif method == "sdp":
        res = _solve_sdp(
            corr, lam, tol=1e-5 if tol is None else tol, max_iter=max_iter or 500,
            level=level, eps=trace_weight, **options,
        )
    else:
        res = _solve_cvxpy(
            corr, lam, tol=1e-9 if tol is None else tol, max_iter=max_iter or 200,
            level=level, eps=trace_weight, **options,
        )
    res.time = time.perf_counter() - t0
    res.trace_weight = trace_weight
    log.log(
        level,
        "recover_maps[%s]: N=%d K=%d P=%d lam=%.4g -> objective %.8g in %d iterations, "
        "%.2f s (converged=%s)",
        method, corr.n_shapes, corr.K, corr.n_pairs, lam, res.objective, res.iterations,
        res.time, res.converged,
    )
    return res


# --------------------------------------------------------------------------------------
# Shared internals
# --------------------------------------------------------------------------------------


_COMMON = {"corr", "lam", "tol", "max_iter", "warm_start", "rank_hint", "level", "eps"}


def _check_options(solver, options: dict, method: str) -> None:
    """Refuse options the chosen solver does not take, naming the ones it does."""
    known = set(inspect.signature(solver).parameters) - _COMMON
    unknown = sorted(set(options) - known)
    if unknown:
        raise InputError(
            f"unknown option(s) {unknown} for method={method!r}; it takes {sorted(known)}"
        )


def _cut_block(X: np.ndarray, basis_sizes: np.ndarray, i: int, j: int) -> np.ndarray:
    K = X.shape[0] // basis_sizes.shape[0]
    return X[j * K : j * K + basis_sizes[j], i * K : i * K + basis_sizes[i]]


def _col_norms(R: np.ndarray) -> np.ndarray:
    """Column 2-norms of stacked (P, K, m) matrices -> (P, m)."""
    return np.sqrt(np.einsum("pkm,pkm->pm", R, R))


def _data_term(blocks: np.ndarray, C: np.ndarray, D: np.ndarray) -> float:
    """``sum_p ||X_p C_p - D_p||_{2,1}`` for stacked blocks (P, K, K)."""
    return float(_col_norms(blocks @ C - D).sum())


def _valid_index(corr: PairCorrespondences) -> np.ndarray | None:
    """Rows of the padded X that belong to a basis (None when there is no padding)."""
    ks, K = corr.basis_sizes, corr.K
    if (ks == K).all():
        return None
    return np.concatenate([i * K + np.arange(k) for i, k in enumerate(ks)])


class _Blocks:
    """Gather/scatter of the graph blocks of a padded (N K) x (N K) matrix, vectorized."""

    def __init__(self, corr: PairCorrespondences):
        self.N, self.K = corr.n_shapes, corr.K
        self.src = corr.pairs[:, 0]
        self.dst = corr.pairs[:, 1]

    def view(self, X: np.ndarray) -> np.ndarray:
        return X.reshape(self.N, self.K, self.N, self.K)

    def gather(self, X: np.ndarray) -> np.ndarray:
        # Advanced indices separated by a slice: the pair axis comes first -> (P, K, K).
        return self.view(X)[self.dst, :, self.src, :]

    def scatter(self, X: np.ndarray, blocks: np.ndarray) -> None:
        self.view(X)[self.dst, :, self.src, :] = blocks


# --------------------------------------------------------------------------------------
# ADMM on the splitting X = Z, E = X C - D
# --------------------------------------------------------------------------------------


def _orth(Y: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the columns of a tall Y (n x k).

    CholeskyQR2 (Fukaya et al. 2014): two Cholesky QR sweeps, O(n k^2) in BLAS-3, several
    times faster than Householder QR for k << n and orthonormal to machine precision while
    cond(Y) < ~1e7 (here Y = A V with V close to singular vectors of A, cond ~ s_1/s_k).
    Falls back to Householder QR when Y is (numerically) rank deficient.
    """
    try:
        Q = Y
        for _ in range(2):
            L = np.linalg.cholesky(Q.T @ Q)
            Q = sla.solve_triangular(L, Q.T, lower=True, check_finite=False).T
        return Q
    except np.linalg.LinAlgError:
        return np.linalg.qr(Y)[0]


@dataclass
class _SvtOut:
    Z: np.ndarray
    s: np.ndarray  # kept singular values of Z (already thresholded)
    basis: np.ndarray
    k: int  # size of the subspace used (n for a dense SVD)


def _svt(
    A: np.ndarray,
    tau: float,
    basis: np.ndarray | None,
    *,
    rng: np.random.Generator,
    passes: int = 1,
    dense: bool = False,
    out: np.ndarray | None = None,
) -> _SvtOut:
    """Singular value thresholding ``U max(S - tau, 0) V^T`` of A (prox of tau ||.||_*).

    With a ``basis`` (n x k, approximate right singular vectors of a nearby matrix, e.g. the
    previous ADMM iterate) this is ``passes`` steps of block subspace iteration and a
    Rayleigh-Ritz step on ``B = Q^T A`` (Halko, Martinsson, Tropp 2011, algorithms 4.4 and
    5.1): O(n^2 k) instead of the O(n^3) of a dense SVD.  The small SVD of B comes from
    the eigendecomposition of ``B B^T`` (k x k); only singular values above tau, i.e. well
    away from zero, are used as such.  If all k computed values exceed tau the rank may be
    larger: k is doubled (one extra pass for the new random block); beyond n/2 a dense SVD
    is cheaper.  ``out`` (n x n) receives Z if given.
    """
    n = A.shape[0]
    if not dense and basis is not None:
        k = basis.shape[1]
        Vb = basis
        extra = 0
        while True:
            for _ in range(passes + extra):
                Q = _orth(A @ Vb)
                B = Q.T @ A
                Vb = B.T
            w, Ub = np.linalg.eigh(B @ B.T)
            w, Ub = w[::-1], Ub[:, ::-1]
            s = np.sqrt(np.maximum(w, 0.0))
            if s[-1] <= tau or k >= n:
                break
            k_new = min(n, 2 * k)
            if k_new > n // 2:
                dense = True
                break
            V = B.T @ (Ub / np.maximum(s, 1e-12 * s[0]))
            Vb = np.hstack([V, rng.standard_normal((n, k_new - k))])
            k = k_new
            extra = 1
        if not dense:
            r = int(np.count_nonzero(s > tau))
            sk = s[:r] - tau
            # Z = Q Ub_r diag((s - tau)/s) Ub_r^T B, i.e. U_r diag(s - tau) V_r^T.
            Z = np.matmul(Q @ (Ub[:, :r] * (sk / s[:r])), Ub[:, :r].T @ B, out=out)
            p = _oversample(r)
            kn = min(k, r + p)
            # Right singular vectors (unit columns) of the top kn values for the next call.
            nxt = B.T @ (Ub[:, :kn] / np.maximum(s[:kn], 1e-12 * max(s[0], 1e-300)))
            return _SvtOut(Z=Z, s=sk, basis=_pad_basis(nxt, r + p, rng), k=k)
    Uf, s, Vt = np.linalg.svd(A, full_matrices=False)
    r = int(np.count_nonzero(s > tau))
    sk = s[:r] - tau
    Z = np.matmul(Uf[:, :r] * sk, Vt[:r], out=out)
    kn = min(n, r + _oversample(r))
    return _SvtOut(Z=Z, s=sk, basis=np.ascontiguousarray(Vt[:kn].T), k=n)


def _oversample(r: int) -> int:
    """Extra subspace vectors beyond the rank r.

    p = max(10, r/4) keeps the convergence factor of the subspace iteration,
    sigma_{r+p+1} / sigma_r, away from 1 when singular values cluster near the threshold.
    """
    return max(10, r // 4)


def _pad_basis(V: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """V with random columns appended up to k columns (at most n)."""
    n = V.shape[0]
    k = min(k, n)
    if V.shape[1] >= k:
        return np.ascontiguousarray(V[:, :k])
    return np.hstack([V, rng.standard_normal((n, k - V.shape[1]))])


def _solve_admm(
    corr: PairCorrespondences,
    lam: float,
    *,
    tol: float,
    max_iter: int,
    warm_start,
    rank_hint: int | None,
    level: int,
    eps: float = 0.0,
    rho: float | None = None,
    kappa: float = 1.0,
    alpha: float = 1.6,
    atol: float | None = None,
    adapt_every: int = 20,
    balance: float = 3.0,
    check_every: int = 5,
    svd: str = "auto",
    precision: str = "double",
    seed: int = 0,
) -> RecoveryResult:
    """ADMM for (7): splitting X = Z (nuclear norm), E_p = X_p C_p - D_p (L2,1).

    Scaled form (Boyd et al. 2011, section 3.1.1) of
    ``min ||Z||_* + lam ||E||_{2,1}  s.t.  X - Z = 0,  P_G(X) C - E = D``, with penalty
    ``rho`` on the first constraint and ``rho w_pl`` on column l of pair p of the second,
    ``w_pl = kappa / ||c_pl||^2`` (the data rows are equilibrated to the unit row norm of
    the X = Z rows, as Ruiz scaling in OSQP/SCS would do; measured on planted networks this
    halves the iteration count against a single rho).  With ``W_p = diag(w_p)``:

    * X-update (least squares, separable by block):
      ``X_p (I + C_p W_p C_p^T) = (Z - U)_p + (E + D - V)_p W_p C_p^T`` on graph blocks,
      ``X = Z - U`` elsewhere.  ``(I + C_p W_p C_p^T)^{-1}`` is formed once.
    * relaxation (Boyd 3.4.3): ``Xh = alpha X + (1 - alpha) Z``,
      ``XCh = alpha X C + (1 - alpha)(E + D)``.
    * Z = SVT_{1/rho}(Xh + U); E = column shrink of R = XCh - D + V, column (p, l) by
      ``lam / (rho w_pl)``.
    * U += Xh - Z, V += XCh - D - E.

    Implementation notes (all for speed, none changes the iteration):

    * X is never formed: off the graph ``A = Xh + U = Z + (1 - alpha) U``; only the graph
      blocks of X are computed, on stacked (P, K, K) arrays.
    * E and V are never formed: after the shrink ``E = R * a``, ``V = R * (1 - a)``
      column-wise (a = shrink factors), so ``E - V`` and ``(1 - alpha) E + V`` are column
      rescalings of R.
    * Preallocated buffers and in-place updates: fresh 6-12 MB temporaries cost page faults.

    Stopping (Boyd 3.3.1, on the equilibrated constraints), tested every ``check_every``
    iterations: ``r = ||(X - Z, W^{1/2}(XC - D - E))||``,
    ``s = rho ||dZ + P_G^*(dE W C^T)||`` against ``sqrt(#) atol + tol * scale`` with the
    usual primal scale and the dual scale ``rho max(||U||, ||V W C^T||)``.

    Residual balancing (Boyd 3.4.1): every ``adapt_every`` iterations, if
    ``q = r / (s * x_scale)`` is beyond ``balance`` (or below its inverse), rho is
    multiplied by ``sqrt(q)`` (clipped to [0.1, 10]) and the scaled duals divided by the
    same factor.  ``x_scale = mean|d| / mean|c|`` makes the rule invariant under D -> c D.
    Measured on planted networks: clean inliers prefer a small rho (the default start is
    near-optimal, ~40-45 iterations), noisy inliers a rho ~10x larger; this rule reaches
    it in ~100-150 iterations where a fixed start would need ~1000.
    """
    rng = np.random.default_rng(seed)
    N, K, P = corr.n_shapes, corr.K, corr.n_pairs
    n = N * K
    C, D = corr.C, corr.D
    m = C.shape[2]
    blk = _Blocks(corr)
    valid = _valid_index(corr)
    nv = n if valid is None else valid.size
    atol = 1e-3 * tol if atol is None else float(atol)
    if svd not in ("auto", "dense"):
        raise InputError(f"unknown svd option {svd!r}: use 'auto' or 'dense'")
    if not 0 < alpha < 2:
        raise InputError(f"alpha must be in (0, 2), got {alpha}")
    if not kappa > 0:
        raise InputError(f"kappa must be positive, got {kappa}")
    dense_svd = svd == "dense" or nv <= 64
    check_every = max(1, int(check_every))
    if adapt_every:
        # Balancing needs fresh residuals.
        adapt_every = max(check_every, check_every * round(adapt_every / check_every))

    if precision not in ("double", "single"):
        raise InputError(f"unknown precision {precision!r}: use 'double' or 'single'")
    # The per-pair arrays (P, K, m) and (P, K, K) dominate the memory traffic; in "single"
    # they are float32 (Z, U and the SVT stay float64; the objective is evaluated in
    # float64 on the original data).
    dt = np.float32 if precision == "single" else np.float64
    w = _column_weights(C, kappa)  # (P, m); 0 on empty (padding) columns
    sw = np.sqrt(w)
    CT64 = np.ascontiguousarray(C.transpose(0, 2, 1))
    # (I + C W C^T)^{-1} per pair, (P, K, K): the only matrix the X-update needs.
    Minv = np.linalg.inv(np.eye(K) + (C * w[:, None, :]) @ CT64).astype(dt, copy=False)
    DWCt = ((D * w[:, None, :]) @ CT64).astype(dt, copy=False)
    norm_D = math.sqrt(_sqnorm(D * sw[:, None, :]))
    C_, D_, CT, w_, sw_ = (x.astype(dt, copy=False) for x in (C, D, CT64, w, sw))
    x_scale = _x_scale(corr)
    # Shrink thresholds per column, lam / (rho w); inf where w = 0 (E stays 0 there).
    with np.errstate(divide="ignore"):
        inv_w = np.where(w > 0, 1.0 / np.maximum(w, 1e-300), np.inf)

    st = _admm_init(warm_start, corr, n, rho, lam, kappa, blk)
    rho = st.rho
    Z, U = st.Z, st.U  # fresh copies: updated in place below
    R, a, b = (x.astype(dt, copy=False) for x in (st.R, st.a, st.b))
    basis = st.basis
    if basis is None:
        k0 = min(nv, (rank_hint or K) + _oversample(rank_hint or K))
        basis = rng.standard_normal((nv, k0))
        first_passes = 2
    else:
        first_passes = 1

    # Work buffers, reused every iteration.
    Z_spare = np.empty((n, n)) if valid is None else None
    R_spare = np.empty_like(R)
    XC = np.empty_like(R)
    tmp = np.empty_like(R)
    tmpK = np.empty((P, K, K), dtype=dt)

    nan = math.nan
    diag = np.arange(n) if valid is None else valid
    hist = {k: [] for k in ("objective", "primal_residual", "dual_residual", "rho", "rank")}
    converged = False
    r_norm = s_norm = nan
    svt = None
    sqrt_pri = math.sqrt(n * n + P * K * m)
    it = 0
    for it in range(1, max_iter + 1):
        check = it % check_every == 0 or it == max_iter
        # ---- X-update on the graph blocks ((E - V) W = R * (a - b) w column-wise).
        Zp = blk.gather(Z)
        Up = blk.gather(U)
        np.multiply(R, ((a - b) * w_)[:, None, :], out=tmp)
        np.matmul(tmp, CT, out=tmpK)
        tmpK += Zp
        tmpK -= Up
        tmpK += DWCt
        Xp = tmpK @ Minv
        np.matmul(Xp, C_, out=XC)
        if check:
            # Only the residual test needs the whole X.
            X = Z - U
            blk.scatter(X, Xp)
            sq_XC = _sqnorm(XC * sw_[:, None, :])
        # ---- A = alpha X + (1 - alpha) Z + U, built in U's buffer.
        U *= 1.0 - alpha
        U += Z
        A = U
        blk.scatter(A, alpha * Xp + (1.0 - alpha) * Zp + Up)
        # ---- Z-update: prox of ||.||_* - eps tr(.) = SVT at 1/rho of A + (eps/rho) I.
        if eps:
            A[diag, diag] += eps / rho
        svt = _svt(
            A if valid is None else A[np.ix_(valid, valid)],
            1.0 / rho,
            basis,
            rng=rng,
            passes=first_passes if it == 1 else 1,
            dense=dense_svd,
            out=Z_spare,
        )
        basis = svt.basis
        if eps:
            A[diag, diag] -= eps / rho
        if valid is None:
            Z_new = svt.Z
        else:
            Z_new = np.zeros((n, n))
            Z_new[np.ix_(valid, valid)] = svt.Z
        # ---- E-update: R_new = alpha (XC - D) + (1 - alpha) E + V, column shrink.
        XC -= D_
        np.multiply(R, ((1.0 - alpha) * a + b)[:, None, :], out=R_spare)
        XC *= alpha
        R_spare += XC
        R_new = R_spare
        nrm = _col_norms(R_new)
        kept = np.maximum(nrm - (lam / rho) * inv_w, 0.0)
        a_new = (kept / np.maximum(nrm, 1e-300)).astype(dt, copy=False)
        b_new = 1.0 - a_new
        # ---- scaled dual updates: U += Xh - Z = A - Z; V = R_new - E_new = R_new * b_new.
        U = np.subtract(A, Z_new, out=A)

        obj = float(svt.s.sum()) + lam * float(kept.sum())
        if eps:
            obj -= eps * float(Z_new[diag, diag].sum())
        if check:
            # XC now holds alpha (XC - D).
            np.multiply(R_new, a_new[:, None, :], out=tmp)  # E_new
            rE = (XC / alpha - tmp) * sw_[:, None, :]
            r_norm = math.sqrt(_sqnorm(X - Z_new) + _sqnorm(rE))
            tmp -= R * a[:, None, :]  # dE
            tmp *= w_[:, None, :]
            s_norm = rho * math.sqrt(_adjoint_sqnorm(Z_new - Z, tmp @ CT, blk))
            scale_pri = max(
                math.sqrt(_sqnorm(X) + sq_XC),
                math.sqrt(_sqnorm(Z_new) + _sqnorm(kept * sw)),  # ||W^1/2 E|| from norms
                norm_D,
            )
            # X has no objective of its own, so A^T y = rho (U + P_G^*(V W C^T)) -> 0 at
            # the optimum and Boyd's ||A^T y|| would make the relative test unreachable:
            # scale by the two terms that cancel instead (as OSQP does for its dual
            # residual).
            np.multiply(R_new, (b_new * w_)[:, None, :], out=tmp)  # V_new W
            scale_dual = rho * max(math.sqrt(_sqnorm(U)), math.sqrt(_sqnorm(tmp @ CT)))
            eps_pri = sqrt_pri * atol + tol * scale_pri
            eps_dual = n * atol + tol * scale_dual
        # Rotate buffers.
        if valid is None:
            Z_spare = Z
        Z = Z_new
        R_spare, R = R, R_new
        a, b = a_new, b_new

        hist["objective"].append(obj)
        hist["primal_residual"].append(r_norm if check else nan)
        hist["dual_residual"].append(s_norm if check else nan)
        hist["rho"].append(rho)
        hist["rank"].append(svt.s.size)
        if not check:
            continue
        if it % (10 * check_every) == 0:
            log.log(
                level,
                "admm it %4d: obj %.8g  r %.2e/%.2e  s %.2e/%.2e  rho %.3g  rank %d (k=%d)",
                it, obj, r_norm, eps_pri, s_norm, eps_dual, rho, svt.s.size, svt.k,
            )
        if r_norm <= eps_pri and s_norm <= eps_dual:
            converged = True
            break
        # ---- residual balancing of rho (Boyd 3.4.1).
        if adapt_every and it % adapt_every == 0:
            # Boyd's rule on r / s (measured: the OSQP-style ratio of relative residuals
            # reacts too late on noisy data, 3-8x more iterations there).  r scales with
            # X and s does not: divide by the scale of X for invariance under D -> c D.
            ratio = r_norm / max(s_norm * x_scale, 1e-300)
            log.debug("admm it %d: residual ratio %.3g (rho %.3g)", it, ratio, rho)
            if ratio > balance or ratio < 1.0 / balance:
                factor = float(np.clip(math.sqrt(ratio), 0.1, 10.0))
                rho *= factor
                # Scaled duals u = y / rho: keep y fixed.
                U /= factor
                b = (b / factor).astype(dt, copy=False)

    if not converged:
        log.warning(
            "admm stopped at max_iter=%d before convergence (r %.2e, s %.2e)",
            max_iter, r_norm, s_norm,
        )
    # Z is exactly U_r diag(s) V_r^T with orthonormal factors: its nuclear norm is sum(s).
    obj = float(svt.s.sum()) + lam * _data_term(blk.gather(Z), C, D)
    obj -= eps * float(Z[diag, diag].sum())
    state = AdmmState(
        Z=Z, U=U, R=R.astype(np.float64), a=a.astype(np.float64), b=b.astype(np.float64),
        rho=rho, basis=basis,
    )
    return RecoveryResult(
        X=Z,
        objective=obj,
        iterations=it,
        converged=converged,
        primal_residual=r_norm,
        dual_residual=s_norm,
        history={k: np.asarray(v) for k, v in hist.items()},
        time=0.0,
        method="admm",
        lam=lam,
        basis_sizes=corr.basis_sizes.copy(),
        rank=int(svt.s.size),
        state=state,
    )


def _column_weights(C: np.ndarray, kappa: float) -> np.ndarray:
    """Equilibration weights ``kappa / ||c_pl||^2`` of the data constraints, shape (P, m).

    Row (k, l) of the constraint ``X_p C_p - E_p = D_p`` has norm ``||c_pl||`` in the
    unknowns X; the rows of ``X - Z = 0`` have norm 1.  Columns that are zero (padding)
    get weight 0: they carry no constraint.
    """
    cn2 = np.einsum("pkm,pkm->pm", C, C)
    big = cn2.max(initial=0.0)
    w = np.zeros_like(cn2)
    used = cn2 > 1e-24 * max(big, 1e-300)
    w[used] = kappa / cn2[used]
    return w


def _sqnorm(a: np.ndarray) -> float:
    a = a.ravel()
    return float(a @ a)


def _adjoint_sqnorm(W: np.ndarray, H: np.ndarray, blk: _Blocks) -> float:
    """``||W + P_G^*(H)||_F^2`` where P_G^* adds the stacked blocks H (P, K, K) into W."""
    Wp = blk.gather(W)
    # Cancellation can make the difference slightly negative when W lives on the graph.
    return max(0.0, _sqnorm(W) - _sqnorm(Wp) + _sqnorm(Wp + H))


def _admm_init(
    warm_start,
    corr: PairCorrespondences,
    n: int,
    rho: float | None,
    lam: float,
    kappa: float,
    blk: _Blocks,
) -> AdmmState:
    """Initial state (copied: the solver updates it in place) from a warm start or zero."""
    P, K, m = corr.C.shape
    shape_E = (P, K, m)
    if isinstance(warm_start, RecoveryResult):
        warm_start = warm_start.X if warm_start.state is None else warm_start.state
    if isinstance(warm_start, AdmmState):
        st = warm_start
        if st.Z.shape != (n, n) or st.R.shape != shape_E:
            raise InputError(
                f"warm start state has Z {st.Z.shape} and R {st.R.shape}, expected "
                f"{(n, n)} and {shape_E}"
            )
        r0 = st.rho if rho is None else float(rho)
        f = st.rho / r0
        return AdmmState(
            Z=st.Z.copy(), U=st.U * f, R=st.R.copy(), a=st.a.copy(), b=st.b * f, rho=r0,
            basis=None if st.basis is None else st.basis.copy(),
        )
    r0 = _default_rho(corr, lam, kappa) if rho is None else float(rho)
    ones, zeros = np.ones((P, m)), np.zeros((P, m))
    if warm_start is not None:
        X0 = np.asarray(warm_start, dtype=float)
        if X0.shape != (n, n):
            raise InputError(f"warm start X has shape {X0.shape}, expected {(n, n)}")
        # E = X C - D exactly (R = E, a = 1), zero duals.
        R = blk.gather(X0) @ corr.C - corr.D
        return AdmmState(Z=X0.copy(), U=np.zeros((n, n)), R=R, a=ones, b=zeros, rho=r0)
    return AdmmState(
        Z=np.zeros((n, n)), U=np.zeros((n, n)), R=np.zeros(shape_E), a=ones, b=zeros, rho=r0
    )


def _x_scale(corr: PairCorrespondences) -> float:
    """Typical size of the entries' effect of X: mean |d| / mean |c| over used columns."""
    cn = _col_norms(corr.C)
    dn = _col_norms(corr.D)
    used = cn > 0
    if not used.any():
        return 1.0
    return max(float(dn[used].mean()), 1e-300) / float(cn[used].mean())


def _default_rho(corr: PairCorrespondences, lam: float, kappa: float) -> float:
    """Initial penalty ``rho = 2 lam |c|^2 / (kappa |d|)`` (|.|: mean column norms of C, D).

    With the column weights ``w = kappa / |c|^2`` the E-threshold ``lam / (rho w)`` is then
    half a typical correspondence ``|d|`` (an outlier residual is of that size, an inlier
    residual much smaller), and the SVT threshold ``1/rho`` is a fraction of the latent
    singular values (~ the number of shapes sharing a latent function) for the paper's
    ``lam = 1/sqrt(degree)``.  On planted networks (N = 15..30) the iteration count is
    within 20 % of the best fixed rho over a factor-16 sweep; residual balancing corrects
    the rest.
    """
    cn = _col_norms(corr.C)
    dn = _col_norms(corr.D)
    used = cn > 0
    if not used.any():
        return 2.0 * lam / kappa
    c2 = float(np.mean(cn[used] ** 2))
    return 2.0 * lam * c2 / (kappa * max(float(dn[used].mean()), 1e-300))


# --------------------------------------------------------------------------------------
# The paper's ADMM on the SDP form (Supplemental section 1, Wen et al. 2010)
# --------------------------------------------------------------------------------------


def _solve_sdp(
    corr: PairCorrespondences,
    lam: float,
    *,
    tol: float,
    max_iter: int,
    level: int,
    eps: float = 0.0,
    mu0: float = 0.1,
    mu_factor: float = 1.1,
    mu_max: float = 1.0,
    inner_max_iter: int = 20,
    inner_tol: float = 1e-8,
) -> RecoveryResult:
    """Alternating direction augmented Lagrangian method on the dual of the SDP form of (7).

    Derivation (our notation; M = N K, Xbar symmetric 2M x 2M).  With
    ``||X||_* = min 1/2 <I, Xbar>`` over ``Xbar = [[W1, X], [X^T, W2]] >= 0`` (Supplemental
    eq. 1), (7) divided by lam is

        min  sum_{p,k} ||y_pk|| + lam' <I, Xbar>   s.t.  A_p(Xbar) c_pk - d_pk = y_pk,
             Xbar >= 0,                                   lam' = 1 / (2 lam),

    where ``A_p(Xbar)`` is the block (j, M + i) of Xbar, i.e. X_ij.  In the space of
    symmetric matrices the adjoint is ``A_p^*(H) = (E_j H F_i^T + F_i H^T E_j^T) / 2``: H/2
    in block (j, M+i) and H^T/2 in block (M+i, j).  The Lagrangian (multipliers z_pk for
    the equalities, S >= 0 for the cone) gives the dual (Supplemental eq. 4)

        min sum <z_pk, d_pk>  s.t.  S = G(Z) := lam' I + sum_p A_p^*(Z_p C_p^T),
        ||z_pk|| <= 1,  S >= 0,

    whose augmented Lagrangian with multiplier Xbar and penalty 1/(2 mu) is minimized
    alternately (Wen et al. 2010):

    * Z-step (Supplemental eq. 6), separable per pair because the blocks A_p^* touches are
      disjoint:  ``min <Z_p, D_p - X_p C_p> + 1/(4 mu) ||2 S_p - Z_p C_p^T||_F^2`` over
      column norms <= 1, with S_p the block (j, M+i) of S.  (The factor 1/(4 mu) and the 2
      come from the symmetric adjoint: the pair appears in two blocks, each with H/2.)
      Solved by FISTA with adaptive restart (O'Donoghue & Candes 2015) on all pairs at
      once, projected onto the balls column-wise, warm-started from the previous Z (the
      paper used a barrier method on the dual of this QP).  The step is inexact: at most
      ``inner_max_iter`` (20) FISTA steps.  Measured: 20 steps give the same outer
      iteration count and optimum (to 1e-7) as 200, at a tenth of the cost; the inner
      problem changes little between outer iterations, so the warm start carries the
      accuracy (inexact ADMM).
    * S- and Xbar-step (Supplemental eq. 7): ``W = G(Z) - mu Xbar``;  with the full
      eigendecomposition ``W = W_+ + W_-``:  ``S = W_+``,  ``Xbar <- -W_- / mu``.
    * ``mu <- min(mu_factor * mu, mu_max)`` (paper: mu0 = 0.1, factor 1.1, no cap).  The
      cap is ours: 1/mu is the step of the multiplier Xbar, and with mu growing without
      bound the steps form a convergent geometric series and Xbar freezes before the
      optimum (measured on a small instance: objective 1.8e-5 above the optimum and
      2.4 % error in X after 500 iterations, against 3e-10 and 3e-6 with mu_max = 1).
      The supplemental calls mu "decaying" while its rule grows it; we follow the rule.

    Stopping: relative dual infeasibility ``||S - G(Z)|| / (1 + ||G(Z)||)`` and relative
    duality gap ``|p - d| / (1 + |p| + |d|)`` (primal p = sum ||X_p C_p - D_p||_{2,1} +
    lam' tr Xbar, dual d = -sum <Z_p, D_p>) both below ``tol``.  They are reported as
    ``primal_residual`` and ``dual_residual`` respectively (named after the ADMM on the
    dual problem: the first is the residual of its equality constraint).
    """
    N, K = corr.n_shapes, corr.K
    M = N * K
    C, D = corr.C, corr.D
    CT = np.ascontiguousarray(C.transpose(0, 2, 1))
    blk = _Blocks(corr)
    valid = _valid_index(corr)
    idx = np.arange(2 * M) if valid is None else np.concatenate([valid, M + valid])
    dv = np.arange(M) if valid is None else valid
    lamp = 1.0 / (2.0 * lam)
    # Lipschitz constants of the Z-step gradients: ||C_p||_2^2 / (2 mu).
    c2 = np.linalg.norm(C, ord=2, axis=(1, 2)) ** 2
    c2 = np.maximum(c2, 1e-300)[:, None, None]

    Xbar = np.zeros((2 * M, 2 * M))
    S = np.zeros((2 * M, 2 * M))
    Z = np.zeros_like(C)
    mu = float(mu0)
    hist = {
        k: []
        for k in (
            "objective", "dual_objective", "primal_residual", "dual_residual", "mu",
            "inner_iterations",
        )
    }
    converged = False
    rp = gap = math.nan
    it = 0
    for it in range(1, max_iter + 1):
        Xp = blk.gather(Xbar[:M, M:])
        Sp = blk.gather(S[:M, M:])
        Z, n_inner = _ball_qp(
            Z, D - Xp @ C, 2.0 * Sp, C, CT, mu, c2, max_iter=inner_max_iter, tol=inner_tol
        )
        H = Z @ CT  # (P, K, K): Z_p C_p^T
        G = np.zeros((2 * M, 2 * M))
        G[np.diag_indices(2 * M)] = lamp
        g12 = np.zeros((M, M))
        blk.scatter(g12, 0.5 * H)
        G[:M, M:] = g12
        G[M:, :M] = g12.T
        if eps:
            # -eps tr(X) = -(eps/2) <J, Xbar>: the cost lam' I becomes lam' (I - eps J).
            G[dv, M + dv] -= lamp * eps
            G[M + dv, dv] -= lamp * eps
        W = G - mu * Xbar
        Wv = W[np.ix_(idx, idx)]
        w, Q = sla.eigh(Wv, overwrite_a=True, check_finite=False)
        neg = w < 0
        Qn = Q[:, neg]
        Xnew_v = -(Qn * (w[neg] / mu)) @ Qn.T
        Xbar_new = np.zeros_like(Xbar)
        Xbar_new[np.ix_(idx, idx)] = Xnew_v
        # S = W_+ = W - W_- = W + mu Xbar_new (outside idx, W is lam' I and PSD).
        S = W + mu * Xbar_new
        # Dual infeasibility of (4): ||S - G|| = mu ||Xbar_new - Xbar||.
        rp = mu * math.sqrt(_sqnorm(Xbar_new - Xbar)) / (1.0 + math.sqrt(_sqnorm(G)))
        Xbar = Xbar_new
        Xp = blk.gather(Xbar[:M, M:])
        pobj = _data_term(Xp, C, D) + lamp * (
            float(np.trace(Xbar)) - 2.0 * eps * float(Xbar[dv, M + dv].sum())
        )
        dobj = -float(np.einsum("pkm,pkm->", Z, D))
        gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        hist["objective"].append(lam * pobj)
        hist["dual_objective"].append(lam * dobj)
        hist["primal_residual"].append(rp)
        hist["dual_residual"].append(gap)
        hist["mu"].append(mu)
        hist["inner_iterations"].append(n_inner)
        if it % 10 == 0 or it == 1:
            log.log(
                level,
                "sdp it %4d: p %.8g d %.8g  infeas %.2e gap %.2e  mu %.3g inner %d",
                it, lam * pobj, lam * dobj, rp, gap, mu, n_inner,
            )
        if rp <= tol and gap <= tol:
            converged = True
            break
        mu = min(mu * mu_factor, mu_max)
    if not converged:
        log.warning(
            "sdp stopped at max_iter=%d before convergence (infeas %.2e, gap %.2e)",
            max_iter, rp, gap,
        )
    X = np.array(Xbar[:M, M:])
    return RecoveryResult(
        X=X,
        objective=objective(X, corr, lam, trace_weight=eps),
        iterations=it,
        converged=converged,
        primal_residual=rp,
        dual_residual=gap,
        history={k: np.asarray(v) for k, v in hist.items()},
        time=0.0,
        method="sdp",
        lam=lam,
        basis_sizes=corr.basis_sizes.copy(),
    )


def _project_balls(Z: np.ndarray) -> np.ndarray:
    """Project every column of stacked (P, K, m) onto the unit 2-norm ball."""
    nrm = _col_norms(Z)
    return Z / np.maximum(nrm, 1.0)[:, None, :]


def _ball_qp(
    Z0: np.ndarray,
    B: np.ndarray,
    T: np.ndarray,
    C: np.ndarray,
    CT: np.ndarray,
    mu: float,
    c2: np.ndarray,
    *,
    max_iter: int,
    tol: float,
) -> tuple[np.ndarray, int]:
    """Solve ``min <Z, B> + 1/(4 mu) ||T - Z C^T||^2 s.t. ||z_k|| <= 1`` for all pairs.

    Accelerated projected gradient (FISTA) with gradient-based adaptive restart; step
    ``2 mu / ||C_p||_2^2`` per pair.  Stops when the relative step
    ``||Z+ - Z|| / max(1, ||Z||)`` is below ``tol``.

    Parameters
    ----------
    Z0 : (P, K, m) warm start.  B : (P, K, m) linear term.  T : (P, K, K).
    C : (P, K, m), CT : (P, m, K).  c2 : (P, 1, 1) squared spectral norms of C_p.

    Returns
    -------
    Z : (P, K, m), and the number of iterations used.
    """
    lin = B - (T @ C) / (2.0 * mu)  # constant part of the gradient
    step = 2.0 * mu / c2
    x = _project_balls(Z0)
    y = x
    t = 1.0
    used = 0
    for k in range(1, max_iter + 1):
        used = k
        grad = lin + ((y @ CT) @ C) / (2.0 * mu)
        x_new = _project_balls(y - step * grad)
        dx = x_new - x
        # Restart when the momentum points uphill (O'Donoghue & Candes 2015).
        if float(np.einsum("pkm,pkm->", y - x_new, dx)) > 0.0:
            t = 1.0
            y = x_new
        else:
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            y = x_new + ((t - 1.0) / t_new) * dx
            t = t_new
        x = x_new
        if math.sqrt(_sqnorm(dx)) <= tol * max(1.0, math.sqrt(_sqnorm(x))):
            break
    return x, used


# --------------------------------------------------------------------------------------
# CVXPY reference
# --------------------------------------------------------------------------------------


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
    import cvxpy as cp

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
