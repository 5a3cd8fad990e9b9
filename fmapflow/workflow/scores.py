"""Match scores for the level-1 grouping (``Config.grouping="rigid"``).

The D2 kNN graph of region growing (:func:`fmapflow.network.grouping.grouping_graph`)
links each shape to a few others; every linked pair gets the residual of a *light* rigid
alignment (:func:`fmapflow.maps.rigid.align_pairs` on 128 surface points: about 1.6 ms a
pair and 10 ms a shape on one core, against 5 ms and 25 ms at the matcher's settings), and
region growing then compares shapes by these scores
(:mod:`fmapflow.network.linkage`).  A similarity alignment tells a chair from a table or a
stool, and a human from a four-legged animal, far better than a histogram of distances.

Tasks get batches of pairs whose shapes lie close together in a reverse Cuthill-McKee
order of the graph, so that each task loads few shapes besides the ones it scores.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from ..errors import ShapeError
from ..geometry import load_shape
from ..log import get_logger
from ..maps.rigid import align_pairs, rigid_shape
from .allocator import worker_task

__all__ = ["ALIGN_OPTIONS", "SHAPE_OPTIONS", "edge_batches", "score_edges_task"]

log = get_logger("fmapflow.workflow.scores")

#: :func:`~fmapflow.maps.rigid.rigid_shape` options of the scores (light: the residual
#: only has to rank shapes, not to map them).
SHAPE_OPTIONS = {"n_points": 128, "grid_cells": 16}
#: :func:`~fmapflow.maps.rigid.align_pairs` options of the scores.
ALIGN_OPTIONS = {"icp_points": 64, "coarse_points": 16, "icp_iterations": 4, "n_refine": 2}


def edge_batches(edges: np.ndarray, n: int, *, batch_shapes: int = 64) -> list[np.ndarray]:
    """Split scored pairs into task batches of nearby shapes.

    Shapes are put in reverse Cuthill-McKee order of the graph (neighbours get close
    ranks); a pair belongs to the block of ``batch_shapes`` ranks holding its lower-ranked
    end.  So a task scores the pairs of about ``batch_shapes`` shapes and loads those
    shapes plus the neighbours just outside its block.

    Parameters
    ----------
    edges : ndarray of int, shape (E, 2)
    n : int
        Number of shapes.
    batch_shapes : int

    Returns
    -------
    list of ndarray of int64
        Edge row indices of each batch (every row exactly once; empty batches dropped).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(edges) == 0:
        return []
    a = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    order = reverse_cuthill_mckee((a + a.T).tocsr(), symmetric_mode=True)
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    block = np.minimum(rank[edges[:, 0]], rank[edges[:, 1]]) // max(1, int(batch_shapes))
    return [np.flatnonzero(block == b) for b in np.unique(block)]


@worker_task
def score_edges_task(items: list[tuple[str, str]], pairs: np.ndarray, config: dict,
                     storage_options: dict | None = None) -> dict[str, Any]:
    """Rigid alignment residual of every pair (a grouping task).

    Parameters
    ----------
    items : list of (id, path)
        The shapes the pairs refer to.
    pairs : ndarray of int, shape (P, 2)
        Rows ``(a, b)`` index ``items``: the residual of aligning a onto b.
    config : dict
        :class:`~fmapflow.config.Config` as a dict (its ``seed``).
    storage_options : dict, optional
        fsspec options for URLs.

    Returns
    -------
    dict
        ``costs`` (P,) float64 (NaN where a shape could not be loaded or aligned),
        ``failed`` (ids that could not be loaded, with the reason), ``seconds``.
    """
    t0 = time.perf_counter()
    seed = int(config.get("seed", 0))
    data: list = [None] * len(items)
    failed = []
    for k, (sid, path) in enumerate(items):
        try:
            shape = load_shape(path, shape_id=sid, storage_options=storage_options)
            data[k] = rigid_shape(shape, sample_ids=np.zeros(1, dtype=np.int64), seed=seed,
                                  **SHAPE_OPTIONS)
        except ShapeError as exc:  # scanned before: only a file changed since
            failed.append({"id": sid, "reason": exc.reason})
        except Exception as exc:  # one shape must not take the grouping down with it
            failed.append({"id": sid, "reason": f"{type(exc).__name__}: {exc}"})
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    costs = np.full(len(pairs), np.nan)
    ok = np.array([data[a] is not None and data[b] is not None for a, b in pairs], dtype=bool)
    if ok.any():
        have = sorted({int(x) for x in pairs[ok].ravel()})
        local = {g: i for i, g in enumerate(have)}
        sub = np.vectorize(local.__getitem__, otypes=[np.int64])(pairs[ok])
        al = align_pairs([data[g] for g in have], sub.reshape(-1, 2), k=1, **ALIGN_OPTIONS)
        costs[ok] = np.where(al.valid[:, 0], al.residual[:, 0], np.nan)
    return {"costs": costs, "failed": failed, "seconds": time.perf_counter() - t0}
