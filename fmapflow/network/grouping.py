"""Sub-collection generation for the multi-level algorithm (paper section 3.2).

Huang, Wang, Guibas 2014 split a large collection into sub-collections of about 30 shapes
by "a k-nearest neighbor graph with respect to the D2 shape descriptor and region
growing"; each sub-collection gets its own latent space, and the latent spaces are then
joined by the single-level algorithm at the next level.  This module holds that grouping,
on plain arrays (no Dask, no files):

:func:`knn_graph`
    Symmetric kNN graph with descriptor distances as edge weights.
:func:`region_growing`
    Partition of the shapes into connected groups of about ``group_size``.
:func:`group_descriptors`
    One descriptor per group (the mean), to group the latent spaces at the next level.
:func:`levels_for`
    Default depth of the hierarchy for ``n`` shapes.
:func:`latent_graph`
    Which ordered pairs of latent spaces get an initial map (12) at the next level.

Distance
    Euclidean (L2) distance between descriptor vectors, by default on the Hellinger
    embedding ``sqrt(h)`` of the histograms (``metric="hellinger"``): for probability
    histograms such as D2 (:func:`fmapflow.geometry.descriptors.d2_descriptor`),
    ``||sqrt(h) - sqrt(g)||_2`` is the Hellinger distance (times sqrt 2), a true metric
    that, unlike plain L2, does not let the few tall bins dominate, and that for small
    differences equals the chi-squared distance up to a constant
    (``sum (h - g)^2 / (h + g)``, the usual histogram distance) while staying Euclidean:
    KD-trees, centroids and the k-means refinement below are all exact in it.
    ``metric="euclidean"`` uses the vectors as given (any real features).

Group sizes (guaranteed, for every ``group_size`` g >= 1)
    Let ``lo = ceil(g / 2)`` and ``hi = floor(3 g / 2)``.  If ``N < 1.5 g`` there is one
    group of all ``N`` shapes (so ``N`` can be below ``lo``).  Otherwise every group has
    between ``lo`` and ``hi`` shapes (15 to 45 for g = 30), and there are at least
    ``round(N / g)`` groups (more only when the kNN graph falls apart into several large
    components, each of which is grouped on its own).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import InputError
from .linkage import connected_without as _connected_without
from .linkage import linkage_growing

__all__ = [
    "group_descriptors",
    "group_size_bounds",
    "grouping_graph",
    "knn_graph",
    "latent_graph",
    "levels_for",
    "region_growing",
]

Metric = Literal["hellinger", "euclidean"]

#: Smallest stored edge weight: zero distances (duplicate descriptors) are stored as this,
#: so that the edge survives sparse arithmetic, which drops explicit zeros.
_MIN_WEIGHT = float(np.finfo(np.float64).tiny)

#: Largest number of refinement sweeps of :func:`region_growing`.
_MAX_SWEEPS = 20


# --------------------------------------------------------------------------------------
# validation and embedding


def _check_descriptors(descriptors: np.ndarray, name: str = "descriptors") -> np.ndarray:
    x = np.asarray(descriptors)
    if x.ndim != 2:
        raise InputError(f"{name} must be a 2-D array (n, d), got shape {x.shape}")
    if x.shape[0] < 1 or x.shape[1] < 1:
        raise InputError(f"{name} must have at least one row and one column, got {x.shape}")
    if not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
        raise InputError(f"{name} must be real numbers, got dtype {x.dtype}")
    x = x.astype(np.float64)
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise InputError(
            f"{name} has non-finite values (NaN or inf) in {rows.size} row(s), "
            f"first: {rows[:5].tolist()}"
        )
    return x


def _check_int(value: int, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _embed(x: np.ndarray, metric: str, name: str = "descriptors") -> np.ndarray:
    if metric == "euclidean":
        return x
    if metric == "hellinger":
        if (x < 0).any():
            raise InputError(
                f'{name} has negative entries: metric="hellinger" needs histograms '
                '(use metric="euclidean" for general features)'
            )
        return np.sqrt(x)
    raise InputError(f'metric must be "hellinger" or "euclidean", got {metric!r}')


# --------------------------------------------------------------------------------------
# kNN graph


def _knn_embedded(y: np.ndarray, k: int) -> sp.csr_matrix:
    """Symmetric kNN graph of already embedded points (Euclidean distances)."""
    n = y.shape[0]
    k = min(k, n - 1)
    if k == 0:
        return sp.csr_matrix((n, n), dtype=np.float64)
    dist, idx = cKDTree(y).query(y, k=k + 1)
    dist = np.atleast_2d(dist)
    idx = np.atleast_2d(idx)
    # Drop the query point itself; with duplicates it need not come first, and it may be
    # missing from the list altogether (then drop the farthest neighbour instead).
    own = idx == np.arange(n)[:, None]
    missing = ~own.any(axis=1)
    own[missing, -1] = True
    keep = ~own
    rows = np.repeat(np.arange(n), k)
    cols = idx[keep]
    w = np.maximum(dist[keep], _MIN_WEIGHT)
    a = sp.csr_matrix((w, (rows, cols)), shape=(n, n))
    return a.maximum(a.T).tocsr()


def knn_graph(
    descriptors: np.ndarray, *, k: int = 10, metric: Metric = "hellinger"
) -> sp.csr_matrix:
    """Symmetric k-nearest-neighbour graph of descriptors.

    Node i is joined to its ``k`` nearest other descriptors, and the union of both
    directions is kept (so degrees are at least ``min(k, n - 1)``).

    Parameters
    ----------
    descriptors : ndarray, shape (n, d)
        One descriptor per shape (e.g. D2 histograms).
    k : int
        Number of neighbours (clipped to ``n - 1``).
    metric : {"hellinger", "euclidean"}
        Distance, see the module docstring; ``"hellinger"`` needs non-negative entries.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
        Symmetric, empty diagonal; entry (i, j) is the distance between i and j (a zero
        distance is stored as the smallest positive float so that the edge is kept).

    Raises
    ------
    InputError
        Not a 2-D finite real array, ``k < 1``, unknown metric, negative histogram entries.
    """
    x = _check_descriptors(descriptors)
    k = _check_int(k, "k", 1)
    return _knn_embedded(_embed(x, metric), k)


# --------------------------------------------------------------------------------------
# region growing


def group_size_bounds(group_size: int) -> tuple[int, int]:
    """Bounds ``(lo, hi) = (ceil(g / 2), floor(3 g / 2))`` guaranteed by region growing.

    Parameters
    ----------
    group_size : int
        Target size g >= 1.

    Returns
    -------
    (int, int)
        Every group of :func:`region_growing` has between ``lo`` and ``hi`` members,
        except the single group of a collection of fewer than ``1.5 g`` shapes.
    """
    g = _check_int(group_size, "group_size", 1)
    return (g + 1) // 2, (3 * g) // 2


def _n_groups(n: int, g: int) -> int:
    """``max(1, round(n / g))`` with halves rounded up."""
    return max(1, (2 * n + g) // (2 * g))


def _merge_small_components(
    y: np.ndarray, labels: np.ndarray, lo: int
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Join every component of fewer than ``lo`` nodes to its nearest other component.

    Returns the new labels (0..c-1, numbered by smallest member) and the joining edges
    (the shortest pair between the small component and the rest).
    """
    n = y.shape[0]
    tree = cKDTree(y)
    edges: list[tuple[int, int]] = []
    while True:
        _, labels = np.unique(labels, return_inverse=True)
        sizes = np.bincount(labels)
        small = np.flatnonzero(sizes < lo)
        if sizes.size == 1 or small.size == 0:
            break
        parent = np.arange(sizes.size)

        def find(a: int, parent: np.ndarray = parent) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = int(parent[a])
            return a

        for c in small:
            members = np.flatnonzero(labels == c)
            # Fewer than lo members: among the lo + 1 nearest points of each member there
            # is one outside, and the nearest outside point is among them.
            kq = min(n, members.size + 1)
            dist, idx = tree.query(y[members], k=kq)
            dist = dist.reshape(members.size, kq)
            idx = idx.reshape(members.size, kq)
            outside = labels[idx] != c
            dist = np.where(outside, dist, np.inf)
            r, q = np.unravel_index(int(np.argmin(dist)), dist.shape)
            i, j = int(members[r]), int(idx[r, q])
            a, b = find(int(c)), find(int(labels[j]))
            if a != b:
                parent[max(a, b)] = min(a, b)
                edges.append((i, j))
        labels = np.array([find(int(c)) for c in labels])
    # number components by their smallest member
    first = np.full(labels.max() + 1, n)
    np.minimum.at(first, labels, np.arange(n))
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[labels], edges


