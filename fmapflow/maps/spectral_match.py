"""Automatic pairwise maps between near-isometric (organic) shapes, in milliseconds per pair.

Pipeline (per shape once, then per ordered pair):

Per shape (:func:`precompute_shape` -> :class:`SpectralShape`)
    * a Laplacian eigenbasis with ``k_desc`` (~100) eigenpairs at unit area;
    * WKS descriptors from the whole basis (:func:`fmapflow.geometry.spectral.wks`),
      normalized to unit surface norm and projected on the first ``k_fit`` eigenfunctions;
    * orientation operators (Ren et al. 2018) of a few descriptors: ``O_f[i, j] = int phi_i
      <n x grad f, grad phi_j>``, the derivative along the rotated descriptor gradient, in the
      reduced basis.  A map commutes with them when it preserves orientation and
      anti-commutes when it reverses it, which is what breaks left/right symmetry (intrinsic
      descriptors cannot: a reflection preserves them exactly).  The face orientation is
      made outward (sign of the enclosed volume), so all shapes share the same convention;
    * a farthest-point subset of ``n_sub`` vertices (the "refinement points") with their
      eigenvector rows, Voronoi areas and a few descriptor values (pointwise features);
    * optionally the shape's intrinsic self-symmetry: the orientation-*reversing* self-map,
      computed like a pair map with the sign of the orientation term flipped.  Composing a
      pair map with it gives its symmetric alternative for free.

Per ordered pair (:func:`match_pair`), about 10-15 ms on one core
    1. descriptor preservation + Laplacian commutativity + orientation, least squares at
       ``k_init`` (~20): one ``k_init^2`` positive definite system (:func:`fit_fmap`);
    2. the same energy minimized over *orthogonal* maps by a few generalized power
       iterations (:func:`orthogonal_refine`).  Without it the orientation term, being
       homogeneous, shrinks the antisymmetric part of the map instead of orienting it; with
       it the orientation term works (SHREC'07 armadillo, k_init only: 21 % -> 54 % of the
       points within 0.1);
    3. ZoomOut (Melzi et al. 2019) on the refinement points from ``k_init`` to ``k_final``,
       the nearest-neighbour searches on spectral coordinates *plus weighted pointwise
       descriptors* (keeps ZoomOut from drifting on non-isometric pairs; +10-20 points);
    4. optional further starts (several ``k_init``) and the symmetric alternative, ranked by
       :func:`orientation_score` (correlation -0.8 with the accuracy of a map).

Dense look-up (:func:`map_vertices`, :func:`sample_correspondences`): nearest target vertex
in the same metric, searched in the Voronoi cells of the nearest refinement points.
:func:`round_trip_error` flags unreliable individual correspondences from the two
directions of a pair.

Direction conventions.  A match of ``src`` to ``dst`` is a point map ``T: src -> dst``;
its functional map is the pull-back ``P = pinv(evecs_src) evecs_dst[T]``, which takes
*target* coefficients to *source* coefficients -- in the convention of
:mod:`fmapflow.conventions` that is ``X_{dst -> src}``, of shape ``(k_src, k_dst)``.  The
image of a source vertex v is the target vertex whose eigenvector row is nearest to
``evecs_src[v] @ P`` (the pull-back relation ``evecs_dst[T(v)] ~= evecs_src[v] @ P``).
For the network, feed the point correspondences of the samples to
:func:`fmapflow.maps.functional.point_correspondences`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree

from ..geometry.basis import Basis, compute_basis
from ..geometry.mesh import Shape
from ..geometry.sampling import farthest_point_sample
from ..geometry.spectral import normalize_descriptors, wks
from .zoomout import nearest_rows, zoomout

__all__ = [
    "SpectralShape",
    "PairMatch",
    "precompute_shape",
    "orientation_operators",
    "laplacian_mask",
    "fit_fmap",
    "orthogonal_refine",
    "orientation_score",
    "match_pair",
    "map_vertices",
    "sample_correspondences",
    "round_trip_error",
]

logger = logging.getLogger("fmapflow.maps")


# --------------------------------------------------------------------------------------
# Per-shape data
# --------------------------------------------------------------------------------------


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
        Vertex positions scaled to unit area (for :func:`round_trip_error`).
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
        Options of :func:`match_pair` for the self-symmetry (``k_init``, ``w_lap``, ...).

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
        X, sub_map = _solve(sshape, sshape, orient_sign=-1.0, **symmetry_options)
        resid = orientation_score(X, sshape.ops, -sshape.ops)
        logger.debug("shape %s: self-symmetry orientation residual %.3f", shape.id, resid)
        sshape = replace(sshape, symmetry=sub_map, symmetry_fmap=X, symmetry_residual=resid)
    object.__setattr__(sshape, "precompute_seconds", time.perf_counter() - t0)
    return sshape


# --------------------------------------------------------------------------------------
# The functional map fit
# --------------------------------------------------------------------------------------


def laplacian_mask(evals_src: np.ndarray, evals_dst: np.ndarray) -> np.ndarray:
    """Laplacian-commutativity weights ``((lambda_src_i - lambda_dst_j) / lambda_max)^2``.

    ``sum_ij mask_ij P_ij^2 = |Lambda_src P - P Lambda_dst|^2 / lambda_max^2`` for diagonal
    eigenvalue matrices; ``lambda_max`` is the largest eigenvalue of either shape.

    Parameters
    ----------
    evals_src, evals_dst : ndarray, shape (k,)

    Returns
    -------
    ndarray, shape (k, k)
    """
    ls = np.asarray(evals_src, dtype=np.float64)
    ld = np.asarray(evals_dst, dtype=np.float64)
    scale = max(float(ls[-1]), float(ld[-1]), 1e-12)
    return ((ls[:, None] - ld[None, :]) / scale) ** 2


def fit_fmap(
    desc_src: np.ndarray,
    desc_dst: np.ndarray,
    evals_src: np.ndarray,
    evals_dst: np.ndarray,
    *,
    ops_src: np.ndarray | None = None,
    ops_dst: np.ndarray | None = None,
    w_lap: float = 100.0,
    w_orient: float = 100.0,
    orient_sign: float = 1.0,
) -> np.ndarray:
    """Pull-back functional map from descriptors, Laplacian and orientation terms.

    Minimizes over P (k x k), the map taking target coefficients to source coefficients::

        |P B - A|^2 / |A|^2
        + w_lap * sum_ij mask_ij P_ij^2                      (see laplacian_mask)
        + w_orient * sum_f |P O_dst_f - s O_src_f P|^2 / sum_f |O_src_f|^2

    with A, B the descriptor coefficients of the source and target and s = ``orient_sign``
    (+1 orientation-preserving, -1 reversing).  Every term is normalized, so the weights
    are relative and shape-independent.  Without the orientation term the rows of P
    decouple into k independent ``k x k`` systems; with it the normal equations form one
    ``k^2 x k^2`` positive definite system (``k = 20``: 400 unknowns, a millisecond or two).

    The orientation term is homogeneous in P, so a large weight also *shrinks* the blocks
    the descriptors do not pin down (on a symmetric shape: the antisymmetric
    eigenfunctions); the shrunk map still points the right way, and
    :func:`orthogonal_refine` restores its scale.

    Parameters
    ----------
    desc_src, desc_dst : ndarray, shape (k, d)
        Descriptor coefficients (same descriptors, same order).
    evals_src, evals_dst : ndarray, shape (>= k,)
    ops_src, ops_dst : ndarray, shape (n_ops, >= k, >= k), optional
        Orientation operators of corresponding descriptors.
    w_lap, w_orient : float
    orient_sign : float

    Returns
    -------
    P : ndarray, shape (k, k)
        ``X_{dst -> src}`` in the conventions' orientation.
    """
    A = np.asarray(desc_src, dtype=np.float64)
    B = np.asarray(desc_dst, dtype=np.float64)
    k = A.shape[0]
    lap = w_lap * laplacian_mask(evals_src[:k], evals_dst[:k])  # weight of every P_ij
    nA = max(float(np.sum(A * A)), 1e-300)
    BB = (B @ B.T) / nA
    rhs = (A @ B.T) / nA  # (k, k)
    use_orient = w_orient > 0 and ops_src is not None and ops_dst is not None
    if not use_orient:
        P = np.empty((k, k))
        for i in range(k):
            P[i] = scipy.linalg.solve(BB + np.diag(lap[i]), rhs[i], assume_a="pos")
        return P
    Os = np.asarray(ops_src, dtype=np.float64)[:, :k, :k]
    Od = np.asarray(ops_dst, dtype=np.float64)[:, :k, :k]
    return _fit_oriented(BB, rhs, lap, Os, Od, _orientation_cross(Os, Od), w_orient, orient_sign)


def _orientation_cross(Os: np.ndarray, Od: np.ndarray) -> np.ndarray:
    """``K + K^T`` with ``K = sum_f Os_f kron Od_f``, shape (k^2, k^2).

    Row-major ``vec(P)`` (index (i, j) -> i k + j): ``vec(P Od) = (I kron Od^T) p`` and
    ``vec(Os P) = (Os kron I) p``, so ``|P Od - s Os P|^2 = p^T H_o p`` with ``H_o = I kron
    (sum Od Od^T) + (sum Os^T Os) kron I - s (K + K^T)``; on orthogonal P only the cross
    term varies.
    """
    f, k = Os.shape[0], Os.shape[1]
    K = (Os.reshape(f, k * k).T @ Od.reshape(f, k * k)).reshape(k, k, k, k)
    K = np.ascontiguousarray(K.transpose(0, 2, 1, 3)).reshape(k * k, k * k)
    return K + K.T


def _fit_oriented(BB, rhs, lap, Os, Od, cross, w_orient, orient_sign):
    """The ``k^2 x k^2`` normal equations of :func:`fit_fmap` with the orientation term."""
    k, f = BB.shape[0], Os.shape[0]
    wo = w_orient / max(float(np.sum(Os * Os)), 1e-300)
    # Built in place on the 4-index view H4[i, j, l, m] (no np.kron temporaries).
    H = (-wo * float(orient_sign)) * cross
    Od_cols = Od.transpose(1, 0, 2).reshape(k, f * k)  # row j: Od_f[j, m] over (f, m)
    Os_rows = Os.reshape(f * k, k)  # column i: Os_f[m, i] over (f, m)
    right = BB + wo * (Od_cols @ Od_cols.T)  # acts on the column index of P
    left = wo * (Os_rows.T @ Os_rows)  # acts on the row index of P
    H4 = H.reshape(k, k, k, k)
    for i in range(k):
        H4[i, :, i, :] += right
        H4[:, i, :, i] += left
    H[np.diag_indices_from(H)] += lap.ravel()
    cf = scipy.linalg.cho_factor(H, check_finite=False)
    return scipy.linalg.cho_solve(cf, rhs.ravel(), check_finite=False).reshape(k, k)


def _polar(M: np.ndarray) -> np.ndarray:
    """Nearest orthogonal matrix (Frobenius): ``U V^T`` of the SVD."""
    U, _, Vt = np.linalg.svd(M)
    return U @ Vt


def orthogonal_refine(
    P: np.ndarray,
    desc_src: np.ndarray,
    desc_dst: np.ndarray,
    evals_src: np.ndarray,
    evals_dst: np.ndarray,
    *,
    ops_src: np.ndarray | None = None,
    ops_dst: np.ndarray | None = None,
    w_lap: float = 100.0,
    w_orient: float = 300.0,
    orient_sign: float = 1.0,
    n_iter: int = 20,
) -> np.ndarray:
    """Minimize the :func:`fit_fmap` energy over orthogonal maps (near-isometries).

    Orthogonality (area preservation) is the constraint the linear fit lacks: it stops the
    orientation term from shrinking the map.  On orthogonal P the descriptor and orientation
    terms are ``const - 2 tr(P^T G(P))`` for a gradient G linear in P, so a
    majorize-minimize (generalized power) iteration ``P <- polar(G(P) + c P)`` (c = the
    spectral norm of G, which makes each step an ascent step) decreases the energy
    monotonically.  Starts from ``polar(P)``; each iteration costs one ``k^2 x k^2``
    matrix-vector product (the orientation term in Kronecker form) and one ``k x k`` SVD.

    Parameters
    ----------
    P : ndarray, shape (>= k, >= k)
        Initial map (its leading ``k x k`` block, k = ``desc_src.shape[0]``).
    desc_src, desc_dst, evals_src, evals_dst, ops_src, ops_dst, w_lap, orient_sign
        As in :func:`fit_fmap`.
    w_orient : float
        Relative weight of the orientation term (no shrinkage here, so it can be larger).
    n_iter : int

    Returns
    -------
    ndarray, shape (k, k)
        Orthogonal.
    """
    A = np.asarray(desc_src, dtype=np.float64)
    B = np.asarray(desc_dst, dtype=np.float64)
    k = A.shape[0]
    nA = max(float(np.sum(A * A)), 1e-300)
    lin = 2.0 * (A @ B.T) / nA
    lap2 = 2.0 * w_lap * laplacian_mask(evals_src[:k], evals_dst[:k])
    cross = None
    if w_orient > 0 and ops_src is not None and ops_dst is not None:
        Os = np.asarray(ops_src, dtype=np.float64)[:, :k, :k]
        Od = np.asarray(ops_dst, dtype=np.float64)[:, :k, :k]
        cross = _orientation_cross(Os, Od)
        w_orient = w_orient / max(float(np.sum(Os * Os)), 1e-300)
    return _orthogonal_iterations(P, lin, lap2, cross, w_orient * orient_sign, n_iter)


def _orthogonal_iterations(P, lin, lap2, cross, w_cross, n_iter):
    """Generalized power iterations of :func:`orthogonal_refine` (``cross`` may be None)."""
    k = lin.shape[0]
    P = _polar(np.asarray(P, dtype=np.float64)[:k, :k])
    v = np.ones(k) / np.sqrt(k)
    for _ in range(n_iter):
        # Gradient of the maximized -energy/2: A B^T - mask * P + sum_f (Os P Od^T + Os^T P Od),
        # the last sum being (K + K^T) vec(P).
        G = lin - lap2 * P
        if cross is not None:
            G += (2.0 * w_cross) * (cross @ P.ravel()).reshape(k, k)
        # Shift by the spectral norm of G, estimated by two power steps warm-started from
        # the previous iteration (G changes little), instead of a second SVD.
        GtG = G.T @ G
        for _ in range(2):
            v = GtG @ v
            v /= max(float(np.linalg.norm(v)), 1e-300)
        shift = 1.05 * float(np.sqrt(max(v @ GtG @ v, 0.0)))
        P = _polar(G + shift * P)
    return P


def orientation_score(
    P: np.ndarray, ops_src: np.ndarray, ops_dst: np.ndarray, *, k: int | None = None
) -> float:
    """Relative orientation residual of a pull-back map (0 preserving, ~2 reversing).

    ``sum_f |P O_dst_f - O_src_f P|^2 / sum_f (|P O_dst_f|^2 + |O_src_f P|^2)`` on the
    leading ``k x k`` block.  For an orientation-preserving map the two products agree
    (0); for a reversing one they are opposite (2); a map that mixes both, or unrelated
    descriptors, gives about 1.  On SHREC'07 pairs it separates the ground-truth-like map
    from its mirror image in 97-100 % of the pairs, and it is the best landmark-free
    predictor of a map's accuracy we found (correlation -0.8 with the fraction of correct
    points).

    Parameters
    ----------
    P : ndarray, shape (>= k, >= k)
    ops_src, ops_dst : ndarray, shape (n_ops, >= k, >= k)
    k : int, optional
        Block size (default: the operators' size, capped by P).

    Returns
    -------
    float
    """
    kk = min(P.shape[0], P.shape[1], ops_src.shape[1]) if k is None else int(k)
    Pk = np.ascontiguousarray(P[:kk, :kk])
    a = np.matmul(Pk, ops_dst[:, :kk, :kk])  # (n_ops, kk, kk)
    b = np.matmul(ops_src[:, :kk, :kk], Pk)
    den = float(np.sum(a * a) + np.sum(b * b))
    return float(np.sum((a - b) ** 2) / den) if den > 0 else 1.0


# --------------------------------------------------------------------------------------
# Pair matching
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PairMatch:
    """One candidate map ``src -> dst``.

    Attributes
    ----------
    src_id, dst_id : str
    fmap : ndarray, shape (k, k)
        Pull-back functional map ``X_{dst -> src}`` (target coefficients -> source
        coefficients) of the point map; see the module docstring.
    sub_map : ndarray of int64, shape (n_sub_src,)
        Image of every source refinement point, as an index into ``dst.sub``.
    orientation : float
        :func:`orientation_score` of the map (lower = more orientation-preserving);
        NaN without orientation operators.
    symmetric : bool
        True for the symmetric alternative of the primary candidate.
    k_init : int
        Basis size of the fit this candidate started from.
    feature_weight : float
        Weight of the pointwise descriptors in the refinement; :func:`map_vertices` uses
        the same by default.
    """

    src_id: str
    dst_id: str
    fmap: np.ndarray
    sub_map: np.ndarray
    orientation: float
    symmetric: bool = False
    k_init: int = 0
    feature_weight: float = 0.0


def _solve(
    src: SpectralShape,
    dst: SpectralShape,
    *,
    k_init: int = 20,
    k_final: int = 50,
    step: int = 10,
    orientation: bool = True,
    orient_sign: float = 1.0,
    w_lap: float = 100.0,
    w_orient: float = 100.0,
    w_orient_refine: float = 300.0,
    n_orthogonal: int = 10,
    feature_weight: float = 2.0,
    refine: str | None = "zoomout",
) -> tuple[np.ndarray, np.ndarray]:
    """Fit, orthogonal refinement and ZoomOut for one start: ``(P, sub_map)``."""
    k0 = min(int(k_init), src.k_fit, dst.k_fit)
    k1 = min(int(k_final), src.k_max, dst.k_max)
    use_orient = orientation and src.ops is not None and dst.ops is not None
    A, B = src.desc[:k0], dst.desc[:k0]
    nA = max(float(np.sum(A * A)), 1e-300)
    rhs = (A @ B.T) / nA
    lap = w_lap * laplacian_mask(src.evals[:k0], dst.evals[:k0])
    cross, w_cross = None, 0.0
    if use_orient and w_orient > 0:
        # The Kronecker cross term is shared by the fit and the orthogonal iterations.
        Os, Od = src.ops[:, :k0, :k0], dst.ops[:, :k0, :k0]
        cross = _orientation_cross(Os, Od)
        P = _fit_oriented((B @ B.T) / nA, rhs, lap, Os, Od, cross, w_orient, orient_sign)
        w_cross = orient_sign * w_orient_refine / max(float(np.sum(Os * Os)), 1e-300)
    else:
        P = fit_fmap(A, B, src.evals, dst.evals, w_lap=w_lap)
    if n_orthogonal > 0:
        P = _orthogonal_iterations(
            P, 2.0 * rhs, 2.0 * lap, cross if w_orient_refine > 0 else None, w_cross,
            n_orthogonal,
        )
    Es, Ed = src.sub_evecs, dst.sub_evecs
    if refine == "zoomout" and k1 > k0:
        feats = {}
        if feature_weight > 0:
            feats = {
                "features_src": feature_weight * dst.sub_feat,
                "features_tgt": feature_weight * src.sub_feat,
            }
        # ZoomOut's "source" is our target: it refines the pull-back P (dst -> src).
        return zoomout(P, Ed, Es, k_end=k1, step=step, weights_tgt=src.sub_weights, **feats)
    return P, nearest_rows(Es[:, :k0] @ P, Ed[:, :k0])


def match_pair(
    src: SpectralShape,
    dst: SpectralShape,
    *,
    k_init: int | Sequence[int] = 20,
    k_final: int = 50,
    step: int = 10,
    orientation: bool = True,
    w_lap: float = 100.0,
    w_orient: float = 100.0,
    w_orient_refine: float = 300.0,
    n_orthogonal: int = 10,
    feature_weight: float = 2.0,
    refine: str | None = "zoomout",
    n_candidates: int = 1,
) -> list[PairMatch]:
    """Candidate maps ``src -> dst``, best first.

    Parameters
    ----------
    src, dst : SpectralShape
    k_init : int or sequence of int
        Basis size of the descriptor fit (at most ``k_fit`` of both shapes).  Several
        sizes run several starts; the one with the best orientation score is kept.
    k_final : int
        Basis size after ZoomOut (at most ``k_max``).
    step : int
        ZoomOut step (basis functions added per iteration).
    orientation : bool
        Use the orientation-preserving term in the fit and the orientation score to rank
        candidates (needs operators on both shapes; silently off otherwise).
    w_lap, w_orient : float
        Relative weights of :func:`fit_fmap`.
    w_orient_refine : float
        Orientation weight of :func:`orthogonal_refine`.
    n_orthogonal : int
        Iterations of :func:`orthogonal_refine` (0: use the linear fit as it is).
    feature_weight : float
        Weight of the pointwise descriptors in the ZoomOut nearest-neighbour searches
        (0: plain ZoomOut).
    refine : {"zoomout", None}
        None returns the fitted ``k_init`` map without ZoomOut.
    n_candidates : int
        1: the map.  2: also its symmetric alternative (the map composed with the
        target's self-symmetry, refined again at ``k_final``); ranked by orientation
        score when orientation is available, else the primary first.

    Returns
    -------
    list of PairMatch
        ``n_candidates`` candidates (fewer when the target has no self-symmetry).
    """
    if refine not in ("zoomout", None):
        raise ValueError(f"refine must be 'zoomout' or None, got {refine!r}")
    opts = {
        "k_final": k_final, "step": step, "orientation": orientation, "w_lap": w_lap,
        "w_orient": w_orient, "w_orient_refine": w_orient_refine,
        "n_orthogonal": n_orthogonal, "feature_weight": feature_weight, "refine": refine,
    }
    have_ops = src.ops is not None and dst.ops is not None
    fw = feature_weight if refine == "zoomout" else 0.0
    starts = [int(k_init)] if np.isscalar(k_init) else [int(k) for k in k_init]
    found = []
    for k0 in starts:
        P, sub_map = _solve(src, dst, k_init=k0, **opts)
        found.append(
            _candidate(src, dst, P, sub_map, have_ops, symmetric=False, k_init=k0,
                       feature_weight=fw)
        )
    if orientation and have_ops:
        found.sort(key=lambda m: m.orientation)
    best = found[0]
    out = [best]
    if n_candidates > 1 and dst.symmetry is not None:
        # Pull-backs compose: src <- dst <- dst (the reflection), so P_sym = P @ S_dst.
        kk = best.fmap.shape[0]
        P_alt = best.fmap @ dst.symmetry_fmap[:kk, :kk]
        sym_map = dst.symmetry[best.sub_map]
        if refine == "zoomout":
            P_alt, sym_map = zoomout(
                P_alt, dst.sub_evecs, src.sub_evecs, k_end=kk, k_start=kk,
                weights_tgt=src.sub_weights,
            )
        out.append(
            _candidate(src, dst, P_alt, sym_map, have_ops, symmetric=True, k_init=best.k_init,
                       feature_weight=fw)
        )
        if orientation and have_ops:
            out.sort(key=lambda m: m.orientation)
    return out[: max(1, n_candidates)]


def _candidate(src, dst, P, sub_map, have_ops, *, symmetric, k_init, feature_weight):
    score = orientation_score(P, src.ops, dst.ops) if have_ops else float("nan")
    return PairMatch(
        src.shape_id, dst.shape_id, P, sub_map, score, symmetric, k_init, feature_weight
    )


def map_vertices(
    match: PairMatch,
    src: SpectralShape,
    dst: SpectralShape,
    vertices: np.ndarray,
    *,
    n_cells: int = 3,
    feature_weight: float | None = None,
    exact: bool = False,
) -> np.ndarray:
    """Target vertex of source vertices under a match (dense look-up).

    The image of v is the target vertex u minimizing ``|evecs_dst[u] - evecs_src[v] P|^2
    (+ feature_weight^2 |feat_dst[u] - feat_src[v]|^2)``.  By default the search is
    restricted to the Voronoi cells of the ``n_cells`` target refinement points nearest in
    that metric (the embedding is continuous, so the nearest vertex lies in one of them):
    O(n_sub + n_cells * cell size) per query instead of O(n_vertices).

    Parameters
    ----------
    match : PairMatch
    src, dst : SpectralShape
    vertices : array_like of int, shape (m,)
        Source vertex ids.
    n_cells : int
        Cells searched per query.
    feature_weight : float, optional
        Weight of the pointwise descriptors in the look-up (0: spectral only).  Default:
        the weight the match was refined with, so that the dense look-up agrees with the
        refinement's last point map (sharper: +2-3 points of the SHREC'07 curves at 0.05).
    exact : bool
        Search all target vertices instead.

    Returns
    -------
    ndarray of int64, shape (m,)
    """
    v = np.asarray(vertices, dtype=np.int64)
    if feature_weight is None:
        feature_weight = match.feature_weight
    P = match.fmap
    k = P.shape[0]
    q = src.evecs[v, :k].astype(np.float64) @ P
    db_sub = dst.sub_evecs[:, :k]
    qf = feature_weight * src.feat[v].astype(np.float64) if feature_weight > 0 else None
    if exact:
        if qf is None:
            return nearest_rows(q, dst.evecs[:, :k])
        return nearest_rows(np.hstack([q, qf]), np.hstack([dst.evecs[:, :k],
                                                           feature_weight * dst.feat]))
    if qf is not None:
        q_sub = np.hstack([q, qf])
        db_sub = np.hstack([db_sub, feature_weight * dst.sub_feat])
    else:
        q_sub = q
    m = len(v)
    d2 = np.einsum("ij,ij->i", db_sub, db_sub)[None, :] - 2.0 * (q_sub @ db_sub.T)
    nc = min(n_cells, db_sub.shape[0])
    near = np.argpartition(d2, nc - 1, axis=1)[:, :nc].ravel()  # (m * nc,) cells
    start, count = dst.cell_ptr[near], dst.cell_ptr[near + 1] - dst.cell_ptr[near]
    # Ragged gather of the candidate vertices, query after query.
    seg = np.repeat(np.arange(near.size), count)
    pos = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    cand = dst.cell_vertices[start[seg] + pos]
    owner = seg // nc  # query of every candidate; non-decreasing
    # |row - q|^2 - |q|^2 per candidate against its own query, spectral part plus feature
    # part (gathered separately: no copy of the whole target).
    q32 = q.astype(np.float32)
    rows = dst.evecs[cand, :k]
    dist = np.einsum("ij,ij->i", rows, rows - 2.0 * q32[owner])
    if qf is not None:
        frows = np.float32(feature_weight) * dst.feat[cand]
        dist += np.einsum("ij,ij->i", frows, frows - 2.0 * qf.astype(np.float32)[owner])
    # Per-query argmin over the contiguous candidate segments.
    offsets = np.searchsorted(owner, np.arange(m))
    best = np.minimum.reduceat(dist, offsets)
    hit = np.flatnonzero(dist <= best[owner])
    return cand[hit[np.searchsorted(owner[hit], np.arange(m))]]


def sample_correspondences(
    src: SpectralShape,
    dst: SpectralShape,
    samples_src: np.ndarray,
    *,
    matches: list[PairMatch] | None = None,
    **options,
) -> np.ndarray:
    """Target vertex of every source sample, for every candidate map.

    Parameters
    ----------
    src, dst : SpectralShape
    samples_src : array_like of int, shape (m,)
        Source vertex ids (e.g. the 60 farthest-point samples of the network).
    matches : list of PairMatch, optional
        Precomputed :func:`match_pair` output; computed with ``options`` if omitted.
    **options
        Keyword options of :func:`match_pair`.

    Returns
    -------
    ndarray of int64, shape (n_candidates, m)
        Row c: the target vertices under candidate c (best first).
    """
    if matches is None:
        matches = match_pair(src, dst, **options)
    return np.stack([map_vertices(m, src, dst, samples_src) for m in matches])


def round_trip_error(
    forward: PairMatch,
    backward: PairMatch,
    src: SpectralShape,
    dst: SpectralShape,
    vertices: np.ndarray,
) -> np.ndarray:
    """How far source vertices land from themselves after ``src -> dst -> src``.

    A landmark-free reliability signal for individual correspondences: on SHREC'07 the
    points whose round trip (with the two independently computed maps of a pair) ends
    within 0.05 of the start are right (within 0.10) 74-83 % of the time, against 43-64 %
    for all points (fourleg, human).  A network can drop the others (``dst_vertices = -1``
    in :func:`fmapflow.maps.functional.point_correspondences`); both ordered pairs are
    computed anyway.

    Parameters
    ----------
    forward : PairMatch
        ``src -> dst`` (from ``match_pair(src, dst)``).
    backward : PairMatch
        ``dst -> src`` (from ``match_pair(dst, src)``).
    src, dst : SpectralShape
    vertices : array_like of int, shape (m,)
        Source vertex ids.

    Returns
    -------
    ndarray, shape (m,)
        Euclidean distance (unit-area coordinates, i.e. over sqrt(area); a lower bound of
        the geodesic one) between every vertex and its round-trip image.
    """
    if (forward.src_id, forward.dst_id) != (backward.dst_id, backward.src_id):
        raise ValueError(
            f"matches {forward.src_id}->{forward.dst_id} and "
            f"{backward.src_id}->{backward.dst_id} are not the two directions of one pair"
        )
    v = np.asarray(vertices, dtype=np.int64)
    img = map_vertices(forward, src, dst, v)
    back = map_vertices(backward, dst, src, img)
    return np.linalg.norm(src.points[back] - src.points[v], axis=1)
