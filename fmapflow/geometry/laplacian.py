"""Discrete Laplacians: cotangent (manifold meshes) and kNN graph (point sets, polygon soups).

Both return ``(W, mass)``: ``W`` is the symmetric positive semi-definite stiffness matrix
(``W @ 1 == 0``) and ``mass`` the lumped (diagonal) mass, so that the Laplacian eigenpairs solve
the generalized problem ``W phi = lambda * diag(mass) phi`` with ``lambda >= 0``.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["cotan_laplacian", "knn_graph_laplacian", "mean_curvature"]

logger = logging.getLogger("fmapflow.geometry")


def cotan_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent stiffness matrix and lumped barycentric mass of a triangle mesh.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (f, 3)

    Returns
    -------
    W : scipy.sparse.csr_matrix, shape (n, n)
        ``W_ij = -(cot a_ij + cot b_ij) / 2`` for an edge ij with opposite angles a, b;
        ``W_ii = -sum_j W_ij``.  Symmetric positive semi-definite.  Invariant to uniform scaling.
    mass : ndarray, shape (n,)
        Barycentric lumped mass (area / 3 per incident face).

    Notes
    -----
    Faces of (numerically) zero area are skipped: their cotangents are undefined.  Edges in more
    than two faces simply add up their cotangents, which is the usual extension to mildly
    non-manifold meshes.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    n = len(V)
    p0, p1, p2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    # Edge vectors opposite each corner; the cotangent at corner i is dot/|cross| of the
    # two edges leaving it, and |cross| is twice the face area for every corner.
    e0, e1, e2 = p2 - p1, p0 - p2, p1 - p0
    dbl = np.linalg.norm(np.cross(e2, -e1), axis=1)
    ok = dbl > 1e-14 * max(dbl.max(initial=0.0), 1e-300)
    F, e0, e1, e2, dbl = F[ok], e0[ok], e1[ok], e2[ok], dbl[ok]
    cot0 = -np.einsum("ij,ij->i", e2, e1) / dbl
    cot1 = -np.einsum("ij,ij->i", e0, e2) / dbl
    cot2 = -np.einsum("ij,ij->i", e1, e0) / dbl
    # The angle at corner k is opposite the edge between the two other corners.
    rows = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    cols = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    w = 0.5 * np.concatenate([cot0, cot1, cot2])
    A = sp.coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    A = A + A.T
    W = sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A
    mass = np.bincount(F.ravel(), weights=np.repeat(dbl / 6.0, 3), minlength=n)
    return W.tocsr(), mass


def _knn(points: np.ndarray, k: int, tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """k nearest other points of every point (self excluded even among duplicates)."""
    n = len(points)
    kk = min(k + 1, n)
    dist, idx = tree.query(points, k=kk)
    not_self = idx != np.arange(n)[:, None]
    order = np.argsort(~not_self, axis=1, kind="stable")[:, : kk - 1]
    return np.take_along_axis(dist, order, 1), np.take_along_axis(idx, order, 1)


def _bridges(points: np.ndarray, labels: np.ndarray) -> list[tuple[int, int]]:
    """Edges joining every component to its nearest other component (one Boruvka round)."""
    edges = []
    for c in np.unique(labels):
        inside = np.flatnonzero(labels == c)
        outside = np.flatnonzero(labels != c)
        d, j = cKDTree(points[outside]).query(points[inside], k=1)
        best = int(np.argmin(d))
        edges.append((int(inside[best]), int(outside[j[best]])))
    return edges


def knn_graph_laplacian(
    points: np.ndarray,
    *,
    k: int = 12,
    mass: np.ndarray | None = None,
    weights: str = "gaussian",
    connect: bool = True,
) -> tuple[sp.csr_matrix, np.ndarray]:
    """Symmetric kNN graph Laplacian of a point set sampled on a surface.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Distinct points (merge duplicates first: a zero distance has no local scale).
    k : int
        Neighbours per point; the graph is the union of the kNN relations (symmetric).
    mass : ndarray, shape (n,), optional
        Surface area represented by each point (e.g. Monte-Carlo Voronoi areas).  Default:
        ``pi * h_i**2 / k`` with ``h_i`` the distance to the k-th neighbour (the kNN disc
        holds k points).
    weights : {"gaussian", "binary"}
        ``"gaussian"`` (default): ``W_ij = -m_i m_j c_ij exp(-d_ij**2 / (h_i h_j))``, a
        self-tuning Gaussian (local scales ``h_i`` follow the sampling density) in the
        point-cloud Laplace-Beltrami form ``(L f)_i = sum_j m_j g_ij (f_i - f_j)``, with
        ``c_ij = sqrt(c_i c_j)`` and ``c_i`` chosen so that ``L`` applied to ``|x - x_i|**2``
        gives 4 at ``x_i``, its Laplacian on a plane.  Eigenvalues then approximate the
        Laplace-Beltrami spectrum (same units as the cotangent basis, within ~10%), and
        neither the sampling density nor the choice of k changes their scale.
        ``"binary"``: the paper's plain connectivity graph, ``W = D - A`` with 0/1 adjacency;
        its eigenvalues scale with k and the sampling.
    connect : bool
        If the graph has several components, join each to its nearest other component
        (repeatedly) with one edge of typical local weight, so the spectrum has a single zero
        eigenvalue.  With False, disconnected pieces give one zero eigenvalue each.

    Returns
    -------
    W : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric positive semi-definite stiffness.
    mass : ndarray, shape (n,)
    """
    P = np.asarray(points, dtype=np.float64)
    n = len(P)
    if n < 2:
        raise ValueError("need at least 2 points")
    k = min(k, n - 1)
    tree = cKDTree(P)
    dist, idx = _knn(P, k, tree)
    diag = float(np.linalg.norm(np.ptp(P, axis=0)))
    h = np.maximum(dist[:, -1], 1e-12 * diag + 1e-300)
    if mass is None:
        mass = np.pi * h**2 / k
    mass = np.asarray(mass, dtype=np.float64)
    if mass.shape != (n,) or not np.all(mass > 0):
        raise ValueError("mass must be a positive array of one entry per point")

    rows = np.repeat(np.arange(n), k)
    cols = idx.ravel()
    # Union of the two kNN directions, every undirected edge once (i < j).
    lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)
    key = np.unique(lo * n + hi)
    i, j = np.divmod(key, n)
    adj = sp.coo_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    extra_i = np.empty(0, dtype=np.int64)
    extra_j = np.empty(0, dtype=np.int64)
    if connect:
        ncomp, labels = connected_components(adj, directed=False)
        if ncomp > 1:
            logger.debug("kNN graph has %d components: bridging them", ncomp)
        bridges: list[tuple[int, int]] = []
        while ncomp > 1:
            new = _bridges(P, labels)
            bridges += new
            b = np.array(new)
            adj = adj + sp.coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n, n))
            ncomp, labels = connected_components(adj, directed=False)
        if bridges:
            b = np.unique(np.sort(np.array(bridges), axis=1), axis=0)
            extra_i, extra_j = b[:, 0], b[:, 1]
            known = set(key.tolist())
            keep = np.array([a * n + c not in known for a, c in b], dtype=bool)
            extra_i, extra_j = extra_i[keep], extra_j[keep]

    if weights == "binary":
        ii = np.concatenate([i, extra_i])
        jj = np.concatenate([j, extra_j])
        w = np.ones(ii.size)
    elif weights == "gaussian":
        d2 = np.sum((P[i] - P[j]) ** 2, axis=1)
        hh = h[i] * h[j]
        g = np.exp(-d2 / hh)
        # Second moment sum_j m_j g_ij d_ij^2 at every point; ~4/c_i for the calibration.
        moment = np.bincount(i, weights=mass[j] * g * d2, minlength=n) + np.bincount(
            j, weights=mass[i] * g * d2, minlength=n
        )
        c = 4.0 / np.maximum(moment, 1e-300)
        w = mass[i] * mass[j] * np.sqrt(c[i] * c[j]) * g
        # A bridge gets the weight of an edge of the typical local length sqrt(h_i h_j).
        wb = mass[extra_i] * mass[extra_j] * np.sqrt(c[extra_i] * c[extra_j]) * np.exp(-1.0)
        ii = np.concatenate([i, extra_i])
        jj = np.concatenate([j, extra_j])
        w = np.concatenate([w, wb])
    else:
        raise ValueError(f"unknown weights {weights!r}: use 'gaussian' or 'binary'")
    A = sp.coo_matrix((w, (ii, jj)), shape=(n, n)).tocsr()
    A = A + A.T
    W = sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A
    return W.tocsr(), mass


def mean_curvature(
    vertices: np.ndarray, faces: np.ndarray, *, merge_tol: float = 1e-9
) -> np.ndarray:
    """Absolute mean curvature ``|H|`` per vertex, from the cotangent Laplacian of position.

    At an interior vertex ``-M^-1 W x = 2 H n`` (Meyer et al. 2003, with the lumped mass),
    so ``|H|_i = ||(W x)_i|| / (2 m_i)``.  Coincident vertices (the seams of a polygon soup)
    are merged first, so that a crease between two faces of a part counts as curvature, as
    it does on the welded surface; the copies get the value of their merged vertex.  Vertices
    on the boundary of the merged surface (an edge in one face) get 0: the formula measures
    the boundary's bending there, not the surface's.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (f, 3)
    merge_tol : float
        Vertices closer than ``merge_tol`` times the bounding-box diagonal are merged.

    Returns
    -------
    ndarray, shape (n,)
        Non-negative, in inverse units of ``vertices`` (1 / r on a sphere of radius r);
        0 on vertices in no face of nonzero area.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    n = len(V)
    diag = float(np.linalg.norm(np.ptp(V, axis=0))) if n else 0.0
    pairs = cKDTree(V).query_pairs(merge_tol * max(diag, 1e-300), output_type="ndarray")
    if len(pairs):
        g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, group = connected_components(g, directed=False)
    else:
        group = np.arange(n)
    _, first, group = np.unique(group, return_index=True, return_inverse=True)
    Vm, Fm = V[first], group[F]
    Fm = Fm[(Fm[:, 0] != Fm[:, 1]) & (Fm[:, 1] != Fm[:, 2]) & (Fm[:, 0] != Fm[:, 2])]
    W, mass = cotan_laplacian(Vm, Fm)
    hn = np.asarray(W @ Vm)
    h = np.zeros(len(Vm))
    ok = mass > 0
    h[ok] = np.linalg.norm(hn[ok], axis=1) / (2.0 * mass[ok])
    # boundary vertices: endpoints of edges used by exactly one face
    e = np.sort(np.concatenate([Fm[:, [0, 1]], Fm[:, [1, 2]], Fm[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    h[np.unique(uniq[count == 1])] = 0.0
    return h[group]
