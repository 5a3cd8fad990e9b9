"""What the solvers of (7) share: the result type, block access, the objective, options.

X is the (N K) x (N K) block matrix of :mod:`fmapflow.conventions` (block row j, block
column i holds X_ij : F_i -> F_j, padded to K = max K_i, padded rows/columns fixed at zero).
The graph blocks X_p, p = (i, j) in ``corr.pairs``, are handled stacked, shape (P, K, K).
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ...errors import InputError
from ..data import PairCorrespondences, default_lambda
from ..linalg import col_norms

if TYPE_CHECKING:  # only an annotation here; admm.py imports this module
    from .admm import AdmmState

__all__ = ["RecoveryResult", "embed_shapes", "graph_blocks", "map_block", "objective"]

log = logging.getLogger("fmapflow.network")


# --------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------


@dataclass
class RecoveryResult:
    """Output of :func:`~fmapflow.network.recovery.recover_maps`.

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
        Final residuals of the method (see ``recover_maps``; NaN for ``"cvxpy"``).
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
# Shared internals
# --------------------------------------------------------------------------------------


# Arguments every solver receives from recover_maps (not user options).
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


def _data_term(blocks: np.ndarray, C: np.ndarray, D: np.ndarray) -> float:
    """``sum_p ||X_p C_p - D_p||_{2,1}`` for stacked blocks (P, K, K)."""
    return float(col_norms(blocks @ C - D).sum())


def _valid_index(corr: PairCorrespondences) -> np.ndarray | None:
    """Rows of the padded X that belong to a basis (None when there is no padding)."""
    ks, K = corr.basis_sizes, corr.K
    if (ks == K).all():
        return None
    return np.concatenate([i * K + np.arange(k) for i, k in enumerate(ks)])


def _sqnorm(a: np.ndarray) -> float:
    a = a.ravel()
    return float(a @ a)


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
