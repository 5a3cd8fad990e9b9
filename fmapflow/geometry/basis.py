"""Reduced functional spaces: Laplacian eigenbases and projections onto them (paper sec. 2.1).

Every shape gets K eigenfunctions of a Laplacian: the cotangent Laplace-Beltrami operator on
manifold meshes, and a kNN graph Laplacian over the vertices plus a uniform surface sample
otherwise (polygon soups, several components).  Functions are encoded by their coefficient
vectors ``a = evecs.T @ (mass * f)``.

Unit-area scaling.  Every shape is scaled to unit total area before its basis is computed:
``mass.sum() == 1``, eigenvalues are those of the shape at unit area (multiply by
``basis.scale**2`` for the original size), and the coefficients of the same function on two
shapes of different sizes are comparable.  ``basis.points`` stay in the original coordinates.

Integrating over faces.  ``basis.face_quadrature`` is a sparse ``(n_faces, n_points)`` matrix
Q with ``integral over face f of g ~= Q[f] @ g`` (unit-area measure) and column sums equal to
``mass``.  For a cotangent basis ``Q[f, v] = area_f / 3`` for the three corners, exact for
piecewise-linear functions; for a kNN basis Q is a stratified Monte-Carlo Voronoi quadrature
(every face gets samples in proportion to its area, at least one; each sample's area goes to
its nearest point), and ``mass`` is built from the same samples.  Either way the coefficients
of the indicator of a face set S are ``face_integrals(basis)[S].sum(0)``, and the whole
surface gives ``(1, 0, ..., 0)`` (the constant eigenfunction is 1 at unit area).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components, reverse_cuthill_mckee
from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, LinearOperator, eigsh, splu
from scipy.spatial import cKDTree

from ..errors import InputError, ShapeError, SolverError
from .laplacian import cotan_laplacian, knn_graph_laplacian
from .mesh import Shape, shape_from_arrays
from .sampling import sample_in_faces, surface_sample

__all__ = [
    "Basis",
    "choose_method",
    "compute_basis",
    "laplacian_eigenpairs",
    "project",
    "reconstruct",
    "evaluate_at_vertices",
    "vertex_functions",
    "face_integrals",
    "face_indicators",
]

logger = logging.getLogger("fmapflow.geometry")

# Below this many points a dense eigensolver is faster and never fails to converge.
DENSE_LIMIT = 400
# choose_method tolerates this fraction of non-manifold edges / vertices on a mesh that is
# otherwise one connected surface: a few pinched edges (common in scanned or remeshed data,
# e.g. 5 edges / 7 vertices on a 5k-vertex camel of the pyFM set) do not hurt the cotangent
# operator, which just sums the cotangents of all incident faces.
NONMANIFOLD_TOLERANCE = 0.01
# Area-uniform samples per node from which the nodes of a point-budget kNN basis are
# farthest-point sampled.
OVERSAMPLE = 3


@dataclass(frozen=True, eq=False)
class Basis:
    """Laplacian eigenbasis of one shape (unit-area scaling, see the module docstring).

    Attributes
    ----------
    evecs : ndarray, shape (n_points, K)
        Eigenfunctions, mass-orthonormal: ``evecs.T @ (mass[:, None] * evecs) == I``.
        Sorted by eigenvalue; the sign of each makes its largest-magnitude entry positive.
    evals : ndarray, shape (K,)
        Eigenvalues at unit area, ascending, ``evals[0] == 0``.
    mass : ndarray, shape (n_points,)
        Lumped masses, summing to 1.
    points : ndarray, shape (n_points, 3)
        Point positions in the shape's original coordinates.  The first ``n_vertices`` are the
        mesh vertices in order (both kinds); kNN bases append surface samples.
    kind : {"cotan", "knn"}
    n_vertices : int
    face_quadrature : scipy.sparse.csr_matrix, shape (n_faces, n_points)
        Face integration weights (see the module docstring).
    interpolation : scipy.sparse.csr_matrix, shape (n_points, n_vertices)
        Linear interpolation of vertex values to all points (identity on the vertices,
        barycentric weights on the samples).
    point_faces : ndarray of int64, shape (n_points,)
        Face each surface sample lies on; -1 for mesh vertices.
    scale : float
        Factor applied to the coordinates for unit area, ``1 / sqrt(original area)``.
    shape_id : str
    """

    evecs: np.ndarray
    evals: np.ndarray
    mass: np.ndarray
    points: np.ndarray
    kind: str
    n_vertices: int
    face_quadrature: sp.csr_matrix = field(repr=False)
    interpolation: sp.csr_matrix = field(repr=False)
    point_faces: np.ndarray = field(repr=False)
    scale: float = 1.0
    shape_id: str = ""

    def __post_init__(self) -> None:
        for name in ("evecs", "evals", "mass", "points", "point_faces"):
            a = np.ascontiguousarray(getattr(self, name)).view()
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __repr__(self) -> str:
        return (
            f"Basis(shape_id={self.shape_id!r}, kind={self.kind!r}, K={self.K}, "
            f"n_points={self.n_points}, n_vertices={self.n_vertices})"
        )

    @property
    def K(self) -> int:
        """Number of basis functions."""
        return int(self.evecs.shape[1])

    @property
    def n_points(self) -> int:
        return int(self.evecs.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.face_quadrature.shape[0])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (for storage); :meth:`from_arrays` inverts it."""
        q, p = self.face_quadrature.tocsr(), self.interpolation.tocsr()
        return {
            "evecs": np.asarray(self.evecs),
            "evals": np.asarray(self.evals),
            "mass": np.asarray(self.mass),
            "points": np.asarray(self.points),
            "point_faces": np.asarray(self.point_faces),
            "quad_data": q.data,
            "quad_indices": q.indices.astype(np.int64),
            "quad_indptr": q.indptr.astype(np.int64),
            "interp_data": p.data,
            "interp_indices": p.indices.astype(np.int64),
            "interp_indptr": p.indptr.astype(np.int64),
            "n_faces": np.array(q.shape[0]),
            "n_vertices": np.array(self.n_vertices),
            "scale": np.array(self.scale),
            "kind": np.array(self.kind),
            "shape_id": np.array(self.shape_id),
        }

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> Basis:
        """Rebuild a basis from :meth:`to_arrays` output."""
        n_points, nv = len(d["mass"]), int(d["n_vertices"])
        q = sp.csr_matrix(
            (d["quad_data"], d["quad_indices"], d["quad_indptr"]),
            shape=(int(d["n_faces"]), n_points),
        )
        p = sp.csr_matrix(
            (d["interp_data"], d["interp_indices"], d["interp_indptr"]), shape=(n_points, nv)
        )
        return cls(
            evecs=np.asarray(d["evecs"]),
            evals=np.asarray(d["evals"]),
            mass=np.asarray(d["mass"]),
            points=np.asarray(d["points"]),
            kind=str(d["kind"]),
            n_vertices=nv,
            face_quadrature=q,
            interpolation=p,
            point_faces=np.asarray(d["point_faces"]),
            scale=float(d["scale"]),
            shape_id=str(d["shape_id"]),
        )


