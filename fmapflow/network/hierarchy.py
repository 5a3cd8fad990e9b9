"""The multi-level hierarchy of paper 3.2 as plain data: which shapes form the level-1
groups, which groups form the groups above, and which latent spaces get an inter-latent
initial map (12).

Level 1 groups shapes by region growing on a kNN graph of their D2 descriptors; level
``l + 1`` groups the level-``l`` groups the same way on their mean descriptors; the top
level is one group.  Solving bottom-up and composing the latent maps (10) gives every shape
a map into one unified latent space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .grouping import group_descriptors, latent_graph, levels_for, region_growing

__all__ = ["Hierarchy", "plan_hierarchy"]


@dataclass(frozen=True)
class Hierarchy:
    """Groups per level and the latent-space pair graph of every upper-level group.

    Attributes
    ----------
    levels : list of list of list of int
        ``levels[0][g]``: shape indices of level-1 group g; ``levels[l][G]`` (l >= 1): the
        level-l group ids that are the members of group G at level l + 1.  The last level
        has exactly one group.
    edges : list of list of list of int
        ``edges[l][G]``: ordered member-position pairs ``[a, b]`` of group G at level
        ``l + 1`` (l >= 1) that get an inter-latent map (12); ``edges[0]`` is empty (level-1
        groups use all ordered shape pairs).
    """

    levels: list[list[list[int]]]
    edges: list[list[list[list[int]]]]

    @property
    def depth(self) -> int:
        return len(self.levels)

    def to_json(self) -> dict:
        return {"levels": self.levels, "edges": self.edges}

    @classmethod
    def from_json(cls, d: dict) -> Hierarchy:
        return cls(levels=d["levels"], edges=d["edges"])


def plan_hierarchy(
    descriptors: np.ndarray,
    *,
    levels: int | None = None,
    group_size: int = 30,
    knn: int = 10,
    latent: str = "knn",
    latent_knn: int = 10,
    seed: int = 0,
    edge_costs: np.ndarray | None = None,
) -> Hierarchy:
    """Plan the hierarchy of a collection from its shape descriptors.

    Parameters
    ----------
    descriptors : ndarray, shape (N, d)
        D2 descriptors of the shapes (:func:`fmapflow.geometry.descriptors.d2_descriptor`).
    levels : int, optional
        Depth (1 = single-level: one group of every shape).  Default
        :func:`~fmapflow.network.grouping.levels_for`.
    group_size : int
        Target group size at every level below the top (paper: 30).
    knn : int
        k of the descriptor kNN graph for region growing.
    latent : {"knn", "complete"}
        Latent-space pair graph of the upper-level groups.
    latent_knn : int
        k of that graph when ``latent="knn"``.
    seed : int
    edge_costs : ndarray, shape (E,), optional
        Match scores of the level-1 grouping graph's pairs
        (:func:`~fmapflow.network.grouping.grouping_graph` with ``group_size`` and ``k =
        knn``), for region growing by average linkage; upper levels group by the mean D2
        descriptors of their groups.

    Returns
    -------
    Hierarchy
    """
    d = np.asarray(descriptors, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] == 0:
        raise InputError(f"descriptors must be a non-empty (N, d) array, got {d.shape}")
    n = d.shape[0]
    depth = levels_for(n, group_size=group_size) if levels is None else int(levels)
    if depth < 1:
        raise InputError(f"levels must be at least 1, got {levels}")
    out: list[list[list[int]]] = []
    edges: list[list[list[list[int]]]] = [[]]
    # level-1 groups of shapes; then groups of groups
    units = d
    for lvl in range(depth):
        if lvl == depth - 1:
            groups = [np.arange(units.shape[0])]
        else:
            groups = region_growing(units, group_size=group_size, k=knn, seed=seed,
                                    edge_costs=edge_costs if lvl == 0 else None)
        out.append([[int(x) for x in g] for g in groups])
        if lvl > 0:
            edges.append([
                [[int(a), int(b)] for a, b in
                 latent_graph(units[np.asarray(g)], graph=latent, k=latent_knn)]
                if len(g) > 1 else []
                for g in groups
            ])
        units = group_descriptors(units, [np.asarray(g) for g in groups])
    return Hierarchy(levels=out, edges=edges)
