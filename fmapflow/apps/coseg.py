"""Co-segmentation from consistent latent basis functions (paper section 5.1, eqs. 14-17).

Pure numpy/scipy on arrays (plus the optional PyMaxflow graph-cut library).  Three steps:

1. **Consistent functional subspaces** (eq. 14).  A group I of latent functions is
   *contained* in shape s if every function of I is present on s (``support[s, l]``, see
   :meth:`fmapflow.network.MapNetwork.support`); ``n(I)`` counts those shapes.  Starting
   from single latent functions, the two groups with the largest

       score(I, J) = n(I u J) / max(n(I), n(J))

   (``n(I u J)``: shapes containing both) are merged until the best score is below 0.9
   (:func:`merge_latent_functions`).  Groups contained in no shape are dropped.  The number
   of groups, i.e. of parts, is decided by the collection: parts that are always present
   together (e.g. seat and back on a set of chairs) end in one group, as the paper says.

2. **Per-shape MRF** (eqs. 15-17).  The subspace of group G on shape i.  With
   ``X_ij = Y_j^+ Y_i`` (see :mod:`fmapflow.conventions`), ``Y_i`` maps F_i to the latent
   space and ``Y_i^+`` maps latent coefficient vectors back to F_i: latent function l *is*
   the function ``Y_i^+ e_l`` (column l of ``Y_i^+``, a K_i vector) on shape i, the function
   every ``X_ji`` sends latent function l's image to.  So ``F_{i,G} = span of the columns
   Y_i^+[:, G]``.  (For rows of Y_i orthogonal, as (8) enforces, column l of ``Y_i^+`` is
   ``y_il / ||y_il||^2``: the same span as the rows ``Y_i[G]``.)  The span's orthonormal
   basis comes from an SVD cut at ``rank_tol`` times the largest singular value of
   ``Y_i^+`` (so that the columns of absent latent functions, near zero, add nothing).
   Coefficient vectors live in a mass-orthonormal basis, so Euclidean norms of coefficients
   are L2 norms of functions.

   Unary (16): ``phi_p(l) = ||f_p - P_l f_p||`` with ``f_p`` the face indicator's
   coefficient vector normalized to unit length and ``P_l`` the orthogonal projector on
   ``F_{i,l}``; only groups contained in shape i are labels of shape i.

   Pairwise (17): Potts ``w_pq [z_p != z_q]`` on adjacent faces with
   ``w_pq = -log(theta_pq / pi)``, ``theta_pq`` the angle between the two face normals
   (0 for coplanar faces, pi/2 across a box edge), clipped to ``[theta_min, pi]`` so that
   coplanar faces cost ``-log(theta_min / pi)`` (default 5 degrees -> 3.58) instead of
   infinity: cutting along sharp edges is cheap, cutting across flat regions expensive
   (the dihedral term of Sidi et al. 2011).  Faces are adjacent when they share an edge
   (vertices welded by position first).  A polygon soup whose faces share no edges gets a
   kNN adjacency instead: each face is joined to its ``knn`` nearest faces by centroid
   distance, all with one constant weight (``knn_weight``): without shared edges there is
   no dihedral angle.  (:func:`face_adjacency`, ``mode="auto"``.)  A global ``smoothness``
   factor multiplies the pairwise term (1 = the paper's unweighted sum).

3. **The MRF solver.**  Alpha-expansion (Boykov, Veksler, Zabih 2001) over the labels, each
   expansion move an exact s-t minimum cut: by PyMaxflow (Boykov-Kolmogorov) when it is
   installed, else by ``scipy.sparse.csgraph.maximum_flow`` on capacities rounded to
   integers (2^30 scale; every move is then checked on the true energy and rejected if it
   does not lower it).  The paper uses TRW-S; for Potts pairwise terms alpha-expansion
   reaches a local minimum no expansion move can improve, within a factor 2 of the global
   minimum (for unaries >= 0, which (16) is), typically at the global minimum;
   ``tests/test_coseg.py`` checks both facts and each move's exactness against brute force.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, maximum_flow
from scipy.spatial import cKDTree

__all__ = [
    "CosegResult",
    "group_presence",
    "merging_score",
    "merge_latent_functions",
    "shape_subspaces",
    "unary_potentials",
    "face_adjacency",
    "potts_energy",
    "alpha_expansion",
    "brute_force_potts",
    "have_pymaxflow",
    "cosegment",
]


# --------------------------------------------------------------------------------------------
# 1. Merging score (14) and greedy grouping
# --------------------------------------------------------------------------------------------


def group_presence(support: np.ndarray, groups: Sequence[Sequence[int]]) -> np.ndarray:
    """``P[s, g]``: shape s contains group g (every latent function of g present on s).

    Parameters
    ----------
    support : bool array (N, L)
    groups : sequence of G index lists

    Returns
    -------
    bool array (N, G)
    """
    support = np.asarray(support, dtype=bool)
    if support.ndim != 2:
        raise ValueError(f"support must be (N, L), got {support.shape}")
    out = np.ones((support.shape[0], len(groups)), dtype=bool)
    for g, idx in enumerate(groups):
        idx = np.asarray(list(idx), dtype=np.int64)
        if idx.size == 0:
            raise ValueError("empty group")
        out[:, g] = support[:, idx].all(axis=1)
    return out


def merging_score(support: np.ndarray, I: Sequence[int], J: Sequence[int]) -> float:
    """Eq. (14): ``n(I u J) / max(n(I), n(J))`` (0 when neither group is on any shape)."""
    P = group_presence(support, [I, J])
    nI, nJ = int(P[:, 0].sum()), int(P[:, 1].sum())
    top = max(nI, nJ)
    return float((P[:, 0] & P[:, 1]).sum()) / top if top else 0.0


def merge_latent_functions(
    support: np.ndarray, *, threshold: float = 0.9
) -> list[list[int]]:
    """Consistent functional subspaces: greedy merging by (14) while the best score >= threshold.

    Parameters
    ----------
    support : bool array (N, L)
        ``support[s, l]``: latent function l is present on shape s.
    threshold : float
        The paper's 0.9.

    Returns
    -------
    list of lists of int
        Groups of latent indices, each sorted, ordered by their smallest index.  Latent
        functions present on no shape are left out.  Ties between equal scores are broken
        towards the pair of groups with the smallest indices (deterministic).
    """
    S = np.asarray(support, dtype=bool)
    if S.ndim != 2:
        raise ValueError(f"support must be (N, L), got {S.shape}")
    groups = [[int(l)] for l in np.flatnonzero(S.any(axis=0))]
    if not groups:
        return []
    P = S[:, [g[0] for g in groups]].astype(np.int64)  # (N, G) presence of every group
    alive = np.ones(len(groups), dtype=bool)
    while alive.sum() > 1:
        n = P.sum(axis=0).astype(float)
        both = (P.T @ P).astype(float)
        den = np.maximum(n[:, None], n[None, :])
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.where(den > 0, both / den, 0.0)
        ok = alive[:, None] & alive[None, :] & np.triu(np.ones_like(score, dtype=bool), 1)
        score = np.where(ok, score, -np.inf)
        a, b = np.unravel_index(int(np.argmax(score)), score.shape)
        if not score[a, b] >= threshold:
            break
        groups[a] = sorted(groups[a] + groups[b])
        P[:, a] = P[:, a] & P[:, b]
        P[:, b] = 0
        alive[b] = False
    out = [groups[g] for g in np.flatnonzero(alive) if P[:, g].any()]
    return sorted(out, key=lambda g: g[0])


# --------------------------------------------------------------------------------------------
# 2. Unary potentials (16)
# --------------------------------------------------------------------------------------------


def shape_subspaces(
    Y_pinv_i: np.ndarray, groups: Sequence[Sequence[int]], *, rank_tol: float = 1e-2
) -> list[np.ndarray]:
    """Orthonormal bases of the subspaces ``F_{i,G} = span Y_i^+[:, G]`` in F_i.

    Parameters
    ----------
    Y_pinv_i : array (K_i, L)
        The pseudo-inverse of shape i's latent map (rows beyond K_i cut off).
    groups : sequence of index lists
    rank_tol : float
        Singular values of ``Y_i^+[:, G]`` below ``rank_tol * sigma_max(Y_i^+)`` are dropped.

    Returns
    -------
    list of arrays (K_i, r_G)
        One orthonormal basis per group (``r_G`` may be 0).
    """
    Yp = np.asarray(Y_pinv_i, dtype=float)
    smax = np.linalg.norm(Yp, 2) if Yp.size else 0.0
    out = []
    for g in groups:
        A = Yp[:, list(g)]
        U, s, _ = np.linalg.svd(A, full_matrices=False)
        out.append(U[:, s > rank_tol * smax] if smax > 0 else U[:, :0])
    return out


def unary_potentials(face_coeffs: np.ndarray, subspaces: Sequence[np.ndarray]) -> np.ndarray:
    """Eq. (16): distance of every normalized face indicator to every subspace.

    Parameters
    ----------
    face_coeffs : array (F, K_i)
        Row p: coefficients of face p's indicator (e.g.
        :func:`fmapflow.geometry.basis.face_integrals`); normalized here to unit length.
    subspaces : sequence of orthonormal bases (K_i, r)

    Returns
    -------
    array (F, len(subspaces)), values in [0, 1]
    """
    f = np.asarray(face_coeffs, dtype=float)
    nrm = np.linalg.norm(f, axis=1, keepdims=True)
    f = f / np.where(nrm > 0, nrm, 1.0)
    U = np.empty((f.shape[0], len(subspaces)))
    for l, Q in enumerate(subspaces):
        if Q.shape[0] != f.shape[1]:
            raise ValueError(f"subspace of dimension {Q.shape[0]} for {f.shape[1]} coefficients")
        U[:, l] = np.linalg.norm(f - (f @ Q) @ Q.T, axis=1)
    return U


# --------------------------------------------------------------------------------------------
# 2b. Face adjacency and pairwise weights (17)
# --------------------------------------------------------------------------------------------


def _weld(vertices: np.ndarray, tol: float) -> np.ndarray:
    """Representative index of every vertex after merging vertices closer than ``tol``."""
    V = np.asarray(vertices, dtype=float)
    if tol <= 0 or len(V) == 0:
        return np.arange(len(V))
    pairs = cKDTree(V).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(len(V))
    from scipy.sparse.csgraph import connected_components

    A = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(V),) * 2)
    return connected_components(A, directed=False)[1]


def face_adjacency(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    mode: str = "auto",
    knn: int = 6,
    knn_weight: float = 1.0,
    theta_min_deg: float = 5.0,
    weld_tol: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray]:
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

    Returns
    -------
    edges : int64 array (E, 2), each unordered pair once with ``edges[:, 0] < edges[:, 1]``
    weights : float array (E,), >= 0
    """
    V = np.asarray(vertices, dtype=float)
    Fc = np.asarray(faces, dtype=np.int64)
    if Fc.ndim != 2 or Fc.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {Fc.shape}")
    if mode not in ("auto", "edges", "knn"):
        raise ValueError(f"mode must be 'auto', 'edges' or 'knn', got {mode!r}")
    nF = len(Fc)
    if mode in ("auto", "edges"):
        diag = float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 0.0
        rep = _weld(V, weld_tol * diag)
        Fw = rep[Fc]
        e = np.concatenate([Fw[:, [0, 1]], Fw[:, [1, 2]], Fw[:, [2, 0]]])
        e.sort(axis=1)
        fid = np.tile(np.arange(nF), 3)
        good = e[:, 0] != e[:, 1]
        e, fid = e[good], fid[good]
        order = np.lexsort((e[:, 1], e[:, 0]))
        e, fid = e[order], fid[order]
        same = np.all(e[1:] == e[:-1], axis=1)
        # all face pairs around each edge (non-manifold edges give every pair)
        starts = np.flatnonzero(np.concatenate([[True], ~same]))
        counts = np.diff(np.concatenate([starts, [len(e)]]))
        pa, pb = [], []
        for c in np.unique(counts[counts > 1]):
            st = starts[counts == c]
            for x in range(c):
                for y in range(x + 1, c):
                    pa.append(fid[st + x])
                    pb.append(fid[st + y])
        if pa:
            ij = np.stack([np.concatenate(pa), np.concatenate(pb)], axis=1)
            ij = ij[ij[:, 0] != ij[:, 1]]
            ij.sort(axis=1)
            ij = np.unique(ij, axis=0)
        else:
            ij = np.zeros((0, 2), dtype=np.int64)
        covered = np.zeros(nF, dtype=bool)
        covered[ij.ravel()] = True
        if mode == "edges" or covered.mean() >= 0.5:
            n = np.cross(V[Fc[:, 1]] - V[Fc[:, 0]], V[Fc[:, 2]] - V[Fc[:, 0]])
            nn = np.linalg.norm(n, axis=1, keepdims=True)
            n = n / np.where(nn > 0, nn, 1.0)
            cos = np.clip(np.sum(n[ij[:, 0]] * n[ij[:, 1]], axis=1), -1.0, 1.0)
            theta = np.clip(np.arccos(cos), np.deg2rad(theta_min_deg), np.pi)
            return ij.astype(np.int64), -np.log(theta / np.pi)
    # kNN adjacency by centroid distance
    cent = V[Fc].mean(axis=1)
    k = min(knn + 1, nF)
    if k < 2:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    _, nb = cKDTree(cent).query(cent, k=k)
    ij = np.stack([np.repeat(np.arange(nF), k - 1), nb[:, 1:].ravel()], axis=1)
    ij = ij[ij[:, 0] != ij[:, 1]]
    ij.sort(axis=1)
    ij = np.unique(ij, axis=0)
    return ij.astype(np.int64), np.full(len(ij), float(knn_weight))