def _grow(
    y: np.ndarray,
    nodes: np.ndarray,
    sizes: list[int],
    indptr: np.ndarray,
    indices: np.ndarray,
    tiebreak: np.ndarray,
) -> list[list[int]]:
    """Sequential region growing inside one connected node set, with exact sizes."""
    unassigned = np.zeros(y.shape[0], dtype=bool)
    unassigned[nodes] = True
    remaining = set(nodes.tolist())
    groups: list[list[int]] = []

    def pick(cands: np.ndarray, target: np.ndarray, far: bool) -> int:
        d = ((y[cands] - target) ** 2).sum(axis=1)
        key = np.lexsort((tiebreak[cands], -d if far else d))
        return int(cands[key[0]])

    for size in sizes:
        rest = np.fromiter(sorted(remaining), dtype=np.int64)
        # Seed at the periphery of what is left (farthest from its centroid), so that the
        # regions eat the collection from the outside in and leave no scattered scraps.
        seed = pick(rest, y[rest].mean(axis=0), far=True)
        region = [seed]
        unassigned[seed] = False
        remaining.discard(seed)
        total = y[seed].copy()
        frontier: set[int] = set()
        while len(region) < size:
            last = region[-1]
            nb = indices[indptr[last] : indptr[last + 1]]
            frontier.update(nb[unassigned[nb]].tolist())
            frontier.discard(last)
            if frontier:
                cands = np.fromiter(frontier, dtype=np.int64)
            else:  # cut off by earlier regions: jump to the nearest free node
                cands = np.fromiter(remaining, dtype=np.int64)
            # add the free neighbour nearest to the region's centroid
            nxt = pick(cands, total / len(region), far=False)
            region.append(nxt)
            unassigned[nxt] = False
            remaining.discard(nxt)
            frontier.discard(nxt)
            total += y[nxt]
        groups.append(region)
    return groups