def choose_method(shape: Shape) -> str:
    """The basis kind ``method="auto"`` uses for a shape.

    ``"cotan"`` if the mesh is one connected surface (``n_components == 1``) whose non-manifold
    edges and vertices are at most 1% of all edges and vertices (a handful of pinched edges,
    as in scanned or remeshed data, is harmless to the cotangent operator); ``"knn"``
    otherwise: polygon soups, assemblies of separate parts, and meshes with many non-manifold
    junctions.  A strictly manifold single-component mesh always gets ``"cotan"``.
    """
    if shape.n_components != 1:
        return "knn"
    if shape.n_nonmanifold_edges > NONMANIFOLD_TOLERANCE * shape.n_edges:
        return "knn"
    if shape.n_nonmanifold_vertices > NONMANIFOLD_TOLERANCE * shape.n_vertices:
        return "knn"
    return "cotan"


def laplacian_eigenpairs(
    W: sp.spmatrix,
    mass: np.ndarray,
    k: int,
    *,
    seed: int = 0,
    tol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenpairs of ``W phi = lambda diag(mass) phi``.

    Parameters
    ----------
    W : sparse matrix, shape (n, n)
        Symmetric positive semi-definite stiffness.
    mass : ndarray, shape (n,)
        Positive lumped masses.
    k : int
        Number of eigenpairs; reduced to n if larger.
    seed : int
        Seeds ARPACK's start vector, so the result (including the basis chosen inside
        repeated eigenvalues) is reproducible.
    tol : float
        ARPACK relative tolerance (0 = machine precision).  The default 1e-10 saves a
        restart (78 instead of 94 shift-invert solves for k = 30 on a 4000-point chair)
        and moved no eigenvalue by more than 1e-14 of the largest there.

    Returns
    -------
    evals : ndarray, shape (k,)
        Ascending, clipped at 0 (negative values are round-off of a PSD problem).
    evecs : ndarray, shape (n, k)
        Mass-orthonormal; the largest-magnitude entry of each column is positive.

    Notes
    -----
    With a diagonal mass the problem is the standard one for ``M^-1/2 W M^-1/2``, solved by
    shift-invert Lanczos (``eigsh``, ``which="LM"``) around a slightly negative shift, so the
    shifted matrix is positive definite even with several zero eigenvalues (disconnected
    shapes); the shifted matrix is factorized once with SuperLU in symmetric mode.
    """
    n = W.shape[0]
    m = np.asarray(mass, dtype=np.float64)
    k = min(int(k), n)
    s = 1.0 / np.sqrt(m)
    A = (sp.diags(s) @ sp.csr_matrix(W) @ sp.diags(s)).tocsc()
    A = 0.5 * (A + A.T)
    if n <= DENSE_LIMIT or k >= n - 1:
        vals, psi = scipy.linalg.eigh(A.toarray(), subset_by_index=[0, k - 1])
    else:
        # Shift: tiny next to the first nonzero eigenvalue of any reasonable unit-area shape,
        # large enough to keep the factorization well conditioned.
        sigma = -1e-6 * float(A.diagonal().mean())
        # Work in a bandwidth-reduced (RCM) order: SuperLU's minimum degree ordering is
        # sensitive to the input order (4x slower solves on subdivision-ordered icospheres).
        perm = reverse_cuthill_mckee(A.tocsr(), symmetric_mode=True)
        Ap = A[perm][:, perm].tocsc()
        try:
            lu = splu(
                (Ap - sigma * sp.identity(n, format="csc")).tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            op = LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
            v0 = np.random.default_rng(seed).standard_normal(n)
            vals, psi_p = eigsh(Ap, k=k, sigma=sigma, which="LM", OPinv=op, v0=v0, tol=tol)
            psi = np.empty_like(psi_p)
            psi[perm] = psi_p
        except (ArpackNoConvergence, ArpackError, RuntimeError) as exc:
            raise SolverError(f"Laplacian eigensolver failed ({exc})") from exc
    order = np.argsort(vals, kind="stable")
    vals, psi = vals[order], psi[:, order]
    gram = psi.T @ psi
    if not np.allclose(gram, np.eye(k), atol=1e-10):
        # Re-orthonormalize (only ever needed inside clusters of near-equal eigenvalues).
        psi = scipy.linalg.solve_triangular(np.linalg.cholesky(gram), psi.T, lower=True).T
    evecs = s[:, None] * psi
    big = np.argmax(np.abs(evecs), axis=0)
    evecs *= np.where(evecs[big, np.arange(k)] < 0, -1.0, 1.0)
    return np.maximum(vals, 0.0), evecs


def _merge_duplicates(points: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of distinct points (first of each group) and the group of every point."""
    pairs = cKDTree(points).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(len(points)), np.arange(len(points))
    n = len(points)
    g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    _, first, group = np.unique(labels, return_index=True, return_inverse=True)
    # np.unique orders groups by label; relabel so groups follow their first point's order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order], rank[group]


