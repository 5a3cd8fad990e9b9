"""Spectral point descriptors: heat kernel (HKS) and wave kernel (WKS) signatures.

Both are diagonal values of spectral kernels, ``d(x) = sum_k w_k(theta) phi_k(x)^2``, so they
are computed for every point at once as ``evecs**2 @ W`` with a ``(K, d)`` weight matrix.
They are intrinsic (isometry invariant), which is what makes them good for matching
near-isometric shapes -- and what makes them blind to intrinsic symmetries (a left/right
reflection preserves them exactly); see :mod:`fmapflow.maps.spectral_match` for the terms
that break the symmetry.

Basis size.  Descriptors want more eigenpairs than the K = 30 functional space of the
network: a WKS band at energy e needs the eigenvalues around ``exp(e)``, and the small-scale
(high energy) bands that localize feature points need ``K ~ 100``.  Compute a separate,
larger basis for them (``compute_basis(shape, k=100)``); the first 30 of its eigenpairs are
the functional space (same eigensolver, same signs).  At unit area (every :class:`Basis` is
scaled to unit area) the energy and time ranges below are comparable across shapes.

Normalization.  Raw HKS/WKS values depend on the local density of the spectrum.  Both are
divided by their spectral partition function (heat trace / sum of the band weights), as in
Sun et al. 2009 and Aubry et al. 2011, and :func:`normalize_descriptors` rescales every
descriptor column to unit L2 norm on the surface (mass-weighted), so that all columns weigh
the same in a least-squares fit without any landmark.
"""

from __future__ import annotations

import numpy as np

from .basis import Basis

__all__ = ["hks", "wks", "normalize_descriptors"]

# Eigenvalues below this fraction of the largest count as zero (the constant function, or
# one per component of a disconnected shape): they carry no scale information.
_ZERO_EVAL = 1e-8


def _spectrum(basis: Basis, k: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and squared eigenfunctions without the zero modes."""
    K = basis.K if k is None else min(int(k), basis.K)
    evals = np.asarray(basis.evals[:K], dtype=np.float64)
    keep = evals > _ZERO_EVAL * max(float(evals[-1]), 1.0)
    if keep.sum() < 2:
        raise ValueError(f"basis of {basis.shape_id!r} has fewer than 2 nonzero eigenvalues")
    phi = np.asarray(basis.evecs[:, :K], dtype=np.float64)[:, keep]
    return evals[keep], phi * phi


def hks(
    basis: Basis,
    *,
    n_times: int = 16,
    times: np.ndarray | None = None,
    k: int | None = None,
) -> np.ndarray:
    """Heat kernel signature ``k_t(x, x) / sum_j exp(-t lambda_j)`` (Sun et al. 2009).

    Parameters
    ----------
    basis : Basis
        Eigenbasis at unit area (use K ~ 100, see the module docstring).
    n_times : int
        Number of diffusion times, log-spaced in ``[4 ln 10 / lambda_max, 4 ln 10 /
        lambda_1]`` (the range of Sun et al.: the largest time damps every mode but the
        first by at least 1e-4 relative to it, the smallest resolves ``lambda_max``).
    times : ndarray, shape (d,), optional
        Explicit times (overrides ``n_times``).
    k : int, optional
        Use only the first k eigenpairs (default: all).

    Returns
    -------
    ndarray, shape (n_points, d)
        One column per time; each column divided by the heat trace at that time.
    """
    evals, phi2 = _spectrum(basis, k)
    if times is None:
        t = np.geomspace(4.0 * np.log(10.0) / evals[-1], 4.0 * np.log(10.0) / evals[0], n_times)
    else:
        t = np.asarray(times, dtype=np.float64).ravel()
    W = np.exp(-np.outer(evals, t))  # (K', d)
    # Divide by the heat trace (the constant mode removed): comparable across shapes.
    return (phi2 @ W) / W.sum(axis=0)


def wks(
    basis: Basis,
    *,
    n_energies: int = 100,
    sigma: float | None = None,
    k: int | None = None,
) -> np.ndarray:
    """Wave kernel signature (Aubry, Schlickewei, Cremers 2011).

    ``wks(x, e) = sum_j phi_j(x)^2 g_e(lambda_j) / sum_j g_e(lambda_j)`` with log-normal
    band filters ``g_e(lambda) = exp(-(e - log lambda)^2 / (2 sigma^2))``.

    Parameters
    ----------
    basis : Basis
        Eigenbasis at unit area (use K ~ 100, see the module docstring).
    n_energies : int
        Number of log-energies ``e``, evenly spaced in ``[log lambda_1 + 2 sigma,
        log lambda_max - 2 sigma]`` so every band lies inside the computed spectrum.
    sigma : float, optional
        Band width in log-energy.  Default ``7 * delta`` with ``delta = (log lambda_max -
        log lambda_1) / n_energies`` (Aubry et al.'s choice: neighbouring bands overlap,
        giving smooth descriptor profiles along e).
    k : int, optional
        Use only the first k eigenpairs (default: all).

    Returns
    -------
    ndarray, shape (n_points, n_energies)
    """
    evals, phi2 = _spectrum(basis, k)
    loge = np.log(evals)
    lo, hi = float(loge[0]), float(loge[-1])
    if sigma is None:
        sigma = 7.0 * (hi - lo) / n_energies
    # The band centres stay 2 sigma inside the spectrum, but never cross (short spectra).
    margin = min(2.0 * sigma, 0.45 * (hi - lo))
    e = np.linspace(lo + margin, hi - margin, n_energies)
    G = np.exp(-((e[None, :] - loge[:, None]) ** 2) / (2.0 * sigma * sigma))  # (K', d)
    return (phi2 @ G) / G.sum(axis=0)


def normalize_descriptors(desc: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """Scale every descriptor column to unit L2 norm on the surface.

    Parameters
    ----------
    desc : ndarray, shape (n_points, d)
    mass : ndarray, shape (n_points,)
        Lumped masses (unit total area).

    Returns
    -------
    ndarray, shape (n_points, d)
        ``desc / sqrt(sum_x mass_x desc_x^2)`` per column (zero columns stay zero).
    """
    d = np.asarray(desc, dtype=np.float64)
    m = np.asarray(mass, dtype=np.float64)
    norm = np.sqrt(np.maximum(m @ (d * d), 0.0))
    return d / np.where(norm > 0, norm, 1.0)
