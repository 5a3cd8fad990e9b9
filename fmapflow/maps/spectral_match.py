"""Automatic pairwise maps between near-isometric (organic) shapes, in milliseconds per pair.

Pipeline (per shape once, then per ordered pair):

Per shape (:func:`precompute_shape` -> :class:`SpectralShape`)
    * a Laplacian eigenbasis with ``k_desc`` (~100) eigenpairs at unit area;
    * WKS descriptors from the whole basis (:func:`fmapflow.geometry.spectral.wks`),
      normalized to unit surface norm and projected on the first ``k_fit`` eigenfunctions;
    * orientation operators (Ren et al. 2018) of a few descriptors: ``O_f[i, j] = int phi_i
      <n x grad f, grad phi_j>``, the derivative along the rotated descriptor gradient, in the
      reduced basis.  A map commutes with them when it preserves orientation and
      anti-commutes when it reverses it, which is what breaks left/right symmetry (intrinsic
      descriptors cannot: a reflection preserves them exactly).  The face orientation is
      made outward (sign of the enclosed volume), so all shapes share the same convention;
    * a farthest-point subset of ``n_sub`` vertices (the "refinement points") with their
      eigenvector rows, Voronoi areas and a few descriptor values (pointwise features);
    * optionally the shape's intrinsic self-symmetry: the orientation-*reversing* self-map,
      computed like a pair map with the sign of the orientation term flipped.  Composing a
      pair map with it gives its symmetric alternative for free.

Per ordered pair (:func:`match_pair`), milliseconds on one core (benchmarks/README.md,
"Pairwise matching")
    1. descriptor preservation + Laplacian commutativity + orientation, least squares at
       ``k_init`` (~20): one ``k_init^2`` positive definite system (:func:`fit_fmap`);
    2. the same energy minimized over *orthogonal* maps by a few generalized power
       iterations (:func:`orthogonal_refine`).  Without it the orientation term, being
       homogeneous, shrinks the antisymmetric part of the map instead of orienting it; with
       it the orientation term works (on SHREC'07 armadillo it more than doubles the
       points within 0.1 at ``k_init``);
    3. ZoomOut (Melzi et al. 2019) on the refinement points from ``k_init`` to ``k_final``,
       the nearest-neighbour searches on spectral coordinates *plus weighted pointwise
       descriptors* (keeps ZoomOut from drifting on non-isometric pairs; +10-20 points);
    4. optional further starts (several ``k_init``) and the symmetric alternative, ranked by
       :func:`orientation_score` (correlation -0.8 with the accuracy of a map).

Dense look-up (:func:`map_vertices`, :func:`sample_correspondences`): nearest target vertex
in the same metric, searched in the Voronoi cells of the nearest refinement points.
:func:`round_trip_error` flags unreliable individual correspondences from the two
directions of a pair.

Direction conventions.  A match of ``src`` to ``dst`` is a point map ``T: src -> dst``;
its functional map is the pull-back ``P = pinv(evecs_src) evecs_dst[T]``, which takes
*target* coefficients to *source* coefficients -- in the convention of
:mod:`fmapflow.conventions` that is ``X_{dst -> src}``, of shape ``(k_src, k_dst)``.  The
image of a source vertex v is the target vertex whose eigenvector row is nearest to
``evecs_src[v] @ P`` (the pull-back relation ``evecs_dst[T(v)] ~= evecs_src[v] @ P``).
For the network, feed the point correspondences of the samples to
:func:`fmapflow.maps.functional.point_correspondences`.

Modules: the per-shape data is in :mod:`fmapflow.maps.spectral_shape`, the fit and
refinement of one start in :mod:`fmapflow.maps.spectral_fit`; this module holds the pair
API and re-exports everything public.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .spectral_fit import (
    fit_and_refine,
    fit_fmap,
    laplacian_mask,
    orientation_score,
    orthogonal_refine,
)
from .spectral_shape import SpectralShape, orientation_operators, precompute_shape
from .zoomout import nearest_rows, zoomout

__all__ = [
    "SpectralShape",
    "PairMatch",
    "precompute_shape",
    "orientation_operators",
    "laplacian_mask",
    "fit_fmap",
    "orthogonal_refine",
    "orientation_score",
    "match_pair",
    "map_vertices",
    "sample_correspondences",
    "round_trip_error",
]


@dataclass(frozen=True, eq=False)
class PairMatch:
    """One candidate map ``src -> dst``.

    Attributes
    ----------
    src_id, dst_id : str
    fmap : ndarray, shape (k, k)
        Pull-back functional map ``X_{dst -> src}`` (target coefficients -> source
        coefficients) of the point map; see the module docstring.
    sub_map : ndarray of int64, shape (n_sub_src,)
        Image of every source refinement point, as an index into ``dst.sub``.
    orientation : float
        :func:`orientation_score` of the map (lower = more orientation-preserving);
        NaN without orientation operators.
    symmetric : bool
        True for the symmetric alternative of the primary candidate.
    k_init : int
        Basis size of the fit this candidate started from.
    feature_weight : float
        Weight of the pointwise descriptors in the refinement; :func:`map_vertices` uses
        the same by default.
    """

    src_id: str
    dst_id: str
    fmap: np.ndarray
    sub_map: np.ndarray
    orientation: float
    symmetric: bool = False
    k_init: int = 0
    feature_weight: float = 0.0


def match_pair(
    src: SpectralShape,
    dst: SpectralShape,
    *,
    k_init: int | Sequence[int] = 20,
    k_final: int = 50,
    step: int = 10,
    orientation: bool = True,
    w_lap: float = 100.0,
    w_orient: float = 100.0,
    w_orient_refine: float = 300.0,
    n_orthogonal: int = 10,
    feature_weight: float = 2.0,
    refine: str | None = "zoomout",
    n_candidates: int = 1,
) -> list[PairMatch]:
    """Candidate maps ``src -> dst``, best first.

    Parameters
    ----------
    src, dst : SpectralShape
    k_init : int or sequence of int
        Basis size of the descriptor fit (at most ``k_fit`` of both shapes).  Several
        sizes run several starts; the one with the best orientation score is kept.
    k_final : int
        Basis size after ZoomOut (at most ``k_max``).
    step : int
        ZoomOut step (basis functions added per iteration).
    orientation : bool
        Use the orientation-preserving term in the fit and the orientation score to rank
        candidates (needs operators on both shapes; silently off otherwise).
    w_lap, w_orient : float
        Relative weights of :func:`fit_fmap`.
    w_orient_refine : float
        Orientation weight of :func:`orthogonal_refine`.
    n_orthogonal : int
        Iterations of :func:`orthogonal_refine` (0: use the linear fit as it is).
    feature_weight : float
        Weight of the pointwise descriptors in the ZoomOut nearest-neighbour searches
        (0: plain ZoomOut).
    refine : {"zoomout", None}
        None returns the fitted ``k_init`` map without ZoomOut.
    n_candidates : int
        1: the map.  2: also its symmetric alternative (the map composed with the
        target's self-symmetry, refined again at ``k_final``); ranked by orientation
        score when orientation is available, else the primary first.

    Returns
    -------
    list of PairMatch
        ``n_candidates`` candidates (fewer when the target has no self-symmetry).
    """
    if refine not in ("zoomout", None):
        raise ValueError(f"refine must be 'zoomout' or None, got {refine!r}")
    opts = {
        "k_final": k_final, "step": step, "orientation": orientation, "w_lap": w_lap,
        "w_orient": w_orient, "w_orient_refine": w_orient_refine,
        "n_orthogonal": n_orthogonal, "feature_weight": feature_weight, "refine": refine,
    }
    have_ops = src.ops is not None and dst.ops is not None
    fw = feature_weight if refine == "zoomout" else 0.0
    starts = [int(k_init)] if np.isscalar(k_init) else [int(k) for k in k_init]
    found = []
    for k0 in starts:
        P, sub_map = fit_and_refine(src, dst, k_init=k0, **opts)
        found.append(
            _candidate(src, dst, P, sub_map, have_ops, symmetric=False, k_init=k0,
                       feature_weight=fw)
        )
    if orientation and have_ops:
        found.sort(key=lambda m: m.orientation)
    best = found[0]
    out = [best]
    if n_candidates > 1 and dst.symmetry is not None:
        out.append(_symmetric_alternative(src, dst, best, refine, have_ops, fw))
        if orientation and have_ops:
            out.sort(key=lambda m: m.orientation)
    return out[: max(1, n_candidates)]


def _symmetric_alternative(src: SpectralShape, dst: SpectralShape, best: PairMatch,
                           refine: str | None, have_ops: bool, fw: float) -> PairMatch:
    """``best`` composed with the target's self-symmetry, refined again at its size."""
    # Pull-backs compose: src <- dst <- dst (the reflection), so P_sym = P @ S_dst.
    kk = best.fmap.shape[0]
    P_alt = best.fmap @ dst.symmetry_fmap[:kk, :kk]
    sym_map = dst.symmetry[best.sub_map]
    if refine == "zoomout":
        P_alt, sym_map = zoomout(
            P_alt, dst.sub_evecs, src.sub_evecs, k_end=kk, k_start=kk,
            weights_tgt=src.sub_weights,
        )
    return _candidate(src, dst, P_alt, sym_map, have_ops, symmetric=True, k_init=best.k_init,
                      feature_weight=fw)


def _candidate(src, dst, P, sub_map, have_ops, *, symmetric, k_init, feature_weight):
    """A :class:`PairMatch` with its orientation score (NaN without operators)."""
    score = orientation_score(P, src.ops, dst.ops) if have_ops else float("nan")
    return PairMatch(
        src.shape_id, dst.shape_id, P, sub_map, score, symmetric, k_init, feature_weight
    )


def map_vertices(
    match: PairMatch,
    src: SpectralShape,
    dst: SpectralShape,
    vertices: np.ndarray,
    *,
    n_cells: int = 3,
    feature_weight: float | None = None,
    exact: bool = False,
) -> np.ndarray:
    """Target vertex of source vertices under a match (dense look-up).

    The image of v is the target vertex u minimizing ``|evecs_dst[u] - evecs_src[v] P|^2
    (+ feature_weight^2 |feat_dst[u] - feat_src[v]|^2)``.  By default the search is
    restricted to the Voronoi cells of the ``n_cells`` target refinement points nearest in
    that metric (the embedding is continuous, so the nearest vertex lies in one of them):
    O(n_sub + n_cells * cell size) per query instead of O(n_vertices).

    Parameters
    ----------
    match : PairMatch
    src, dst : SpectralShape
    vertices : array_like of int, shape (m,)
        Source vertex ids.
    n_cells : int
        Cells searched per query.
    feature_weight : float, optional
        Weight of the pointwise descriptors in the look-up (0: spectral only).  Default:
        the weight the match was refined with, so that the dense look-up agrees with the
        refinement's last point map (sharper: +2-3 points of the SHREC'07 curves at 0.05).
    exact : bool
        Search all target vertices instead.

    Returns
    -------
    ndarray of int64, shape (m,)
    """
    v = np.asarray(vertices, dtype=np.int64)
    if feature_weight is None:
        feature_weight = match.feature_weight
    P = match.fmap
    k = P.shape[0]
    q = src.evecs[v, :k].astype(np.float64) @ P
    db_sub = dst.sub_evecs[:, :k]
    qf = feature_weight * src.feat[v].astype(np.float64) if feature_weight > 0 else None
    if exact:
        if qf is None:
            return nearest_rows(q, dst.evecs[:, :k])
        return nearest_rows(np.hstack([q, qf]), np.hstack([dst.evecs[:, :k],
                                                           feature_weight * dst.feat]))
    if qf is not None:
        q_sub = np.hstack([q, qf])
        db_sub = np.hstack([db_sub, feature_weight * dst.sub_feat])
    else:
        q_sub = q
    m = len(v)
    d2 = np.einsum("ij,ij->i", db_sub, db_sub)[None, :] - 2.0 * (q_sub @ db_sub.T)
    nc = min(n_cells, db_sub.shape[0])
    near = np.argpartition(d2, nc - 1, axis=1)[:, :nc].ravel()  # (m * nc,) cells
    start, count = dst.cell_ptr[near], dst.cell_ptr[near + 1] - dst.cell_ptr[near]
    # Ragged gather of the candidate vertices, query after query.
    seg = np.repeat(np.arange(near.size), count)
    pos = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    cand = dst.cell_vertices[start[seg] + pos]
    owner = seg // nc  # query of every candidate; non-decreasing
    # |row - q|^2 - |q|^2 per candidate against its own query, spectral part plus feature
    # part (gathered separately: no copy of the whole target).
    q32 = q.astype(np.float32)
    rows = dst.evecs[cand, :k]
    dist = np.einsum("ij,ij->i", rows, rows - 2.0 * q32[owner])
    if qf is not None:
        frows = np.float32(feature_weight) * dst.feat[cand]
        dist += np.einsum("ij,ij->i", frows, frows - 2.0 * qf.astype(np.float32)[owner])
    # Per-query argmin over the contiguous candidate segments.
    offsets = np.searchsorted(owner, np.arange(m))
    best = np.minimum.reduceat(dist, offsets)
    hit = np.flatnonzero(dist <= best[owner])
    return cand[hit[np.searchsorted(owner[hit], np.arange(m))]]


def sample_correspondences(
    src: SpectralShape,
    dst: SpectralShape,
    samples_src: np.ndarray,
    *,
    matches: list[PairMatch] | None = None,
    **options,
) -> np.ndarray:
    """Target vertex of every source sample, for every candidate map.

    Parameters
    ----------
    src, dst : SpectralShape
    samples_src : array_like of int, shape (m,)
        Source vertex ids (e.g. the 60 farthest-point samples of the network).
    matches : list of PairMatch, optional
        Precomputed :func:`match_pair` output; computed with ``options`` if omitted.
    **options
        Keyword options of :func:`match_pair`.

    Returns
    -------
    ndarray of int64, shape (n_candidates, m)
        Row c: the target vertices under candidate c (best first).
    """
    if matches is None:
        matches = match_pair(src, dst, **options)
    return np.stack([map_vertices(m, src, dst, samples_src) for m in matches])


def round_trip_error(
    forward: PairMatch,
    backward: PairMatch,
    src: SpectralShape,
    dst: SpectralShape,
    vertices: np.ndarray,
) -> np.ndarray:
    """How far source vertices land from themselves after ``src -> dst -> src``.

    A landmark-free reliability signal for individual correspondences: on SHREC'07 the
    points whose round trip (with the two independently computed maps of a pair) ends
    within 0.05 of the start are right (within 0.10) markedly more often than the points
    overall.  A network can drop the others (``dst_vertices = -1``
    in :func:`fmapflow.maps.functional.point_correspondences`); both ordered pairs are
    computed anyway.

    Parameters
    ----------
    forward : PairMatch
        ``src -> dst`` (from ``match_pair(src, dst)``).
    backward : PairMatch
        ``dst -> src`` (from ``match_pair(dst, src)``).
    src, dst : SpectralShape
    vertices : array_like of int, shape (m,)
        Source vertex ids.

    Returns
    -------
    ndarray, shape (m,)
        Euclidean distance (unit-area coordinates, i.e. over sqrt(area); a lower bound of
        the geodesic one) between every vertex and its round-trip image.
    """
    if (forward.src_id, forward.dst_id) != (backward.dst_id, backward.src_id):
        raise ValueError(
            f"matches {forward.src_id}->{forward.dst_id} and "
            f"{backward.src_id}->{backward.dst_id} are not the two directions of one pair"
        )
    v = np.asarray(vertices, dtype=np.int64)
    img = map_vertices(forward, src, dst, v)
    back = map_vertices(backward, dst, src, img)
    return np.linalg.norm(src.points[back] - src.points[v], axis=1)
