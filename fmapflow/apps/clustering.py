"""Clustering of unit vectors: spherical k-means and the cosine silhouette.

Used by the co-segmentation (:func:`fmapflow.apps.coseg.consistent_parts`) to cluster the
latent coordinates of the faces of all shapes; generic otherwise.
"""

from __future__ import annotations

import numpy as np

__all__ = ["spherical_kmeans", "cosine_silhouette"]


def spherical_kmeans(
    X: np.ndarray, k: int, *, weights: np.ndarray | None = None, seed: int = 0,
    n_init: int = 8, max_iter: int = 100,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted spherical k-means (Dhillon & Modha 2001) with k-means++ seeding.

    Maximizes ``sum_p w_p cos(x_p, mu_{c(p)})`` over unit centres; best of ``n_init`` runs.

    Parameters
    ----------
    X : array (n, d)
        Unit rows.
    k : int
        Number of clusters, ``1 <= k <= n``.
    weights : array (n,), optional
        Point weights (default all 1; normalized here).
    seed : int
        Seed of the k-means++ seeding.
    n_init : int
        Number of seeded runs; the best objective wins (the first on ties).
    max_iter : int
        Lloyd iterations per run (stops when the assignment is stable).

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

    Parameters
    ----------
    X : array (n, d)
        Unit rows (cosine distance ``1 - x_p . x_q``).
    labels : int array (n,)
    chunk : int
        Rows per block of the (chunk, n) distance matrix (memory only).

    Returns
    -------
    float
        0 for fewer than two clusters.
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
