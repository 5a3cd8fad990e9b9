"""Non-rigid refinement of an alignment prior within a network's shortlists.

A similarity alignment puts each source point near its counterpart when the two shapes
have the same proportions; a chair with a taller back or longer legs leaves those parts
misplaced.  :func:`deform_prior` bends the aligned source points onto the target by a
smooth displacement field (Gaussian radial basis functions on a few hundred centres, a
ridge-regularized least-squares fit), in a symmetric, trimmed ICP: source samples move
towards their target counterparts and target samples pull their source counterparts.
Unlike a plain non-rigid ICP, a point may only match the target points among its
``candidates`` nearest in the network's embedding (and a target point the source points
among its nearest in the reverse embedding), so parts are matched as the consistent maps
say and the deformation cannot slide one part onto another.

It is the prior of ``fmapflow transfer --conversion deformed``
(:mod:`fmapflow.workflow.conversion`).  Coordinates are at unit target area, so the
default kernel width (0.15) is a fraction of the target's size.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["deform_prior"]

_CHUNK = 4096  # rows of the kernel matrix evaluated at once at the end


def _kernel(P: np.ndarray, C: np.ndarray, width: float) -> np.ndarray:
    d2 = np.maximum((P * P).sum(1)[:, None] + (C * C).sum(1)[None] - 2.0 * P @ C.T, 0.0)
    return np.exp(-d2 / (2.0 * width * width))


def deform_prior(
    prior: np.ndarray,
    points_tgt: np.ndarray,
    emb_src: np.ndarray,
    emb_tgt: np.ndarray,
    rev_tgt: np.ndarray,
    rev_src: np.ndarray,
    *,
    width: float = 0.15,
    smoothness: float = 0.01,
    iterations: int = 8,
    centers: int = 500,
    candidates: int = 20,
    trim: float = 0.1,
    seed: int = 0,
) -> np.ndarray:
    """Source points bent onto the target, matched within the network's shortlists.

    Parameters
    ----------
    prior : ndarray, shape (n_src, 3)
        Every source point placed in the target's frame by an alignment (unit target
        area); NaN rows (no placement) are left out and stay NaN.
    points_tgt : ndarray, shape (n_tgt, 3)
        Target points, same frame.
    emb_src, emb_tgt : ndarray, shapes (n_src, d) and (n_tgt, d)
        The network's embedding source -> target (as for
        :func:`fmapflow.maps.pointmap.guided_pointmap`).
    rev_tgt, rev_src : ndarray, shapes (n_tgt, d') and (n_src, d')
        The embedding target -> source.
    width : float
        Gaussian kernel width of the displacement field.
    smoothness : float
        Ridge weight on the field's RKHS norm, per matched pair.
    iterations : int
        ICP rounds (match, refit).
    centers : int
        Source samples carrying the field; as many target samples pull.
    candidates : int
        Shortlist length in each embedding.
    trim : float
        Fraction of the worst matches of each direction left out of each fit.
    seed : int
        Seed of the samples.

    Returns
    -------
    ndarray, shape (n_src, 3)
        The deformed prior.
    """
    y = np.asarray(prior, dtype=float)
    pt = np.asarray(points_tgt, dtype=float)
    es, et = np.asarray(emb_src, dtype=float), np.asarray(emb_tgt, dtype=float)
    rt, rs = np.asarray(rev_tgt, dtype=float), np.asarray(rev_src, dtype=float)
    n_s, n_t = y.shape[0], pt.shape[0]
    if y.shape != (n_s, 3) or pt.shape != (n_t, 3):
        raise ValueError(f"prior {y.shape} and points_tgt {pt.shape} must be (n, 3)")
    if es.shape[0] != n_s or et.shape[0] != n_t or es.shape[1] != et.shape[1]:
        raise ValueError(f"emb_src {es.shape} / emb_tgt {et.shape} do not fit {n_s} source "
                         f"and {n_t} target points")
    if rt.shape[0] != n_t or rs.shape[0] != n_s or rt.shape[1] != rs.shape[1]:
        raise ValueError(f"rev_tgt {rt.shape} / rev_src {rs.shape} do not fit {n_t} target "
                         f"and {n_s} source points")
    if width <= 0 or smoothness < 0 or not 0 <= trim < 1 or iterations < 0:
        raise ValueError("width must be > 0, smoothness >= 0, 0 <= trim < 1, iterations >= 0")
    valid = np.flatnonzero(np.isfinite(y).all(axis=1))
    out = y.copy()
    if valid.size == 0 or n_t == 0 or iterations == 0:
        return out
    rng = np.random.default_rng(seed)
    ss = rng.choice(valid, min(int(centers), valid.size), replace=False)
    ts = rng.choice(n_t, min(int(centers), n_t), replace=False)
    C = y[ss]
    G = _kernel(C, C, width)
    kf = min(int(candidates), n_t)
    kr = min(int(candidates), valid.size)
    cand_f = np.asarray(cKDTree(et).query(es[ss], k=kf)[1]).reshape(ss.size, kf)
    cand_r = valid[np.asarray(cKDTree(rs[valid]).query(rt[ts], k=kr)[1]).reshape(ts.size, kr)]
    used = np.unique(np.concatenate([ss, cand_r.ravel()]))
    pos = {int(v): k for k, v in enumerate(used)}
    Ku = _kernel(y[used], C, width)  # the field at every point a fit may look at
    row_ss = np.array([pos[int(v)] for v in ss])
    row_cr = np.vectorize(pos.__getitem__, otypes=[np.int64])(cand_r)
    W = np.zeros((ss.size, 3))
    for _ in range(int(iterations)):
        z = y[used] + Ku @ W
        zf = z[row_ss]
        df = np.linalg.norm(pt[cand_f] - zf[:, None, :], axis=-1)
        bf = df.argmin(axis=1)
        tf, dmin_f = cand_f[np.arange(ss.size), bf], df[np.arange(ss.size), bf]
        dr = np.linalg.norm(z[row_cr] - pt[ts][:, None, :], axis=-1)
        br = dr.argmin(axis=1)
        sr, dmin_r = row_cr[np.arange(ts.size), br], dr[np.arange(ts.size), br]
        keep_f = dmin_f <= np.quantile(dmin_f, 1.0 - trim)
        keep_r = dmin_r <= np.quantile(dmin_r, 1.0 - trim)
        A = np.vstack([Ku[row_ss][keep_f], Ku[sr][keep_r]])
        R = np.vstack([pt[tf][keep_f] - y[ss][keep_f], pt[ts][keep_r] - y[used][sr][keep_r]])
        M = A.T @ A + smoothness * len(A) * G
        # coincident centres (duplicate vertices of polygon soups) make M singular
        M[np.diag_indices_from(M)] += 1e-6 * max(np.trace(M), 1e-300) / len(M)
        W = np.linalg.solve(M, A.T @ R)
    for a in range(0, valid.size, _CHUNK):
        v = valid[a : a + _CHUNK]
        out[v] = y[v] + _kernel(y[v], C, width) @ W
    return out