def _cotan_basis(shape: Shape, k: int, seed: int) -> Basis:
    V, F = shape.vertices, shape.faces
    scale = 1.0 / np.sqrt(shape.area)
    W, mass = cotan_laplacian(V, F)  # W is scale-invariant, mass scales with area
    mass = mass * scale**2
    if not np.all(mass > 0):
        raise ShapeError(shape.path, "a vertex is in no face of nonzero area")
    evals, evecs = laplacian_eigenpairs(W, mass, k, seed=seed)
    nf, nv = shape.n_faces, shape.n_vertices
    a3 = np.repeat(shape.face_areas * scale**2 / 3.0, 3)
    quad = sp.csr_matrix((a3, (np.repeat(np.arange(nf), 3), F.ravel())), shape=(nf, nv))
    return Basis(
        evecs=evecs,
        evals=evals,
        mass=mass,
        points=V,
        kind="cotan",
        n_vertices=nv,
        face_quadrature=quad,
        interpolation=sp.identity(nv, format="csr"),
        point_faces=np.full(nv, -1, dtype=np.int64),
        scale=float(scale),
        shape_id=shape.id,
    )


def _knn_basis(
    shape: Shape, k: int, knn: int, n_samples: int | None, seed: int, mass_samples: int,
    max_points: int | None = None,
) -> Basis:
    rng = np.random.default_rng(seed)
    V, F = shape.vertices, shape.faces
    nv, nf = shape.n_vertices, shape.n_faces
    scale = 1.0 / np.sqrt(shape.area)
    if n_samples is None:
        n_samples = max(1000, 4000 - nv)
    if max_points is not None and nv + n_samples > max_points:
        return _budget_basis(shape, k, knn, max_points, rng, seed, mass_samples)
    pts, fids, bary = surface_sample(shape, n_samples, seed=rng)
    points = np.vstack([V, pts])
    point_faces = np.concatenate([np.full(nv, -1, dtype=np.int64), fids])
    n_points = len(points)

    # Coincident points (split vertices of a soup) have no local scale: build the graph on
    # distinct points and give the copies equal rows and an equal share of the mass.
    scaled = points * scale
    first, group = _merge_duplicates(scaled, 1e-9 * np.linalg.norm(np.ptp(scaled, axis=0)))
    uniq = scaled[first]
    nu = len(uniq)
    copies = np.bincount(group, minlength=nu)

    # Stratified Monte-Carlo Voronoi areas: samples in every face in proportion to its area
    # (at least one), each sample's area credited to its nearest point.
    areas = shape.face_areas * scale**2
    total = min(mass_samples * nu, 2_000_000)
    per_face = np.maximum(1, np.round(total * areas).astype(np.int64))
    sample_face = np.repeat(np.arange(nf), per_face)
    mc, _ = sample_in_faces(V * scale, F, sample_face, rng)
    _, owner = cKDTree(uniq).query(mc, k=1)
    quad_u = sp.csr_matrix(((areas / per_face)[sample_face], (sample_face, owner)), shape=(nf, nu))
    mass_u = np.asarray(quad_u.sum(axis=0)).ravel()
    # Points whose cell caught no sample get a small mass, credited to a face they lie on,
    # so the mass matrix stays positive definite and Q's column sums stay equal to the mass.
    empty = np.flatnonzero(mass_u <= 0)
    if empty.size:
        home = point_faces.copy()
        home[F.ravel()[::-1]] = np.repeat(np.arange(nf), 3)[::-1]
        floor = 0.01 / nu
        quad_u = quad_u + sp.csr_matrix(
            (np.full(empty.size, floor), (home[first[empty]], empty)), shape=(nf, nu)
        )
        mass_u[empty] = floor
    norm = float(mass_u.sum())
    quad_u, mass_u = quad_u / norm, mass_u / norm

    W, _ = knn_graph_laplacian(uniq, k=knn, mass=mass_u, connect=True)
    evals, evecs_u = laplacian_eigenpairs(W, mass_u, k, seed=seed)

    share = 1.0 / copies[group]
    expand = sp.csr_matrix((share, (group, np.arange(n_points))), shape=(nu, n_points))
    quad = (quad_u @ expand).tocsr()
    mass = mass_u[group] * share
    rows = np.concatenate([np.arange(nv), np.repeat(np.arange(nv, n_points), 3)])
    cols = np.concatenate([np.arange(nv), F[fids].ravel()])
    vals = np.concatenate([np.ones(nv), bary.ravel()])
    interp = sp.csr_matrix((vals, (rows, cols)), shape=(n_points, nv))
    return Basis(
        evecs=evecs_u[group],
        evals=evals,
        mass=mass,
        points=points,
        kind="knn",
        n_vertices=nv,
        face_quadrature=quad,
        interpolation=interp,
        point_faces=point_faces,
        scale=float(scale),
        shape_id=shape.id,
    )


