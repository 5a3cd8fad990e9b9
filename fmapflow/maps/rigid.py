"""Initial point correspondences for man-made shapes: similarity alignment + nearest neighbours.

Man-made shapes of one class (chairs, tables, ...) are, up to a similarity transform, close
to each other part by part, so a good initial map for the network is: align the source
onto the target with a rotation, a translation and a uniform scale, then send each source
sample to the nearest target vertex.  The functional-map network then repairs the pairs
this gets wrong.

Pipeline
--------
1. :func:`rigid_shape` precomputes, once per shape, a :class:`RigidShape`: the exact
   area-weighted centroid, covariance and principal axes of the surface, an area-weighted
   random surface sample in a *normalized frame* (centred at the centroid and divided by the
   RMS radius of the surface), a k-d tree and a nearest-point voxel grid over that sample,
   and the 60 farthest-point sample vertices (:func:`fmapflow.geometry.sample_vertices`).
2. :func:`align_pairs` (many pairs, vectorized; the fast path) and :func:`align_pair` /
   :func:`align_pair_candidates` (one pair) search over initial poses.  The identity
   rotation comes first (repository shapes are usually upright and facing one way), from
   14 translation / scale starts (:data:`START_LABELS`: centroids or bounding-box sides
   aligned, RMS-normalized or input units), which matter under partial similarity.  Then,
   for the pairs the identity fits badly (``candidates="auto"``) or for all, the 24 proper
   rotations mapping the principal axes of the source onto those of the target in any
   order and with any signs (the rotation group of the cube; reflections are excluded),
   each optionally also tilted by 45 degrees about each axis (96).  Every start runs a
   short *coarse* ICP, the best distinct ones the *fine* ICP, and the preferred distinct
   results (lowest residual, the identity first among near-ties) are polished and
   returned, best first.
3. :func:`pair_correspondences` / :func:`rigid_correspondences` map the source samples
   through the alignment and take the nearest target vertex, optionally marking samples
   far from the target surface as ``-1`` ("no counterpart", a zero function downstream).

ICP
---
Point-to-point, symmetric and trimmed, in the normalized frames (``y_n = s R x_n + t``): in
every iteration the source points are matched to their nearest target points *and* the
target points to their nearest source points; in each direction the worst ``trim`` fraction
of the pairs is dropped, since under partial similarity (a stool against a chair) some
parts have no counterpart; then the similarity is refitted to both pair sets in closed form
(weighted Kabsch, reflections excluded; the same fit as ``trimesh.registration.procrustes``,
batched).  The scale is the symmetric estimate ``sqrt(var(b) / var(a))`` of the matched
sets: swapping the shapes inverts it exactly, whereas the least-squares (Umeyama) scale
shrinks with noisy matches (regression dilution).  The *residual* of an alignment is
the trimmed RMS nearest-point distance, averaged over the two directions, in units of the
target's RMS radius.

Speed
-----
A k-d tree query costs ~1 us per point and cannot be batched across shapes, so the ICP looks
nearest points up in a voxel grid per shape instead (~20 ns per point): every cell stores
the sample point nearest to its centre, found by a Euclidean distance transform of the
occupied cells and two steps of descent over the points' precomputed neighbours.  Distances
are computed exactly to the point found.  The coarse and fine stages use the grid alone
(error up to about one voxel); the polish adds one descent step per look-up (nearly exact)
or uses the tree.  All starts of a batch of pairs run as one array program, so the cost per
pair is a few ms (see ``benchmarks/bench_rigid.py``).  The exact vertex tree gives the
correspondences.

Modules
-------
:mod:`fmapflow.maps.rigid_data` (per-shape data, voxel-grid look-ups),
:mod:`fmapflow.maps.rigid_store` (array packing for stores),
:mod:`fmapflow.maps.rigid_icp` (starts, ICP, similarity fit) and
:mod:`fmapflow.maps.rigid_align` (the search); everything public is importable from here.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .rigid_align import (
    Alignment,
    PairAlignments,
    align_pair,
    align_pair_candidates,
    align_pairs,
)
from .rigid_data import RigidShape, rigid_shape, surface_moments
from .rigid_data import _Stack as _Stack  # re-exported: tests import it from here
from .rigid_icp import START_LABELS, axis_rotations
from .rigid_icp import _fit_similarity as _fit_similarity  # re-exported for the tests
from .rigid_store import RIGID_ARRAY_NAMES, rigid_shape_from_arrays, rigid_shapes_to_arrays

__all__ = [
    "RigidShape",
    "Alignment",
    "PairAlignments",
    "START_LABELS",
    "rigid_shape",
    "rigid_shapes_to_arrays",
    "RIGID_ARRAY_NAMES",
    "rigid_shape_from_arrays",
    "surface_moments",
    "axis_rotations",
    "align_pairs",
    "align_pair",
    "align_pair_candidates",
    "pair_correspondences",
    "rigid_correspondences",
    "nearest_vertices",
]


# --------------------------------------------------------------------------------------
# Correspondences
# --------------------------------------------------------------------------------------


def nearest_vertices(
    dst: RigidShape, points: np.ndarray, *, max_distance: float | None = None,
    return_distance: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Nearest vertex of ``dst`` to every point (``dst``'s normalized frame).

    Parameters
    ----------
    dst : RigidShape
    points : ndarray, shape (n, 3)
        Mapped source samples, in ``dst``'s normalized frame.
    max_distance : float, optional
        Points farther than this from the surface (target RMS radii) get ``-1``.
    return_distance : bool
        Also return the distances to the surface (to the nearer of the vertices and the
        surface sample).

    Returns
    -------
    ids : ndarray of int64, shape (n,)
    distance : ndarray, shape (n,)
        Only with ``return_distance``.
    """
    dist, ids = dst.vertex_tree.query(points)
    ids = ids.astype(np.int64)
    if max_distance is not None or return_distance:
        # vertices are sparse on large flat faces: the surface sample fills them in
        dist = np.minimum(dist, dst.tree.query(points)[0])
    if max_distance is not None:
        ids[dist > max_distance] = -1
    return (ids, dist) if return_distance else ids


