"""Singular value thresholding by warm-started truncated SVD (the Z-update of the ADMM).

The prox of ``tau ||.||_*`` of an (n x n) matrix needs only its singular triplets above
tau.  Between ADMM iterations the argument changes little, so its right singular subspace
from the previous call seeds one pass of block subspace iteration instead of a dense SVD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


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