def _budget_basis(
    shape: Shape, k: int, knn: int, n_nodes: int, rng, seed: int, mass_samples: int
) -> Basis:
    """kNN basis on ``n_nodes`` area-uniform surface samples only; the mesh vertices get
    the eigenfunctions by out-of-sample extension and no mass (see :func:`compute_basis`)."""
    V, F = shape.vertices, shape.faces
    nv, nf = shape.n_vertices, shape.n_faces
    scale = 1.0 / np.sqrt(shape.area)
    # Evenly spread nodes (an area-uniform oversample thinned to a minimum distance):
    # i.i.d. samples clump, and a clumped graph has a worse spectrum (unit sphere, 2000
    # nodes: 16% eigenvalue error against 6%).
    over, ofids, obary = surface_sample(shape, OVERSAMPLE * n_nodes, seed=rng)
    _, keep = trimesh.points.remove_close(over, np.sqrt(shape.area / (OVERSAMPLE * n_nodes)))
    pick = np.flatnonzero(keep)[:n_nodes]
    n_nodes = len(pick)
    pts, fids, bary = over[pick], ofids[pick], obary[pick]
    nodes = pts * scale
    tree = cKDTree(nodes)

    areas = shape.face_areas * scale**2
    total = min(mass_samples * n_nodes, 2_000_000)
    per_face = np.maximum(1, np.round(total * areas).astype(np.int64))
    sample_face = np.repeat(np.arange(nf), per_face)
    mc, _ = sample_in_faces(V * scale, F, sample_face, rng)
    _, owner = tree.query(mc, k=1)
    quad_n = sp.csr_matrix(((areas / per_face)[sample_face], (sample_face, owner)),
                           shape=(nf, n_nodes))
    mass_n = np.asarray(quad_n.sum(axis=0)).ravel()
    empty = np.flatnonzero(mass_n <= 0)
    if empty.size:  # a node whose cell caught no sample: small mass on its own face
        floor = 0.01 / n_nodes
        quad_n = quad_n + sp.csr_matrix((np.full(empty.size, floor), (fids[empty], empty)),
                                        shape=(nf, n_nodes))
        mass_n[empty] = floor
    norm = float(mass_n.sum())
    quad_n, mass_n = quad_n / norm, mass_n / norm

    W, _ = knn_graph_laplacian(nodes, k=knn, mass=mass_n, connect=True)
    evals, evecs_n = laplacian_eigenpairs(W, mass_n, k, seed=seed)

    # Out-of-sample (Nystrom) extension to the vertices with the graph's self-tuning kernel:
    # phi(v) = sum_j g_vj phi_j / sum_j g_vj, the first-order form of (d_v - lambda m_v)
    # phi(v) = sum_j w_vj phi_j, exact for the constant and accurate for the smooth low
    # eigenfunctions that are kept.
    kk = min(knn, n_nodes)
    dist_v, idx_v = tree.query(V * scale, k=kk)
    dist_v, idx_v = dist_v.reshape(nv, kk), idx_v.reshape(nv, kk)
    dist_n, _ = tree.query(nodes, k=min(knn + 1, n_nodes))
    h_n = np.maximum(dist_n[:, -1], 1e-300)
    h_v = np.maximum(dist_v[:, -1], 1e-300)
    g = np.exp(-(dist_v**2) / (h_v[:, None] * h_n[idx_v]))
    g /= g.sum(axis=1, keepdims=True)
    ext = sp.csr_matrix((g.ravel(), (np.repeat(np.arange(nv), kk), idx_v.ravel())),
                        shape=(nv, n_nodes))
    evecs = np.vstack([ext @ evecs_n, evecs_n])

    n_points = nv + n_nodes
    quad = sp.hstack([sp.csr_matrix((nf, nv)), quad_n]).tocsr()
    mass = np.concatenate([np.zeros(nv), mass_n])
    rows = np.concatenate([np.arange(nv), np.repeat(np.arange(nv, n_points), 3)])
    cols = np.concatenate([np.arange(nv), F[fids].ravel()])
    vals = np.concatenate([np.ones(nv), bary.ravel()])
    interp = sp.csr_matrix((vals, (rows, cols)), shape=(n_points, nv))
    return Basis(
        evecs=evecs,
        evals=evals,
        mass=mass,
        points=np.vstack([V, pts]),
        kind="knn",
        n_vertices=nv,
        face_quadrature=quad,
        interpolation=interp,
        point_faces=np.concatenate([np.full(nv, -1, dtype=np.int64), fids]),
        scale=float(scale),
        shape_id=shape.id,
    )


