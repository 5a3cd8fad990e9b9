"""Inner products (measures) on the functions of a shape, in basis coefficients.

The shape difference operators of :mod:`fmapflow.apps.differences` (paper section 5.2,
eq. 18) compare shapes through the change of an inner product ``H`` (K x K) under a map.
For a mass-orthonormal basis (:mod:`fmapflow.geometry.basis`) the area measure is the
identity (:func:`area_inner_products`); :func:`curvature_inner_product` weights it by a
per-point function (the paper's |mean curvature| of Figure 11) and
:func:`conformal_inner_product` is the Dirichlet form of Rustamov et al. 2013's conformal
difference.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["area_inner_products", "curvature_inner_product", "conformal_inner_product"]


def area_inner_products(K: int) -> np.ndarray:
    """Area inner product in the coefficients of a mass-orthonormal basis.

    ``<f, g> = int f g dA = a_f^T a_g`` because ``evecs.T @ diag(mass) @ evecs = I``, so the
    matrix is the identity.

    Parameters
    ----------
    K : int
        Basis size (> 0).

    Returns
    -------
    ndarray, shape (K, K)
        The identity.
    """
    if isinstance(K, bool) or not isinstance(K, int | np.integer) or int(K) < 1:
        raise InputError(f"K must be a positive integer, got {K!r}")
    return np.eye(int(K))


def curvature_inner_product(basis, weights) -> np.ndarray:
    """Inner product ``<f, g> = int f g w dA`` of a per-point weight ``w``, in coefficients.

    ``H = Phi^T diag(mass * w) Phi`` with ``Phi = basis.evecs``.  The paper (Figure 11) uses
    ``w = |H(x)|``, the absolute mean curvature, so that interpolation of Windsor chairs
    ignores beam radii.  ``w = 1`` gives the identity (area measure).

    Parameters
    ----------
    basis : Basis
        Anything with ``evecs`` (n_points, K) and ``mass`` (n_points,); for a kNN basis with
        surface samples, ``interpolation`` (n_points, n_vertices) is used to extend vertex
        weights to the samples.
    weights : array_like, shape (n_points,) or (n_vertices,)
        Finite, non-negative weight per point (pass ``np.abs(mean_curvature)``), or per mesh
        vertex.

    Returns
    -------
    ndarray, shape (K, K)
        Symmetric positive semi-definite.  ``kind="area"`` differences need it positive
        definite: a weight that vanishes where some basis function lives makes it singular.

    Raises
    ------
    InputError
        Wrong length, NaN/inf or negative weights.
    """
    Phi = np.asarray(basis.evecs, dtype=float)
    mass = np.asarray(basis.mass, dtype=float)
    w = np.asarray(weights, dtype=float)
    n_points = Phi.shape[0]
    if w.ndim != 1:
        raise InputError(f"weights must be 1-D, got shape {w.shape}")
    if w.shape[0] != n_points:
        nv = getattr(basis, "n_vertices", None)
        interp = getattr(basis, "interpolation", None)
        if nv is not None and interp is not None and w.shape[0] == nv:
            w = np.asarray(interp @ w, dtype=float).ravel()
        else:
            raise InputError(
                f"weights have length {w.shape[0]}, expected {n_points} (points)"
                + (f" or {nv} (vertices)" if nv is not None else "")
            )
    if not np.all(np.isfinite(w)):
        raise InputError("weights hold NaN or inf")
    if np.any(w < 0):
        raise InputError("weights must be non-negative (pass np.abs(mean_curvature))")
    H = Phi.T @ ((mass * w)[:, None] * Phi)
    return 0.5 * (H + H.T)


def conformal_inner_product(basis) -> np.ndarray:
    """Dirichlet form ``<f, g> = int grad f . grad g`` in coefficients: ``diag(evals)``.

    For a mass-orthonormal Laplacian eigenbasis ``Phi^T W Phi = diag(evals)``.  Use with
    ``kind="conformal"`` (Rustamov et al. 2013's conformal shape difference); it is singular
    (constants), which the conformal kind handles with a pseudo-inverse.

    Returns
    -------
    ndarray, shape (K, K)
    """
    ev = np.asarray(basis.evals, dtype=float)
    if ev.ndim != 1 or not np.all(np.isfinite(ev)):
        raise InputError("basis.evals must be a finite 1-D array")
    return np.diag(np.maximum(ev, 0.0))
