"""Region growing by average linkage on scored graph edges (grouping with match scores).

:func:`fmapflow.network.grouping.region_growing` compares shapes through their D2
descriptors alone, which tell shape families apart poorly: on 90 generated chairs, stools
and tables the nearest D2 neighbour is of the same family for 80 % of the shapes, on the
80 meshes of four SHREC'07 classes for 90 %.  A cheap match score of the shapes linked by
the D2 kNN graph (the rigid alignment residual, :mod:`fmapflow.workflow.scores`) does much
better there (97 % and 96 %), but it exists only on the graph's edges: there is no
centroid to grow towards.  This module grows the groups by **average linkage** instead:

* a node's cost to a set of nodes is the mean cost of its edges into the set, times
  ``1 + 1 / links`` (a node tied to the set by one edge is trusted less than one tied by
  many);
* growth: seeded at the free node whose edges cost most on average (the periphery, as
  the descriptor version seeds farthest from the centroid), each region absorbs the free
  neighbour of lowest cost until it has its size; with no free neighbour left it jumps to
  the free node nearest in descriptor space to the region's mean;
* refinement: a node moves to the neighbouring group that costs at least
  :data:`MOVE_GAIN` less than its own, if the sizes stay within bounds and its group
  stays connected; at most :data:`MAX_SWEEPS` sweeps.

The graph, the number of groups per component and their sizes are those of the
descriptor version, so the size guarantees of :func:`~fmapflow.network.grouping.region_growing`
hold unchanged.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp

__all__ = ["MAX_SWEEPS", "MOVE_GAIN", "connected_without", "linkage_cost", "linkage_growing"]

#: A node moves only to a group whose linkage cost is below this fraction of its own's.
MOVE_GAIN = 0.98
#: Largest number of refinement sweeps.
MAX_SWEEPS = 20


def connected_without(
    members: list[int], drop: int, indptr: np.ndarray, indices: np.ndarray
) -> bool:
    """Whether ``members`` minus ``drop`` stays connected (or was not connected anyway)."""

    def n_components(nodes: set[int]) -> int:
        seen: set[int] = set()
        count = 0
        for s in nodes:
            if s in seen:
                continue
            count += 1
            stack = [s]
            seen.add(s)
            while stack:
                u = stack.pop()
                for v in indices[indptr[u] : indptr[u + 1]].tolist():
                    if v in nodes and v not in seen:
                        seen.add(v)
                        stack.append(v)
        return count

    full = set(members)
    rest = full - {drop}
    return n_components(rest) <= n_components(full)


def linkage_cost(total: np.ndarray, links: np.ndarray) -> np.ndarray:
    """Average-linkage cost from summed edge costs and edge counts (inf without links)."""
    links = np.asarray(links, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(links > 0, total / links * (1.0 + 1.0 / links), np.inf)


def _grow_component(y, costs: sp.csr_matrix, nodes: np.ndarray, sizes: list[int],
                    tiebreak: np.ndarray, free: np.ndarray) -> list[list[int]]:
    indptr, indices, data = costs.indptr, costs.indices, costs.data
    deg = np.diff(indptr)
    mean_cost = np.asarray(costs.sum(axis=1)).ravel() / np.maximum(deg, 1)
    n = costs.shape[0]
    groups = []
    for size in sizes:
        rest = nodes[free[nodes]]
        seed = int(rest[np.lexsort((tiebreak[rest], -mean_cost[rest]))[0]])
        total = np.zeros(n)
        links = np.zeros(n)
        region = []

        def take(u: int, region=region, total=total, links=links) -> None:
            region.append(u)
            free[u] = False
            row = slice(indptr[u], indptr[u + 1])
            total[indices[row]] += data[row]
            links[indices[row]] += 1

        take(seed)
        while len(region) < size:
            rest = nodes[free[nodes]]
            front = rest[links[rest] > 0]
            if front.size:
                c = linkage_cost(total[front], links[front])
                u = int(front[np.lexsort((tiebreak[front], c))[0]])
            else:  # cut off by earlier regions: the free node nearest in descriptor space
                d = ((y[rest] - y[region].mean(axis=0)) ** 2).sum(axis=1)
                u = int(rest[np.lexsort((tiebreak[rest], d))[0]])
            take(u)
        groups.append(region)
    return groups


def _refine(costs: sp.csr_matrix, labels: np.ndarray, bounds: tuple[int, int]) -> np.ndarray:
    lo, hi = bounds
    indptr, indices, data = costs.indptr, costs.indices, costs.data
    n_groups = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=n_groups)
    members = [list(np.flatnonzero(labels == g)) for g in range(n_groups)]
    for _ in range(MAX_SWEEPS):
        moved = False
        for u in range(costs.shape[0]):
            row = slice(indptr[u], indptr[u + 1])
            lab = labels[indices[row]]
            cost = linkage_cost(np.bincount(lab, weights=data[row], minlength=n_groups),
                                np.bincount(lab, minlength=n_groups))
            a = int(labels[u])
            b = int(np.argmin(cost))
            if b == a or not cost[b] < MOVE_GAIN * cost[a]:
                continue
            if counts[a] <= lo or counts[b] >= hi:
                continue
            if not connected_without(members[a], u, indptr, indices):
                continue
            labels[u] = b
            counts[a] -= 1
            counts[b] += 1
            members[a].remove(u)
            members[b].append(u)
            moved = True
        if not moved:
            break
    return labels


def linkage_growing(
    y: np.ndarray,
    costs: sp.csr_matrix,
    components: np.ndarray,
    n_groups: Callable[[int], int],
    bounds: tuple[int, int],
    *,
    seed: int = 0,
    refine: bool = True,
) -> list[np.ndarray]:
    """Groups of a scored graph by average linkage (see the module docstring).

    Parameters
    ----------
    y : ndarray, shape (n, d)
        Embedded descriptors (only for jumps across a region's cut-off frontier).
    costs : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric; the positive cost of every graph edge (its sparsity is the graph).
    components : ndarray of int, shape (n,)
        Connected component of every node (0..c-1), each to be split on its own.
    n_groups : callable
        Number of groups of a component of the given size.
    bounds : (int, int)
        ``(lo, hi)`` size bounds the refinement keeps.
    seed : int
        Random tie-break order of equal costs.
    refine : bool
        Run the refinement moves.

    Returns
    -------
    list of ndarray of int64
        Every node exactly once, each group sorted, groups ordered by smallest member.
    """
    n = costs.shape[0]
    costs = sp.csr_matrix(costs)
    tiebreak = np.random.default_rng(seed).permutation(n)
    free = np.ones(n, dtype=bool)
    labels = np.empty(n, dtype=np.int64)
    done = 0
    for comp in range(int(components.max()) + 1):
        nodes = np.flatnonzero(components == comp)
        m = n_groups(nodes.size)
        q, r = divmod(nodes.size, m)
        for region in _grow_component(y, costs, nodes, [q + 1] * r + [q] * (m - r),
                                      tiebreak, free):
            labels[region] = done
            done += 1
    if refine:
        labels = _refine(costs, labels, bounds)
    groups = [np.flatnonzero(labels == c).astype(np.int64) for c in range(done)]
    groups = [g for g in groups if g.size]
    groups.sort(key=lambda g: int(g[0]))
    return groups
