"""Automatic initial sample correspondences for the network: shapes in, point matches out.

The production pipeline turns raw shapes into the network's input in three steps:

1. :func:`fmapflow.maps.probe.choose_matcher` picks one registered matcher
   (:mod:`fmapflow.maps.registry`) for the collection: ``matcher="auto"`` is the policy
   :data:`fmapflow.maps.probe.AUTO`, which scores every applicable matcher on a probe of
   the collection -- ``"rigid"`` (similarity alignment, man-made shapes and polygon
   soups), ``"upright"`` (support surfaces aligned, heights warped: upright furniture
   whose parts' proportions differ), ``"spectral"`` (intrinsic, organic near-isometric
   single-component manifolds);
2. :func:`prepare_matching` computes the per-shape data once per shape
   (:class:`~fmapflow.maps.matcher.MatchData`, picklable, so it can be computed by workers
   and cached);
3. :func:`match_samples` matches the network's farthest-point samples of every ordered
   pair, and :func:`functional_pair_correspondences` turns the matches into the stacked
   functional correspondences ``(C, D)`` of :class:`fmapflow.network.PairCorrespondences`.

Reliability filter.  A correspondence ``s -> t`` of the pair (i, j) is kept only when the
round trip ``s -> t -> s'`` through the independently computed reverse map (j, i) ends
near where it started: ``|s' - s| / sqrt(area_i) <= round_trip``.  The reverse map is
computed when ``pairs`` does not contain it.  Dropped correspondences are returned as
``-1``; :func:`functional_pair_correspondences` leaves them out of (C, D) (zero columns, an
exact no-op of the L2,1 data term) unless asked to treat ``-1`` as "no counterpart".

Several candidates.  With ``n_candidates=c > 1`` every pair also gets its alternative maps
(the spectral matcher's symmetric alternative, the rigid matcher's second-best alignment):
the result has ``c * m`` columns, candidate k in columns ``k * m:(k + 1) * m``, and the
network's L2,1 term is left to reject the inconsistent ones.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from ..geometry.basis import Basis
from ..geometry.mesh import Shape
from ..log import get_logger
from .functional import point_correspondences
from .matcher import MatchData, check_data_pairs, check_samples
from .registry import get_matcher

__all__ = [
    "MatchData",
    "dense_maps",
    "prepare_matching",
    "match_samples",
    "functional_pair_correspondences",
]

log = get_logger("fmapflow.maps.initial")


def prepare_matching(
    shape: Shape,
    samples: np.ndarray,
    *,
    matcher: str,
    basis: Basis | None = None,
    seed: int = 0,
    **options,
) -> MatchData:
    """Per-shape data of the initial matching.

    Parameters
    ----------
    shape : Shape
    samples : array_like of int, shape (m,)
        The network's sample vertices of the shape.
    matcher : str
        A registered matcher (:func:`fmapflow.maps.registry.matcher_names`).
    basis : Basis, optional
        For matchers that use a basis (``Matcher.basis_size``, spectral: a cotangent basis
        with at least 100 eigenpairs); computed when omitted or smaller.
    seed : int
        Seed of the matcher's own sampling.
    **options
        Keyword options of the matcher's preparation
        (:func:`fmapflow.maps.rigid.rigid_shape`,
        :func:`fmapflow.maps.spectral_match.precompute_shape`).

    Returns
    -------
    MatchData

    Raises
    ------
    InputError
        Unknown matcher, bad samples.
    """
    m = get_matcher(matcher)
    s = check_samples(shape, samples)
    t0 = time.perf_counter()
    payload = m.prepare(shape, s, basis=basis, seed=seed, **options)
    dt = time.perf_counter() - t0
    log.debug("shape %s: %s matching data in %.2f s", shape.id, m.name, dt)
    return MatchData(
        shape_id=shape.id, matcher=m.name, samples=s, payload=payload,
        n_vertices=shape.n_vertices, area=float(shape.area), prepare_seconds=dt,
    )


def match_samples(
    data: Sequence[MatchData],
    pairs: np.ndarray,
    *,
    round_trip: float | None | str = "auto",
    n_candidates: int = 1,
    return_round_trip: bool = False,
    **options,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Target vertex of every source sample, for every ordered pair.

    Parameters
    ----------
    data : sequence of MatchData
        Per-shape data, all of one matcher (:func:`prepare_matching`).
    pairs : array_like of int, shape (P, 2)
        Row ``(i, j)``: source ``data[i]`` -> target ``data[j]``.
    round_trip : float, None or "auto"
        Drop correspondences whose round trip ``i -> j -> i`` (through the reverse pair's
        own map, computed if ``pairs`` lacks it) misses its start by more than this, in
        unit-area distance (Euclidean / sqrt(source area)).  None disables the filter.
        ``"auto"``: the matcher's ``round_trip`` attribute, chosen by measurement --
        spectral 0.05, rigid and upright None.
    n_candidates : int
        Candidate maps per pair (1: the best).  2: also the spectral matcher's symmetric
        alternative, or the rigid matcher's second-best alignment; the result then has
        ``n_candidates * m`` columns (candidate k in columns ``k*m:(k+1)*m``; all -1 where
        a pair has fewer candidates).  Each candidate's round trip uses the reverse pair's
        candidate of the same rank.
    return_round_trip : bool
        Also return the round-trip distances (NaN where not computed).
    **options
        Matcher options: :func:`fmapflow.maps.spectral_match.match_pair` (spectral),
        :func:`fmapflow.maps.rigid.align_pairs` plus ``max_distance`` of
        :func:`fmapflow.maps.rigid.pair_correspondences` (rigid), or
        :func:`fmapflow.maps.upright.align_upright_pairs` plus ``max_distance`` (upright).

    Returns
    -------
    matches : ndarray of int64, shape (P, n_candidates * m)
        Target vertex of each source sample (``data[i].samples`` order; m is the largest
        sample count, shorter sample lists are padded with -1); -1 = dropped or no
        counterpart.
    round_trip_distance : ndarray, shape (P, n_candidates * m)
        Only with ``return_round_trip``.

    Raises
    ------
    InputError
        Mixed matchers, empty samples, pair indices out of range, self pairs.
    """
    data, pairs = check_data_pairs(data, pairs)
    matcher = get_matcher(data[0].matcher)
    if isinstance(round_trip, str):
        if round_trip != "auto":
            raise InputError(f"round_trip must be a number, None or 'auto', got {round_trip!r}")
        round_trip = matcher.round_trip
    if round_trip is not None and not round_trip > 0:
        raise InputError(f"round_trip must be positive or None, got {round_trip}")
    c = int(n_candidates)
    if c < 1:
        raise InputError(f"n_candidates must be at least 1, got {n_candidates}")
    m = max(d.n_samples for d in data)
    P = len(pairs)
    out = np.full((P, c * m), -1, dtype=np.int64)
    dist = np.full((P, c * m), np.nan)
    if P == 0:
        return (out, dist) if return_round_trip else out
    t0 = time.perf_counter()
    matcher.match(data, pairs, out, dist, n_candidates=c, round_trip=round_trip,
                  options=options)
    dt = time.perf_counter() - t0
    kept = float(np.mean(out[:, :m] >= 0))
    # a multi-level run calls this thousands of times: only big calls are worth a line
    (log.info if P >= 100 else log.debug)(
        "matched %d pairs (%s, %d candidate(s)) in %.2f s (%.1f ms/pair); %.0f%% of the "
        "primary correspondences kept (round trip %s)", P, matcher.name, c, dt, 1e3 * dt / P,
        100 * kept, round_trip)
    return (out, dist) if return_round_trip else out