def compute_basis(
    shape: Shape | trimesh.Trimesh,
    *,
    k: int = 30,
    method: str = "auto",
    knn: int = 12,
    n_samples: int | None = None,
    seed: int = 0,
    mass_samples: int = 20,
    max_points: int | None = None,
) -> Basis:
    """The first k Laplacian eigenfunctions of a shape, at unit area.

    Parameters
    ----------
    shape : Shape or trimesh.Trimesh
        A trimesh is first converted with :func:`~fmapflow.geometry.shape_from_arrays`, as
        :func:`~fmapflow.geometry.load_shape` does (id ``"trimesh"``; degenerate faces and
        unreferenced vertices are dropped).
    k : int
        Number of eigenfunctions (the paper's K = 30).  Shapes with fewer points get fewer.
    method : {"auto", "cotan", "knn"}
        ``"auto"`` uses :func:`choose_method`.  ``"cotan"``: cotangent Laplace-Beltrami with
        barycentric mass on the mesh vertices.  ``"knn"``: Gaussian kNN graph Laplacian
        (:func:`~fmapflow.geometry.knn_graph_laplacian`) on the vertices plus ``n_samples``
        uniform surface samples, components bridged, Monte-Carlo Voronoi masses.
    knn : int
        Neighbours of the kNN graph (paper: 12).
    n_samples : int, optional
        Surface samples added for the kNN basis.  Default ``max(1000, 4000 - n_vertices)``:
        about 4k points in all, and at least 1000 spread by area so that large polygon-soup
        triangles (few vertices, much area) are covered.
    seed : int
        Seeds the surface and Monte-Carlo samples and the eigensolver start vector.
    mass_samples : int
        Monte-Carlo samples per point for the kNN masses and face quadrature (capped at 2M
        in all, at least one per face).
    max_points : int, optional
        Point budget of a kNN basis.  When the vertices plus ``n_samples`` exceed it, the
        graph is built on at most ``max_points`` evenly spread surface samples only (an
        area-uniform oversample thinned to a minimum distance with
        :func:`trimesh.points.remove_close`), and the vertices get the eigenfunctions by
        out-of-sample extension with the graph's kernel and zero mass: ``points`` are still
        the vertices followed by the samples, so every vertex-indexed use is unchanged, but
        the cost no longer grows with the mesh resolution.  On a 2562-vertex sphere, 2000
        nodes give eigenvalues nearly as accurate as all vertices and samples (within ~7%);
        cost and map accuracy on generated chairs: benchmarks/README.md ("Basis point
        budget").  None (default): every vertex is a node.

    Returns
    -------
    Basis

    Raises
    ------
    ShapeError
        If the eigen-decomposition fails or the mesh has isolated vertices (cotan), or a
        trimesh fails the checks of :func:`~fmapflow.geometry.shape_from_arrays`.
    InputError
        If ``shape`` is neither a Shape nor a trimesh.Trimesh.
    """
    if isinstance(shape, trimesh.Trimesh):
        shape = shape_from_arrays(
            np.asarray(shape.vertices), np.asarray(shape.faces), shape_id="trimesh"
        )
    elif not isinstance(shape, Shape):
        raise InputError(
            f"compute_basis needs a fmapflow Shape or a trimesh.Trimesh, "
            f"got {type(shape).__module__}.{type(shape).__qualname__}"
        )
    if method == "auto":
        method = choose_method(shape)
    if method not in ("cotan", "knn"):
        raise ValueError(f"unknown method {method!r}: use 'auto', 'cotan' or 'knn'")
    try:
        if method == "cotan":
            basis = _cotan_basis(shape, k, seed)
        else:
            basis = _knn_basis(shape, k, knn, n_samples, seed, mass_samples, max_points)
    except SolverError as exc:
        raise ShapeError(shape.path, f"basis of shape {shape.id}: {exc}") from exc
    if basis.K < k:
        logger.warning("shape %s: only %d basis functions (asked %d)", shape.id, basis.K, k)
    n_zero = int((basis.evals <= 1e-8 * max(basis.evals[-1], 1.0)).sum())
    if n_zero > 1:
        logger.info(
            "shape %s: %d zero eigenvalues (disconnected %s basis)", shape.id, n_zero, basis.kind
        )
    return basis


