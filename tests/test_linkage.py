"""Grouping with match scores: the grouping graph and region growing by average linkage
(fmapflow.network.grouping.grouping_graph, region_growing(edge_costs=...),
fmapflow.network.linkage)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fmapflow.errors import InputError
from fmapflow.network.grouping import group_size_bounds, grouping_graph, region_growing
from fmapflow.network.linkage import linkage_cost


def _purity(groups, labels):
    return sum(Counter(labels[g].tolist()).most_common(1)[0][1] for g in groups) / len(labels)


def _partition_ok(groups, n, g):
    allidx = np.sort(np.concatenate(groups))
    assert np.array_equal(allidx, np.arange(n))
    lo, hi = group_size_bounds(g)
    assert all(lo <= len(x) <= hi for x in groups), sorted(map(len, groups))
    assert all(x.dtype == np.int64 and np.all(np.diff(x) > 0) for x in groups)


def _uninformative(n, dim=6, seed=0):
    """Descriptors that carry no class information (one Gaussian cloud)."""
    return np.random.default_rng(seed).normal(size=(n, dim))


def _planted_costs(edges, labels, seed=0):
    """Low cost inside a planted class, high across, with noise."""
    rng = np.random.default_rng(seed)
    same = labels[edges[:, 0]] == labels[edges[:, 1]]
    return np.where(same, 0.1, 1.0) + 0.05 * rng.random(len(edges))


def test_grouping_graph_holds_every_knn_pair_once():
    x = _uninformative(60)
    e = grouping_graph(x, group_size=10, k=5, metric="euclidean")
    assert e.dtype == np.int64 and (e[:, 0] < e[:, 1]).all()
    assert len({tuple(r) for r in e.tolist()}) == len(e)
    assert np.array_equal(e, e[np.lexsort((e[:, 1], e[:, 0]))])
    _, nb = cKDTree(x).query(x, k=6)
    have = {tuple(r) for r in e.tolist()}
    for i in range(60):
        for j in nb[i, 1:]:
            assert (min(i, j), max(i, j)) in have
    # one group: nothing to score
    assert grouping_graph(x[:12], group_size=10, metric="euclidean").shape == (0, 2)


def test_planted_scores_recover_classes_the_descriptors_cannot_see():
    n, g = 90, 15
    labels = np.repeat(np.arange(3), 30)
    x = _uninformative(n, seed=1)
    # the kNN graph of random descriptors links every class to the others; with k = 20
    # each node still has same-class neighbours to grow along
    e = grouping_graph(x, group_size=g, k=20, metric="euclidean")
    costs = _planted_costs(e, labels)
    plain = region_growing(x, group_size=g, k=20, metric="euclidean")
    scored = region_growing(x, group_size=g, k=20, metric="euclidean", edge_costs=costs)
    _partition_ok(scored, n, g)
    assert _purity(plain, labels) < 0.7  # descriptors alone: little better than chance
    assert _purity(scored, labels) >= 0.95, _purity(scored, labels)


def test_costs_equal_to_descriptor_distances_recover_separated_blobs():
    rng = np.random.default_rng(3)
    centres = rng.normal(size=(4, 8)) * 20
    labels = np.repeat(np.arange(4), 25)
    x = centres[labels] + rng.normal(size=(100, 8))
    e = grouping_graph(x, group_size=25, metric="euclidean")
    costs = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    groups = region_growing(x, group_size=25, metric="euclidean", edge_costs=costs)
    _partition_ok(groups, 100, 25)
    assert _purity(groups, labels) == 1.0


@pytest.mark.parametrize("seed", range(4))
def test_sizes_within_bounds_for_arbitrary_costs(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(40, 200))
    g = int(rng.integers(5, 30))
    x = rng.random((n, 16))
    x /= x.sum(axis=1, keepdims=True)  # histograms (the default Hellinger metric)
    e = grouping_graph(x, group_size=g)
    costs = rng.random(len(e))
    costs[rng.random(len(e)) < 0.05] = np.nan  # failed scores
    groups = region_growing(x, group_size=g, edge_costs=costs)
    if 2 * n < 3 * g:
        assert len(groups) == 1
    else:
        _partition_ok(groups, n, g)
    # deterministic
    again = region_growing(x, group_size=g, edge_costs=costs)
    assert all(np.array_equal(a, b) for a, b in zip(groups, again, strict=True))


def test_a_shape_without_any_score_is_still_grouped():
    labels = np.repeat(np.arange(2), 20)
    x = _uninformative(40, seed=4)
    e = grouping_graph(x, group_size=20, k=10, metric="euclidean")
    costs = _planted_costs(e, labels)
    costs[(e == 7).any(axis=1)] = np.nan  # shape 7 could not be aligned
    groups = region_growing(x, group_size=20, k=10, metric="euclidean", edge_costs=costs)
    _partition_ok(groups, 40, 20)
    assert _purity(groups, labels) >= 0.9


def test_bad_costs_are_refused():
    x = _uninformative(40)
    e = grouping_graph(x, group_size=10, metric="euclidean")
    with pytest.raises(InputError, match="one value per edge"):
        region_growing(x, group_size=10, metric="euclidean", edge_costs=np.ones(len(e) - 1))
    with pytest.raises(InputError, match="non-negative"):
        region_growing(x, group_size=10, metric="euclidean", edge_costs=-np.ones(len(e)))


def test_linkage_cost_prefers_many_links():
    # the same mean cost over 4 links beats 1 link; no link is infinitely far
    c = linkage_cost(np.array([0.4, 0.1, 0.0]), np.array([4, 1, 0]))
    assert c[0] < c[1] and np.isinf(c[2])