def _refine(
    y: np.ndarray,
    labels: np.ndarray,
    lo: int,
    hi: int,
    indptr: np.ndarray,
    indices: np.ndarray,
) -> np.ndarray:
    """Hartigan k-means moves restricted to graph neighbours, sizes kept in [lo, hi].

    A node moves from group a to the neighbouring group b that most decreases the
    within-group sum of squared distances (gain ``n_a/(n_a-1) |x-c_a|^2 -
    n_b/(n_b+1) |x-c_b|^2 > 0``), if a keeps at least ``lo`` and b at most ``hi`` members
    and a stays connected.  Every move strictly decreases the objective, so it stops.
    """
    n_groups = int(labels.max()) + 1
    counts = np.bincount(labels, minlength=n_groups).astype(np.float64)
    sums = np.zeros((n_groups, y.shape[1]))
    np.add.at(sums, labels, y)
    members = [list(np.flatnonzero(labels == g)) for g in range(n_groups)]
    rows = np.repeat(np.arange(y.shape[0]), np.diff(indptr))
    sq = (y**2).sum(axis=1)
    for _ in range(_MAX_SWEEPS):
        # Screen all (node, neighbouring group) pairs at once with the current centroids;
        # only nodes with a positive gain are re-examined one by one (with exact updates).
        cent = sums / np.maximum(counts, 1)[:, None]
        csq = (cent**2).sum(axis=1)
        la, lb = labels[rows], labels[indices]
        d_a = sq[rows] - 2 * np.einsum("ij,ij->i", y[rows], cent[la]) + csq[la]
        d_b = sq[rows] - 2 * np.einsum("ij,ij->i", y[rows], cent[lb]) + csq[lb]
        na, nb_ = counts[la], counts[lb]
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = na / (na - 1) * d_a - nb_ / (nb_ + 1) * d_b
        ok = (la != lb) & (na > lo) & (nb_ < hi) & (gain > 0)
        todo = np.unique(rows[ok])
        moved = False
        for i in todo.tolist():
            a = int(labels[i])
            if counts[a] <= lo:
                continue
            nb = indices[indptr[i] : indptr[i + 1]]
            cand = np.unique(labels[nb])
            cand = cand[(cand != a) & (counts[cand] < hi)]
            if cand.size == 0:
                continue
            x = y[i]
            na = counts[a]
            cost_a = na / (na - 1) * ((x - sums[a] / na) ** 2).sum()
            nbs = counts[cand]
            cost_b = nbs / (nbs + 1) * ((x - sums[cand] / nbs[:, None]) ** 2).sum(axis=1)
            gain = cost_a - cost_b
            best = int(np.argmax(gain))
            if gain[best] <= 1e-12 * max(cost_a, 1e-300):
                continue
            if not _connected_without(members[a], i, indptr, indices):
                continue
            b = int(cand[best])
            labels[i] = b
            counts[a] -= 1
            counts[b] += 1
            sums[a] -= x
            sums[b] += x
            members[a].remove(i)
            members[b].append(i)
            moved = True
        if not moved:
            break
    return labels