def _point_values(basis: Basis, f: np.ndarray) -> np.ndarray:
    f = np.asarray(f, dtype=np.float64)
    if f.shape[0] == basis.n_points:
        return f
    if f.shape[0] == basis.n_vertices:
        return basis.interpolation @ f
    raise ValueError(
        f"function has {f.shape[0]} values; basis has {basis.n_points} points "
        f"({basis.n_vertices} vertices)"
    )


def project(basis: Basis, f: np.ndarray) -> np.ndarray:
    """Coefficients of functions in the basis, ``evecs.T @ (mass * f)``.

    Parameters
    ----------
    basis : Basis
    f : ndarray, shape (n_points,) or (n_points, c)
        Values at the basis points; values at the ``n_vertices`` mesh vertices only are
        accepted too and interpolated to the samples of a kNN basis.

    Returns
    -------
    ndarray, shape (K,) or (K, c)
    """
    fp = _point_values(basis, f)
    w = basis.mass if fp.ndim == 1 else basis.mass[:, None]
    return basis.evecs.T @ (w * fp)


def reconstruct(basis: Basis, a: np.ndarray) -> np.ndarray:
    """Function values at all basis points from coefficients.

    Parameters
    ----------
    a : ndarray, shape (K,) or (K, c)

    Returns
    -------
    ndarray, shape (n_points,) or (n_points, c)
    """
    return basis.evecs @ np.asarray(a, dtype=np.float64)


