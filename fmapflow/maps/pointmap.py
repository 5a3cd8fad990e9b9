"""Conversions between functional maps and point-to-point maps (Ovsjanikov et al. 2012).

Conventions (see :mod:`fmapflow.conventions`): a functional map ``X`` from a source shape to
a target shape is ``(K_tgt, K_src)`` and takes coefficient vectors of functions on the source
(in the basis ``evecs_src``, orthonormal for the source mass matrix) to coefficient vectors on
the target.  A function with coefficients ``a`` has vertex values ``evecs @ a``; a function
with vertex values ``f`` has coefficients ``evecs^T M f``.

Two point-map directions occur, and they are different objects:

* :func:`fmap_to_pointmap` returns ``T: S_src -> S_tgt`` as an ``(n_src,)`` array of target
  vertices: the functional map *pushes forward* the delta function of every source vertex
  and T(v) is where its image concentrates.
* :func:`pointmap_to_fmap` takes ``T: S_tgt -> S_src`` as an ``(n_tgt,)`` array of source
  vertices: a point map *pulls back* functions, ``(T^* f)(u) = f(T(u))``, so a map from the
  target to the source induces the functional map from the source to the target, which is
  ``X = evecs_tgt^T M_tgt Pi evecs_src`` with ``Pi[u, T(u)] = 1``.  This is defined for any
  T (not only bijections), unlike a push-forward of functions.

For a bijection the two are inverse to each other: ``fmap_to_pointmap(pointmap_to_fmap(p))``
recovers ``argsort(p)``, the inverse permutation.

:func:`guided_pointmap` converts with a spatial prior as well: of the few target points
nearest in the embedding (the map says *which region*), the one nearest to where a spatial
alignment puts the source point (the alignment says *where in it*).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["fmap_to_pointmap", "guided_pointmap", "pointmap_to_fmap"]

_CHUNK_ENTRIES = 1 << 22  # score entries per block: 32 MB of float64


def _basis(evecs: np.ndarray, k: int, name: str) -> np.ndarray:
    evecs = np.asarray(evecs, dtype=float)
    if evecs.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array (n_vertices, K), got {evecs.shape}")
    if evecs.shape[1] < k:
        raise ValueError(f"{name} has {evecs.shape[1]} basis functions but the map needs {k}")
    return evecs[:, :k]


def fmap_to_pointmap(
    X: np.ndarray,
    evecs_src: np.ndarray,
    evecs_tgt: np.ndarray,
    *,
    mass_src: np.ndarray | None = None,
    method: str = "score",
    chunk: int | None = None,
    workers: int = 1,
) -> np.ndarray:
    """Point map ``T: S_src -> S_tgt`` from a functional map (Ovsjanikov et al. 2012).

    The delta function at source vertex v has coefficients ``a_v = m_v evecs_src[v]`` and
    its image under X has coefficients ``X a_v``.

    * ``method="score"``: T(v) is the target vertex where the image function is largest,
      ``argmax_u evecs_tgt[u] . (X a_v)``.
    * ``method="nn"`` (the common practice): T(v) is the target vertex whose own delta,
      mass-normalized, has the nearest coefficients, i.e. the nearest neighbour of
      ``X evecs_src[v]`` among the rows of ``evecs_tgt`` (the spectral embedding), found with
      a k-d tree.  For a full basis both give the same answer on an exact map; with a
      truncated basis only "nn" is exact for an exact (orthogonal) map, because
      ``evecs_tgt[u] . evecs_tgt[w]`` can exceed ``|evecs_tgt[w]|^2``.

    Parameters
    ----------
    X : ndarray, shape (K_tgt, K_src)
        Functional map from the source to the target.
    evecs_src : ndarray, shape (n_src, >= K_src)
        Source basis (first K_src columns are used), orthonormal w.r.t. the source mass.
    evecs_tgt : ndarray, shape (n_tgt, >= K_tgt)
        Target basis (first K_tgt columns are used).
    mass_src : ndarray, shape (n_src,), optional
        Lumped source masses.  Accepted for completeness of the delta-function formulation:
        a positive per-vertex scale of ``a_v`` changes neither the argmax nor the normalized
        nearest neighbour, so the result does not depend on it.
    method : {"score", "nn"}
    chunk : int, optional
        Source vertices per block for "score" (default: about 4M score entries per block,
        so memory stays O(chunk x n_tgt), never O(n_src x n_tgt)).
    workers : int
        Threads for the k-d tree queries ("nn").

    Returns
    -------
    ndarray of int64, shape (n_src,)
        ``T[v]`` is the target vertex of source vertex v.
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2:
        raise ValueError(f"X must be a 2-D (K_tgt, K_src) matrix, got {X.shape}")
    k_tgt, k_src = X.shape
    Ps = _basis(evecs_src, k_src, "evecs_src")
    Pt = _basis(evecs_tgt, k_tgt, "evecs_tgt")
    if mass_src is not None:
        m = np.asarray(mass_src, dtype=float)
        if m.shape != (Ps.shape[0],) or not np.all(m > 0):
            raise ValueError(f"mass_src must be ({Ps.shape[0]},) positive masses, got {m.shape}")
    emb = Ps @ X.T  # (n_src, K_tgt): row v = X evecs_src[v], the mass-free image of delta_v
    if method == "nn":
        _, idx = cKDTree(Pt).query(emb, k=1, workers=workers)
        return np.asarray(idx, dtype=np.int64)
    if method != "score":
        raise ValueError(f"method must be 'score' or 'nn', got {method!r}")
    n_src, n_tgt = emb.shape[0], Pt.shape[0]
    step = int(chunk) if chunk else max(1, _CHUNK_ENTRIES // max(n_tgt, 1))
    if step < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    out = np.empty(n_src, dtype=np.int64)
    PtT = np.ascontiguousarray(Pt.T)
    for a in range(0, n_src, step):
        out[a : a + step] = np.argmax(emb[a : a + step] @ PtT, axis=1)
    return out


def pointmap_to_fmap(
    pmap: np.ndarray,
    evecs_src: np.ndarray,
    evecs_tgt: np.ndarray,
    mass_tgt,
) -> np.ndarray:
    """Functional map source -> target induced by a point map ``T: S_tgt -> S_src``.

    ``X = evecs_tgt^T M_tgt Pi evecs_src`` with ``Pi[u, T(u)] = 1``: a source function f
    (coefficients a) is pulled back to the target, ``(f o T)(u) = evecs_src[T(u)] . a``,
    and projected on the target basis.  So ``X`` maps source coefficients to target
    coefficients, ``(K_tgt, K_src)``, as every functional map in fmapflow.

    Parameters
    ----------
    pmap : array_like of int, shape (n_tgt,)
        ``pmap[u]`` is the source vertex corresponding to target vertex u.
    evecs_src : ndarray, shape (n_src, K_src)
    evecs_tgt : ndarray, shape (n_tgt, K_tgt)
        Orthonormal for ``mass_tgt``.
    mass_tgt : ndarray (n_tgt,) or matrix (n_tgt, n_tgt), dense or scipy sparse
        Target mass matrix (a vector means a lumped, diagonal one).

    Returns
    -------
    X : ndarray, shape (K_tgt, K_src)
    """
    Ps = np.asarray(evecs_src, dtype=float)
    Pt = np.asarray(evecs_tgt, dtype=float)
    if Ps.ndim != 2 or Pt.ndim != 2:
        raise ValueError("evecs_src and evecs_tgt must be 2-D (n_vertices, K)")
    p = np.asarray(pmap)
    if p.shape != (Pt.shape[0],) or not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"pmap must be ({Pt.shape[0]},) integer source vertices, got "
                         f"{p.dtype} {p.shape}")
    if p.size and (p.min() < 0 or p.max() >= Ps.shape[0]):
        raise ValueError(f"pmap holds vertex indices outside 0..{Ps.shape[0] - 1}")
    pulled = Ps[p]  # (n_tgt, K_src): the source basis pulled back to the target
    if np.ndim(mass_tgt) == 1:
        m = np.asarray(mass_tgt, dtype=float)
        if m.shape != (Pt.shape[0],):
            raise ValueError(f"mass_tgt must have {Pt.shape[0]} entries, got {m.shape}")
        weighted = m[:, None] * pulled
    else:
        if mass_tgt.shape != (Pt.shape[0], Pt.shape[0]):
            raise ValueError(f"mass_tgt must be ({Pt.shape[0]}, {Pt.shape[0]}), "
                             f"got {mass_tgt.shape}")
        weighted = np.asarray(mass_tgt @ pulled)
    return Pt.T @ weighted


