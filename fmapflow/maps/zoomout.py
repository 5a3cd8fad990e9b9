"""ZoomOut: spectral upsampling of a functional map (Melzi et al. 2019), on point subsets.

Conventions (:mod:`fmapflow.conventions`): ``X`` maps source coefficients to target
coefficients, ``(k_tgt, k_src)``.  One ZoomOut step at size k alternates

1. the point map ``T: tgt -> src`` induced by X: ``T(u) = argmin_v |evecs_tgt[u, :k] X -
   evecs_src[v, :k]|`` (the pull-back relation ``evecs_src[T] ~= evecs_tgt X``, see
   :mod:`fmapflow.maps.pointmap`);
2. the functional map of T at size ``k + step``: ``X = pinv(evecs_tgt[:, :k']) @
   evecs_src[T, :k']``, with a (mass-)weighted pseudo-inverse on the point subset.

Everything runs on point subsets (a few hundred to a few thousand points per shape): the
rows of the eigenvectors at the subset are all it needs, and the cost per step is one
``(n_tgt, n_src)`` nearest-neighbour search in k dimensions plus a ``k x k`` solve.  The
nearest neighbours are found by brute force with one float32 matrix product per step (for
the sizes used here it is faster than a k-d tree, whose pruning fails in 30-100 dimensions).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["nearest_rows", "zoomout", "zoomout_energy"]

# Entries of the (queries x database) distance block computed at once (float32: 64 MB).
_BLOCK = 1 << 24


def nearest_rows(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """Index of the nearest database row (Euclidean) for every query row, by brute force.

    Parameters
    ----------
    queries : ndarray, shape (m, k)
    database : ndarray, shape (n, k)

    Returns
    -------
    ndarray of int64, shape (m,)
    """
    q = np.ascontiguousarray(queries, dtype=np.float32)
    db = np.ascontiguousarray(database, dtype=np.float32)
    if q.ndim != 2 or db.ndim != 2 or q.shape[1] != db.shape[1]:
        raise ValueError(f"queries {q.shape} and database {db.shape} must be (m, k) and (n, k)")
    # |q - d|^2 = |q|^2 - 2 q.d + |d|^2; |q|^2 does not change the argmin.
    half_sq = 0.5 * np.einsum("ij,ij->i", db, db)
    out = np.empty(q.shape[0], dtype=np.int64)
    step = max(1, _BLOCK // max(db.shape[0], 1))
    for a in range(0, q.shape[0], step):
        out[a : a + step] = np.argmin(half_sq[None, :] - q[a : a + step] @ db.T, axis=1)
    return out


def _weighted_gram(evecs: np.ndarray, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    Wphi = evecs if weights is None else evecs * np.asarray(weights, dtype=np.float64)[:, None]
    return Wphi, Wphi.T @ evecs


def zoomout(
    X0: np.ndarray,
    evecs_src: np.ndarray,
    evecs_tgt: np.ndarray,
    *,
    k_end: int,
    k_start: int | None = None,
    step: int = 1,
    weights_tgt: np.ndarray | None = None,
    features_src: np.ndarray | None = None,
    features_tgt: np.ndarray | None = None,
    ridge: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine a functional map by ZoomOut iterations on point subsets.

    Parameters
    ----------
    X0 : ndarray, shape (k0_tgt, k0_src)
        Initial functional map source -> target; its leading ``(k_start, k_start)`` block
        is used.
    evecs_src : ndarray, shape (n_src, >= k_end)
        Source eigenfunctions at the source points (a subset of the source is fine).
    evecs_tgt : ndarray, shape (n_tgt, >= k_end)
        Target eigenfunctions at the target points.
    k_end : int
        Size of the returned map.
    k_start : int, optional
        Size the iterations start from (default ``min(X0.shape)``).
    step : int
        Basis functions added per iteration (Melzi et al. use 1; larger steps trade a
        little accuracy for fewer nearest-neighbour searches).
    weights_tgt : ndarray, shape (n_tgt,), optional
        Quadrature weights of the target points (e.g. the areas of their Voronoi cells,
        or the lumped masses when all points are used) for the pseudo-inverse; default:
        uniform weights, which suit a well-spread (farthest-point) subset.
    features_src : ndarray, shape (n_src, f), optional
    features_tgt : ndarray, shape (n_tgt, f), optional
        Point features (e.g. weighted descriptors) appended to the spectral coordinates in
        every nearest-neighbour search, so that the point map balances the spectral
        embedding of the current map against pointwise descriptor agreement.  This keeps
        the iterations from drifting on non-isometric pairs, where the spectral embedding
        alone is ambiguous.  Their scale relative to the eigenfunctions (values of order 1
        at unit area) is the trade-off; both or neither must be given.
    ridge : float
        Relative Tikhonov term of the pseudo-inverse, keeps it stable when the subset is
        barely larger than k.

    Returns
    -------
    X : ndarray, shape (k_end, k_end)
        Refined map source -> target.
    pmap : ndarray of int64, shape (n_tgt,)
        The point map ``T: tgt -> src`` (indices into the source rows) of the last step,
        consistent with X (X is its functional map).
    """
    X = np.asarray(X0, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X0 must be 2-D, got {X.shape}")
    Ps = np.asarray(evecs_src, dtype=np.float64)
    Pt = np.asarray(evecs_tgt, dtype=np.float64)
    k0 = min(X.shape) if k_start is None else int(k_start)
    if not 1 <= k0 <= min(X.shape):
        raise ValueError(f"k_start={k0} does not fit X0 of shape {X.shape}")
    if k_end < k0:
        raise ValueError(f"k_end={k_end} is smaller than k_start={k0}")
    if min(Ps.shape[1], Pt.shape[1]) < k_end:
        raise ValueError(f"evecs have {Ps.shape[1]}/{Pt.shape[1]} columns, k_end={k_end}")
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    if (features_src is None) != (features_tgt is None):
        raise ValueError("give both features_src and features_tgt, or neither")
    if features_src is not None:
        Fs = np.asarray(features_src, dtype=np.float64)
        Ft = np.asarray(features_tgt, dtype=np.float64)
        if Fs.shape[0] != Ps.shape[0] or Ft.shape[0] != Pt.shape[0] or Fs.shape[1] != Ft.shape[1]:
            raise ValueError(f"features {Fs.shape}/{Ft.shape} do not match the points")
    X = X[:k0, :k0]
    Wt, gram = _weighted_gram(Pt[:, :k_end], weights_tgt)
    sizes = list(range(k0 + step, k_end, step)) + [k_end]
    if k0 == k_end:
        sizes = [k_end]
    pmap = np.zeros(Pt.shape[0], dtype=np.int64)
    k = k0
    for k_next in sizes:
        if features_src is None:
            pmap = nearest_rows(Pt[:, :k] @ X, Ps[:, :k])
        else:
            pmap = nearest_rows(np.hstack([Pt[:, :k] @ X, Ft]), np.hstack([Ps[:, :k], Fs]))
        X = _fit_block(gram, Wt, Ps[pmap], k_next, ridge)
        k = k_next
    return X, pmap


def _fit_block(gram, Wt, pulled, k, ridge):
    """``pinv(Pt[:, :k]) @ pulled[:, :k]`` from the prefix of the weighted Gram matrix."""
    G = gram[:k, :k]
    rhs = Wt[:, :k].T @ pulled[:, :k]
    lam = ridge * float(np.trace(G)) / k
    return scipy.linalg.solve(G + lam * np.eye(k), rhs, assume_a="pos")


def zoomout_energy(
    X: np.ndarray,
    evecs_src: np.ndarray,
    evecs_tgt: np.ndarray,
) -> float:
    """Mean squared spectral residual of the point map induced by X (lower is better).

    ``mean_u min_v |evecs_tgt[u] X - evecs_src[v]|^2 / k``: how well X is explained by a
    point map, a landmark-free measure used to compare candidate maps of the same pair.

    Parameters
    ----------
    X : ndarray, shape (k, k)
    evecs_src : ndarray, shape (n_src, >= k)
    evecs_tgt : ndarray, shape (n_tgt, >= k)

    Returns
    -------
    float
    """
    k = X.shape[0]
    q = np.asarray(evecs_tgt[:, :k], dtype=np.float64) @ X
    db = np.asarray(evecs_src[:, :k], dtype=np.float64)
    idx = nearest_rows(q, db)
    return float(np.mean(np.sum((q - db[idx]) ** 2, axis=1)) / k)