def evaluate_at_vertices(basis: Basis, a: np.ndarray) -> np.ndarray:
    """Function values at the mesh vertices from coefficients.

    Parameters
    ----------
    a : ndarray, shape (K,) or (K, c)

    Returns
    -------
    ndarray, shape (n_vertices,) or (n_vertices, c)
    """
    return basis.evecs[: basis.n_vertices] @ np.asarray(a, dtype=np.float64)


def vertex_functions(basis: Basis, vertex_ids: np.ndarray, *, smoothing: float = 1.0) -> np.ndarray:
    """Coefficients of heat-smoothed point indicators (one column per point).

    The column of point v is the heat kernel ``k_t(v, .)``: ``exp(-t * evals) * evecs[v]``,
    i.e. the projected unit point mass at v diffused for time t.  Time is relative to the
    spectrum, ``t = smoothing / evals[-1]``, so the highest retained frequency is damped by
    ``exp(-smoothing)`` whatever the shape (default: by 1/e, which tames the ringing of a
    truncated delta while keeping it localized); ``smoothing=0`` gives the plain projected
    delta ``evecs[v]``.

    Parameters
    ----------
    basis : Basis
    vertex_ids : array_like of int, shape (m,)
        Point indices (mesh vertex ids are the first ``n_vertices`` points).
    smoothing : float

    Returns
    -------
    ndarray, shape (K, m)
    """
    ids = np.asarray(vertex_ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= basis.n_points):
        raise IndexError(f"point index out of range for {basis.n_points} points")
    t = smoothing / basis.evals[-1] if basis.evals[-1] > 0 else 0.0
    return np.exp(-t * basis.evals)[:, None] * basis.evecs[ids].T


