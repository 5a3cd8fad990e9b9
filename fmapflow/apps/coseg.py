"""Co-segmentation from consistent latent basis functions (paper section 5.1, eqs. 14-17).

Pure numpy/scipy on arrays (plus the optional PyMaxflow graph-cut library).  Three steps:

1. **Consistent functional subspaces** (eq. 14).  A group I of latent functions is
   *contained* in shape s if every function of I is present on s (``support[s, l]``, see
   :meth:`fmapflow.network.MapNetwork.support`); ``n(I)`` counts those shapes.  Starting
   from single latent functions, the two groups with the largest

       score(I, J) = n(I u J) / max(n(I), n(J))

   (``n(I u J)``: shapes containing both) are merged until the best score is below 0.9
   (:func:`merge_latent_functions`).  Groups contained in no shape are dropped.  The number
   of groups is decided by the collection: parts that are always present together (seat
   and back on a set of chairs) end in one group, as the paper says ("our approach would
   return each shape as a single segment if all input shapes were the same").

1b. **Splitting by spatial coherence** (our addition, ``method="refined"``, the default).
   (14) sees only *which shapes* hold a latent function, never *where* on the shape it
   lives, so it cannot separate parts that always co-exist; on real networks, whose
   supports are noisy, it also leaves many single-function fragments.  The latent space
   does know where: with ``X_ij = Y_j^+ Y_i`` a function f on shape i has the latent
   coordinates ``Y_i f``, and its image on shape j has the same ones.  So the face
   indicators of *all* shapes, low-pass filtered by each shape's heat operator and carried
   to the latent space (:func:`latent_face_embedding`), are clustered jointly by spherical
   k-means (:func:`consistent_parts`): a cluster centre is a latent direction, i.e. a
   consistent function, the same on every shape, concentrated where its faces are.  The
   number of clusters is the one with the best silhouette (Rousseeuw 1987), at most
   ``max_parts``: read off the collection, not fixed.  Spatial clustering separates the
   repeated instances of one part (left and right legs), which (14) and a user count as
   one part; instances are intrinsically alike and congruent, so clusters whose
   heat-kernel-type face signatures (:func:`spectral_signature`) differ by a small effect
   size and which cover equal areas on each shape are merged (:func:`merge_instances`).
   Those statistics are taken on the MRF segmentation with one label per cluster (the
   clusters' faces after (15)-(17), boundaries on sharp edges), not on each face's nearest
   prototype: a nearest-prototype cluster of a rear leg also holds the foot of the back
   post it continues into, which makes it look neither alike nor congruent.
   The unary of part k (16) is then the distance of the face's latent coordinates to the
   nearest prototype of part k (:func:`prototype_unaries`).
   Labels are consistent across shapes by construction: one set of prototypes serves all.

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

   Unary (16) (``method="subspaces"``): ``phi_p(l) = ||f_p - P_l f_p||`` with ``f_p``
   the face indicator's coefficient vector normalized to unit length and ``P_l`` the
   orthogonal projector on ``F_{i,l}``; only groups contained in shape i are labels of
   shape i.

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
   factor multiplies the pairwise term (1 = the paper's unweighted sum).  Given face areas
   and edge lengths, (15) is made resolution-independent: the unary of face p is
   multiplied by ``area_p / mean area`` and the pairwise weight by ``length / mean
   length`` (COSEG meshes put a few huge triangles on a flat seat and thousands of small
   ones on a curved back; an unweighted sum would let the seat be mislabelled for free).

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
    "latent_face_embedding",
    "spherical_kmeans",
    "cosine_silhouette",
    "consistent_parts",
    "prototype_unaries",
    "spectral_signature",
    "merge_instances",
    "merge_exclusive_parts",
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
# 2a. Splitting the consistent subspaces by spatial coherence (our addition to 5.1)
# --------------------------------------------------------------------------------------------


def latent_face_embedding(
    Y_i: np.ndarray,
    face_coeffs: np.ndarray,
    *,
    evals: np.ndarray | None = None,
    heat: float = 8.0,
) -> np.ndarray:
    """Unit latent coordinates of every (heat-smoothed) face indicator of one shape.

    Row p is ``x_p / ||x_p||`` with ``x_p = Y_i exp(-heat Lambda_i / lambda_max) f_p``: the
    face indicator ``f_p`` of (16), low-pass filtered by the heat operator of shape i
    (eigenvalues relative to the largest one, so the filter is scale-free), carried to
    the latent space by ``Y_i``.  Because ``X_ij = Y_j^+ Y_i``, a function of shape i and
    its image on shape j have the same latent coordinates wherever the network is
    consistent: faces of corresponding parts on different shapes get nearby rows, so the
    rows of all shapes can be clustered together (:func:`consistent_parts`).

    Parameters
    ----------
    Y_i : array (L, K)
        The latent map of shape i (padded columns beyond the K_i of ``face_coeffs`` ignored).
    face_coeffs : array (F, K_i)
        Face indicator coefficients (any per-face scale).
    evals : array (K_i,), optional
        Laplacian eigenvalues of shape i's basis; without them no smoothing.
    heat : float
        Diffusion time in units of ``1 / lambda_max`` (0: no smoothing).

    Returns
    -------
    array (F, L), rows of unit length (zero rows stay zero)
    """
    f = np.asarray(face_coeffs, dtype=float)
    K = f.shape[1]
    if evals is not None and heat > 0:
        lam = np.asarray(evals, dtype=float)[:K]
        top = float(lam.max()) if lam.size else 0.0
        if top > 0:
            f = f * np.exp(-heat * np.clip(lam, 0.0, None) / top)
    x = f @ np.asarray(Y_i, dtype=float)[:, :K].T
    nrm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(nrm > 0, nrm, 1.0)


def spherical_kmeans(
    X: np.ndarray, k: int, *, weights: np.ndarray | None = None, seed: int = 0,
    n_init: int = 8, max_iter: int = 100,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted spherical k-means (Dhillon & Modha 2001) with k-means++ seeding.

    Maximizes ``sum_p w_p cos(x_p, mu_{c(p)})`` over unit centres; best of ``n_init`` runs.

    Returns
    -------
    centres : array (k, d), unit rows
    labels : int64 array (n,)
    objective : float, the weighted mean cosine to the assigned centre
    """
    X = np.asarray(X, dtype=float)
    n = len(X)
    if not 1 <= k <= n:
        raise ValueError(f"k = {k} for {n} points")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(n_init):
        C = [X[rng.choice(n, p=w)]]
        for _ in range(1, k):
            d = np.clip(1.0 - np.max(X @ np.array(C).T, axis=1), 0.0, None) * w
            C.append(X[rng.choice(n, p=d / d.sum())] if d.sum() > 0 else X[rng.choice(n)])
        C = np.array(C)
        lab = np.argmax(X @ C.T, axis=1)
        for _ in range(max_iter):
            M = np.zeros_like(C)
            np.add.at(M, lab, w[:, None] * X)
            nm = np.linalg.norm(M, axis=1, keepdims=True)
            C = np.where(nm > 0, M / np.where(nm > 0, nm, 1.0), C)
            new = np.argmax(X @ C.T, axis=1)
            if np.array_equal(new, lab):
                break
            lab = new
        obj = float(np.sum(w * np.sum(X * C[lab], axis=1)))
        if best is None or obj > best[2] + 1e-12:
            best = (C, lab.astype(np.int64), obj)
    return best


