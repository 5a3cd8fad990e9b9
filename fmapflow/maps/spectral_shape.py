"""Per-shape data of the spectral matcher: descriptors, orientation operators, symmetry.

See :mod:`fmapflow.maps.spectral_match` for the pipeline.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.basis import Basis, compute_basis
from ..geometry.mesh import Shape
from ..geometry.sampling import farthest_point_sample
from ..geometry.spectral import normalize_descriptors, wks
from .spectral_fit import fit_and_refine, orientation_score

__all__ = ["SpectralShape", "precompute_shape", "orientation_operators"]

logger = logging.getLogger("fmapflow.maps")


@dataclass(frozen=True, eq=False)
class SpectralShape:
    """Per-shape data of the spectral matcher (see the module docstring).

    Attributes
    ----------
    shape_id : str
    evals : ndarray, shape (k_max,)
        Eigenvalues at unit area.
    evecs : ndarray of float32, shape (n_vertices, k_max)
        Eigenfunctions at the mesh vertices (mass-orthonormal on the full mesh).  Single
        precision: they only serve nearest-neighbour look-ups, which are memory-bound.
    desc : ndarray, shape (k_fit, d)
        Coefficients of the normalized descriptors on the first ``k_fit`` eigenfunctions.
    ops : ndarray, shape (n_ops, k_fit, k_fit) or None
        Orientation operators of ``n_ops`` of the descriptors (outward orientation), or
        None when the shape has no consistent orientation (polygon soups, kNN bases).
    op_index : ndarray of int64, shape (n_ops,)
        Which descriptor columns the operators belong to.
    points : ndarray, shape (n_vertices, 3)
        Vertex positions scaled to unit area (for
        :func:`~fmapflow.maps.spectral_match.round_trip_error`).
    feat : ndarray of float32, shape (n_vertices, n_feat)
        Normalized descriptor values at the vertices (``n_feat`` energies), the pointwise
        features of the refinement.
    sub : ndarray of int64, shape (n_sub,)
        Vertex ids of the refinement points (farthest-point samples).
    sub_weights : ndarray, shape (n_sub,)
        Area of every refinement point's Voronoi cell (sums to 1).
    cell_ptr : ndarray of int64, shape (n_sub + 1,)
    cell_vertices : ndarray of int64, shape (n_vertices,)
        The vertices of refinement point c's Voronoi cell are
        ``cell_vertices[cell_ptr[c]:cell_ptr[c + 1]]`` (CSR layout; dense look-up).
    symmetry : ndarray of int64, shape (n_sub,) or None
        Refinement-point index of the mirror image of every refinement point (the
        orientation-reversing self-map), or None if not computed.
    symmetry_fmap : ndarray, shape (k_max, k_max) or None
        Pull-back functional map of the self-symmetry.
    symmetry_residual : float
        :func:`orientation_score` of the self-symmetry against the *reversed* operators:
        near 0 for a shape with a clean intrinsic reflection, about 1 or more when it has
        none (NaN if not computed).
    precompute_seconds : float
        Wall time of :func:`precompute_shape` (including the basis if it computed it).
    """

    shape_id: str
    evals: np.ndarray
    evecs: np.ndarray
    desc: np.ndarray
    ops: np.ndarray | None
    op_index: np.ndarray
    points: np.ndarray = field(repr=False)
    feat: np.ndarray = field(repr=False)
    sub: np.ndarray = field(repr=False)
    sub_weights: np.ndarray = field(repr=False)
    cell_ptr: np.ndarray = field(repr=False)
    cell_vertices: np.ndarray = field(repr=False)
    symmetry: np.ndarray | None = field(default=None, repr=False)
    symmetry_fmap: np.ndarray | None = field(default=None, repr=False)
    symmetry_residual: float = float("nan")
    precompute_seconds: float = 0.0

    def __post_init__(self) -> None:
        # Row subsets used in every pair: gathered once.
        sub_evecs = np.ascontiguousarray(self.evecs[self.sub], dtype=np.float64)
        object.__setattr__(self, "_sub_evecs", sub_evecs)
        sub_feat = np.ascontiguousarray(self.feat[self.sub], dtype=np.float64)
        object.__setattr__(self, "_sub_feat", sub_feat)

    @property
    def k_max(self) -> int:
        return int(self.evecs.shape[1])

    @property
    def k_fit(self) -> int:
        return int(self.desc.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.evecs.shape[0])

    @property
    def sub_evecs(self) -> np.ndarray:
        """Eigenvector rows of the refinement points, shape (n_sub, k_max)."""
        return self._sub_evecs

    @property
    def sub_feat(self) -> np.ndarray:
        """Features of the refinement points, shape (n_sub, n_feat)."""
        return self._sub_feat


def orientation_operators(
    basis: Basis,
    faces: np.ndarray,
    functions: np.ndarray,
    *,
    k: int,
    sign: float = 1.0,
) -> np.ndarray:
    """Orientation operators of functions in the reduced basis (Ren et al. 2018).

    ``O_f[i, j] = int_S phi_i <n x grad f, grad phi_j> dA = int_S phi_i n . (grad f x
    grad phi_j) dA`` for piecewise-linear f and phi.  On a triangle with corners (0, 1, 2)
    ordered counter-clockwise about n, ``n . (grad f x grad g) = (f0 (g1 - g2) + f1 (g2 -
    g0) + f2 (g0 - g1)) / (2 area)``, so with the face mean of phi_i the area cancels and
    the operator is a purely combinatorial, scale-invariant sum over faces.

    Parameters
    ----------
    basis : Basis
        Its first ``n_vertices`` points are the mesh vertices.
    faces : ndarray of int, shape (F, 3)
        Consistently oriented faces.
    functions : ndarray, shape (n_vertices, d)
        The functions f (e.g. normalized descriptors).
    k : int
        Basis size of the operators.
    sign : float
        +1 if the faces are ordered counter-clockwise seen from outside, -1 if inward
        (makes the operators of all shapes use the outward orientation).

    Returns
    -------
    ndarray, shape (d, k, k)
    """
    F = np.asarray(faces, dtype=np.int64)
    phi = np.asarray(basis.evecs[: basis.n_vertices, :k], dtype=np.float64)
    f = np.asarray(functions, dtype=np.float64)
    P0, P1, P2 = phi[F[:, 0]], phi[F[:, 1]], phi[F[:, 2]]
    S = (P0 + P1 + P2) * (sign / 6.0)  # area * face mean of phi_i, over 2 * area
    E0, E1, E2 = P1 - P2, P2 - P0, P0 - P1
    out = np.empty((f.shape[1], k, k))
    for c in range(f.shape[1]):
        g = f[:, c]
        D = g[F[:, 0], None] * E0 + g[F[:, 1], None] * E1 + g[F[:, 2], None] * E2
        out[c] = S.T @ D
    return out


def _signed_volume(shape: Shape) -> float:
    V, F = shape.vertices, shape.faces
    c = V.mean(axis=0)
    a, b, d = V[F[:, 0]] - c, V[F[:, 1]] - c, V[F[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


def _cells(points: np.ndarray, sub: np.ndarray, mass: np.ndarray):
    """Voronoi (Euclidean) cells of the subset points: areas and CSR member lists."""
    _, owner = cKDTree(points[sub]).query(points, k=1)
    n_sub = len(sub)
    weights = np.bincount(owner, weights=mass, minlength=n_sub)
    order = np.argsort(owner, kind="stable").astype(np.int64)
    ptr = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=n_sub))]).astype(np.int64)
    return weights / weights.sum(), ptr, order


def precompute_shape(
    shape: Shape,
    basis: Basis | None = None,
    *,
    k_desc: int = 100,
    k_max: int = 60,
    k_fit: int = 30,
    n_descriptors: int = 100,
    wks_sigma: float | None = None,
    n_ops: int = 20,
    n_feat: int = 20,
    n_sub: int = 400,
    symmetry: bool = True,
    seed: int = 0,
    **symmetry_options,
) -> SpectralShape:
    """Per-shape data of the spectral matcher.

    Parameters
    ----------
    shape : Shape
    basis : Basis, optional
        An eigenbasis of the shape with at least ``max(k_desc, k_max)`` eigenpairs
        (computed if omitted).
    k_desc : int
        Eigenpairs for the descriptors (WKS over the whole spectrum of the basis): the
        descriptors want a larger basis than the functional space, see
        :mod:`fmapflow.geometry.spectral`.
    k_max : int
        Eigenpairs kept for refinement and look-up (the largest ``k_final``).
    k_fit : int
        Basis size of descriptor coefficients and orientation operators (the largest
        ``k_init``).
    n_descriptors : int
        WKS energies (all used in the fit).
    wks_sigma : float, optional
        WKS band width in log-energy (default: that of :func:`~fmapflow.geometry.spectral.wks`).
    n_ops : int
        Descriptors (evenly spread over the energies) that get an orientation operator;
        0 disables orientation.
    n_feat : int
        Descriptors (evenly spread) kept as pointwise features for the refinement.
    n_sub : int
        Refinement points (farthest-point samples of the vertices).
    symmetry : bool
        Compute the intrinsic self-symmetry (needed for ``n_candidates > 1``).
    seed : int
        First farthest-point sample.
    **symmetry_options
        Options of :func:`~fmapflow.maps.spectral_match.match_pair` for the self-symmetry
        (``k_init``, ``w_lap``, ...).

    Returns
    -------
    SpectralShape
    """
    t0 = time.perf_counter()
    if basis is None:
        basis = compute_basis(shape, k=max(k_desc, k_max))
    if basis.K < max(k_max, k_fit):
        raise ValueError(f"basis of {shape.id!r} has K={basis.K} < k_max={k_max}")
    nv = basis.n_vertices
    mass_v = np.asarray(basis.mass[:nv])
    desc = wks(basis, n_energies=n_descriptors, sigma=wks_sigma, k=k_desc)
    desc = normalize_descriptors(desc, basis.mass)
    coeffs = basis.evecs[:, :k_fit].T @ (basis.mass[:, None] * desc)
    feat_index = np.unique(np.linspace(0, n_descriptors - 1, n_feat).round().astype(np.int64))

    ops, op_index = _orientation(shape, basis, desc, n_ops=n_ops, n_descriptors=n_descriptors,
                                 k_fit=k_fit)
    sub = farthest_point_sample(basis.points[:nv], min(n_sub, nv), seed=seed)
    sub_weights, cell_ptr, cell_vertices = _cells(np.asarray(basis.points[:nv]), sub, mass_v)
    sshape = SpectralShape(
        shape_id=shape.id,
        evals=np.array(basis.evals[:k_max]),
        evecs=np.ascontiguousarray(basis.evecs[:nv, :k_max], dtype=np.float32),
        desc=coeffs,
        ops=ops,
        op_index=op_index,
        points=np.asarray(basis.points[:nv]) * basis.scale,
        feat=np.ascontiguousarray(desc[:nv, feat_index], dtype=np.float32),
        sub=sub,
        sub_weights=sub_weights,
        cell_ptr=cell_ptr,
        cell_vertices=cell_vertices,
    )
    if symmetry and ops is not None:
        sshape = _with_self_symmetry(sshape, **symmetry_options)
    object.__setattr__(sshape, "precompute_seconds", time.perf_counter() - t0)
    return sshape



def _orientation(shape: Shape, basis: Basis, desc: np.ndarray, *, n_ops: int,
                 n_descriptors: int, k_fit: int) -> tuple[np.ndarray | None, np.ndarray]:
    """Orientation operators of ``n_ops`` descriptors (outward) and their columns.

    ``(None, [])`` when ``n_ops`` is 0 or the shape has no consistent orientation.
    """
    nv = basis.n_vertices
    op_index = np.zeros(0, dtype=np.int64)
    ops = None
    oriented = basis.kind == "cotan" and shape.is_oriented
    if n_ops > 0 and oriented:
        op_index = np.unique(np.linspace(0, n_descriptors - 1, n_ops).round().astype(np.int64))
        # Outward orientation on every shape, so that "preserving" means the same thing.
        sign = 1.0 if _signed_volume(shape) >= 0 else -1.0
        ops = orientation_operators(basis, shape.faces, desc[:nv, op_index], k=k_fit, sign=sign)
    elif n_ops > 0:
        logger.info("shape %s: no consistent orientation, orientation terms off", shape.id)
    return ops, op_index


def _with_self_symmetry(sshape: SpectralShape, **options) -> SpectralShape:
    """``sshape`` with its orientation-reversing self-map (a pair map, orientation flipped)."""
    X, sub_map = fit_and_refine(sshape, sshape, orient_sign=-1.0, **options)
    resid = orientation_score(X, sshape.ops, -sshape.ops)
    logger.debug("shape %s: self-symmetry orientation residual %.3f", sshape.shape_id, resid)
    return replace(sshape, symmetry=sub_map, symmetry_fmap=X, symmetry_residual=resid)