def face_integrals(basis: Basis, shape: Shape | None = None) -> np.ndarray:
    """Integral of every basis function over every face (unit-area measure).

    Parameters
    ----------
    basis : Basis
    shape : Shape, optional
        Only checked for consistency with the basis.

    Returns
    -------
    ndarray, shape (n_faces, K)
        Row f is the coefficient vector of the indicator of face f, so a face set S has
        coefficients ``face_integrals(basis)[S].sum(0)``.  Exact for cotan bases (area_f times
        the mean of the eigenfunction over the three corners), a Monte-Carlo Voronoi
        quadrature for kNN bases.
    """
    if shape is not None and shape.n_faces != basis.n_faces:
        raise ValueError(f"shape {shape.id} has {shape.n_faces} faces, basis {basis.n_faces}")
    return np.asarray(basis.face_quadrature @ basis.evecs)


def face_indicators(
    basis: Basis,
    shape: Shape | None,
    labels: np.ndarray,
    *,
    label_values: np.ndarray | None = None,
) -> np.ndarray:
    """Coefficients of part indicators from per-face labels.

    Parameters
    ----------
    basis : Basis
    shape : Shape or None
        Only checked for consistency.
    labels : array_like, shape (n_faces,)
        Part label of every face (for ``shape.faces``; see ``Shape.map_face_values``).
    label_values : array_like, optional
        Labels of the columns, in order (labels absent from the shape give zero columns).
        Default: ``np.unique(labels)``.

    Returns
    -------
    ndarray, shape (K, n_labels)
    """
    labels = np.asarray(labels)
    if labels.shape != (basis.n_faces,):
        raise ValueError(f"{labels.shape[0]} labels for {basis.n_faces} faces")
    values = np.unique(labels) if label_values is None else np.asarray(label_values)
    fi = face_integrals(basis, shape)
    col = np.searchsorted(np.sort(values), labels)
    sorter = np.argsort(values, kind="stable")
    col = np.minimum(col, len(values) - 1)
    hit = np.sort(values)[col] == labels
    ind = sp.csr_matrix(
        (np.ones(int(hit.sum())), (sorter[col[hit]], np.flatnonzero(hit))),
        shape=(len(values), basis.n_faces),
    )
    return np.asarray((ind @ fi).T)