def cosine_silhouette(X: np.ndarray, labels: np.ndarray, *, chunk: int = 1024) -> float:
    """Mean silhouette (Rousseeuw 1987) of a clustering under the cosine distance.

    ``s(p) = (b - a) / max(a, b)`` with ``a`` the mean distance of p to its own cluster and
    ``b`` the smallest mean distance to another cluster; singletons count 0.  1: tight,
    separated clusters; below 0.25: no substantial structure (Kaufman & Rousseeuw 1990).
    """
    X = np.asarray(X, dtype=float)
    lab = np.asarray(labels, dtype=np.int64)
    ks, lab = np.unique(lab, return_inverse=True)
    if len(ks) < 2:
        return 0.0
    cnt = np.bincount(lab, minlength=len(ks)).astype(float)
    out = np.zeros(len(X))
    onehot = np.zeros((len(X), len(ks)))
    onehot[np.arange(len(X)), lab] = 1.0
    for a in range(0, len(X), chunk):
        D = 1.0 - X[a:a + chunk] @ X.T  # (c, n)
        S = D @ onehot  # summed distance to each cluster
        own = lab[a:a + chunk]
        r = np.arange(len(own))
        c_own = cnt[own]
        ain = np.where(c_own > 1, S[r, own] / np.maximum(c_own - 1, 1), 0.0)
        mean = S / cnt[None, :]
        mean[r, own] = np.inf
        b = mean.min(axis=1)
        s = np.where(c_own > 1, (b - ain) / np.maximum(np.maximum(ain, b), 1e-300), 0.0)
        out[a:a + chunk] = s
    return float(out.mean())


