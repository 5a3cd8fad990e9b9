"""Latent basis extraction: factor a recovered map matrix X* as in (6) (paper section 3.1).

Given the map matrix X* of (7) (padded ``(N K, N K)``; block row j, block column i holds
X*_ij, see :mod:`fmapflow.conventions`), find latent maps ``Y_i`` (``L x K_i``) with nearly
orthogonal rows such that ``Y_j^+ Y_i`` approximates every block, by minimizing (8)

    f(Y) = sum_{i,j} ||X*_ij - Y_j^+ Y_i||_F^2 + mu sum_i sum_{k<l} (y_ik . y_il)^2

over all i, j including i = j.  Pipeline of :func:`extract_latent`:

1. **Initialization (9).**  ``X* ~ U Sigma V^T`` keeping the singular values
   ``>= sigma_cut * sigma_max`` (this fixes L), ``(Y_1 ... Y_N) = Sigma^(1/2) V^T``.  The
   top singular triplets come from a randomized range finder with power iterations whose
   sketch grows until it passes the cut (no ``O((N K)^3)`` dense SVD).
2. **Un-mixing** (``init="jd"``, the default; ``init="svd"`` skips it).  (9) fixes Y only up
   to an invertible ``L x L`` mixing common to all shapes.  For a consistent network the
   whitened blocks ``V_i = Sigma^(-1/2) Y_i`` (``sum_i V_i V_i^T = I``) have Gram matrices
   ``V_i V_i^T = O Lambda_i O^T`` with one orthogonal O and diagonal Lambda_i (the rows of the
   true Y_i are orthogonal, zero rows included), so orthogonal joint approximate
   diagonalization by Jacobi rotations (Cardoso & Souloumiac 1996,
   :mod:`~fmapflow.network.jointdiag`) recovers the canonical latent basis up to
   permutation and a per-function scale.  Plain GN from (9) has to find that rotation
   through the penalty alone, shape by shape: on partial networks with tied singular values
   it stalls in wrong local minima or needs hundreds of iterations
   (``tests/test_latent.py::test_joint_diagonalization_is_needed``).
3. **Gauss-Newton** (supplemental section 2).  Each ``Y_i`` is linearized in its own SVD
   frame with the pseudo-inverse differential of Proposition 1 (``dY_i = U D V^T`` with
   ``D22 = 0``: the rank is kept to first order).  Block-Jacobi: only the block diagonal of
   the normal equations is kept (``dY_i`` / ``dY_j`` cross terms dropped), and the N
   per-shape systems are solved together, matrix-free, by batched preconditioned conjugate
   gradients (:class:`_Linearization` lists the terms: the source terms give a left
   multiplication by ``sum_j Y_j^+T Y_j^+``, the target terms a right multiplication of
   ``dY_i^+`` by ``sum_j Y_j Y_j^T``).  The residual ``R = X* - Y^+ Y`` is one
   ``(N K)^2 L`` product per iteration.  Levenberg-Marquardt damping ``gamma ||dY||^2``
   (adaptive), step length = minimizer of the *full* GN model (cross terms included) along
   the block-Jacobi direction, and a step is accepted only if (8) decreases: the objective
   history is monotone.

Retraction and gauge: after every step each ``Y_i`` is cut to its numerical rank, and every
latent function l is rescaled by a common factor so that ``sum_i ||Y_i^+ e_l||^2 =
sum_i ||e_l^T Y_i||^2`` (the balance the SVD factors of (9) have; :func:`_balance`).  The
data term of (8) cannot see a common scale of Y (``(cY)^+ (cY) = Y^+ Y``) while the penalty
scales as ``c^4``, so without this gauge fix (8) is minimized by letting Y shrink, which
switches the orthogonality penalty off.

Thresholds: the numerical rank of ``Y_i`` counts singular values ``> rank_tol *
sigma_max(Y_i)`` (default 1e-2, also the pseudo-inverse cut of :func:`latent_maps`); latent
function l is present on shape i if ``||row l of Y_i|| > support_tol * max_l ||row l||``
(default 0.1).

Note on shrinkage: Y_j^+ Y_i is scale-free, so a uniformly shrunk X* (as nuclear-norm
recovery returns) cannot be fitted exactly.  When row norms differ between shapes, (8)
fits part of the shrinkage by compressing the per-shape row scales, so its minimizer is
biased towards the shrunk input (it keeps 50-60 % of the shrinkage for row-norm spread 0.3,
see ``tests/test_latent.py::test_shrunk_noisy_network``); the structure (L, ranks, supports,
orthogonality) is unaffected.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..errors import InputError
from .jointdiag import joint_diagonalize
from .linalg import pcg
from .pinv import _frames, pinv_differential

__all__ = [
    "MU",
    "SIGMA_CUT",
    "LatentResult",
    "extract_latent",
    "latent_maps",
    "latent_objective",
    "pinv_differential",
    "initial_latent",
    "joint_diagonalize",
]

log = logging.getLogger("fmapflow.network")

#: The paper's defaults: weight of the soft row-orthogonality term of (8), and the
#: relative singular-value cut of (9).
MU = 100.0
SIGMA_CUT = 0.1

_TINY = 1e-300


@dataclass(frozen=True, eq=False)
class LatentResult:
    """Output of :func:`extract_latent`.

    Attributes
    ----------
    Y : ndarray, shape (N, L, K)
        Latent maps ``Y_i`` (F_i -> latent space), zero beyond column K_i.
    Y_pinv : ndarray, shape (N, K, L)
        Their pseudo-inverses (rank threshold ``rank_tol``), zero beyond row K_i.
    latent_dim : int
        L, the number of singular values of X* kept by (9).
    objective : ndarray, shape (iterations + 1,)
        Value of (8) at the initialization and after every accepted Gauss-Newton step.
    iterations : int
        Accepted Gauss-Newton steps.
    converged : bool
        Whether the stopping rule was met before ``max_iter``.
    support : ndarray of bool, shape (N, L)
        ``support[i, l]``: latent function l is present on shape i, i.e. row l of ``Y_i`` has
        norm ``> support_tol`` times the largest row norm of ``Y_i``.
    ranks : ndarray of int, shape (N,)
        Numerical rank of every ``Y_i``.
    singular_values : ndarray, shape (L,)
        The singular values of X* kept by (9).
    time : float
        Wall-clock seconds.
    """

    Y: np.ndarray
    Y_pinv: np.ndarray
    latent_dim: int
    objective: np.ndarray
    iterations: int
    converged: bool
    support: np.ndarray
    ranks: np.ndarray
    singular_values: np.ndarray
    time: float


# --------------------------------------------------------------------------------------------
# Latent maps
# --------------------------------------------------------------------------------------------


def latent_maps(
    Y: np.ndarray, basis_sizes: np.ndarray | None = None, *, rank_tol: float = 1e-2
) -> np.ndarray:
    """Pseudo-inverses ``Y_i^+`` of the latent maps with a relative rank threshold.

    Parameters
    ----------
    Y : ndarray, shape (N, L, K)
        Latent maps, zero beyond column K_i.
    basis_sizes : ndarray of int, shape (N,), optional
        K_i; columns beyond K_i are zeroed first (default: all K).
    rank_tol : float
        Singular values ``<= rank_tol * sigma_max(Y_i)`` are treated as zero.

    Returns
    -------
    Y_pinv : ndarray, shape (N, K, L)
        So that ``X_ij = Y_pinv[j] @ Y[i]`` (paper eq. 4-5).
    """
    Y = np.asarray(Y, dtype=float)
    if Y.ndim != 3:
        raise ValueError(f"Y must have shape (N, L, K), got {Y.shape}")
    if basis_sizes is not None:
        Y = Y * _colmask(np.asarray(basis_sizes), Y.shape[2])
    return _frames(Y, rank_tol).pinv


# --------------------------------------------------------------------------------------------
# Objective (8) and initialization (9)
# --------------------------------------------------------------------------------------------


def _colmask(basis_sizes: np.ndarray, K: int) -> np.ndarray:
    return (np.arange(K)[None, :] < basis_sizes[:, None]).astype(float)[:, None, :]


def _stack_rows(Y_pinv: np.ndarray) -> np.ndarray:
    """``[Y_1^+; ...; Y_N^+]`` as (N K, L)."""
    N, K, L = Y_pinv.shape
    return Y_pinv.reshape(N * K, L)


def _stack_cols(Y: np.ndarray) -> np.ndarray:
    """``[Y_1 ... Y_N]`` as (L, N K)."""
    N, L, K = Y.shape
    return np.swapaxes(Y, 0, 1).reshape(L, N * K)


def _unstack_cols(Z: np.ndarray, N: int) -> np.ndarray:
    """(L, N K) -> (N, L, K)."""
    L = Z.shape[0]
    return np.swapaxes(Z.reshape(L, N, -1), 0, 1)


def _offdiag(G: np.ndarray) -> np.ndarray:
    L = G.shape[-1]
    return G * (1.0 - np.eye(L))


def latent_objective(
    X: np.ndarray, Y: np.ndarray, Y_pinv: np.ndarray, *, mu: float = MU
) -> tuple[float, float]:
    """The two terms of (8): ``sum_ij ||X_ij - Y_j^+ Y_i||^2`` and the orthogonality penalty.

    Parameters
    ----------
    X : ndarray, shape (N K, N K)
        Padded map matrix (block row j, block column i holds X_ij).
    Y : ndarray, shape (N, L, K)
    Y_pinv : ndarray, shape (N, K, L)
    mu : float
        Weight of the penalty.

    Returns
    -------
    data, penalty : float
        (8) is ``data + penalty``; ``penalty = mu sum_i sum_{k<l} (y_ik . y_il)^2``.
    """
    R = X - _stack_rows(Y_pinv) @ _stack_cols(Y)
    G = Y @ np.swapaxes(Y, 1, 2)
    return float(np.vdot(R, R)), 0.5 * mu * float(np.sum(_offdiag(G) ** 2))


def _check_X(X: np.ndarray, basis_sizes) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=float)
    ks = np.asarray(basis_sizes)
    if ks.ndim != 1 or ks.size == 0 or not np.issubdtype(ks.dtype, np.integer):
        raise InputError(f"basis_sizes must be a non-empty 1-D integer array, got {ks!r}")
    N = ks.size
    K = int(ks.max())
    if ks.min() < 1:
        raise InputError("basis_sizes must be positive")
    if X.shape != (N * K, N * K):
        raise InputError(
            f"X must be the padded ({N * K}, {N * K}) map matrix of {N} shapes with "
            f"K = {K}, got shape {X.shape}"
        )
    if not np.all(np.isfinite(X)):
        raise InputError("X holds NaN or inf")
    if np.all(ks == K):
        return X, ks.astype(np.int64)  # read only below: no copy of the (N K)^2 matrix
    # Padded rows/columns carry no map: zero them so they cannot leak into the factors.
    valid = (np.arange(K)[None, :] < ks[:, None]).ravel().astype(float)
    return X * valid[:, None] * valid[None, :], ks.astype(np.int64)


def _top_singular(
    X: np.ndarray, sigma_cut: float, *, oversample: int = 10, power: int = 2, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, float]:
    """Singular values ``>= sigma_cut * sigma_max`` of X, their right singular vectors,
    and the largest singular value below the cut (0 if none).

    Randomized range finder with power iterations (Halko, Martinsson & Tropp 2011), with the
    sketch size doubled until the smallest computed singular value falls below the cut, so
    that every value above it has been captured; dense SVD when the sketch would be large.
    Costs a few ``(N K)^2 x k`` products instead of an ``O((N K)^3)`` full SVD.
    """
    n = X.shape[1]
    rng = np.random.default_rng(seed)
    k = min(n, 48)
    while True:
        if 3 * (k + oversample) >= n:
            _, s, Vt = np.linalg.svd(X, full_matrices=False)
            break
        Qm, _ = np.linalg.qr(X @ rng.standard_normal((n, k + oversample)))
        for _ in range(power):
            Qm, _ = np.linalg.qr(X.T @ Qm)
            Qm, _ = np.linalg.qr(X @ Qm)
        _, s, Vt = np.linalg.svd(Qm.T @ X, full_matrices=False)
        if s[k - 1] < sigma_cut * s[0]:
            break
        k *= 2
    keep = s >= sigma_cut * s[0]
    below = s[~keep]
    return s[keep], Vt[keep], float(below[0]) if below.size else 0.0


def gap_rank(sigma: np.ndarray, lowest: int) -> int:
    """The number of singular values before the largest relative gap ``s_l / s_(l+1)``,
    among ``l >= lowest`` (``len(sigma)`` if there is no gap to look at).

    A network of shapes that share L latent functions has a rank-L ``X*`` up to noise: the
    largest drop of the spectrum marks L.  ``lowest`` keeps the first few values (the
    smooth functions every shape shares, far above the rest) from being taken for it.
    """
    s = np.asarray(sigma, dtype=np.float64)
    lo = max(int(lowest), 1)
    if s.size <= lo:
        return int(s.size)
    ratios = s[lo - 1: -1] / np.maximum(s[lo:], _TINY)
    return lo + int(np.argmax(ratios))


def initial_latent(
    X: np.ndarray, basis_sizes, *, sigma_cut: float = SIGMA_CUT, rank: str = "cut"
) -> tuple[np.ndarray, np.ndarray]:
    """Initialization (9): ``(Y_1 ... Y_N) = Sigma^(1/2) V^T`` from the SVD of X*.

    Parameters
    ----------
    X : ndarray, shape (N K, N K)
    basis_sizes : array_like of int, shape (N,)
    sigma_cut : float
        Singular values below ``sigma_cut * sigma_max`` are dropped; the rest give L.
    rank : {"cut", "gap"}
        ``"cut"``: L counts every value above the cut (the paper).  ``"gap"``: L is the
        position of the largest relative gap among those values, at ``K_min / 2`` or later
        (:func:`gap_rank`).

    Returns
    -------
    Y : ndarray, shape (N, L, K)
    sigma : ndarray, shape (L,)
        The kept singular values.
    """
    X, ks = _check_X(X, basis_sizes)
    if not 0 < sigma_cut < 1:
        raise InputError(f"sigma_cut must be in (0, 1), got {sigma_cut}")
    if not np.any(X):
        raise InputError("X is zero: no map to factor")
    if rank not in ("cut", "gap"):
        raise InputError(f"rank must be 'cut' or 'gap', got {rank!r}")
    s, Vt, s_next = _top_singular(X, sigma_cut)
    if rank == "gap":
        # the drop after the last kept value counts too (an exact rank-L network)
        L = min(gap_rank(np.append(s, s_next), int(np.ceil(ks.min() / 2))), s.size)
        s, Vt = s[:L], Vt[:L]
    Y = _unstack_cols(np.sqrt(s)[:, None] * Vt, ks.size)
    return Y * _colmask(ks, Y.shape[2]), s


def _balance(Y: np.ndarray, rank_tol: float) -> np.ndarray:
    """Scale each latent function so that ``sum_i ||Y_i^+ e_l||^2 = sum_i ||e_l^T Y_i||^2``.

    A common overall scale never changes the maps ``Y_j^+ Y_i``; a common per-function
    scaling does not either when the ``Y_i`` are row-orthogonal with zero rows (it commutes
    with every ``Y_i Y_i^+``), which is the structure (8) drives to.  This picks the balanced
    representative, fixing the gauge in which the penalty of (8) is measured.
    """
    Yp = _frames(Y, rank_tol).pinv
    q = np.sum(Y**2, axis=(0, 2))
    p = np.sum(Yp**2, axis=(0, 1))
    ok = (q > _TINY) & (p > _TINY)
    d = np.where(ok, (np.where(ok, p, 1.0) / np.where(ok, q, 1.0)) ** 0.25, 1.0)
    return Y * d[None, :, None]


def _unmix(Y0: np.ndarray, sigma: np.ndarray, rank_tol: float) -> tuple[np.ndarray, int]:
    """Common rotation of the latent space making every ``Y_i`` row-orthogonal (see module)."""
    Vt = Y0 / np.sqrt(sigma)[None, :, None]  # blocks of V^T: sum_i V_i V_i^T = I
    G = Vt @ np.swapaxes(Vt, 1, 2)
    O, sweeps = joint_diagonalize(G)
    Y = np.swapaxes(O, 0, 1)[None] @ Vt
    return _balance(Y, rank_tol), sweeps


# --------------------------------------------------------------------------------------------
# Gauss-Newton with block-Jacobi normal equations (supplemental section 2)
# --------------------------------------------------------------------------------------------


def _corner(A: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Copy the leading ``min`` x ``min`` corner of a stack into zeros of another shape."""
    out = np.zeros((A.shape[0], *shape))
    m = min(A.shape[1], A.shape[2], *shape)
    out[:, :m, :m] = A[:, :m, :m]
    return out


