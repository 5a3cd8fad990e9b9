"""Shape difference operators on functional map networks (paper section 5.2, Appendix B).

The shape difference operator of Rustamov et al. 2013 compares two shapes through a map
between them.  For ``X_ij : F_i -> F_j`` (shape ``(K_j, K_i)``, see
:mod:`fmapflow.conventions`) and inner-product matrices ``H_i`` (K_i x K_i), ``H_j``
(K_j x K_j) of a measure on each shape, eq. (18) is the self-map of F_i

    D_ij = H_i^{-1} X_ij^T H_j X_ij                                              (18)

``<f, D_ij g>_{H_i} = <X_ij f, X_ij g>_{H_j}``: D_ij says how the inner products of functions
on shape i change when they are carried to shape j.  D_ij = I exactly when X_ij preserves the
inner product.  Nothing in (18) inverts X_ij, so it stays well defined for the rank-deficient
maps of a partial-similarity network (Appendix B); the inverse map there is the
Moore-Penrose pseudo-inverse ``X_ji = X_ij^+`` (which a consistent network with orthogonal
latent rows produces: ``Y_i^+ Y_j = (Y_j^+ Y_i)^+``), and with H = I

    D_ij^+ = X_ij^+ D_ji X_ij,     D_ji^+ = X_ij D_ij X_ij^+                        (21)

Network form.  With ``X_ij = Y_j^+ Y_i`` (eq. 4-5)

    D_ij = (H_i^{-1} Y_i^T) (Y_j^{+T} H_j Y_j^+) Y_i = H_{L,i} H_{L,j} Y_i           (19)
    D_ij g = H_{L,i} H_{L,j} (Y_i g)                                               (20)

``H_{L,j}`` (L x L) is the inner product of shape j pulled back to the latent space.  (The
paper prints ``H_{L,j} = Y_j^+ H_j Y_j^+``, whose sizes do not match; the transpose follows
from ``X_ij^T = Y_i^T Y_j^{+T}``.)  The latent vector ``Y_i g`` does not depend on j, so
:func:`difference_vectors` gets ``D_ij g`` for every shape j from a few batched
matrix-vector products, never forming the N^2 maps.

Inner products (built in :mod:`fmapflow.apps.inner_products`, re-exported here).  Bases of
:mod:`fmapflow.geometry.basis` are mass-orthonormal, so the area inner product in
coefficients is the identity (:func:`area_inner_products`); pass ``H=None`` for it.
:func:`curvature_inner_product` builds the weighted measure ``int f g w`` (the paper uses
``w = |mean curvature|`` for Figure 11) and :func:`conformal_inner_product` the Dirichlet
form of Rustamov's conformal difference (``kind="conformal"``).

Network functions take ``H`` as one of

* ``None``: the identity on every shape (area measure; ``kind="area"`` only);
* an array ``(K, K)``: the same matrix for every shape (its leading K_i x K_i block);
* an array ``(N, K, K)``: one per shape, zero-padded beyond K_i;
* a sequence of N arrays ``(K_i, K_i)``, e.g. ``[curvature_inner_product(b, w) ...]``.

Norms of difference vectors (retrieval scores, interpolation distances) are Euclidean norms
of coefficient vectors, i.e. L2(area) norms for mass-orthonormal bases.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy.cluster.vq import kmeans2

from ..errors import InputError
from .inner_products import area_inner_products, conformal_inner_product, curvature_inner_product

# The inner-product builders live in .inner_products; re-exported (callers import them here).
__all__ = [
    "area_inner_products",
    "curvature_inner_product",
    "conformal_inner_product",
    "shape_difference",
    "reverse_shape_difference",
    "latent_inner_products",
    "network_difference",
    "difference_vectors",
    "roi_retrieval",
    "interpolate",
    "difference_descriptors",
    "classify",
    "Retrieval",
    "Interpolation",
]

_KINDS = ("area", "conformal")
# Relative cut-off for the pseudo-inverse of a conformal (Dirichlet) inner product: its
# kernel (the constants, eigenvalue 0 up to round-off) must be dropped, not inverted.
_CONFORMAL_RTOL = 1e-8
_SYM_RTOL = 1e-6


# ------------------------------------------------------------------------------------------
# Pairwise operators


def shape_difference(X_ij, H_i=None, H_j=None, *, kind: str = "area") -> np.ndarray:
    """Shape difference operator of one map, eq. (18): ``D_ij = H_i^{-1} X_ij^T H_j X_ij``.

    Parameters
    ----------
    X_ij : array_like, shape (K_j, K_i)
        Functional map F_i -> F_j.  May be rank-deficient (partial similarity).
    H_i : array_like, shape (K_i, K_i), optional
        Inner product on shape i (None: identity, the area measure of an orthonormal basis).
    H_j : array_like, shape (K_j, K_j), optional
        Inner product on shape j (None: identity).
    kind : {"area", "conformal"}
        ``"area"``: H_i must be positive definite (area or weighted-area measure) and is
        inverted.  ``"conformal"``: H_i is a positive semi-definite Dirichlet form and
        ``H_i^{-1}`` is its pseudo-inverse (Rustamov's conformal difference).

    Returns
    -------
    ndarray, shape (K_i, K_i)
        ``D_ij``, a self-map of F_i.

    Raises
    ------
    InputError
        Bad shapes, NaN/inf, a non-symmetric H, a non positive-definite H_i for
        ``kind="area"``, or an unknown kind.
    """
    kind = _check_kind(kind)
    X = _finite_matrix(X_ij, "X_ij")
    Kj, Ki = X.shape
    Hi = _inner(H_i, Ki, "H_i", kind)
    Hj = _inner(H_j, Kj, "H_j", kind)
    M = X.T @ (X if Hj is None else Hj @ X)
    return M if Hi is None else _inverse_apply(Hi, M, kind, "H_i")


def reverse_shape_difference(X_ij, H_i=None, H_j=None, *, kind: str = "area") -> np.ndarray:
    """``D_ji`` from the map ``X_ij`` alone, taking the inverse map ``X_ji = X_ij^+``.

    Appendix B: for a rank-deficient map the inverse is the Moore-Penrose pseudo-inverse,
    so ``D_ji = H_j^{-1} X_ij^{+T} H_i X_ij^+``; with H = I it satisfies (21).

    Parameters
    ----------
    X_ij : array_like, shape (K_j, K_i)
    H_i : array_like, shape (K_i, K_i), optional
    H_j : array_like, shape (K_j, K_j), optional
    kind : {"area", "conformal"}

    Returns
    -------
    ndarray, shape (K_j, K_j)
    """
    X = _finite_matrix(X_ij, "X_ij")
    return shape_difference(np.linalg.pinv(X), H_j, H_i, kind=kind)


# ------------------------------------------------------------------------------------------
# Network (latent-space) form


def latent_inner_products(net, H=None, *, shapes=None, kind: str = "area") -> np.ndarray:
    """Latent pull-backs ``H_{L,j} = Y_j^{+T} H_j Y_j^+`` of eq. (19).

    Parameters
    ----------
    net : MapNetwork
    H : None, array (K, K), array (N, K, K) or sequence of (K_i, K_i)
        Inner products (module docstring).
    shapes : sequence of int or str, optional
        Shapes j to compute (default: all).  Memory is ``len(shapes) L^2`` floats.
    kind : {"area", "conformal"}

    Returns
    -------
    ndarray, shape (M, L, L)
    """
    kind = _check_kind(kind)
    return _latent_inner(net, _network_inner(net, H, kind), _targets(net, shapes))


def network_difference(net, H, i, j, *, kind: str = "area") -> np.ndarray:
    """``D_ij`` from the latent maps, eq. (19): ``(H_i^{-1} Y_i^T)(Y_j^{+T} H_j Y_j^+) Y_i``.

    Equal to ``shape_difference(net.map(i, j), H_i, H_j)`` without forming X_ij.

    Parameters
    ----------
    net : MapNetwork
    H : None, array (K, K), array (N, K, K) or sequence of (K_i, K_i)
    i, j : int or str
        Shape indices or ids.
    kind : {"area", "conformal"}

    Returns
    -------
    ndarray, shape (K_i, K_i)
    """
    kind = _check_kind(kind)
    Hs = _network_inner(net, H, kind)
    i, j = _shape(net, i, "i"), _shape(net, j, "j")
    HLi = _left_factor(net, Hs, i, kind)  # (K_i, L)
    HLj = _latent_inner(net, Hs, np.array([j]))[0]  # (L, L)
    Ki = int(net.basis_sizes[i])
    return HLi @ (HLj @ net.Y[i, :, :Ki])


def difference_vectors(net, H, i, g, *, targets=None, kind: str = "area") -> np.ndarray:
    """``D_ij g`` for many shapes j at once, eq. (20): ``H_{L,i} H_{L,j} (Y_i g)``.

    ``y = Y_i g`` is computed once; for each j, ``H_{L,j} y`` is evaluated as
    ``Y_j^{+T} (H_j (Y_j^+ y))`` in a batched einsum (no L x L matrix per shape), then mapped
    back by ``H_{L,i} = H_i^{-1} Y_i^T``.  Cost O(M K L) for M targets.

    Parameters
    ----------
    net : MapNetwork
    H : None, array (K, K), array (N, K, K) or sequence of (K_i, K_i)
    i : int or str
        The shape carrying g (query / source).
    g : array_like, shape (K_i,)
        Coefficients of a function on shape i (e.g. a projected ROI indicator).
    targets : sequence of int or str, optional
        Shapes j (default: all N, in index order).
    kind : {"area", "conformal"}

    Returns
    -------
    ndarray, shape (M, K_i)
        Row m is ``D_{i, targets[m]} g``.
    """
    kind = _check_kind(kind)
    Hs = _network_inner(net, H, kind)
    i = _shape(net, i, "i")
    g = _vector(net, i, g, "g")
    idx = None if targets is None else _targets(net, targets)
    return _diff_vectors(net, Hs, i, g, idx, kind)


# ------------------------------------------------------------------------------------------
# Applications (paper Figures 10-12)


class Retrieval(NamedTuple):
    """Result of :func:`roi_retrieval`.

    Attributes
    ----------
    order : ndarray of int, shape (M,)
        Shape indices, most similar first.
    scores : ndarray, shape (M,)
        ``||D_qj g - g||`` of ``order[m]`` (ascending).
    """

    order: np.ndarray
    scores: np.ndarray


class Interpolation(NamedTuple):
    """Result of :func:`interpolate`.

    Attributes
    ----------
    point : ndarray, shape (K_a,)
        ``p = (1 - t) g + t D_ab g``.
    order : ndarray of int, shape (M,)
        Shape indices, nearest to p first.
    distances : ndarray, shape (M,)
        ``||D_aj g - p||`` of ``order[m]`` (ascending).
    line_position : ndarray, shape (M,)
        Projection of ``D_aj g`` on the line, in units of t (0 at g, 1 at D_ab g).
    line_distance : ndarray, shape (M,)
        Distance of ``D_aj g`` from the line (Figure 11's two coordinates).
    """

    point: np.ndarray
    order: np.ndarray
    distances: np.ndarray
    line_position: np.ndarray
    line_distance: np.ndarray


def roi_retrieval(
    net, H, query, g, *, top=None, exclude_query: bool = True, kind: str = "area"
) -> Retrieval:
    """Rank shapes by how little they change an ROI of the query (paper Figure 10).

    Score of shape j: ``||D_qj g - g||`` with ``D_qj g`` from eq. (20); smaller is more
    similar.  Vectorized over j (milliseconds for thousands of shapes at K = 30).

    Parameters
    ----------
    net : MapNetwork
    H : None, array (K, K), array (N, K, K) or sequence of (K_i, K_i)
        Inner products (None: area measure).
    query : int or str
        The query shape q.
    g : array_like, shape (K_q,)
        Coefficients of the ROI function on q (the projected indicator of the ROI).
    top : int, optional
        Keep only the ``top`` best shapes.
    exclude_query : bool
        Leave q itself out of the ranking (the paper ranks "each other shape").
    kind : {"area", "conformal"}

    Returns
    -------
    Retrieval
        ``order`` (shape indices, best first; ties by index) and aligned ``scores``.
    """
    kind = _check_kind(kind)
    Hs = _network_inner(net, H, kind)
    q = _shape(net, query, "query")
    g = _vector(net, q, g, "g")
    top = _top(top)
    scores = np.linalg.norm(_diff_vectors(net, Hs, q, g, None, kind) - g, axis=1)
    idx = np.arange(net.n_shapes)
    if exclude_query:
        idx = idx[idx != q]
        scores = scores[idx]
    rank = np.argsort(scores, kind="stable")[:top]
    return Retrieval(order=idx[rank], scores=scores[rank])


def interpolate(
    net,
    H,
    a,
    b,
    g,
    *,
    t: float,
    top=None,
    exclude_endpoints: bool = True,
    kind: str = "area",
) -> Interpolation:
    """Shapes whose difference from a sits at position t between a and b (Figure 11).

    The line through ``g`` (shape a itself) and ``D_ab g`` (shape b) is
    ``p(t) = (1 - t) g + t D_ab g``: t = 1/2 interpolates (the paper's ``(g + D_ab g)/2``),
    t = 2 extrapolates (``2 D_ab g - g``).  Shapes j are ranked by ``||D_aj g - p(t)||``.

    Parameters
    ----------
    net : MapNetwork
    H : None, array (K, K), array (N, K, K) or sequence of (K_i, K_i)
        Inner products (the paper uses |mean curvature| weights here,
        :func:`curvature_inner_product`).
    a, b : int or str
        Source and target shapes (distinct).
    g : array_like, shape (K_a,)
        ROI function on shape a.
    t : float
        Position on the line.
    top : int, optional
        Keep only the ``top`` nearest shapes.
    exclude_endpoints : bool
        Leave a and b out of the ranking.
    kind : {"area", "conformal"}

    Returns
    -------
    Interpolation
    """
    kind = _check_kind(kind)
    Hs = _network_inner(net, H, kind)
    a, b = _shape(net, a, "a"), _shape(net, b, "b")
    if a == b:
        raise InputError("interpolate needs two different shapes a and b")
    g = _vector(net, a, g, "g")
    if isinstance(t, bool) or not isinstance(t, int | float | np.integer | np.floating):
        raise InputError(f"t must be a number, got {t!r}")
    t = float(t)
    if not np.isfinite(t):
        raise InputError(f"t must be finite, got {t}")
    top = _top(top)
    V = _diff_vectors(net, Hs, a, g, None, kind)  # (N, K_a)
    d = V[b] - g
    dd = float(d @ d)
    if dd <= np.finfo(float).tiny:
        raise InputError("D_ab g equals g: shapes a and b do not differ on g, so there is no line")
    p = g + t * d
    idx = np.arange(net.n_shapes)
    if exclude_endpoints:
        idx = idx[(idx != a) & (idx != b)]
    R = V[idx] - g
    pos = R @ d / dd
    line_dist = np.linalg.norm(R - pos[:, None] * d, axis=1)
    dist = np.linalg.norm(V[idx] - p, axis=1)
    rank = np.argsort(dist, kind="stable")[:top]
    return Interpolation(
        point=p,
        order=idx[rank],
        distances=dist[rank],
        line_position=pos[rank],
        line_distance=line_dist[rank],
    )


def difference_descriptors(net, H, landmarks, g_list, *, kind: str = "area") -> np.ndarray:
    """Per-shape descriptors ``(D_{l1,j} g_1, ..., D_{lm,j} g_m)`` (paper Figure 12).

    Parameters
    ----------
    net : MapNetwork
    H : None, array (K, K), array (N, K, K) or sequence of (K_i, K_i)
    landmarks : sequence of int or str, length m
        Landmark shapes l_1..l_m.
    g_list : sequence of array_like, length m
        ``g_list[k]`` has shape (K_{l_k},): the ROI function on landmark l_k.
    kind : {"area", "conformal"}

    Returns
    -------
    ndarray, shape (N, sum_k K_{l_k})
        Row j is the concatenation of the difference vectors of shape j.
    """
    kind = _check_kind(kind)
    Hs = _network_inner(net, H, kind)
    if isinstance(landmarks, str | bytes) or not isinstance(landmarks, Sequence | np.ndarray):
        raise InputError("landmarks must be a sequence of shape indices or ids")
    if isinstance(g_list, np.ndarray) and g_list.ndim == 1:
        raise InputError("g_list must be a sequence with one coefficient vector per landmark")
    if len(landmarks) == 0 or len(landmarks) != len(g_list):
        raise InputError(
            f"need one g per landmark and at least one landmark, got {len(landmarks)} "
            f"landmarks and {len(g_list)} functions"
        )
    blocks = []
    for lm, g in zip(landmarks, g_list, strict=True):
        l_idx = _shape(net, lm, "landmark")
        blocks.append(_diff_vectors(net, Hs, l_idx, _vector(net, l_idx, g, "g"), None, kind))
    return np.concatenate(blocks, axis=1)


def classify(descriptors, k: int, seed: int = 0, *, n_iter: int = 50):
    """K-means clustering of descriptors (``scipy.cluster.vq.kmeans2``, k-means++ init).

    Parameters
    ----------
    descriptors : array_like, shape (N, d)
        E.g. from :func:`difference_descriptors`.
    k : int
        Number of clusters, 1 <= k <= N.
    seed : int
        Seed of the initialization (same seed, same labels).
    n_iter : int
        K-means iterations.

    Returns
    -------
    labels : ndarray of int, shape (N,)
    centroids : ndarray, shape (k, d)
    """
    X = np.asarray(descriptors, dtype=float)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise InputError(f"descriptors must have shape (N, d) with N, d > 0, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise InputError("descriptors hold NaN or inf")
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= X.shape[0]:
        raise InputError(f"k must be an integer in 1..{X.shape[0]}, got {k!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise InputError(f"seed must be an integer, got {seed!r}")
    if isinstance(n_iter, bool) or not isinstance(n_iter, int | np.integer) or n_iter < 1:
        raise InputError(f"n_iter must be a positive integer, got {n_iter!r}")
    centroids, labels = kmeans2(
        X,
        int(k),
        iter=int(n_iter),
        minit="++",
        missing="warn",
        rng=np.random.default_rng(int(seed)),
    )
    return labels.astype(np.int64), centroids


# ------------------------------------------------------------------------------------------
# Internals


def _check_kind(kind) -> str:
    """``kind`` if it is one of ``_KINDS``, else InputError."""
    if kind not in _KINDS:
        raise InputError(f"kind must be one of {_KINDS}, got {kind!r}")
    return kind


def _finite_matrix(A, name: str) -> np.ndarray:
    """``A`` as a finite, non-empty 2-D float array, else InputError."""
    try:
        A = np.asarray(A, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a numeric matrix") from None
    if A.ndim != 2 or 0 in A.shape:
        raise InputError(f"{name} must be a non-empty 2-D matrix, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise InputError(f"{name} holds NaN or inf")
    return A


def _symmetric(H: np.ndarray, name: str) -> np.ndarray:
    """Symmetric part of H (..., K, K); InputError if H is not symmetric to ``_SYM_RTOL``."""
    scale = float(np.abs(H).max(initial=0.0))
    if np.abs(H - np.swapaxes(H, -1, -2)).max(initial=0.0) > _SYM_RTOL * max(scale, 1e-300):
        raise InputError(f"{name} must be symmetric")
    return 0.5 * (H + np.swapaxes(H, -1, -2))


def _inner(H, K: int, name: str, kind: str):
    """One inner product ``H`` (K, K), checked and symmetrized; None stays None (identity)."""
    if H is None:
        if kind == "conformal":
            raise InputError(f"kind='conformal' needs the Dirichlet form {name}, got None")
        return None
    H = _finite_matrix(H, name)
    if H.shape != (K, K):
        raise InputError(f"{name} must have shape ({K}, {K}), got {H.shape}")
    return _symmetric(H, name)


def _inverse_apply(Hi: np.ndarray, M: np.ndarray, kind: str, name: str) -> np.ndarray:
    """``H_i^{-1} M`` (area: H_i positive definite) or ``H_i^+ M`` (conformal)."""
    if kind == "area":
        try:
            np.linalg.cholesky(Hi)
        except np.linalg.LinAlgError:
            raise InputError(
                f"{name} is not positive definite (kind='area' inverts it); a weighted measure "
                "must not vanish on the support of a basis function"
            ) from None
        return np.linalg.solve(Hi, M)
    return np.linalg.pinv(Hi, rtol=_CONFORMAL_RTOL, hermitian=True) @ M


def _network_inner(net, H, kind: str):
    """Validate H for a network: None (identity), a shared (K, K) array or an (N, K, K)
    array zero beyond K_i."""
    N, K, ks = net.n_shapes, net.K, net.basis_sizes
    if H is None:
        if kind == "conformal":
            raise InputError("kind='conformal' needs Dirichlet forms H, got None")
        return None
    if (isinstance(H, np.ndarray) and H.ndim == 2) or (
        not isinstance(H, np.ndarray) and _is_matrix_like(H)
    ):
        H2 = _finite_matrix(H, "H")
        if H2.shape != (K, K):
            raise InputError(f"a shared H must have shape ({K}, {K}), got {H2.shape}")
        H2 = _symmetric(H2, "H")
        if kind == "area" and np.array_equal(H2, np.eye(K)):
            return None
        return H2  # shared by all shapes; only its leading K_i block meets shape i
    elif isinstance(H, np.ndarray):
        if H.ndim != 3 or H.shape != (N, K, K):
            raise InputError(f"H must have shape ({K}, {K}) or ({N}, {K}, {K}), got {H.shape}")
        out = np.asarray(H, dtype=float)
        if not np.all(np.isfinite(out)):
            raise InputError("H holds NaN or inf")
        out = _symmetric(out, "H")
    elif isinstance(H, Sequence):
        if len(H) != N:
            raise InputError(f"H must hold one matrix per shape ({N}), got {len(H)}")
        out = np.zeros((N, K, K))
        for n, Hn in enumerate(H):
            Hn = _finite_matrix(Hn, f"H[{n}]")
            Kn = int(ks[n])
            if Hn.shape != (Kn, Kn):
                raise InputError(f"H[{n}] must have shape ({Kn}, {Kn}), got {Hn.shape}")
            out[n, :Kn, :Kn] = _symmetric(Hn, f"H[{n}]")
    else:
        raise InputError(f"H must be None, an array or a sequence of arrays, got {type(H)}")
    # Padding beyond K_i never reaches a result (Y_i^+ has zero rows there) but keep it 0.
    pad = np.arange(K)[None, :] >= np.asarray(ks)[:, None]
    out[pad[:, :, None] | pad[:, None, :]] = 0.0
    return out


def _is_matrix_like(H) -> bool:
    """A nested list that is one 2-D matrix (not a list of per-shape matrices)."""
    try:
        a = np.asarray(H, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.ndim == 2


def _shape(net, s, name: str) -> int:
    """Index of shape ``s`` (index or id) in ``net``, else InputError."""
    try:
        return net.index(s)
    except (KeyError, IndexError, TypeError) as exc:
        raise InputError(f"{name}: {exc.args[0] if exc.args else exc}") from None


def _targets(net, targets) -> np.ndarray:
    """Shape indices (M,) of ``targets`` (default all shapes)."""
    if targets is None:
        return np.arange(net.n_shapes)
    if isinstance(targets, str | bytes) or not isinstance(targets, Sequence | np.ndarray):
        raise InputError("targets must be a sequence of shape indices or ids")
    idx = np.array([_shape(net, s, "targets") for s in targets], dtype=np.int64)
    if idx.size == 0:
        raise InputError("targets is empty")
    return idx


def _vector(net, i: int, g, name: str) -> np.ndarray:
    """``g`` as a finite float vector (K_i,) of shape i's coefficients, else InputError."""
    Ki = int(net.basis_sizes[i])
    try:
        g = np.asarray(g, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a numeric vector") from None
    if g.shape != (Ki,):
        raise InputError(f"{name} must have shape ({Ki},) for shape {i}, got {g.shape}")
    if not np.all(np.isfinite(g)):
        raise InputError(f"{name} holds NaN or inf")
    return g


def _top(top):
    """``top`` as a positive int, or None (keep all)."""
    if top is None:
        return None
    if isinstance(top, bool) or not isinstance(top, int | np.integer) or top < 1:
        raise InputError(f"top must be a positive integer or None, got {top!r}")
    return int(top)


def _left_factor(net, Hs, i: int, kind: str) -> np.ndarray:
    """``H_{L,i} = H_i^{-1} Y_i^T``, shape (K_i, L)."""
    Ki = int(net.basis_sizes[i])
    YiT = net.Y[i, :, :Ki].T
    if Hs is None:
        return YiT
    Hi = Hs[:Ki, :Ki] if Hs.ndim == 2 else Hs[i, :Ki, :Ki]
    return _inverse_apply(Hi, YiT, kind, f"H[{i}]")


def _latent_inner(net, Hs, idx: np.ndarray) -> np.ndarray:
    """``Y_j^{+T} H_j Y_j^+`` for j in idx, shape (M, L, L)."""
    Yp = net.Y_pinv[idx]  # (M, K, L)
    if Hs is None:
        return np.einsum("mkl,mkn->mln", Yp, Yp)
    if Hs.ndim == 2:  # shared H
        return np.einsum("mkl,kq,mqn->mln", Yp, Hs, Yp, optimize=True)
    return np.einsum("mkl,mkq,mqn->mln", Yp, Hs[idx], Yp, optimize=True)


def _diff_vectors(net, Hs, i: int, g: np.ndarray, idx, kind: str) -> np.ndarray:
    """Rows ``D_ij g`` for j in idx (all shapes if None), eq. (20); inputs validated.

    Memory-bound: two passes over ``Y_pinv`` (N K L floats), no copy of it when idx is None.
    """
    Ki = int(net.basis_sizes[i])
    y = net.Y[i, :, :Ki] @ g  # (L,)  Y_i g, independent of j
    Yp = net.Y_pinv if idx is None else net.Y_pinv[idx]  # (M, K, L)
    M, K, L = Yp.shape
    z = (Yp.reshape(M * K, L) @ y).reshape(M, K)  # Y_j^+ y
    if Hs is not None:
        if Hs.ndim == 2:  # shared H
            z = z @ Hs.T
        else:
            z = np.einsum("mkq,mq->mk", Hs if idx is None else Hs[idx], z, optimize=True)
    u = np.einsum("mkl,mk->ml", Yp, z, optimize=True)  # H_{L,j} y = Y_j^{+T} H_j Y_j^+ y
    return u @ _left_factor(net, Hs, i, kind).T  # (M, K_i)
