"""Functional map <-> point map conversions (Ovsjanikov et al. 2012)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from fmapflow.maps.pointmap import fmap_to_pointmap, pointmap_to_fmap


def _graph_laplacian(points, k=8, eps=0.01):
    """Gaussian-weighted kNN graph Laplacian and lumped masses of a point cloud."""
    n = len(points)
    d, idx = cKDTree(points).query(points, k=k + 1)
    rows = np.repeat(np.arange(n), k)
    w = np.exp(-(d[:, 1:].ravel() ** 2) / eps)
    W = sp.coo_matrix((w, (rows, idx[:, 1:].ravel())), shape=(n, n)).tocsr()
    W = W.maximum(W.T).toarray()
    deg = W.sum(1)
    return np.diag(deg) - W, deg / deg.mean()


@pytest.fixture(scope="module")
def twin():
    """A shape and a copy with permuted vertices: target vertex u is source vertex perm[u]."""
    rng = np.random.default_rng(0)
    n = 200
    pts = rng.random((n, 2))
    Lap, mass = _graph_laplacian(pts)
    perm = rng.permutation(n)
    return pts, Lap, mass, perm


def _eig(Lap, mass, K):
    """First K generalized eigenvectors of (Lap, diag(mass)), mass-orthonormal."""
    r = 1.0 / np.sqrt(mass)
    _, V = np.linalg.eigh(r[:, None] * Lap * r[None, :])
    return r[:, None] * V[:, :K]


def _bases(Lap, mass, perm, K):
    # Independent eigen-solves: the target basis differs by signs (a diagonal +-1 map).
    return _eig(Lap, mass, K), _eig(Lap[np.ix_(perm, perm)], mass[perm], K)


@pytest.mark.parametrize("K", [20, 200])
def test_permutation_round_trip(twin, K):
    pts, Lap, mass, perm = twin
    Ps, Pt = _bases(Lap, mass, perm, K)
    X = pointmap_to_fmap(perm, Ps, Pt, mass[perm])
    assert X.shape == (K, K)
    # Isometric copies: the map is orthogonal (a signed identity with distinct eigenvalues).
    assert np.allclose(X.T @ X, np.eye(K), atol=1e-8)
    inverse = np.argsort(perm)  # source vertex v is target vertex inverse[v]
    nn = fmap_to_pointmap(X, Ps, Pt, method="nn")
    np.testing.assert_array_equal(nn, inverse)
    score = fmap_to_pointmap(X, Ps, Pt, method="score", mass_src=mass)
    if K == len(pts):
        # Full basis: the image of a delta is a delta, both methods are exact and agree.
        np.testing.assert_array_equal(score, nn)
    else:
        # Truncated basis: the image of a delta is a smooth bump; its peak lands near the
        # true point (within ~2 sample spacings on average), not always on it.
        err = np.linalg.norm(pts[perm[score]] - pts, axis=1)
        assert np.mean(err) < 2.0 / np.sqrt(len(pts))
        assert np.mean(score == nn) > 0.05


def test_sparse_and_dense_mass_and_functional_meaning(twin):
    pts, Lap, mass, perm = twin
    Ps, Pt = _bases(Lap, mass, perm, 30)
    mt = mass[perm]
    X = pointmap_to_fmap(perm, Ps, Pt, mt)
    assert np.allclose(X, pointmap_to_fmap(perm, Ps, Pt, sp.diags(mt)))
    assert np.allclose(X, pointmap_to_fmap(perm, Ps, Pt, np.diag(mt)))
    # X takes the coefficients of a source function to those of its pull-back f o T.
    a = np.random.default_rng(1).standard_normal(30)
    f_src = Ps @ a
    assert np.allclose(Pt @ (X @ a), f_src[perm], atol=1e-8)


def test_chunking_gives_identical_results_and_bounded_memory():
    rng = np.random.default_rng(2)
    n_src, n_tgt, K = 5000, 20000, 10
    Ps = rng.standard_normal((n_src, K))
    Pt = rng.standard_normal((n_tgt, K))
    X = rng.standard_normal((K, K))
    small = fmap_to_pointmap(X, Ps[:500], Pt, chunk=37)
    ref = np.argmax((Ps[:500] @ X.T) @ Pt.T, axis=1)
    np.testing.assert_array_equal(small, ref)
    tracemalloc.start()
    fmap_to_pointmap(X, Ps, Pt)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 100e6  # an n_src x n_tgt score matrix would be 800 MB


def test_validation():
    Ps, Pt = np.ones((5, 3)), np.ones((6, 4))
    with pytest.raises(ValueError, match="method"):
        fmap_to_pointmap(np.ones((4, 3)), Ps, Pt, method="bogus")
    with pytest.raises(ValueError, match="evecs_tgt"):
        fmap_to_pointmap(np.ones((5, 3)), Ps, Pt)
    with pytest.raises(ValueError, match="mass_src"):
        fmap_to_pointmap(np.ones((4, 3)), Ps, Pt, mass_src=-np.ones(5))
    with pytest.raises(ValueError, match="pmap"):
        pointmap_to_fmap(np.zeros(5, dtype=int), Ps, Pt, np.ones(6))
    with pytest.raises(ValueError, match="outside"):
        pointmap_to_fmap(np.full(6, 9), Ps, Pt, np.ones(6))
    # Extra basis columns are ignored: the map's size decides.
    assert fmap_to_pointmap(np.eye(2), np.eye(5)[:, :4], np.eye(5)[:, :3]).shape == (5,)
