"""Planted partial-similarity map networks with known ground truth.

Each shape i carries a subset S_i of L latent functions; its latent map ``Y_i`` (L x K_i) has
orthogonal rows on S_i and zero rows elsewhere, so the true maps ``X_ij = Y_j^+ Y_i`` form a
cycle-consistent network (paper Proposition 3).  Functional correspondences are random
functions C_ij on shape i and their true images D_ij = X_ij C_ij, with a chosen fraction of
columns replaced by outliers (random functions unrelated to the map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..maps.correspondence import normalize_correspondences
from ..network.data import PairCorrespondences

__all__ = ["PlantedNetwork", "planted_network", "true_map"]


@dataclass(frozen=True)
class PlantedNetwork:
    """A planted network and its noisy correspondences.

    Attributes
    ----------
    corr : PairCorrespondences
        The (noisy, normalized) correspondences to feed to the solvers.
    Y : ndarray, shape (N, L, K)
        True latent maps (zero-padded beyond K_i); row l of ``Y[i]`` is zero iff latent
        function l is absent from shape i.
    support : ndarray of bool, shape (N, L)
        ``support[i, l]`` is True iff latent function l is present on shape i.
    outliers : ndarray of bool, shape (P, m)
        Which correspondence columns are outliers.
    """

    corr: PairCorrespondences
    Y: np.ndarray
    support: np.ndarray
    outliers: np.ndarray

    def map(self, i: int, j: int) -> np.ndarray:
        """True map X_ij (K_j x K_i)."""
        return true_map(self.Y, self.corr.basis_sizes, i, j)


def true_map(Y: np.ndarray, basis_sizes: np.ndarray, i: int, j: int) -> np.ndarray:
    """``Y_j^+ Y_i`` cut to (K_j, K_i)."""
    Ki, Kj = int(basis_sizes[i]), int(basis_sizes[j])
    return np.linalg.pinv(Y[j][:, :Kj]) @ Y[i][:, :Ki]


def planted_network(
    n_shapes: int,
    *,
    basis_size: int | np.ndarray = 10,
    latent_dim: int = 12,
    presence: float = 0.8,
    n_corr: int = 30,
    outlier_fraction: float = 0.0,
    pairs: str | np.ndarray = "complete",
    degree: int = 6,
    row_scale_spread: float = 0.0,
    seed: int = 0,
) -> PlantedNetwork:
    """Generate a planted partial-similarity network.

    Parameters
    ----------
    n_shapes : int
        N.
    basis_size : int or array of int (N,)
        K_i of every shape.
    latent_dim : int
        L, the number of latent functions.
    presence : float
        Probability that a latent function is present on a shape (1.0: full similarity).
        Every shape keeps at most K_i latent functions, and every latent function is present
        on at least two shapes.
    n_corr : int
        m, correspondences (columns) per ordered pair.
    outlier_fraction : float
        Fraction of columns of each pair whose D column is replaced by a random function.
    pairs : "complete", "knn" or ndarray (P, 2)
        The pair graph: all ordered pairs, a random symmetric graph of about ``degree``
        neighbours per shape (kept connected through a ring), or explicit pairs.
    degree : int
        Neighbours per shape for ``pairs="knn"``.
    row_scale_spread : float
        If > 0, row l of Y_i is scaled by exp(N(0, spread)): present latent functions then
        have different magnitudes on different shapes (Y_i^+ is no longer Y_i^T).
    seed : int
        Random seed.
    """
    rng = np.random.default_rng(seed)
    N, L = int(n_shapes), int(latent_dim)
    ks = np.broadcast_to(np.asarray(basis_size, dtype=np.int64), (N,)).copy()
    # the draws happen in this order: support, latent maps, pair graph, correspondences
    support = _sample_support(rng, ks, L, presence)
    Y = _sample_latent_maps(rng, support, ks, row_scale_spread)
    pair_arr = _pair_graph(rng, pairs, N, degree)
    Cs, Ds, outl = _sample_correspondences(rng, Y, ks, pair_arr, int(n_corr), outlier_fraction)
    corr = PairCorrespondences.from_arrays(pair_arr, Cs, Ds, basis_sizes=ks, source="planted")
    return PlantedNetwork(corr=corr, Y=Y, support=support, outliers=outl)


def _sample_support(
    rng: np.random.Generator, ks: np.ndarray, L: int, presence: float
) -> np.ndarray:
    """``support[i, l]``: latent function l present on shape i (at most K_i per shape, at
    least one per shape, every function on at least two shapes)."""
    N = len(ks)
    support = rng.random((N, L)) < presence
    for i in range(N):
        on = np.flatnonzero(support[i])
        if on.size > ks[i]:
            support[i, rng.choice(on, on.size - ks[i], replace=False)] = False
        if not support[i].any():
            support[i, rng.integers(L)] = True
    for l in range(L):
        while support[:, l].sum() < min(2, N):
            cand = np.flatnonzero(~support[:, l] & (support.sum(1) < ks))
            if cand.size == 0:
                raise ValueError("latent_dim too large for the basis sizes")
            support[rng.choice(cand), l] = True
    return support


def _sample_latent_maps(
    rng: np.random.Generator, support: np.ndarray, ks: np.ndarray, row_scale_spread: float
) -> np.ndarray:
    """True latent maps Y (N, L, K): orthonormal rows on the support, zero elsewhere."""
    N, L = support.shape
    Y = np.zeros((N, L, int(ks.max())))
    for i in range(N):
        on = np.flatnonzero(support[i])
        # Orthonormal rows: the first |S_i| rows of a random orthogonal K_i x K_i matrix.
        Q, _ = np.linalg.qr(rng.standard_normal((ks[i], ks[i])))
        rows = Q[: on.size]
        if row_scale_spread > 0:
            rows = rows * np.exp(row_scale_spread * rng.standard_normal(on.size))[:, None]
        Y[i, on, : ks[i]] = rows
    return Y


def _pair_graph(
    rng: np.random.Generator, pairs: str | np.ndarray, N: int, degree: int
) -> np.ndarray:
    """Ordered pairs (P, 2) of the pair graph (see :func:`planted_network`)."""
    if not isinstance(pairs, str):
        return np.asarray(pairs, dtype=np.int64)
    if pairs == "complete":
        return np.array([(i, j) for i in range(N) for j in range(N) if i != j])
    if pairs != "knn":
        raise ValueError(f"unknown pair graph {pairs!r}")
    und = {(i, (i + 1) % N) for i in range(N)} if N > 2 else {(0, 1)}
    for i in range(N):
        for j in rng.choice(N, size=min(degree, N - 1), replace=False):
            if j != i:
                und.add((min(i, j), max(i, j)))
    und = {tuple(sorted(e)) for e in und}
    return np.array(sorted({e for a, b in und for e in ((a, b), (b, a))}))


def _sample_correspondences(
    rng: np.random.Generator,
    Y: np.ndarray,
    ks: np.ndarray,
    pair_arr: np.ndarray,
    m: int,
    outlier_fraction: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalized correspondences C, D (P, K, m) of every pair, and the outlier mask (P, m)."""
    P, K = len(pair_arr), Y.shape[2]
    Cs = np.zeros((P, K, m))
    Ds = np.zeros((P, K, m))
    outl = np.zeros((P, m), dtype=bool)
    n_out = int(round(outlier_fraction * m))
    for p, (i, j) in enumerate(pair_arr):
        Ki, Kj = ks[i], ks[j]
        C = rng.standard_normal((Ki, m))
        D = true_map(Y, ks, i, j) @ C
        if n_out:
            bad = rng.choice(m, n_out, replace=False)
            outl[p, bad] = True
            # An outlier maps to an unrelated function of typical magnitude.
            scale = np.linalg.norm(D, axis=0).mean() + 1e-12
            R = rng.standard_normal((Kj, n_out))
            D[:, bad] = R / np.linalg.norm(R, axis=0) * scale
        C, D = normalize_correspondences(C, D)
        Cs[p, :Ki] = C
        Ds[p, :Kj] = D
    return Cs, Ds, outl
