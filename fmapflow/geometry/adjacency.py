"""Face adjacency of a triangle mesh or soup, with the dihedral weights of paper eq. (17).

Faces are adjacent when they share an edge, after welding vertices by position (meshes
stored as separate triangles still share edges).  The weight of an adjacent pair is
``-log(theta / pi)``, ``theta`` the angle between the two face normals clipped to
``[theta_min, pi]``: cutting along a sharp edge is cheap, cutting across a flat region
expensive (the dihedral term of Sidi et al. 2011, used by the co-segmentation MRF of
:mod:`fmapflow.apps.coseg`).  A polygon soup whose faces share no edges gets a kNN adjacency
by centroid distance instead, with one constant weight: without a shared edge there is no
dihedral angle.

Pure numpy/scipy on vertex and face arrays.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["face_adjacency", "vertex_components"]


def face_adjacency(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    mode: str = "auto",
    knn: int = 6,
    knn_weight: float = 1.0,
    theta_min_deg: float = 5.0,
    weld_tol: float = 1e-9,
    convex_factor: float = 1.0,
    return_lengths: bool = False,
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Adjacent face pairs and the pairwise weights of (17).

    Parameters
    ----------
    vertices : array (n, 3)
    faces : int array (F, 3)
    mode : {"auto", "edges", "knn"}
        ``"edges"``: faces sharing an edge (after welding vertices within ``weld_tol`` times
        the bounding-box diagonal), weight ``-log(clip(theta, theta_min, pi) / pi)`` with
        theta the angle between the face normals.  ``"knn"``: every face joined to its
        ``knn`` nearest faces by centroid distance, constant weight ``knn_weight`` (no
        dihedral angle exists without a shared edge).  ``"auto"``: ``"edges"`` unless fewer
        than half of the faces have a shared-edge neighbour (a polygon soup), then
        ``"knn"``.
    theta_min_deg : float
        Clip of the normal angle, so that coplanar faces get a finite weight.
    convex_factor : float
        ``eta``: the angle of a *convex* edge is multiplied by ``eta`` before the weight is
        taken (1: the paper's unsigned angle).  Part boundaries follow concave creases (the
        minima rule of Hoffman & Richards 1984); the sides of a box-shaped leg are convex
        and should not attract a cut (the paper's remark on chair legs in section 2).
        Katz & Tal 2003 and Golovinskiy & Funkhouser 2008 use ``eta`` = 0.1-0.2.  An edge
        is convex when the centroid of the neighbour face lies behind the face's plane
        (needs consistently outward-oriented faces; not used by ``fmapflow coseg``).
    return_lengths : bool
        Also return the length of each shared edge (the kNN mode: the mean centroid
        distance of the pair's two faces to each other, per pair).

    Returns
    -------
    edges : int64 array (E, 2), each unordered pair once with ``edges[:, 0] < edges[:, 1]``
    weights : float array (E,), >= 0
    lengths : float array (E,), only with ``return_lengths``
    """
    V = np.asarray(vertices, dtype=float)
    Fc = np.asarray(faces, dtype=np.int64)
    if Fc.ndim != 2 or Fc.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {Fc.shape}")
    if mode not in ("auto", "edges", "knn"):
        raise ValueError(f"mode must be 'auto', 'edges' or 'knn', got {mode!r}")
    if mode in ("auto", "edges"):
        diag = float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 0.0
        Fw = _weld(V, weld_tol * diag)[Fc]
        ij = _edge_sharing_pairs(Fw)
        covered = np.zeros(len(Fc), dtype=bool)
        covered[ij.ravel()] = True
        if mode == "edges" or covered.mean() >= 0.5:
            w = _dihedral_weights(V, Fc, ij, theta_min_deg, convex_factor)
            if not return_lengths:
                return ij.astype(np.int64), w
            return ij.astype(np.int64), w, _shared_edge_lengths(Fw, Fc, V, ij)
    return _knn_adjacency(V, Fc, knn, knn_weight, return_lengths)


def vertex_components(vertices: np.ndarray, faces: np.ndarray, *,
                      weld: float = 0.0) -> np.ndarray:
    """Connected component of every vertex, faces connecting their corners.

    Parameters
    ----------
    vertices : array (n, 3)
    faces : int array (m, 3)
    weld : float
        With ``weld > 0``, two faces whose edges coincide (corners closer than ``weld``)
        are connected too: a file split at seams or per triangle (STL) is one component
        per surface, while separate parts that only touch at a corner stay apart.

    Returns
    -------
    int64 array (n,), read-only
        Components numbered from 0 in the order of their first vertex; a vertex in no
        face is a component of its own.
    """
    V, F = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    n = len(V)
    rows = np.repeat(np.arange(len(F)), 3)
    inc = sp.csr_matrix((np.ones(F.size), (rows, F.ravel())), shape=(len(F), n))
    graph = inc.T @ inc
    if weld > 0 and len(F):
        ij = _edge_sharing_pairs(_weld(V, weld)[F])
        if len(ij):  # join one corner of each face to one of the other
            a, b = F[ij[:, 0], 0], F[ij[:, 1], 0]
            graph = graph + sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    labels = connected_components(graph, directed=False)[1].astype(np.int64)
    labels.flags.writeable = False
    return labels


def _weld(vertices: np.ndarray, tol: float) -> np.ndarray:
    """Representative index of every vertex after merging vertices closer than ``tol``.

    Parameters
    ----------
    vertices : array (n, 3)
    tol : float
        Absolute distance; ``<= 0``: no welding.

    Returns
    -------
    int array (n,)
        Vertices with the same value are one vertex (connected components of the
        "closer than ``tol``" graph).
    """
    V = np.asarray(vertices, dtype=float)
    if tol <= 0 or len(V) == 0:
        return np.arange(len(V))
    pairs = cKDTree(V).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(len(V))
    A = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(V),) * 2)
    return connected_components(A, directed=False)[1]