class _Linearization:
    """Block-diagonal Gauss-Newton system of (8) at Y, in every shape's own SVD frame.

    With ``Y_i = U_i S_i V_i^T`` (full SVD, rank r_i) a perturbation is ``dY_i = U_i D_i V_i^T``
    with ``D22 = 0`` (Proposition 1).  In this frame ``Y Y^+`` and ``Y^+ Y`` are diagonal
    masks and the differential of the pseudo-inverse, ``E = V^T dY^+ U`` (K x L), is an
    entrywise scaling ``T(D)``: ``E11 = -S^-1 D11 S^-1``, ``E12 = S^-2 D21^T``,
    ``E21 = D12^T S^-2``.  Applying the block of shape i of the normal matrix then costs a few
    small products, batched over all shapes:

    * source terms ``sum_j ||R_ij - Y_j^+ dY_i||^2``: ``A_i D``,
      ``A_i = U^T (sum_j Y_j^+T Y_j^+) U``;
    * target terms ``sum_j ||R_ji - dY_i^+ Y_j||^2``: ``T^*(T(D) M_i)``,
      ``M_i = U^T (sum_j Y_j Y_j^T) U``;
    * the cross term of the diagonal block (i, i), where both factors move: ``-2 S^-2 D11``;
    * the penalty: ``mu U^T off(dY Y^T + Y dY^T) Y V`` (off-diagonal in latent coordinates);
    * the damping ``gamma D``.

    (Here R_ij denotes the residual block of the map i -> j.)  The right-hand side needs the
    residual ``R = X* - Y^+ Y`` only through ``P^T R`` and ``R Q^T``.
    """

    def __init__(self, Y, X, colmask, mu, rank_tol):
        N, L, K = Y.shape
        self.N, self.L, self.K, self.mu = N, L, K, mu
        U, s, Vt = np.linalg.svd(Y, full_matrices=True)
        m = s.shape[1]
        keep = s > rank_tol * s[:, :1]
        self.ranks = keep.sum(1)
        sig = np.where(keep, s, 0.0)
        isig = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
        self.U, self.Vt, self.sig = U, Vt, sig
        UT = np.swapaxes(U, 1, 2)
        V = np.swapaxes(Vt, 1, 2)
        # Truncated Y and its pseudo-inverse.
        self.Y = (U[:, :, :m] * sig[:, None, :]) @ Vt[:, :m, :]
        self.Yp = (V[:, :, :m] * isig[:, None, :]) @ UT[:, :m, :]
        isL = np.zeros((N, L))
        isL[:, :m] = isig
        isK = np.zeros((N, K))
        isK[:, :m] = isig
        rowr = np.arange(L)[None, :] < self.ranks[:, None]
        colr = np.arange(K)[None, :] < self.ranks[:, None]
        self.m11 = rowr[:, :, None] & colr[:, None, :]
        self.free = (rowr[:, :, None] | colr[:, None, :]).astype(float)  # not the D22 block
        # Entrywise coefficients of T in E-space (N, K, L).
        self.c11 = -isK[:, :, None] * isL[:, None, :]
        self.c12 = (isK**2)[:, :, None] * (~rowr)[:, None, :] + (~colr)[:, :, None] * (
            isL**2
        )[:, None, :]
        self.cross = -2.0 * self.m11 * (isL**2)[:, :, None]
        # Padded columns must stay zero: D -> D V^T diag(mask) V (commutes with the D22 mask).
        self.Ppad = None if colmask.all() else Vt @ (colmask[:, 0, :, None] * V)

        self.P = _stack_rows(self.Yp)
        self.Q = _stack_cols(self.Y)
        self.R = self.P @ self.Q
        np.subtract(X, self.R, out=self.R)  # in place: R is the one (N K)^2 array we keep
        G = self.Y @ np.swapaxes(self.Y, 1, 2)
        self.offG = _offdiag(G)
        self.f = float(np.vdot(self.R, self.R)) + 0.5 * mu * float(np.sum(self.offG**2))

    def prepare(self) -> None:
        """Frame matrices A_i, M_i, the right-hand side ``J^T r`` and the diagonal."""
        N, L, K, mu = self.N, self.L, self.K, self.mu
        U, Vt = self.U, self.Vt
        UT = np.swapaxes(U, 1, 2)
        V = np.swapaxes(Vt, 1, 2)
        self.A0 = A0 = self.P.T @ self.P
        self.M0 = M0 = self.Q @ self.Q.T
        self.A = UT @ A0[None] @ U
        self.M = UT @ M0[None] @ U
        # J^T r: source part P^T R, target part (R Q^T) pulled back through dpinv, penalty.
        self.PtR = self.P.T @ self.R
        self.RQt = self.R @ self.Q.T
        b_src = _unstack_cols(self.PtR, N)
        g_tgt = self.RQt.reshape(N, K, L)
        b = UT @ (b_src - mu * (self.offG @ self.Y)) @ V + self._Tadj(Vt @ g_tgt @ U)
        self.b = self.project(b)
        # Diagonal of the normal matrix (without damping), for preconditioning.
        Ad = np.einsum("nii->ni", self.A)
        Md = np.einsum("nii->ni", self.M)
        MdK = np.zeros((N, K))
        m = min(L, K)
        MdK[:, :m] = Md[:, :m]
        c11 = np.swapaxes(self.c11, 1, 2)
        c12 = np.swapaxes(self.c12, 1, 2)
        tgt = c11**2 * MdK[:, None, :] + c12**2 * Md[:, :, None]
        U2 = U**2
        W = np.swapaxes(U2, 1, 2) @ U2  # W_ab = sum_k U_ka^2 U_kb^2
        sigK = np.zeros((N, K))
        sigK[:, : self.sig.shape[1]] = self.sig
        pen = mu * sigK[:, None, :] ** 2 * (1.0 + _corner(np.eye(L)[None] - 2.0 * W, (L, K)))
        self.diag = Ad[:, :, None] + tgt + self.cross + pen
        self.scale = float(np.mean(self.diag[self.free > 0]))

    def project(self, D):
        """Onto the admissible perturbations: ``D22 = 0`` and zero padded columns."""
        if self.Ppad is not None:
            D = D @ self.Ppad
        return D * self.free

    def _T(self, D):
        """``E = V^T dY^+ U`` for ``dY = U D V^T`` (Proposition 1 in the frame), (N, K, L)."""
        return self.c11 * _corner(D, (self.K, self.L)) + self.c12 * np.swapaxes(D, 1, 2)

    def _Tadj(self, E):
        """Adjoint of :meth:`_T`."""
        return _corner(self.c11 * E, (self.L, self.K)) + np.swapaxes(self.c12 * E, 1, 2)

    def _pen_lin(self, D):
        """``U^T off(dY Y^T + Y dY^T) U`` for ``dY = U D V^T`` (N, L, L), and its ``S``."""
        Z = np.zeros((self.N, self.L, self.L))
        m = self.sig.shape[1]
        Z[:, :, :m] = D[:, :, :m] * self.sig[:, None, :]
        S = self.U @ Z @ np.swapaxes(self.U, 1, 2)
        return _offdiag(S + np.swapaxes(S, 1, 2))

    def hess(self, D, damp):
        """Block-diagonal normal matrix (+ damping) applied to D, all shapes at once."""
        out = self.A @ D + self._Tadj(self._T(D) @ self.M) + self.cross * D + damp * D
        W = np.swapaxes(self.U, 1, 2) @ self._pen_lin(D) @ self.U
        m = self.sig.shape[1]
        out[:, :, :m] += self.mu * W[:, :, :m] * self.sig[:, None, :]
        return self.project(out)

    def to_original(self, D):
        return self.U @ D @ self.Vt

    def model_step(self, D):
        """Minimizer of the full GN model of (8) along ``dY = U D V^T`` (cross terms kept)."""
        dY = self.to_original(D)
        dYp = np.swapaxes(self.Vt, 1, 2) @ self._T(D) @ np.swapaxes(self.U, 1, 2)
        dP, dQ = _stack_rows(dYp), _stack_cols(dY)
        # J d = dP Q + P dQ; its inner products reduce to L x L matrices, so the (N K)^2
        # product is never formed: <R, J d> = <R Q^T, dP> + <P^T R, dQ>, and
        # ||J d||^2 = <dP^T dP, Q Q^T> + 2 <P^T dP, dQ Q^T> + <P^T P, dQ dQ^T>.
        r_jd = float(np.vdot(self.RQt, dP)) + float(np.vdot(self.PtR, dQ))
        jd2 = (
            float(np.vdot(dP.T @ dP, self.M0))
            + 2.0 * float(np.vdot(self.P.T @ dP, dQ @ self.Q.T))
            + float(np.vdot(self.A0, dQ @ dQ.T))
        )
        Ld = self._pen_lin(D)  # in latent coordinates: off(dY Y^T + Y dY^T)
        num = r_jd - 0.5 * self.mu * float(np.vdot(self.offG, Ld))
        den = jd2 + 0.5 * self.mu * float(np.vdot(Ld, Ld))
        return num / den if den > 0 else 1.0, dY