# --------------------------------------------------------------------------------------------
# 3. Potts MRF: energy, alpha-expansion, brute force
# --------------------------------------------------------------------------------------------


def potts_energy(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, labels) -> float:
    """``sum_p unary[p, z_p] + sum_(p,q) w_pq [z_p != z_q]`` (eq. 15 with the Potts term 17)."""
    z = np.asarray(labels, dtype=np.int64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    u = float(np.asarray(unary)[np.arange(len(z)), z].sum())
    return u + float(np.sum(np.asarray(weights, dtype=float)[z[e[:, 0]] != z[e[:, 1]]]))


def have_pymaxflow() -> bool:
    """Whether the PyMaxflow graph-cut library is importable."""
    try:
        import maxflow  # noqa: F401
    except ImportError:
        return False
    return True


def _mincut_pymaxflow(n, cost0, cost1, ei, ej, cap):
    """x in {0,1}^n minimizing sum cost_x + sum cap [x_i = 0, x_j = 1]; True = 1."""
    import maxflow

    g = maxflow.Graph[float](n, len(ei))
    nodes = g.add_nodes(n)
    # t-edges: cut s->p (cost cost1) when p ends on the sink side (x=1)
    g.add_grid_tedges(nodes, cost1, cost0)
    if len(ei):
        g.add_edges(nodes[ei], nodes[ej], cap, np.zeros_like(cap))
    g.maxflow()
    return g.get_grid_segments(nodes).astype(bool)


def _mincut_scipy(n, cost0, cost1, ei, ej, cap):
    """Same cut with scipy's integer max-flow (capacities scaled to < 2^30 in total)."""
    s, t = n, n + 1
    rows = np.concatenate([np.full(n, s), np.arange(n), ei])
    cols = np.concatenate([np.arange(n), np.full(n, t), ej])
    vals = np.concatenate([cost1, cost0, cap]).astype(float)
    total = float(vals.sum())
    scale = (2.0**30) / total if total > 0 else 1.0
    iv = np.rint(vals * scale).astype(np.int64)
    keep = iv > 0
    C = sp.csr_matrix(
        (iv[keep].astype(np.int32), (rows[keep], cols[keep])), shape=(n + 2, n + 2)
    )
    C.sum_duplicates()
    F = maximum_flow(C, s, t, method="dinic").flow
    R = (C - F).tocsr()
    R.data = np.where(R.data > 0, 1, 0).astype(np.int32)
    R.eliminate_zeros()
    reach = breadth_first_order(R, s, directed=True, return_predecessors=False)
    x = np.ones(n + 2, dtype=bool)
    x[reach] = False
    return x[:n]


def _expansion_move(unary, edges, weights, z, alpha, mincut):
    """Optimal alpha-expansion of labelling z: each node keeps z_p or takes alpha.

    Returns the new labelling (exact minimizer over the 2^n expansion moves, up to the
    min-cut backend's arithmetic).
    """
    n = len(z)
    p, q = edges[:, 0], edges[:, 1]
    zp, zq = z[p], z[q]
    w = weights
    # 2x2 table per edge, x=0 keep, x=1 alpha:  A=E00, B=E01, C=E10, D=E11
    A = w * (zp != zq)
    B = w * (zp != alpha)  # p keeps, q alpha
    Cc = w * (zq != alpha)  # p alpha, q keeps
    # E = A + (C-A) x_p + (D-C) x_q + (B+C-A-D)(1-x_p) x_q with D = 0
    cost0 = unary[np.arange(n), z].astype(float).copy()
    cost1 = unary[:, alpha].astype(float).copy()
    np.add.at(cost1, p, Cc - A)
    np.add.at(cost1, q, -Cc)
    lam = B + Cc - A  # >= 0 for the Potts metric
    m = np.minimum(cost0, cost1)
    cost0, cost1 = cost0 - m, cost1 - m
    sel = lam > 0
    x = mincut(n, cost0, cost1, p[sel], q[sel], lam[sel])
    out = z.copy()
    out[x] = alpha
    return out


def alpha_expansion(
    unary: np.ndarray,
    edges: np.ndarray,
    weights: np.ndarray,
    *,
    init: np.ndarray | None = None,
    max_sweeps: int = 20,
    backend: str = "auto",
) -> np.ndarray:
    """Minimize the Potts energy (15)+(17) by alpha-expansion.

    Parameters
    ----------
    unary : array (n, L)
    edges : int array (E, 2)
    weights : array (E,), >= 0
    init : int array (n,), optional
        Start labelling; default the unary minimizer.
    max_sweeps : int
        Sweeps over all labels; stops earlier at a sweep without improvement.
    backend : {"auto", "pymaxflow", "scipy"}
        Min-cut solver of each move (``"auto"``: PyMaxflow if installed).

    Returns
    -------
    int64 array (n,)
        A labelling no single expansion move improves (when it converged within
        ``max_sweeps``), energy within a factor 2 of the minimum for ``unary >= 0``.
    """
    U = np.asarray(unary, dtype=float)
    if U.ndim != 2 or U.shape[1] == 0:
        raise ValueError(f"unary must be (n, L) with L >= 1, got {U.shape}")
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    w = np.asarray(weights, dtype=float).ravel()
    if len(w) != len(e):
        raise ValueError(f"{len(w)} weights for {len(e)} edges")
    if np.any(w < 0) or not np.all(np.isfinite(w)) or not np.all(np.isfinite(U)):
        raise ValueError("weights must be finite and >= 0, unaries finite")
    n, L = U.shape
    if backend == "auto":
        backend = "pymaxflow" if have_pymaxflow() else "scipy"
    mincut = {"pymaxflow": _mincut_pymaxflow, "scipy": _mincut_scipy}.get(backend)
    if mincut is None:
        raise ValueError(f"unknown backend {backend!r}")
    z = np.argmin(U, axis=1) if init is None else np.asarray(init, dtype=np.int64).copy()
    if n == 0 or L == 1:
        return z
    energy = potts_energy(U, e, w, z)
    for _ in range(max_sweeps):
        improved = False
        for alpha in range(L):
            cand = _expansion_move(U, e, w, z, alpha, mincut)
            ce = potts_energy(U, e, w, cand)
            if ce < energy - 1e-12 * max(1.0, abs(energy)):
                z, energy, improved = cand, ce, True
        if not improved:
            break
    return z


def brute_force_potts(unary, edges, weights) -> tuple[np.ndarray, float]:
    """Global minimum of the Potts energy by enumeration (tiny graphs only: L^n labellings)."""
    import itertools

    U = np.asarray(unary, dtype=float)
    n, L = U.shape
    if L**n > 2_000_000:
        raise ValueError(f"{L}^{n} labellings is too many to enumerate")
    best, best_e = None, np.inf
    for z in itertools.product(range(L), repeat=n):
        en = potts_energy(U, edges, weights, z)
        if en < best_e:
            best, best_e = np.array(z, dtype=np.int64), en
    return best, float(best_e)


# --------------------------------------------------------------------------------------------
# Putting it together
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CosegResult:
    """Output of :func:`cosegment`.

    Attributes
    ----------
    labels : list of N int64 arrays (F_s,)
        Face labels; label g means group ``groups[g]``: the same label is the same part on
        every shape.  -1 only on a shape that contains no group (then every face).
    groups : list of lists of int
        The consistent functional subspaces (latent indices), from (14).
    presence : bool array (N, G)
        Group g is a label of shape s.
    energies : float array (N,)
        The MRF energy (15) reached on every shape.
    """

    labels: list
    groups: list
    presence: np.ndarray
    energies: np.ndarray


def cosegment(
    net,
    face_indicator_coeffs: Sequence[np.ndarray],
    adjacency: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    *,
    support: np.ndarray | None = None,
    support_tol: float = 0.1,
    threshold: float = 0.9,
    smoothness: float = 1.0,
    rank_tol: float = 1e-2,
    backend: str = "auto",
    max_sweeps: int = 20,
) -> CosegResult:
    """Consistent co-segmentation of the shapes of a map network (paper section 5.1).

    Parameters
    ----------
    net : MapNetwork (or anything with ``Y`` (N, L, K), ``Y_pinv`` (N, K, L),
        ``basis_sizes`` (N,))
    face_indicator_coeffs : sequence of N arrays (F_s, K_s)
        Row p: coefficients of the indicator of face p on shape s in that shape's basis
        (:func:`fmapflow.geometry.basis.face_integrals`); normalized here.
    adjacency : sequence of N int arrays (E_s, 2)
        Adjacent face pairs (:func:`face_adjacency`).
    weights : sequence of N arrays (E_s,)
        Pairwise weights of (17) (:func:`face_adjacency`).
    support : bool array (N, L), optional
        Latent functions present on each shape; default ``net.support(tol=support_tol)``
        when ``net`` has it, else row norms of Y above ``support_tol`` times the largest.
    threshold : float
        Merging threshold of (14) (paper: 0.9).
    smoothness : float
        Factor on the pairwise term (1: the paper's energy).
    rank_tol : float
        See :func:`shape_subspaces`.
    backend, max_sweeps
        See :func:`alpha_expansion`.

    Returns
    -------
    CosegResult
    """
    Y = np.asarray(net.Y, dtype=float)
    Yp = np.asarray(net.Y_pinv, dtype=float)
    ks = np.asarray(getattr(net, "basis_sizes", np.full(Y.shape[0], Y.shape[2])))
    N = Y.shape[0]
    if not (len(face_indicator_coeffs) == len(adjacency) == len(weights) == N):
        raise ValueError(f"need {N} face-coefficient, adjacency and weight arrays")
    if support is None:
        norms = np.linalg.norm(Y, axis=2)
        top = norms.max(axis=1, keepdims=True)
        support = norms > support_tol * np.where(top > 0, top, np.inf)
    support = np.asarray(support, dtype=bool)
    groups = merge_latent_functions(support, threshold=threshold)
    presence = group_presence(support, groups) if groups else np.zeros((N, 0), dtype=bool)
    labels, energies = [], np.zeros(N)
    for s in range(N):
        Ks = int(ks[s])
        fc = np.asarray(face_indicator_coeffs[s], dtype=float)
        if fc.ndim != 2 or fc.shape[1] != Ks:
            raise ValueError(f"shape {s}: face coefficients must be (F, {Ks}), got {fc.shape}")
        mine = np.flatnonzero(presence[s])
        if mine.size == 0:
            labels.append(np.full(fc.shape[0], -1, dtype=np.int64))
            continue
        subs = shape_subspaces(Yp[s, :Ks], [groups[g] for g in mine], rank_tol=rank_tol)
        U = unary_potentials(fc, subs)
        e = np.asarray(adjacency[s], dtype=np.int64).reshape(-1, 2)
        w = smoothness * np.asarray(weights[s], dtype=float).ravel()
        z = alpha_expansion(U, e, w, backend=backend, max_sweeps=max_sweeps)
        energies[s] = potts_energy(U, e, w, z)
        labels.append(mine[z].astype(np.int64))
    return CosegResult(labels=labels, groups=groups, presence=presence, energies=energies)
