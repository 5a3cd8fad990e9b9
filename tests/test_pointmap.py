"""Functional map <-> point map conversions (Ovsjanikov et al. 2012)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from fmapflow.maps.pointmap import fmap_to_pointmap, guided_pointmap, pointmap_to_fmap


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


def _guided_brute(es, et, prior, pt, c):
    """guided_pointmap written the slow way: full distance matrices and argsort."""
    d_emb = ((es[:, None, :] - et[None]) ** 2).sum(-1)
    short = np.argsort(d_emb, axis=1)[:, :c]
    d_sp = np.linalg.norm(pt[short] - prior[:, None, :], axis=-1)
    return short[np.arange(len(es)), d_sp.argmin(axis=1)]


def test_guided_agrees_with_brute_force_and_with_nn_for_one_candidate():
    rng = np.random.default_rng(5)
    et, pt = rng.standard_normal((300, 8)), rng.random((300, 3))
    es, prior = rng.standard_normal((120, 8)), rng.random((120, 3))
    for c in (1, 7, 20):
        np.testing.assert_array_equal(guided_pointmap(es, et, prior, pt, candidates=c),
                                      _guided_brute(es, et, prior, pt, c))
    X = rng.standard_normal((8, 6))
    Ps = rng.standard_normal((50, 6))
    np.testing.assert_array_equal(
        guided_pointmap(Ps @ X.T, et, rng.random((50, 3)), pt, candidates=1),
        fmap_to_pointmap(X, Ps, et, method="nn"))


def test_guided_resolves_what_the_embedding_cannot():
    # two copies of one point set side by side, the right one (+5 in x) slightly farther in
    # the embedding: the embedding alone always picks the wrong copy, a prior near the
    # right copy (noise within its spacing) the right vertex
    rng = np.random.default_rng(1)
    n = 200
    P = rng.random((n, 3))
    pt = np.vstack([P, P + [5.0, 0.0, 0.0]])
    E = rng.standard_normal((n, 6))
    et = np.vstack([E, E + 1e-3])
    idx = rng.choice(n, 80, replace=False)
    es = E[idx]
    prior = P[idx] + [5.0, 0.0, 0.0] + 0.2 * rng.standard_normal((80, 3))
    np.testing.assert_array_equal(guided_pointmap(es, et, prior, pt, candidates=1), idx)
    np.testing.assert_array_equal(guided_pointmap(es, et, prior, pt, candidates=2), idx + n)
    # no prior (NaN rows): the embedding's nearest neighbour
    prior[::2] = np.nan
    got = guided_pointmap(es, et, prior, pt, candidates=2)
    np.testing.assert_array_equal(got[::2], idx[::2])
    np.testing.assert_array_equal(got[1::2], idx[1::2] + n)


def test_guided_validation():
    es, et, pr, pt = np.ones((4, 3)), np.ones((5, 3)), np.ones((4, 3)), np.ones((5, 3))
    with pytest.raises(ValueError, match="same number of columns"):
        guided_pointmap(es, np.ones((5, 2)), pr, pt)
    with pytest.raises(ValueError, match="prior"):
        guided_pointmap(es, et, np.ones((3, 3)), pt)
    with pytest.raises(ValueError, match="points_tgt"):
        guided_pointmap(es, et, pr, np.ones((5, 2)))
    with pytest.raises(ValueError, match="candidates"):
        guided_pointmap(es, et, pr, pt, candidates=0)
    # more candidates than target points: all of them
    assert guided_pointmap(es, et, pr, pt, candidates=50).shape == (4,)
    assert guided_pointmap(np.ones((0, 3)), et, np.ones((0, 3)), pt).shape == (0,)
