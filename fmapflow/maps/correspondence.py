"""Functional correspondences (C_ij, D_ij) between two shapes (paper section 2.1)."""

from __future__ import annotations

import numpy as np

__all__ = ["normalize_correspondences"]


def normalize_correspondences(
    C: np.ndarray, D: np.ndarray, *, eps: float = 1e-12
) -> tuple[np.ndarray, np.ndarray]:
    """Normalize functional correspondences as the paper prescribes (section 2.1).

    Corresponding columns of C and D are scaled together so that every nonzero column of C
    has the same magnitude, then both are divided by the largest singular value of C, which
    becomes 1.  Scaling a corresponding column pair leaves ``X C = D`` unchanged, so the
    underlying map is the same; only the weight of each correspondence in (7) changes.

    Parameters
    ----------
    C : ndarray, shape (K_i, m)
        Functions on the source shape (coefficient vectors, one per column).
    D : ndarray, shape (K_j, m)
        The corresponding functions on the target shape.
    eps : float
        Columns of C with norm below ``eps`` (times the largest column norm) are zeroed,
        with their D column: they carry no information about the map.

    Returns
    -------
    C, D : ndarray
        Normalized copies.
    """
    C = np.array(C, dtype=float)
    D = np.array(D, dtype=float)
    if C.ndim != 2 or D.ndim != 2 or C.shape[1] != D.shape[1]:
        raise ValueError(f"C {C.shape} and D {D.shape} must be 2-D with equal column counts")
    norms = np.linalg.norm(C, axis=0)
    big = norms.max(initial=0.0)
    keep = norms > eps * max(big, eps)
    scale = np.zeros_like(norms)
    scale[keep] = 1.0 / norms[keep]
    C *= scale
    D *= scale
    if keep.any():
        smax = np.linalg.norm(C, 2)
        C /= smax
        D /= smax
    return C, D