def dense_maps(
    data: Sequence[MatchData],
    pairs,
    *,
    vertices: Sequence[np.ndarray] | None = None,
    **options,
) -> list[np.ndarray]:
    """The matcher's dense point map of every ordered pair (no network).

    Parameters
    ----------
    data : sequence of MatchData
        Per-shape data, all of one matcher (:func:`prepare_matching`).
    pairs : array_like of int, shape (P, 2)
        Row ``(i, j)``: source ``data[i]`` -> target ``data[j]``.
    vertices : sequence of P arrays of int, optional
        Source vertices (cleaned-mesh indices) to map per pair (default: all of them).
    **options
        Matcher options (as for :func:`match_samples`).

    Returns
    -------
    list of ndarray of int64
        Per pair, the target vertex of each source vertex; -1 where the pair has no map.
    """
    data, pairs = check_data_pairs(data, pairs)
    if vertices is None:
        vertices = [np.arange(data[i].n_vertices) for i in pairs[:, 0]]
    vertices = [np.asarray(v, dtype=np.int64).ravel() for v in vertices]
    if len(vertices) != len(pairs):
        raise InputError(f"{len(vertices)} vertex lists for {len(pairs)} pairs")
    for p, (i, v) in enumerate(zip(pairs[:, 0], vertices, strict=True)):
        if v.size and (v.min() < 0 or v.max() >= data[i].n_vertices):
            raise InputError(f"pair {p}: source vertex ids must be in "
                             f"0..{data[i].n_vertices - 1} (shape {data[i].shape_id})")
    if len(pairs) == 0:
        return []
    matcher = get_matcher(data[0].matcher)
    return matcher.dense_maps(data, pairs, vertices, options=options)