def rigid_correspondences(
    src: RigidShape,
    dst: RigidShape,
    alignment: Alignment | None = None,
    *,
    max_distance: float | None = None,
    return_distance: bool = False,
    **options,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Target vertex of every source sample: the nearest target vertex after alignment.

    Parameters
    ----------
    src, dst : RigidShape
    alignment : Alignment, optional
        Default: :func:`align_pair` with ``options``.
    max_distance : float, optional
        Samples whose aligned position is farther than this from the target surface (in
        target RMS radii) get ``-1``, "no counterpart".  Default: off.
    return_distance : bool
        Also return the distances to the target surface.
    **options
        Keyword options of :func:`align_pairs` (only used when ``alignment`` is None).

    Returns
    -------
    ids : ndarray of int64, shape (k,)
        Target vertex for each of ``src.sample_ids`` (or -1).
    distance : ndarray, shape (k,)
        Only if ``return_distance``: distance of each aligned sample to the target surface
        (to the nearer of the target's vertices and surface points), target RMS radii.
    """
    if alignment is None:
        alignment = align_pair(src, dst, **options)
    y = dst.normalize(alignment.apply(src.denormalize(src.sample_points)))
    return nearest_vertices(dst, y, max_distance=max_distance,
                            return_distance=return_distance)


def pair_correspondences(
    shapes: Sequence[RigidShape],
    pairs: np.ndarray,
    alignments: PairAlignments | None = None,
    *,
    candidate: int = 0,
    max_distance: float | None = None,
    **options,
) -> list[np.ndarray]:
    """Sample correspondences of many pairs (see :func:`rigid_correspondences`).

    Parameters
    ----------
    shapes : sequence of RigidShape
    pairs : array of int, shape (P, 2)
    alignments : PairAlignments, optional
        Default: :func:`align_pairs` of ``shapes, pairs`` with ``options``.
    candidate : int
        Which alignment of each pair to use (0 = best); pairs without it get all ``-1``.
    max_distance : float, optional
        See :func:`rigid_correspondences`.

    Returns
    -------
    list of ndarray of int64
        Per pair, the target vertex of every sample of the source (``shapes[i].sample_ids``
        order), or -1.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if alignments is None:
        alignments = align_pairs(shapes, pairs, k=candidate + 1, **options)
    elif not np.array_equal(alignments.pairs, pairs):
        raise ValueError("alignments were computed for other pairs")
    out: list[np.ndarray] = [np.empty(0, dtype=np.int64)] * len(pairs)
    valid = alignments.valid[:, candidate]
    # one vertex-tree query per target shape over all the pairs that map into it
    for j in np.unique(pairs[:, 1]):
        rows = np.flatnonzero(pairs[:, 1] == j)
        dst = shapes[j]
        ys = []
        for p in rows:
            src = shapes[pairs[p, 0]]
            if valid[p]:
                x = src.denormalize(src.sample_points)
                ys.append(dst.normalize(alignments.alignment(p, candidate).apply(x)))
            else:
                ys.append(np.full((len(src.sample_ids), 3), np.nan))
        y = np.concatenate(ys)
        good = np.isfinite(y[:, 0])
        ids = np.full(len(y), -1, dtype=np.int64)
        if good.any():
            ids[good] = nearest_vertices(dst, y[good], max_distance=max_distance)
        for p, chunk in zip(rows, np.split(ids, np.cumsum([len(v) for v in ys])[:-1]),
                            strict=True):
            out[p] = chunk
    return out
