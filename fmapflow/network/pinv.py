"""Pseudo-inverses of stacked matrices and their differential (supplemental Proposition 1).

Batched over a stack (N, L, K) (one matrix per shape), with a relative rank threshold: the
numerical rank of ``A`` counts singular values ``> rank_tol * sigma_max(A)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["pinv_differential"]


@dataclass(frozen=True)
class _Frames:
    """Batched compact SVD data of a stack of matrices ``A`` (N, L, K) cut to their ranks."""

    pinv: np.ndarray  # (N, K, L)   A^+
    Pu: np.ndarray  # (N, L, L)     A A^+   (projector on the column space)
    Pv: np.ndarray  # (N, K, K)     A^+ A   (projector on the row space)
    ranks: np.ndarray  # (N,)
    trunc: np.ndarray  # (N, L, K)  A cut to its numerical rank


def _frames(A: np.ndarray, rank_tol: float) -> _Frames:
    """Pseudo-inverses, projectors and truncations of the stack A, cut at ``rank_tol``."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    keep = s > rank_tol * s[:, :1]
    inv_s = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    U1 = U * keep[:, None, :]
    V1 = np.swapaxes(Vt, 1, 2) * keep[:, None, :]
    pinv = (V1 * inv_s[:, None, :]) @ np.swapaxes(U, 1, 2)
    trunc = (U1 * s[:, None, :]) @ Vt
    return _Frames(
        pinv=pinv,
        Pu=U1 @ np.swapaxes(U1, 1, 2),
        Pv=V1 @ np.swapaxes(V1, 1, 2),
        ranks=keep.sum(1),
        trunc=trunc,
    )


def _dpinv(fr: _Frames, dA: np.ndarray) -> np.ndarray:
    """First-order change of ``A^+`` for a rank-preserving ``dA`` (D22 = 0), batched.

    Proposition 1 in the SVD frame is, written back in the original coordinates,
    ``dA^+ = -A^+ dA A^+ + A^+ A^+T dA^T (I - A A^+) + (I - A^+ A) dA^T A^+T A^+``
    (the three terms are the D11, D21 and D12 blocks of the proposition).
    """
    Ap = fr.pinv
    ApT = np.swapaxes(Ap, 1, 2)
    dAT = np.swapaxes(dA, 1, 2)
    t1 = -Ap @ dA @ Ap
    t2 = (Ap @ ApT) @ (dAT - dAT @ fr.Pu)
    t3 = (dAT - fr.Pv @ dAT) @ (ApT @ Ap)
    return t1 + t2 + t3


def _project_tangent(fr: _Frames, d: np.ndarray, colmask: np.ndarray) -> np.ndarray:
    """Remove the D22 block (``(I - A A^+) d (I - A^+ A)``) and the padded columns."""
    d = d * colmask
    return d - (d - fr.Pu @ d) + (d - fr.Pu @ d) @ fr.Pv


def pinv_differential(A: np.ndarray, dA: np.ndarray, *, rank_tol: float = 1e-2) -> np.ndarray:
    """First-order change of the pseudo-inverse (supplemental Proposition 1).

    Parameters
    ----------
    A : ndarray, shape (n, m) or (N, n, m)
        Matrix (or stack); its numerical rank r counts singular values
        ``> rank_tol * sigma_max``.
    dA : ndarray, same shape as A
        Perturbation.  Its ``D22`` block ``(I - A A^+) dA (I - A^+ A)`` is discarded: the
        differential is only defined for rank-preserving perturbations.
    rank_tol : float
        Relative rank threshold.

    Returns
    -------
    ndarray, shape (m, n) or (N, m, n)
        ``d(A^+)`` with ``(A + t dA)^+ = A^+ + t d(A^+) + O(t^2)`` when ``D22 = 0``.
    """
    A = np.asarray(A, dtype=float)
    dA = np.asarray(dA, dtype=float)
    single = A.ndim == 2
    if single:
        A, dA = A[None], dA[None]
    fr = _frames(A, rank_tol)
    ones = np.ones((1, 1, A.shape[2]))
    out = _dpinv(fr, _project_tangent(fr, dA, ones))
    return out[0] if single else out