# --------------------------------------------------------------------------------------
# Functional correspondences
# --------------------------------------------------------------------------------------


def functional_pair_correspondences(
    bases: Sequence[Basis],
    data: Sequence[MatchData],
    pairs,
    matches,
    *,
    missing: str = "drop",
    smoothing: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Stacked functional correspondences (C, D) of every pair from sample matches.

    For pair p = (i, j), column k is the heat-smoothed indicator of source sample k on
    shape i (C) and of its image ``matches[p, k]`` on shape j (D), normalized as the paper
    prescribes (:func:`fmapflow.maps.functional.point_correspondences`).

    Parameters
    ----------
    bases : sequence of Basis
        The network's reduced functional spaces (e.g. K = 30), one per shape.
    data : sequence of MatchData
        The per-shape data the matches were computed with (for the sample vertices).
    pairs : array_like of int, shape (P, 2)
    matches : array_like of int, shape (P, c * m)
        :func:`match_samples` output (c candidates of m samples).
    missing : {"drop", "zero"}
        What ``-1`` means.  ``"drop"`` (default): the correspondence is left out (zero
        columns in both C and D, an exact no-op of (7)'s data term): right for the
        round-trip filter, which marks *unreliable* correspondences.  ``"zero"``: the
        source point has no counterpart and maps to the zero function (D column zero),
        right for partial shapes (e.g. rigid ``max_distance``).
    smoothing : float
        See :func:`fmapflow.geometry.basis.vertex_functions`.

    Returns
    -------
    C, D : ndarray, shape (P, K, c * m)
        ``K = max K_i``, zero-padded; ready for
        :meth:`fmapflow.network.PairCorrespondences.from_arrays` (with
        ``basis_sizes = [b.K for b in bases]``).

    Raises
    ------
    InputError
        Inconsistent lengths or shapes, indices out of range.
    """
    data, pairs = check_data_pairs(data, pairs)
    bases = list(bases)
    if len(bases) != len(data):
        raise InputError(f"{len(bases)} bases for {len(data)} shapes")
    if missing not in ("drop", "zero"):
        raise InputError(f"missing must be 'drop' or 'zero', got {missing!r}")
    for b, d in zip(bases, data, strict=True):
        if b.n_vertices != d.n_vertices or (d.samples.max() >= b.n_vertices):
            raise InputError(f"shape {d.shape_id}: basis has {b.n_vertices} vertices, the "
                             f"matching data {d.n_vertices}")
    M = np.asarray(matches)
    m = max(d.n_samples for d in data)
    if M.ndim != 2 or M.shape[0] != len(pairs) or M.shape[1] % m:
        raise InputError(f"matches must have shape ({len(pairs)}, c * {m}), got {M.shape}")
    if not np.issubdtype(M.dtype, np.integer):
        raise InputError(f"matches must be integer vertex ids, got {M.dtype}")
    c = M.shape[1] // m
    K = max(b.K for b in bases)
    P = len(pairs)
    C = np.zeros((P, K, c * m))
    D = np.zeros((P, K, c * m))
    for p, (i, j) in enumerate(pairs):
        si = data[i].samples
        src = np.full(c * m, -1, dtype=np.int64)
        for k in range(c):
            src[k * m : k * m + si.size] = si
        dst = M[p].astype(np.int64)
        if dst.max(initial=-1) >= bases[j].n_vertices:
            raise InputError(f"pair {p} ({i}->{j}): target vertex {int(dst.max())} out of "
                             f"range ({bases[j].n_vertices} vertices)")
        use = src >= 0
        if missing == "drop":
            use &= dst >= 0
        if not use.any():
            log.warning("pair %d (%s -> %s): no correspondence left", p, data[i].shape_id,
                        data[j].shape_id)
            continue
        cp, dp = point_correspondences(bases[i], bases[j], src[use], dst[use],
                                       smoothing=smoothing)
        C[p, : cp.shape[0], use] = cp.T
        D[p, : dp.shape[0], use] = dp.T
    return C, D
