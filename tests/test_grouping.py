"""Sub-collection generation (fmapflow.network.grouping): kNN graph, region growing, levels."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from fmapflow.errors import InputError
from fmapflow.network.grouping import (
    group_descriptors,
    group_size_bounds,
    knn_graph,
    latent_graph,
    levels_for,
    region_growing,
)


def _blobs(n_blobs=5, size=30, dim=8, spread=20.0, seed=0, sizes=None):
    rng = np.random.default_rng(seed)
    sizes = [size] * n_blobs if sizes is None else sizes
    centres = rng.normal(size=(len(sizes), dim)) * spread
    x = np.concatenate([c + rng.normal(size=(s, dim)) for c, s in zip(centres, sizes, strict=True)])
    labels = np.repeat(np.arange(len(sizes)), sizes)
    perm = rng.permutation(len(labels))
    return x[perm], labels[perm]


def _assert_partition(groups, n):
    allidx = np.concatenate(groups)
    assert allidx.size == n
    assert np.array_equal(np.sort(allidx), np.arange(n))
    for g in groups:
        assert g.dtype == np.int64
        assert np.all(np.diff(g) > 0)
    assert [int(g[0]) for g in groups] == sorted(int(g[0]) for g in groups)


def _purity(groups, labels):
    return sum(Counter(labels[g].tolist()).most_common(1)[0][1] for g in groups) / len(labels)


# ------------------------------------------------------------------------- knn_graph


def test_knn_graph_symmetric_with_distances():
    x, _ = _blobs(2, 20)
    a = knn_graph(x, k=5, metric="euclidean")
    assert a.shape == (40, 40)
    assert abs(a - a.T).max() == 0
    assert a.diagonal().sum() == 0
    assert (np.diff(a.indptr) >= 5).all()
    i, j = a.nonzero()
    assert np.allclose(np.asarray(a[i, j]).ravel(), np.linalg.norm(x[i] - x[j], axis=1))


def test_knn_graph_hellinger_and_duplicates():
    h = np.abs(np.random.default_rng(1).normal(size=(12, 16)))
    h = np.concatenate([h, h[:3]])  # duplicates: zero distances must stay edges
    h /= h.sum(axis=1, keepdims=True)
    a = knn_graph(h, k=3)
    assert (np.diff(a.indptr) >= 3).all()
    assert a[0, 12] > 0 and a[12, 0] > 0
    b = knn_graph(np.sqrt(h), k=3, metric="euclidean")
    assert np.allclose(a.toarray(), b.toarray())
    assert knn_graph(h[:1]).nnz == 0


@pytest.mark.parametrize(
    "bad",
    [np.zeros(5), np.zeros((2, 3, 4)), np.array([[0.0, np.nan]]), np.zeros((0, 3))],
)
def test_invalid_descriptors(bad):
    for f in (knn_graph, region_growing, latent_graph):
        with pytest.raises(InputError):
            f(bad)


def test_invalid_options():
    x = np.abs(np.random.default_rng(0).normal(size=(50, 4)))
    with pytest.raises(InputError):
        knn_graph(x, k=0)
    with pytest.raises(InputError):
        knn_graph(-x)  # hellinger needs histograms
    with pytest.raises(InputError):
        knn_graph(x, metric="cosine")
    with pytest.raises(InputError):
        region_growing(x, group_size=0)
    with pytest.raises(InputError):
        latent_graph(x, graph="star")
    with pytest.raises(InputError):
        levels_for(0)
    with pytest.raises(InputError):
        group_descriptors(x, [np.array([0, 50])])


# -------------------------------------------------------------------- region_growing


def test_planted_blobs_recovered():
    x, labels = _blobs(5, 30)
    groups = region_growing(x, metric="euclidean")
    _assert_partition(groups, 150)
    assert len(groups) == 5
    assert all(len(set(labels[g].tolist())) == 1 for g in groups)


def test_planted_touching_blobs_recovered():
    # close enough that the kNN graph is connected: region growing, not components
    x, labels = _blobs(4, 30, spread=2.0, seed=0)
    a = knn_graph(x, metric="euclidean")
    assert connected_components(a, directed=False)[0] == 1
    groups = region_growing(x, metric="euclidean")
    assert _purity(groups, labels) >= 0.95


@pytest.mark.parametrize("n", [1, 7, 29, 31, 44, 45, 100, 301, 1000])
def test_sizes_within_bounds(n):
    x = np.random.default_rng(n).normal(size=(n, 6))
    groups = region_growing(x, metric="euclidean")
    _assert_partition(groups, n)
    lo, hi = group_size_bounds(30)
    if n < 45:
        assert len(groups) == 1
    else:
        assert len(groups) >= round(n / 30)
        assert all(lo <= len(g) <= hi for g in groups)


@pytest.mark.parametrize("g", [1, 2, 3, 5, 7])
def test_sizes_small_group_size(g):
    x = np.random.default_rng(g).normal(size=(53, 3))
    groups = region_growing(x, group_size=g, k=4, metric="euclidean")
    _assert_partition(groups, 53)
    lo, hi = group_size_bounds(g)
    assert all(lo <= len(grp) <= hi for grp in groups)


def test_groups_mostly_connected():
    x = np.random.default_rng(5).normal(size=(600, 5))
    a = knn_graph(x, metric="euclidean")
    groups = region_growing(x, metric="euclidean")
    n_disconnected = sum(
        connected_components(a[g][:, g], directed=False)[0] > 1 for g in groups
    )
    assert n_disconnected <= 1


def test_deterministic():
    x = np.random.default_rng(2).normal(size=(200, 4))
    x = np.concatenate([x, x[:40]])  # ties
    a = region_growing(x, metric="euclidean", seed=3)
    b = region_growing(x.copy(), metric="euclidean", seed=3)
    assert len(a) == len(b) and all(np.array_equal(p, q) for p, q in zip(a, b, strict=True))
    _assert_partition(region_growing(x, metric="euclidean", seed=4), 240)


def test_disconnected_graph_and_small_components():
    # three big blobs and four tiny far-away clumps (components of 3 < group_size / 2)
    x, labels = _blobs(sizes=[30, 30, 30, 3, 3, 3, 3], spread=50.0, seed=7)
    a = knn_graph(x, k=2, metric="euclidean")
    assert connected_components(a, directed=False)[0] >= 7
    groups = region_growing(x, k=2, metric="euclidean")
    _assert_partition(groups, 102)
    lo, hi = group_size_bounds(30)
    assert all(lo <= len(g) <= hi for g in groups)
    big = [g for g in groups if Counter(labels[g].tolist()).most_common(1)[0][0] < 3]
    assert len(big) == 3  # each big blob stays whole, the clumps are attached to one


def test_all_duplicates():
    x = np.ones((100, 3))
    groups = region_growing(x)
    _assert_partition(groups, 100)
    assert sorted(len(g) for g in groups) == [33, 33, 34]


def test_mixed_families_d2_purity():
    from fmapflow.geometry import shape_from_arrays
    from fmapflow.geometry.descriptors import d2_descriptor
    from fmapflow.synth.chairs import generate_shape

    h, fam = [], []
    for i in range(120):
        s = generate_shape("mixed", i, seed=0)
        mesh = shape_from_arrays(s.vertices, s.faces, shape_id=s.id)
        h.append(d2_descriptor(mesh, n_pairs=16384, bins=32))
        fam.append(s.family)
    h, fam = np.array(h), np.array(fam)
    majority = Counter(fam.tolist()).most_common(1)[0][1] / len(fam)  # 0.47
    # measured 0.79 (groups of 15) and 0.68 (groups of 30); a random split gives ~0.5
    p15 = _purity(region_growing(h, group_size=15), fam)
    p30 = _purity(region_growing(h, group_size=30), fam)
    assert p15 >= 0.72 and p15 >= majority + 0.2
    assert p30 >= 0.62 and p30 >= majority + 0.12


# ------------------------------------------------------------------------ next level


def test_group_descriptors():
    x = np.arange(12.0).reshape(6, 2)
    out = group_descriptors(x, [np.array([0, 1]), np.array([2, 3, 4, 5])])
    assert np.allclose(out, [[1.0, 2.0], [7.0, 8.0]])


@pytest.mark.parametrize(
    ("n", "levels"),
    [(1, 1), (30, 1), (44, 1), (45, 2), (300, 2), (1334, 2), (1335, 3), (8401, 3),
     (40034, 3), (40035, 4)],
)
def test_levels_for(n, levels):
    assert levels_for(n, group_size=30) == levels


def test_levels_for_other_sizes():
    assert levels_for(100, group_size=10) == 2
    assert levels_for(10**6, group_size=30) == 4
    assert levels_for(5, group_size=1) == 1


def _check_pairs(pairs, m):
    assert pairs.dtype == np.int64 and pairs.shape[1] == 2
    assert (pairs[:, 0] != pairs[:, 1]).all()
    s = {tuple(p) for p in pairs.tolist()}
    assert len(s) == len(pairs)
    assert all((j, i) in s for i, j in s)
    adj = np.zeros((m, m))
    adj[pairs[:, 0], pairs[:, 1]] = 1
    assert connected_components(adj, directed=False)[0] == 1


def test_latent_graph_knn_connected_symmetric():
    x, _ = _blobs(3, 10, spread=100.0)  # three far clusters: kNN alone is disconnected
    pairs = latent_graph(x, k=3, metric="euclidean")
    _check_pairs(pairs, 30)
    assert len(pairs) < 30 * 29
    rng = np.random.default_rng(0)
    h = rng.dirichlet(np.ones(16), size=30)
    pairs = latent_graph(h)
    _check_pairs(pairs, 30)
    assert len(pairs) >= 30 * 10


def test_latent_graph_complete_and_small():
    h = np.random.default_rng(0).dirichlet(np.ones(4), size=5)
    full = latent_graph(h, graph="complete")
    assert len(full) == 20
    _check_pairs(full, 5)
    assert np.array_equal(latent_graph(h, k=10), full)
    assert latent_graph(h[:1]).shape == (0, 2)
    assert latent_graph(h[:2]).tolist() == [[0, 1], [1, 0]]