def _growth_graph(y: np.ndarray, k: int, lo: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Step 1 of :func:`region_growing`: the kNN graph of the embedded descriptors with
    the components below ``lo`` nodes joined, and the component labels."""
    n = y.shape[0]
    a = _knn_embedded(y, k)
    _, labels = connected_components(a, directed=False)
    labels, extra = _merge_small_components(y, labels, lo)
    if extra:
        e = np.array(extra)
        d = np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1)
        a = a.maximum(_symmetric(n, e, d)).tocsr()
    return a, labels


def _symmetric(n: int, pairs: np.ndarray, w: np.ndarray) -> sp.csr_matrix:
    """Symmetric (n, n) matrix with weight ``w`` on each pair (kept if zero)."""
    w = np.maximum(np.asarray(w, dtype=np.float64), _MIN_WEIGHT)
    i, j = pairs[:, 0], pairs[:, 1]
    return sp.csr_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(n, n))


def _pairs(a: sp.csr_matrix) -> np.ndarray:
    """The edges of a symmetric graph, each once as ``(i, j)``, ``i < j``, sorted."""
    u = sp.triu(a, k=1).tocoo()
    e = np.stack([u.row, u.col], axis=1).astype(np.int64)
    return e[np.lexsort((e[:, 1], e[:, 0]))]


def grouping_graph(
    descriptors: np.ndarray,
    *,
    group_size: int = 30,
    k: int = 10,
    metric: Metric = "hellinger",
) -> np.ndarray:
    """The shape pairs that :func:`region_growing` links: its kNN graph plus the edges
    joining small components (step 1), each pair once.

    These are the pairs a match score is needed for (``edge_costs`` of
    :func:`region_growing`): ``O(n k)`` of them.

    Parameters
    ----------
    descriptors, group_size, k, metric
        As for :func:`region_growing`.

    Returns
    -------
    ndarray of int64, shape (E, 2)
        Rows ``(i, j)`` with ``i < j``, sorted; empty when one group is made.
    """
    x = _check_descriptors(descriptors)
    g = _check_int(group_size, "group_size", 1)
    k = _check_int(k, "k", 1)
    y = _embed(x, metric)
    if _n_groups(y.shape[0], g) == 1:
        return np.empty((0, 2), dtype=np.int64)
    a, _ = _growth_graph(y, k, group_size_bounds(g)[0])
    return _pairs(a)


def _edge_cost_matrix(a: sp.csr_matrix, costs) -> sp.csr_matrix:
    """Symmetric sparse matrix of ``costs`` on the edges of ``a`` (in
    :func:`grouping_graph` order); failed scores (NaN, inf) cost twice the largest."""
    e = _pairs(a)
    c = np.asarray(costs, dtype=np.float64).ravel()
    if c.shape != (len(e),):
        raise InputError(f"edge_costs must have one value per edge of grouping_graph "
                         f"({len(e)}), got shape {np.shape(costs)}")
    ok = np.isfinite(c)
    if (c[ok] < 0).any():
        raise InputError("edge_costs must be non-negative")
    top = float(c[ok].max()) if ok.any() else 1.0
    return _symmetric(a.shape[0], e, np.where(ok, c, 2.0 * top if top > 0 else 1.0))


def region_growing(
    descriptors: np.ndarray,
    *,
    group_size: int = 30,
    k: int = 10,
    seed: int = 0,
    metric: Metric = "hellinger",
    refine: bool = True,
    edge_costs: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Partition shapes into groups of similar shapes of about ``group_size``.

    1. Build the :func:`knn_graph`.  Components with fewer than ``ceil(g/2)`` nodes are
       joined to their nearest other component by the shortest edge between them.
    2. Each resulting component of ``c`` nodes is split into ``round(c / g)`` (at least
       one) groups of sizes ``floor`` / ``ceil`` of ``c / round(c / g)``, grown one at a
       time: the seed is the free node farthest from the centroid of the free nodes of
       the component, and the region repeatedly absorbs the free graph neighbour nearest
       to its centroid (jumping to the nearest free node only if no free neighbour is
       left).
    3. With ``refine``, single nodes then move to a neighbouring group whose centroid
       fits them better (k-means moves of Hartigan), keeping sizes within the bounds and
       groups connected.

    Parameters
    ----------
    descriptors : ndarray, shape (n, d)
        One descriptor per shape (D2 histograms, or group means from
        :func:`group_descriptors`).
    group_size : int
        Target group size g (the paper uses about 30).
    k : int
        Neighbours of the kNN graph.
    seed : int
        Seeds the random tie-break order of equal distances (duplicates); apart from ties
        the result does not depend on it.  The result is a deterministic function of the
        inputs.
    metric : {"hellinger", "euclidean"}
        Distance, see the module docstring.
    refine : bool
        Run step 3.
    edge_costs : ndarray, shape (E,), optional
        A dissimilarity of every edge of :func:`grouping_graph` (same arguments, same
        order), e.g. a cheap match score of the two shapes.  Steps 2-3 then compare
        shapes by these costs instead of descriptor centroids (average linkage,
        :func:`fmapflow.network.linkage.linkage_growing`); the graph, the component
        split and the size bounds stay those of the descriptors.

    Returns
    -------
    list of ndarray of int64
        The groups: every index 0..n-1 exactly once, each group sorted, groups ordered by
        their smallest member.  Sizes: one group if ``n < 1.5 g``; otherwise each
        between ``ceil(g/2)`` and ``floor(3g/2)`` (:func:`group_size_bounds`).  Groups are
        connected in the kNN graph (plus the joining edges of step 1) whenever the
        greedy growth did not have to jump; refinement never disconnects a group.

    Raises
    ------
    InputError
        Invalid descriptors or options.
    """
    x = _check_descriptors(descriptors)
    g = _check_int(group_size, "group_size", 1)
    k = _check_int(k, "k", 1)
    seed = _check_int(seed, "seed", 0)
    y = _embed(x, metric)
    n = y.shape[0]
    if _n_groups(n, g) == 1:
        return [np.arange(n, dtype=np.int64)]
    lo, hi = group_size_bounds(g)
    a, labels = _growth_graph(y, k, lo)
    if edge_costs is not None:
        return linkage_growing(y, _edge_cost_matrix(a, edge_costs), labels,
                               lambda c: _n_groups(c, g), (lo, hi), seed=seed, refine=refine)
    indptr, indices = a.indptr, a.indices
    tiebreak = np.random.default_rng(seed).permutation(n)
    out = np.empty(n, dtype=np.int64)
    n_done = 0
    for comp in range(int(labels.max()) + 1):
        nodes = np.flatnonzero(labels == comp)
        m = _n_groups(nodes.size, g)
        q, r = divmod(nodes.size, m)
        sizes = [q + 1] * r + [q] * (m - r)
        for region in _grow(y, nodes, sizes, indptr, indices, tiebreak):
            out[region] = n_done
            n_done += 1
    if refine:
        out = _refine(y, out, lo, hi, indptr, indices)
    groups = [np.flatnonzero(out == c).astype(np.int64) for c in range(n_done)]
    groups = [grp for grp in groups if grp.size]
    groups.sort(key=lambda grp: int(grp[0]))
    return groups


# --------------------------------------------------------------------------------------
# next level


def group_descriptors(descriptors: np.ndarray, groups: list[np.ndarray]) -> np.ndarray:
    """Mean descriptor of each group, the descriptor of its latent space at the next level.

    The mean of histograms is a histogram, so the result can be grouped again with
    :func:`region_growing` (same metric) and linked with :func:`latent_graph`.

    Parameters
    ----------
    descriptors : ndarray, shape (n, d)
    groups : list of array_like of int
        Non-empty index arrays into the rows of ``descriptors`` (need not be a partition).

    Returns
    -------
    ndarray, shape (len(groups), d)
    """
    x = _check_descriptors(descriptors)
    if len(groups) == 0:
        raise InputError("groups is empty")
    out = np.empty((len(groups), x.shape[1]))
    for c, grp in enumerate(groups):
        idx = np.asarray(grp)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise InputError(f"group {c} must be a non-empty 1-D integer array")
        if idx.min() < 0 or idx.max() >= x.shape[0]:
            raise InputError(f"group {c} has indices outside 0..{x.shape[0] - 1}")
        out[c] = x[idx].mean(axis=0)
    return out


def levels_for(n: int, *, group_size: int = 30) -> int:
    """Default number of levels of the hierarchy for ``n`` shapes.

    Level 1 solves the shapes in groups; each further level groups the latent spaces of
    the level below; the top level is a single solve.  Starting from ``m = n``, each level
    replaces ``m`` by ``round(m / g)`` (the number of groups :func:`region_growing` makes)
    until one group is left: ``1`` if ``n < 1.5 g`` (single-level algorithm), and in
    general about the smallest L with ``n < 1.5 g^L`` (exactly, with the rounding).  For
    g = 30: 1 up to 44 shapes, 2 from 45 to 1334 (300 -> 10 groups -> 2 levels), 3 from
    1335 to 40034 (8401 -> 280 groups -> 9 groups -> 3 levels), 4 beyond.

    Parameters
    ----------
    n : int
        Number of shapes, >= 1.
    group_size : int
        Target group size g.

    Returns
    -------
    int
    """
    n = _check_int(n, "n", 1)
    g = _check_int(group_size, "group_size", 1)
    if g == 1:
        return 1  # groups of one shape never shrink the problem
    levels, m = 1, n
    while _n_groups(m, g) > 1:
        m = _n_groups(m, g)
        levels += 1
    return levels


def _connect(y: np.ndarray, a: sp.csr_matrix) -> sp.csr_matrix:
    """Add the shortest edges between components until the graph is connected (Boruvka)."""
    a = a.tolil()
    n_comp, labels = connected_components(a.tocsr(), directed=False)
    while n_comp > 1:
        for c in range(n_comp):
            inside = labels == c
            members = np.flatnonzero(inside)
            others = np.flatnonzero(~inside)
            dist, idx = cKDTree(y[others]).query(y[members], k=1)
            r = int(np.argmin(dist))
            i, j = int(members[r]), int(others[idx[r]])
            w = max(float(dist[r]), _MIN_WEIGHT)
            a[i, j] = w
            a[j, i] = w
        n_comp, labels = connected_components(a.tocsr(), directed=False)
    return a.tocsr()


def latent_graph(
    group_descriptors: np.ndarray,
    *,
    graph: Literal["knn", "complete"] = "knn",
    k: int = 10,
    metric: Metric = "hellinger",
) -> np.ndarray:
    """Ordered pairs of latent spaces that get an initial map (12) at the next level.

    Parameters
    ----------
    group_descriptors : ndarray, shape (m, d)
        One descriptor per latent space (:func:`group_descriptors`).
    graph : {"knn", "complete"}
        ``"complete"``: all ordered pairs (``m (m - 1)``), the paper's single-level choice.
        ``"knn"``: the symmetric :func:`knn_graph`, made connected by adding the shortest
        edges between its components, each edge in both directions.  With the default
        ``k = 10`` a sub-collection of 30 latent spaces gets every space linked to at
        least 10 of its 29 peers (about half of all pairs, diameter 2-3), dense enough for
        the low-rank recovery, at about half the cost of (12) on the complete graph; for
        ``m <= k + 1`` it is the complete graph.
    k : int
        Neighbours for ``"knn"``.
    metric : {"hellinger", "euclidean"}
        Distance for ``"knn"``.

    Returns
    -------
    ndarray of int64, shape (P, 2)
        Rows ``(k, l)`` with ``k != l``, sorted; ``(l, k)`` is present whenever ``(k, l)``
        is; the graph is connected.  Empty ``(0, 2)`` when ``m == 1``.
    """
    x = _check_descriptors(group_descriptors, "group_descriptors")
    k = _check_int(k, "k", 1)
    m = x.shape[0]
    if graph == "complete":
        i, j = np.nonzero(~np.eye(m, dtype=bool))
    elif graph == "knn":
        y = _embed(x, metric, "group_descriptors")
        a = _connect(y, _knn_embedded(y, k)).tocoo()
        i, j = a.row, a.col
    else:
        raise InputError(f'graph must be "knn" or "complete", got {graph!r}')
    pairs = np.stack([i, j], axis=1).astype(np.int64).reshape(-1, 2)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return np.ascontiguousarray(pairs[order])