def consistent_parts(
    embeddings: Sequence[np.ndarray],
    face_areas: Sequence[np.ndarray] | None = None,
    *,
    max_parts: int = 8,
    n_parts: int | None = None,
    samples_per_shape: int = 300,
    max_samples: int = 20000,
    min_silhouette: float = 0.25,
    silhouette_samples: int = 4000,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Consistent part prototypes: clusters of the latent face coordinates of all shapes.

    Faces are drawn per shape with probability proportional to area (every shape gets the
    same number, so each counts equally), their rows of :func:`latent_face_embedding` are
    pooled and clustered by :func:`spherical_kmeans` for ``k = 2 .. max_parts``; the ``k``
    with the largest :func:`cosine_silhouette` wins, or a single part when no ``k`` reaches
    ``min_silhouette``.  The number of parts is thus read off the collection.  Each centre
    ``mu_k`` is a unit latent vector: the part's prototype, the same on every shape, so a
    face labelled k on shape i and one labelled k on shape j lie in the same part.

    Returns
    -------
    centres : array (P, L)
    info : dict
        ``silhouette`` ({k: value}), ``objective`` ({k: mean cosine}), ``n_samples``.
    """
    N = len(embeddings)
    if N == 0:
        raise ValueError("no shapes")
    rng = np.random.default_rng(seed)
    per = max(8, min(int(samples_per_shape), int(max_samples) // N))
    rows = []
    for s, E in enumerate(embeddings):
        E = np.asarray(E, dtype=float)
        if len(E) == 0:
            continue
        a = None if face_areas is None else np.asarray(face_areas[s], dtype=float)
        p = None if a is None or a.sum() <= 0 else a / a.sum()
        rows.append(E[rng.choice(len(E), per, replace=True, p=p)])
    X = np.concatenate(rows)
    X = X[np.linalg.norm(X, axis=1) > 0]
    sil_idx = rng.choice(len(X), min(len(X), int(silhouette_samples)), replace=False)
    info: dict = {"silhouette": {}, "objective": {}, "n_samples": int(len(X))}
    if n_parts is not None:
        C, _, obj = spherical_kmeans(X, int(n_parts), seed=seed)
        info["objective"][int(n_parts)] = obj
        return C, info
    best_s, best_C = -np.inf, None
    for k in range(2, max(2, int(max_parts)) + 1):
        if k > len(X):
            break
        C, _, obj = spherical_kmeans(X, k, seed=seed)
        sil = cosine_silhouette(X[sil_idx], np.argmax(X[sil_idx] @ C.T, axis=1))
        info["silhouette"][k], info["objective"][k] = sil, obj
        if sil > best_s:
            best_s, best_C = sil, C
    if best_C is None or best_s < min_silhouette:
        C, _, obj = spherical_kmeans(X, 1, seed=seed)
        info["objective"][1] = obj
        return C, info
    return best_C, info


def prototype_unaries(embedding: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``phi_p(k) = 1 - cos(x_p, mu_k)``: the (16)-type distance of face p to part k.

    ``1 - cos = ||x_p - mu_k||^2 / 2`` for unit vectors: the squared distance of the face's
    latent coordinates to the part's prototype direction, the quantity the clustering of
    :func:`consistent_parts` minimizes.  Values in [0, 2].
    """
    return 1.0 - np.asarray(embedding, dtype=float) @ np.asarray(centres, dtype=float).T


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
            theta = np.arccos(cos)
            if convex_factor != 1.0 and len(ij):
                cent = V[Fc].mean(axis=1)
                convex = np.sum((cent[ij[:, 1]] - cent[ij[:, 0]]) * n[ij[:, 0]], axis=1) < 0
                theta = np.where(convex, convex_factor * theta, theta)
            theta = np.clip(theta, np.deg2rad(theta_min_deg), np.pi)
            w = -np.log(theta / np.pi)
            if not return_lengths:
                return ij.astype(np.int64), w
            return ij.astype(np.int64), w, _shared_edge_lengths(Fw, Fc, V, ij)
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
    w = np.full(len(ij), float(knn_weight))
    if not return_lengths:
        return ij.astype(np.int64), w
    return ij.astype(np.int64), w, np.linalg.norm(cent[ij[:, 0]] - cent[ij[:, 1]], axis=1)


def _shared_edge_lengths(Fw: np.ndarray, Fc: np.ndarray, V: np.ndarray,
                         ij: np.ndarray) -> np.ndarray:
    """Length of the edge shared by faces ``ij[:, 0]`` and ``ij[:, 1]`` (welded corner ids
    ``Fw``, original corner ids ``Fc``)."""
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


def spectral_signature(
    face_coeffs: np.ndarray, evals: np.ndarray, *, times: Sequence[float] = (1, 4, 16, 64)
) -> np.ndarray:
    """Intrinsic per-face signature: log fraction of the face's spectral energy kept by heat.

    Column t is ``log(sum_k exp(-t lambda_k / lambda_max) c_pk^2 / sum_k c_pk^2)`` for the
    face indicator coefficients ``c_p``: a normalized heat kernel signature (Sun, Ovsjanikov
    & Guibas 2009) of the face, invariant to isometries of the shape, hence equal on the
    mirror-symmetric instances of a part (left and right legs), and to the shape's scale.

    Returns
    -------
    array (F, len(times)), values <= 0
    """
    c = np.asarray(face_coeffs, dtype=float)
    K = c.shape[1]
    lam = np.clip(np.asarray(evals, dtype=float)[:K], 0.0, None)
    top = float(lam.max()) if lam.size else 0.0
    lam = lam / top if top > 0 else lam
    e2 = c**2
    tot = np.maximum(e2.sum(axis=1), 1e-300)
    cols = [np.maximum((e2 * np.exp(-float(t) * lam)).sum(axis=1) / tot, 1e-300)
            for t in times]
    return np.log(np.stack(cols, axis=1))


def merge_instances(
    assignments: Sequence[np.ndarray],
    signatures: Sequence[np.ndarray],
    face_areas: Sequence[np.ndarray] | None,
    n_prototypes: int,
    *,
    max_effect: float = 0.3,
    max_area_ratio: float = 0.25,
) -> tuple[list[list[int]], np.ndarray]:
    """Merge prototypes that are instances of one part (left and right legs).

    Spatial clustering in the latent space separates the repeated instances of a part,
    which sit in different places (the four legs of a chair), although they are the same
    part to a user and to the paper's criterion (14) (they always co-exist).  Instances are
    intrinsically alike: their faces have the same distribution of
    :func:`spectral_signature`.  Clusters are merged by average linkage on the effect size
    (Cohen's d) of the difference of their area-weighted mean signatures,

        d(a, b) = ||m_a - m_b|| / sqrt((s_a^2 + s_b^2) / 2),

    ``s`` the area-weighted root mean square spread of a cluster's signatures about ``m``,
    while the smallest linkage is below ``max_effect`` (default 0.3: between Cohen's
    "small" 0.2 and "medium" 0.5 effects; 0 disables merging).  Instances are also
    congruent, so they cover the same area on each shape: two clusters are merged only if
    the median over the shapes holding both (more than 1 % of the area each) of
    ``|log(area_a / area_b)|`` is below ``max_area_ratio`` (default 0.25: areas within
    about 28 %; average linkage too).  Intrinsic likeness alone would merge the seat and
    the back of a chair made of boards; equal areas alone would merge unrelated parts.

    Parameters
    ----------
    assignments : N int arrays (F_s,)
        Prototype (cluster) of every face; -1 = unassigned, ignored.
    signatures : N arrays (F_s, T)
    face_areas : N arrays (F_s,) or None
    n_prototypes : int

    Returns
    -------
    parts : list of lists of prototype indices (every prototype in exactly one)
    effect : array (P0, P0), the pairwise d
    area_ratio : array (P0, P0), the median absolute log area ratios (inf: never together)
    """
    k = int(n_prototypes)
    T = np.asarray(signatures[0]).shape[1]
    mass, s1, s2 = np.zeros(k), np.zeros((k, T)), np.zeros((k, T))
    per = np.zeros((len(assignments), k))
    for s, z in enumerate(assignments):
        z = np.asarray(z, dtype=np.int64)
        H = np.asarray(signatures[s], dtype=float)
        a = np.ones(len(z)) if face_areas is None else np.asarray(face_areas[s], dtype=float)
        ok = z >= 0
        z, H, a = z[ok], H[ok], a[ok]
        a = a / a.sum() if a.sum() > 0 else a
        np.add.at(mass, z, a)
        np.add.at(per[s], z, a)
        np.add.at(s1, z, a[:, None] * H)
        np.add.at(s2, z, a[:, None] * H**2)
    m = s1 / np.maximum(mass, 1e-300)[:, None]
    var = np.clip(s2 / np.maximum(mass, 1e-300)[:, None] - m**2, 0.0, None).sum(axis=1)
    pooled = np.sqrt((var[:, None] + var[None, :]) / 2.0)
    dist = np.linalg.norm(m[:, None] - m[None, :], axis=2)
    effect = np.where(pooled > 0, dist / np.where(pooled > 0, pooled, 1.0), np.inf)
    np.fill_diagonal(effect, 0.0)
    ratio = np.full((k, k), np.inf)
    for a_ in range(k):
        for b_ in range(k):
            both = (per[:, a_] > 0.01) & (per[:, b_] > 0.01)
            if both.any():
                ratio[a_, b_] = float(np.median(np.abs(np.log(per[both, a_] / per[both, b_]))))
    parts = [[j] for j in range(k)]
    while len(parts) > 1:
        best = None
        for x in range(len(parts)):
            for y in range(x + 1, len(parts)):
                blk = np.ix_(parts[x], parts[y])
                d, r = float(np.mean(effect[blk])), float(np.mean(ratio[blk]))
                if d < max_effect and r < max_area_ratio and (best is None or d < best[0]):
                    best = (d, x, y)
        if best is None:
            break
        _, x, y = best
        parts[x] = sorted(parts[x] + parts[y])
        del parts[y]
    return sorted(parts, key=lambda g: g[0]), effect, ratio



def merge_exclusive_parts(
    labels: Sequence[np.ndarray],
    adjacency: Sequence[np.ndarray],
    face_areas: Sequence[np.ndarray] | None = None,
    *,
    min_fraction: float = 0.02,
    max_overlap: float = 0.2,
    min_similarity: float = 0.5,
) -> list[list[int]]:
    """Parts that play one role on different shapes: groups of labels to merge.

    Two parts a and b are variants of one part (four legs on some chairs, a swivel base on
    others) when they are almost never on the same shape -- at most ``max_overlap`` of the
    shapes of the rarer one carry both (a part counts on a shape from ``min_fraction`` of
    its area) -- and they touch the same other parts: the cosine similarity of their
    neighbour profiles (for every other part, the fraction of the part's shapes on which
    they share a boundary) is at least ``min_similarity``.  Pairs are merged greedily,
    the most exclusive and most similar first, profiles recomputed after every merge.

    This is a convention of the labelling, not of the geometry: benchmarks that label
    legs and bases alike (COSEG) want it, ones that tell them apart do not, hence an
    option of :func:`cosegment` (``merge_exclusive``), off by default.

    Parameters
    ----------
    labels : sequence of N int arrays (F_s,)
        Face labels in ``range(P)`` (-1: unlabelled).
    adjacency : sequence of N int arrays (E_s, 2)
        Adjacent face pairs.
    face_areas : sequence of N arrays (F_s,), optional
        Default: every face counts 1.

    Returns
    -------
    list of lists of int
        A partition of ``range(P)`` (sorted groups, in order of their smallest label).
    """
    labs = [np.asarray(z, dtype=np.int64) for z in labels]
    P = int(max((z.max() for z in labs if z.size), default=-1)) + 1
    if P < 2:
        return [[p] for p in range(P)]
    N = len(labs)
    pres = np.zeros((N, P), dtype=bool)
    touch = np.zeros((N, P, P), dtype=bool)
    for s, z in enumerate(labs):
        a = (np.ones(z.size) if face_areas is None
             else np.asarray(face_areas[s], dtype=float))
        ok = z >= 0
        frac = np.bincount(z[ok], weights=a[ok], minlength=P) / max(a[ok].sum(), 1e-300)
        pres[s] = frac >= min_fraction
        e = np.asarray(adjacency[s], dtype=np.int64).reshape(-1, 2)
        if e.size:
            i, j = z[e[:, 0]], z[e[:, 1]]
            cut = (i != j) & (i >= 0) & (j >= 0)
            touch[s, i[cut], j[cut]] = True
            touch[s, j[cut], i[cut]] = True
    groups = [[p] for p in range(P)]
    while len(groups) > 1:
        G = len(groups)
        gp = np.stack([pres[:, g].any(axis=1) for g in groups], axis=1)  # (N, G)
        gt = np.zeros((N, G, G), dtype=bool)
        for x, gx in enumerate(groups):
            for y, gy in enumerate(groups):
                if x != y:
                    gt[:, x, y] = touch[:, gx][:, :, gy].any(axis=(1, 2))
        n = gp.sum(axis=0)
        prof = gt.sum(axis=0) / np.maximum(n, 1)[:, None]  # (G, G)
        best, pick = None, None
        for x in range(G):
            for y in range(x + 1, G):
                if min(n[x], n[y]) == 0:
                    continue
                both = int(np.sum(gp[:, x] & gp[:, y]))
                overlap = both / min(n[x], n[y])
                if overlap > max_overlap:
                    continue
                keep = np.ones(G, dtype=bool)
                keep[[x, y]] = False
                u, v = prof[x, keep], prof[y, keep]
                nu, nv = np.linalg.norm(u), np.linalg.norm(v)
                sim = float(u @ v / (nu * nv)) if nu > 0 and nv > 0 else 0.0
                if sim < min_similarity:
                    continue
                key = (overlap, -sim)
                if best is None or key < best:
                    best, pick = key, (x, y)
        if pick is None:
            break
        x, y = pick
        groups[x] = sorted(groups[x] + groups[y])
        del groups[y]
    return sorted(groups, key=min)


@dataclass(frozen=True, eq=False)
class CosegResult:
    """Output of :func:`cosegment`.

    Attributes
    ----------
    labels : list of N int64 arrays (F_s,)
        Face labels in ``range(n_parts)``: the same label is the same part on every shape.
        -1 on shapes left out of the MRF (``mrf_shapes``) or containing no part.
    groups : list of lists of int
        The consistent functional subspaces of (14) (latent indices).
    presence : bool array (N, P)
        Part k is a label of shape s (method ``"subspaces"``: the shape contains the group;
        ``"refined"``: the MRF gave it some face).
    energies : float array (N,)
        The MRF energy (15) reached on every shape (with the weights actually used).
    parts : list of lists of int
        Label k's definition: for ``"subspaces"`` ``[k]`` (group k); for ``"refined"`` the
        prototypes (rows of ``prototypes``) merged into part k.
    prototypes : array (P0, L) or None
        Unit latent prototypes of :func:`consistent_parts` (``"refined"`` only).
    info : dict
        Diagnostics: the method, the silhouettes per k, the instance-merging effects.
    """

    labels: list
    groups: list
    presence: np.ndarray
    energies: np.ndarray
    parts: list = None  # type: ignore[assignment]
    prototypes: np.ndarray | None = None
    info: dict = None  # type: ignore[assignment]

    @property
    def n_parts(self) -> int:
        """Number of labels (parts)."""
        return len(self.parts) if self.parts is not None else len(self.groups)


def _mrf_weights(unary, weights, areas, lengths):
    """Area-weighted unaries and length-weighted pairwise terms (both mean 1 factors)."""
    U = np.asarray(unary, dtype=float)
    w = np.asarray(weights, dtype=float).ravel()
    if areas is not None:
        a = np.asarray(areas, dtype=float)
        if a.shape != (U.shape[0],):
            raise ValueError(f"{a.size} face areas for {U.shape[0]} faces")
        mean = a.mean() if a.size and a.mean() > 0 else 1.0
        U = U * (a / mean)[:, None]
    if lengths is not None:
        ln = np.asarray(lengths, dtype=float).ravel()
        if ln.shape != w.shape:
            raise ValueError(f"{ln.size} edge lengths for {w.size} edges")
        pos = ln[ln > 0]
        w = w * (ln / pos.mean() if pos.size else 1.0)
    return U, w


def cosegment(
    net,
    face_indicator_coeffs: Sequence[np.ndarray],
    adjacency: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    *,
    method: str = "refined",
    support: np.ndarray | None = None,
    support_tol: float = 0.1,
    threshold: float = 0.9,
    smoothness: float = 1.0,
    rank_tol: float = 1e-2,
    backend: str = "auto",
    max_sweeps: int = 20,
    evals: Sequence[np.ndarray] | None = None,
    face_areas: Sequence[np.ndarray] | None = None,
    edge_lengths: Sequence[np.ndarray] | None = None,
    heat: float = 8.0,
    max_parts: int = 8,
    n_parts: int | None = None,
    min_silhouette: float = 0.25,
    merge_effect: float = 0.4,
    merge_area_ratio: float = 0.35,
    merge_exclusive: bool = False,
    merge_on: str = "mrf",
    samples_per_shape: int = 300,
    mrf_shapes: Sequence[int] | None = None,
    seed: int = 0,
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
    method : {"refined", "subspaces"}
        ``"subspaces"``: the paper's 5.1 as written: labels are the groups of (14), unary
        (16) the distance of the face indicator to each group's subspace.  ``"refined"``
        (default): the groups of (14) are computed and reported, then the span of the
        consistent latent functions is split by spatial coherence: the heat-smoothed face
        indicators of every shape, carried to the latent space
        (:func:`latent_face_embedding`), are clustered jointly
        (:func:`consistent_parts`, the number of clusters by the silhouette), clusters
        that are instances of one part are merged (:func:`merge_instances`), and the MRF
        (15) takes as unary the (16)-type distance of each face to its nearest prototype
        of each part (:func:`prototype_unaries`).  (14) alone cannot separate parts that
        are present on the same shapes (seat and back of every chair): the paper notes
        that it then returns one segment; the refinement gives them separate labels while
        keeping one label space for the whole collection.
    support : bool array (N, L), optional
        Latent functions present on each shape; default row norms of Y above
        ``support_tol`` times the largest (as :meth:`MapNetwork.support`).
    threshold : float
        Merging threshold of (14) (paper: 0.9).
    smoothness : float
        Factor on the pairwise term (1: the paper's energy).
    rank_tol : float
        See :func:`shape_subspaces` (``"subspaces"``).
    backend, max_sweeps
        See :func:`alpha_expansion`.
    evals : sequence of N arrays (K_s,), optional
        Laplacian eigenvalues of every basis: heat smoothing of the embedding and the
        signatures of :func:`merge_instances` (``"refined"``; without them neither).
    face_areas : sequence of N arrays (F_s,), optional
        Face areas: area-proportional face sampling for the clustering, and the unary of
        face p multiplied by ``area_p / mean area`` so that (15) measures area, not face
        counts (meshes with a few large faces on flat parts and many small ones elsewhere).
    edge_lengths : sequence of N arrays (E_s,), optional
        Shared edge lengths (:func:`face_adjacency` ``return_lengths``): the pairwise term
        multiplied by ``length / mean length``, so (17) integrates along the cut.
    heat, max_parts, n_parts, min_silhouette, samples_per_shape
        See :func:`latent_face_embedding` and :func:`consistent_parts` (``n_parts`` forces
        the number of clusters; below ``min_silhouette`` for every number of clusters the
        collection is one part: 0.25 is Kaufman and Rousseeuw's "no substantial structure"
        bound).
    merge_effect, merge_area_ratio : float
        ``max_effect`` and ``max_area_ratio`` of :func:`merge_instances` (0: no merging).
        Defaults 0.4 and 0.35 for statistics on MRF segments (``merge_on="mrf"``); they
        merge the four legs of the COSEG chairs (harmonized accuracy 0.891 against 0.827
        with nearest-prototype statistics at 0.3 / 0.25) and change nothing on generated
        chairs (0.801, and the oracle network of the tests), where looser values on
        nearest-prototype statistics merge distinct box-like parts.
    merge_on : {"mrf", "nearest"}
        Where :func:`merge_instances` takes its area and signature statistics: on an MRF
        segmentation with one label per cluster (default; one more MRF pass), or on the
        nearest prototype of every face (cheaper, noisier).
    merge_exclusive : bool
        ``"refined"``: after the MRF, merge parts that are variants of one part on
        different shapes (:func:`merge_exclusive_parts`: almost never on one shape, same
        neighbouring parts) and solve the MRF again with the merged labels.  Off by
        default: whether legs and a swivel base are one part is the labelling's choice.
    mrf_shapes : sequence of int, optional
        Shapes whose MRF is solved (default all); the parts still come from all shapes.
    seed : int
        Seed of the face sampling and of k-means.

    Returns
    -------
    CosegResult
    """
    if method not in ("refined", "subspaces"):
        raise ValueError(f"method must be 'refined' or 'subspaces', got {method!r}")
    if merge_on not in ("mrf", "nearest"):
        raise ValueError(f"merge_on must be 'mrf' or 'nearest', got {merge_on!r}")
    Y = np.asarray(net.Y, dtype=float)
    Yp = np.asarray(net.Y_pinv, dtype=float)
    ks = np.asarray(getattr(net, "basis_sizes", np.full(Y.shape[0], Y.shape[2])))
    N = Y.shape[0]
    if not (len(face_indicator_coeffs) == len(adjacency) == len(weights) == N):
        raise ValueError(f"need {N} face-coefficient, adjacency and weight arrays")
    for name, seq in (("evals", evals), ("face_areas", face_areas),
                      ("edge_lengths", edge_lengths)):
        if seq is not None and len(seq) != N:
            raise ValueError(f"need {N} {name} arrays, got {len(seq)}")
    if support is None:
        norms = np.linalg.norm(Y, axis=2)
        top = norms.max(axis=1, keepdims=True)
        support = norms > support_tol * np.where(top > 0, top, np.inf)
    support = np.asarray(support, dtype=bool)
    groups = merge_latent_functions(support, threshold=threshold)
    todo = set(range(N)) if mrf_shapes is None else {int(s) for s in mrf_shapes}
    fcs = []
    for s in range(N):
        fc = np.asarray(face_indicator_coeffs[s], dtype=float)
        if fc.ndim != 2 or fc.shape[1] != int(ks[s]):
            raise ValueError(f"shape {s}: face coefficients must be (F, {int(ks[s])}), "
                             f"got {fc.shape}")
        fcs.append(fc)
    area = (lambda s: None) if face_areas is None else (lambda s: face_areas[s])
    length = (lambda s: None) if edge_lengths is None else (lambda s: edge_lengths[s])
    labels, energies = [], np.zeros(N)

    if method == "subspaces":
        presence = (group_presence(support, groups) if groups
                    else np.zeros((N, 0), dtype=bool))
        for s in range(N):
            mine = np.flatnonzero(presence[s])
            if mine.size == 0 or s not in todo:
                labels.append(np.full(fcs[s].shape[0], -1, dtype=np.int64))
                continue
            Ks = int(ks[s])
            subs = shape_subspaces(Yp[s, :Ks], [groups[g] for g in mine], rank_tol=rank_tol)
            U, w = _mrf_weights(unary_potentials(fcs[s], subs), weights[s], area(s), length(s))
            e = np.asarray(adjacency[s], dtype=np.int64).reshape(-1, 2)
            z = alpha_expansion(U, e, smoothness * w, backend=backend, max_sweeps=max_sweeps)
            energies[s] = potts_energy(U, e, smoothness * w, z)
            labels.append(mine[z].astype(np.int64))
        return CosegResult(labels=labels, groups=groups, presence=presence,
                           energies=energies, parts=[[g] for g in range(len(groups))],
                           prototypes=None, info={"method": method})

    # "refined": split the consistent latent span by spatial coherence
    rows = sorted({int(x) for g in groups for x in g})
    if not rows:
        raise ValueError("no latent function is present on any shape")
    ev = (lambda s: None) if evals is None else (lambda s: evals[s])
    E = [latent_face_embedding(Y[s][rows], fcs[s], evals=ev(s), heat=heat) for s in range(N)]
    C, info = consistent_parts(E, face_areas, max_parts=max_parts, n_parts=n_parts,
                               min_silhouette=min_silhouette,
                               samples_per_shape=samples_per_shape, seed=seed)
    def solve_mrfs(parts):
        labels, presence = [], np.zeros((N, len(parts)), dtype=bool)
        for s in range(N):
            if s not in todo or fcs[s].shape[0] == 0:
                labels.append(np.full(fcs[s].shape[0], -1, dtype=np.int64))
                continue
            U0 = prototype_unaries(E[s], C)
            U = np.stack([U0[:, g].min(axis=1) for g in parts], axis=1)
            U, w = _mrf_weights(U, weights[s], area(s), length(s))
            e = np.asarray(adjacency[s], dtype=np.int64).reshape(-1, 2)
            z = alpha_expansion(U, e, smoothness * w, backend=backend, max_sweeps=max_sweeps)
            energies[s] = potts_energy(U, e, smoothness * w, z)
            labels.append(z.astype(np.int64))
            presence[s, np.unique(z)] = True
        return labels, presence

    singles = [[j] for j in range(len(C))]
    merging = evals is not None and merge_effect > 0 and len(C) > 1
    per_cluster = solve_mrfs(singles) if merging and merge_on == "mrf" else None
    if per_cluster is not None:
        assign = per_cluster[0]
    else:
        assign = [np.argmax(E[s] @ C.T, axis=1) for s in range(N)]
    if merging:
        sig = [spectral_signature(fcs[s], evals[s]) for s in range(N)]
        parts, effect, ratio = merge_instances(assign, sig, face_areas, len(C),
                                               max_effect=merge_effect,
                                               max_area_ratio=merge_area_ratio)
        info["merge_effect"] = effect.round(4).tolist()
        info["merge_area_ratio"] = ratio.round(4).tolist()
    else:
        parts = singles
    info.update({"method": method, "n_prototypes": int(len(C)), "latent_rows": len(rows),
                 "heat": float(heat)})

    # nothing merged: the per-cluster MRF of the statistics is already the answer
    labels, presence = (per_cluster if per_cluster is not None and parts == singles
                        else solve_mrfs(parts))
    if merge_exclusive and len(parts) > 1:
        roles = merge_exclusive_parts(labels, adjacency, face_areas)
        info["exclusive_merges"] = [g for g in roles if len(g) > 1]
        if len(roles) < len(parts):
            parts = [sorted(x for p in g for x in parts[p]) for g in roles]
            labels, presence = solve_mrfs(parts)
    return CosegResult(labels=labels, groups=groups, presence=presence, energies=energies,
                       parts=parts, prototypes=C, info=info)
