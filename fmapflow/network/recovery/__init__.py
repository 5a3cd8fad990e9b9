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
    nuclear norm's shrinkage.  On planted networks with two-shape latent functions (and at
    N = 2) eps = 0.1 recovers the maps to solver precision where eps = 0 does not;
    eps = 0.01 is too weak to pin the face down within the solvers' tolerance.
    ``trace_weight=0`` gives the paper's (7) exactly.

Three solvers share one entry point, :func:`recover_maps`, one module each:

``"admm"`` (default, :mod:`.admm`)
    A two-block ADMM on the splitting ``X = Z``, ``E_p = X_p C_p - D_p``, with a
    warm-started truncated SVD (:mod:`.svt`); about 35-45 iterations at the paper's size
    (N = K = 30; timings in benchmarks/README.md, "Low-rank recovery").
``"sdp"`` (:mod:`.sdp`)
    The paper's solver (Supplemental section 1): ADMM on the dual of the SDP form of (7)
    (Wen, Goldfarb, Yin 2010), a full 2M x 2M eigendecomposition per iteration.  Slow;
    the paper-faithful baseline.
``"cvxpy"`` (:mod:`.reference`)
    The reference: the problem written in CVXPY and solved by Clarabel (SCS as fallback).
    Small problems only.

Shared pieces (result type, block access, the objective) are in :mod:`.common`.
"""

from __future__ import annotations

import logging
import time
from typing import Literal

import numpy as np

from ...errors import InputError
from ..data import PairCorrespondences, default_lambda
from .admm import AdmmState, _solve_admm
from .common import (
    RecoveryResult,
    _check_options,
    embed_shapes,
    graph_blocks,
    log,
    map_block,
    objective,
)
from .reference import CVXPY_MAX_DIM, _solve_cvxpy
from .sdp import _solve_sdp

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

#: Default weight of the trace tie-break (see the module docstring).
TRACE_WEIGHT = 0.1

Method = Literal["admm", "sdp", "cvxpy"]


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
        section 3.3.1 with ``eps_abs = atol`` (default ``1e-3 * tol``); at the paper's
        size 1e-4 puts the objective and X within about 2e-5 of the exact minimizer, and
        1e-5 gains about one digit for some 30 % more iterations.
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
        Method-specific options.  admm: ``rho`` (initial penalty, see
        ``admm._default_rho``), ``kappa`` (weight of the equilibrated data constraints,
        1.0), ``alpha`` (over-relaxation, 1.6), ``atol``, ``adapt_every`` (iterations
        between rho updates, 20), ``balance`` (residual ratio that triggers one, 3.0),
        ``check_every`` (iterations between residual tests, 5), ``svd`` ("auto" |
        "dense"), ``precision`` ("double" | "single": float32 per-pair arrays, ~20 %
        faster at N = 30, accurate to ~1e-7 so usable down to tol ~1e-6), ``seed`` (of the
        random start subspace).  sdp: ``mu0`` (0.1), ``mu_factor`` (1.1), ``mu_max``
        (1.0), ``inner_max_iter`` (20), ``inner_tol`` (1e-8).  cvxpy: ``solver``
        ("CLARABEL" | "SCS").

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