def guided_pointmap(
    emb_src: np.ndarray,
    emb_tgt: np.ndarray,
    prior: np.ndarray,
    points_tgt: np.ndarray,
    *,
    candidates: int = 20,
    workers: int = 1,
) -> np.ndarray:
    """Point map from an embedding shortlist and a spatial prior.

    Source point v goes to the target point nearest to ``prior[v]`` in space among the
    ``candidates`` target points nearest to ``emb_src[v]`` in the embedding.  The embedding
    is the network's (``X Phi_src[v]`` against ``Phi_tgt``, or the latent coordinates
    ``Phi Y^+``): consistent, but at K = 30 it localizes only to a region.  The prior is
    where a spatial matcher (a similarity alignment) puts v: precise within a part, wrong
    across parts of other proportions.  Together they beat both on generated chairs
    (``benchmarks/bench_conversion.py``).  ``candidates=1`` is the embedding's nearest
    neighbour (:func:`fmap_to_pointmap`, ``method="nn"``).

    Parameters
    ----------
    emb_src : ndarray, shape (n_src, d)
        Embedding of the source points to map, in the target's embedding space.
    emb_tgt : ndarray, shape (n_tgt, d)
        Embedding of every target point.
    prior : ndarray, shape (n_src, 3)
        Spatial prior of each source point in the target's coordinates; a row of NaN
        means none (that point gets the embedding's nearest neighbour).
    points_tgt : ndarray, shape (n_tgt, 3)
        Target point positions, in the coordinates of ``prior``.
    candidates : int
        Shortlist length.
    workers : int
        Threads for the k-d tree queries.

    Returns
    -------
    ndarray of int64, shape (n_src,)
        Target point (row of ``emb_tgt``) of every source point.
    """
    es = np.asarray(emb_src, dtype=float)
    et = np.asarray(emb_tgt, dtype=float)
    pr = np.asarray(prior, dtype=float)
    pt = np.asarray(points_tgt, dtype=float)
    if es.ndim != 2 or et.ndim != 2 or es.shape[1] != et.shape[1]:
        raise ValueError(f"emb_src {es.shape} and emb_tgt {et.shape} must be 2-D with the "
                         "same number of columns")
    if pr.shape != (es.shape[0], 3):
        raise ValueError(f"prior must be ({es.shape[0]}, 3), got {pr.shape}")
    if pt.shape != (et.shape[0], 3):
        raise ValueError(f"points_tgt must be ({et.shape[0]}, 3), got {pt.shape}")
    c = int(candidates)
    if c < 1:
        raise ValueError(f"candidates must be at least 1, got {candidates}")
    c = min(c, et.shape[0])
    if es.shape[0] == 0:
        return np.empty(0, dtype=np.int64)
    _, cand = cKDTree(et).query(es, k=c, workers=workers)
    cand = np.asarray(cand, dtype=np.int64).reshape(es.shape[0], c)
    has = np.isfinite(pr).all(axis=1)
    out = cand[:, 0].copy()
    if has.any():
        d = np.linalg.norm(pt[cand[has]] - pr[has, None, :], axis=-1)
        out[has] = cand[has][np.arange(int(has.sum())), d.argmin(axis=1)]
    return out