def extract_latent(
    X: np.ndarray,
    basis_sizes,
    *,
    sigma_cut: float = SIGMA_CUT,
    mu: float = MU,
    gamma: float = 1e-4,
    max_iter: int = 50,
    tol: float = 1e-4,
    init: str = "jd",
    rank: str = "cut",
    rank_tol: float = 1e-2,
    support_tol: float = 0.1,
    cg_iter: int = 30,
    cg_tol: float = 1e-2,
    verbose: bool = False,
) -> LatentResult:
    """Extract latent bases ``Y_i`` with ``X*_ij ~ Y_j^+ Y_i`` by minimizing (8).

    Parameters
    ----------
    X : ndarray, shape (N K, N K)
        Map matrix X* (e.g. the solution of (7)), padded to ``K = max K_i``; block row j,
        block column i holds ``X*_ij`` (K_j x K_i).  Padded rows/columns are ignored.
    basis_sizes : array_like of int, shape (N,)
        K_i.
    sigma_cut : float
        Relative singular-value cut of (9); determines L.
    mu : float
        Weight of the row-orthogonality penalty of (8) (paper: 100).
    gamma : float
        Initial Levenberg-Marquardt damping ``gamma ||dY||^2``, relative to the mean diagonal
        of the Gauss-Newton matrix; divided by 3 after an accepted step, multiplied by 10
        after a rejected one.
    max_iter : int
        Maximum Gauss-Newton steps.
    tol : float
        Stop when an accepted step decreases (8) by less than ``tol`` times its value, or
        when (8) is below ``1e-24 ||X||_F^2`` (an exact factorization).
    init : {"jd", "svd"}
        ``"svd"``: (9) only.  ``"jd"``: (9) followed by the common un-mixing rotation
        (joint diagonalization of the shapes' Gram matrices, see the module docstring).
    rank : {"cut", "gap"}
        How (9) chooses L (:func:`initial_latent`).
    rank_tol : float
        Relative singular-value threshold of the numerical rank of each ``Y_i``.
    support_tol : float
        Row l of ``Y_i`` is "present" if its norm exceeds ``support_tol`` times the largest
        row norm of ``Y_i``.
    cg_iter, cg_tol : int, float
        Batched preconditioned conjugate gradients: budget and relative residual tolerance
        per Gauss-Newton step (an inexact Newton step; acceptance keeps (8) monotone).
    verbose : bool
        Log every iteration at INFO level (otherwise DEBUG).

    Returns
    -------
    LatentResult
    """
    t0 = time.perf_counter()
    _check_options(init, mu, gamma, rank_tol, support_tol, max_iter, cg_iter)
    X, ks = _check_X(X, basis_sizes)
    N, K = ks.size, int(ks.max())
    say = log.info if verbose else log.debug
    colmask = _colmask(ks, K)

    Y, sigma = initial_latent(X, ks, sigma_cut=sigma_cut, rank=rank)
    L = Y.shape[1]
    say("latent extraction: N=%d K=%d L=%d (sigma %.3g..%.3g)", N, K, L, sigma[0], sigma[-1])
    if init == "jd":
        Y, sweeps = _unmix(Y, sigma, rank_tol)
        say("joint diagonalization: %d sweeps", sweeps)

    def linearize(Y):
        # Retraction: cut to the numerical rank (inside _Linearization), and fix the scale
        # gauge (see _balance), which (8)'s data term does not see.
        return _Linearization(_balance(Y, rank_tol), X, colmask, mu, rank_tol)

    lin, history, converged = _gauss_newton(
        linearize(Y), linearize, floor=1e-24 * float(np.vdot(X, X)), gamma=gamma,
        max_iter=max_iter, tol=tol, cg_iter=cg_iter, cg_tol=cg_tol, say=say,
    )
    Yt = lin.Y
    norms = np.linalg.norm(Yt, axis=2)
    support = norms > support_tol * norms.max(axis=1, keepdims=True)
    elapsed = time.perf_counter() - t0
    say("latent extraction done: %d steps, f=%.3e, %.2fs", len(history) - 1, lin.f, elapsed)
    return LatentResult(
        Y=Yt,
        Y_pinv=lin.Yp,
        latent_dim=L,
        objective=np.asarray(history),
        iterations=len(history) - 1,
        converged=bool(converged),
        support=support,
        ranks=lin.ranks,
        singular_values=sigma,
        time=elapsed,
    )