def _edge_sharing_pairs(Fw: np.ndarray) -> np.ndarray:
    """Unordered pairs of faces that share an edge.

    Parameters
    ----------
    Fw : int array (F, 3)
        Welded corner ids of every face.

    Returns
    -------
    int64 array (E, 2)
        Sorted rows ``i < j``, each pair once.  Around a non-manifold edge every pair of its
        faces is adjacent; degenerate edges (both corners welded into one) join nothing.
    """
    nF = len(Fw)
    e = np.concatenate([Fw[:, [0, 1]], Fw[:, [1, 2]], Fw[:, [2, 0]]])
    e.sort(axis=1)
    fid = np.tile(np.arange(nF), 3)
    good = e[:, 0] != e[:, 1]
    e, fid = e[good], fid[good]
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, fid = e[order], fid[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    # runs of equal edges: every pair of faces in a run (non-manifold edges give all pairs)
    starts = np.flatnonzero(np.concatenate([[True], ~same]))
    counts = np.diff(np.concatenate([starts, [len(e)]]))
    pa, pb = [], []
    for c in np.unique(counts[counts > 1]):
        st = starts[counts == c]
        for x in range(c):
            for y in range(x + 1, c):
                pa.append(fid[st + x])
                pb.append(fid[st + y])
    if not pa:
        return np.zeros((0, 2), dtype=np.int64)
    ij = np.stack([np.concatenate(pa), np.concatenate(pb)], axis=1)
    ij = ij[ij[:, 0] != ij[:, 1]]
    ij.sort(axis=1)
    return np.unique(ij, axis=0)


def _dihedral_weights(
    V: np.ndarray, Fc: np.ndarray, ij: np.ndarray, theta_min_deg: float, convex_factor: float
) -> np.ndarray:
    """Eq. (17) weights ``-log(clip(theta, theta_min, pi) / pi)`` of adjacent face pairs.

    Parameters
    ----------
    V : array (n, 3)
    Fc : int array (F, 3)
    ij : int array (E, 2)
        Adjacent face pairs.
    theta_min_deg, convex_factor : float
        See :func:`face_adjacency`.

    Returns
    -------
    float array (E,), >= 0
    """
    n = np.cross(V[Fc[:, 1]] - V[Fc[:, 0]], V[Fc[:, 2]] - V[Fc[:, 0]])
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(nn > 0, nn, 1.0)
    cos = np.clip(np.sum(n[ij[:, 0]] * n[ij[:, 1]], axis=1), -1.0, 1.0)
    theta = np.arccos(cos)
    if convex_factor != 1.0 and len(ij):
        cent = V[Fc].mean(axis=1)
        convex = np.sum((cent[ij[:, 1]] - cent[ij[:, 0]]) * n[ij[:, 0]], axis=1) < 0
        theta = np.where(convex, convex_factor * theta, theta)
    theta = np.clip(theta, np.deg2rad(theta_min_deg), np.pi)
    return -np.log(theta / np.pi)


def _knn_adjacency(
    V: np.ndarray, Fc: np.ndarray, knn: int, knn_weight: float, return_lengths: bool
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every face joined to its ``knn`` nearest faces by centroid distance (a soup).

    Parameters
    ----------
    V : array (n, 3)
    Fc : int array (F, 3)
    knn : int
    knn_weight : float
        The one weight of every pair.
    return_lengths : bool
        Also return the centroid distance of every pair.

    Returns
    -------
    edges : int64 array (E, 2), rows ``i < j``
    weights : float array (E,)
    lengths : float array (E,), only with ``return_lengths`` and at least 2 faces
    """
    nF = len(Fc)
    cent = V[Fc].mean(axis=1)
    k = min(knn + 1, nF)
    if k < 2:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    _, nb = cKDTree(cent).query(cent, k=k)
    ij = np.stack([np.repeat(np.arange(nF), k - 1), nb[:, 1:].ravel()], axis=1)
    ij = ij[ij[:, 0] != ij[:, 1]]
    ij.sort(axis=1)
    ij = np.unique(ij, axis=0)
    w = np.full(len(ij), float(knn_weight))
    if not return_lengths:
        return ij.astype(np.int64), w
    return ij.astype(np.int64), w, np.linalg.norm(cent[ij[:, 0]] - cent[ij[:, 1]], axis=1)


def _shared_edge_lengths(Fw: np.ndarray, Fc: np.ndarray, V: np.ndarray,
                         ij: np.ndarray) -> np.ndarray:
    """Length of the edge shared by faces ``ij[:, 0]`` and ``ij[:, 1]``.

    Parameters
    ----------
    Fw : int array (F, 3)
        Welded corner ids (which corners the two faces share).
    Fc : int array (F, 3)
        Original corner ids (where the corners are).
    V : array (n, 3)
    ij : int array (E, 2)

    Returns
    -------
    float array (E,)
        0 for a pair with fewer than two shared corners.
    """
    if len(ij) == 0:
        return np.zeros(0)
    A, B = Fw[ij[:, 0]], Fw[ij[:, 1]]
    shared = (A[:, :, None] == B[:, None, :]).any(axis=2)  # (E, 3): corners of A also in B
    out = np.zeros(len(ij))
    two = shared.sum(axis=1) >= 2
    k = np.argsort(~shared[two], axis=1, kind="stable")[:, :2]
    rows = np.flatnonzero(two)
    a = np.take_along_axis(Fc[ij[two, 0]], k, axis=1)  # the two shared corners of face A
    out[rows] = np.linalg.norm(V[a[:, 0]] - V[a[:, 1]], axis=1)
    return out