def _check_options(init, mu, gamma, rank_tol, support_tol, max_iter, cg_iter) -> None:
    """Range checks of the options of :func:`extract_latent`."""
    if init not in ("jd", "svd"):
        raise InputError(f"init must be 'jd' or 'svd', got {init!r}")
    for name, value, ok in (
        ("mu", mu, mu >= 0),
        ("gamma", gamma, gamma > 0),
        ("rank_tol", rank_tol, 0 < rank_tol < 1),
        ("support_tol", support_tol, 0 <= support_tol < 1),
        ("max_iter", max_iter, max_iter >= 0),
        ("cg_iter", cg_iter, cg_iter >= 1),
    ):
        if not ok:
            raise InputError(f"{name}={value!r} is out of range")


def _gauss_newton(
    lin: _Linearization, linearize, *, floor: float, gamma: float, max_iter: int,
    tol: float, cg_iter: int, cg_tol: float, say,
) -> tuple[_Linearization, list[float], bool]:
    """Damped Gauss-Newton on (8) from ``lin``; ``linearize(Y)`` retracts and linearizes.

    Stops when an accepted step decreases (8) by less than ``tol`` relative, when (8) is
    below ``floor``, when no damping up to 1e6 gives a decrease, or after ``max_iter``
    steps.  Returns the last linearization, the objective history and ``converged``.
    """
    history = [lin.f]
    lam = gamma
    converged = lin.f <= floor
    it = 0
    while not converged and it < max_iter:
        it += 1
        trial, lam, alpha, n_cg = _damped_step(lin, linearize, lam, cg_iter, cg_tol)
        if trial is None:
            say("GN: no decrease found (damping %.1e): stop", lam)
            converged = True
            break
        rel = (lin.f - trial.f) / lin.f
        say(
            "GN %3d: f=%.6e  rel.dec=%.2e  alpha=%.3f  damp=%.1e  cg=%d",
            it, trial.f, rel, alpha, lam, n_cg,
        )
        lin = trial
        history.append(lin.f)
        lam = max(lam / 3.0, 1e-12)
        converged = rel < tol or lin.f <= floor
    return lin, history, converged


def _damped_step(
    lin: _Linearization, linearize, lam: float, cg_iter: int, cg_tol: float
) -> tuple[_Linearization | None, float, float, int]:
    """One accepted Levenberg-Marquardt step: raise the damping by 10 until (8) decreases.

    Returns the linearization at the new point (None if the damping passed 1e6 without a
    decrease), the damping used, the step length and the CG iterations of the last try.
    """
    lin.prepare()
    while lam <= 1e6:
        damp = lam * lin.scale
        Minv = lin.free / (lin.diag + damp)
        D, n_cg = pcg(
            partial(lin.hess, damp=damp), lin.b, prec=Minv, rtol=cg_tol, max_iter=cg_iter,
            batched=True,
        )
        alpha, dY = lin.model_step(D)
        alpha = min(alpha, 1.0) if alpha > 0 else 1.0
        trial = linearize(lin.Y + alpha * dY)
        if trial.f < lin.f:
            return trial, lam, alpha, n_cg
        lam *= 10.0
    return None, lam, 0.0, 0
