"""Automatic initial sample correspondences for the network: shapes in, point matches out.

The production pipeline turns raw shapes into the network's input in three steps:

1. :func:`choose_matcher` picks one matcher for the collection: ``"spectral"``
   (:mod:`fmapflow.maps.spectral_match`, intrinsic, for organic near-isometric shapes) when
   every shape is a single-component manifold mesh, ``"rigid"``
   (:mod:`fmapflow.maps.rigid`, similarity alignment, for man-made shapes and polygon soups)
   otherwise; ``"upright"`` (:mod:`fmapflow.maps.upright`: support surfaces aligned,
   heights warped) is chosen by the user for upright collections of furniture whose
   parts' proportions differ (stools and bar chairs among chairs);
2. :func:`prepare_matching` computes the per-shape data once per shape
   (:class:`MatchData`, picklable, so it can be computed by workers and cached);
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

Measured choices of the defaults are in ``benchmarks/results/shrec07_network.json``
(``symmetry_experiments``) and in the docstring of :func:`match_samples`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry.basis import Basis
from ..geometry.mesh import Shape
from ..log import get_logger
from . import spectral_match as sm
from .functional import point_correspondences
from .rigid import (
    RigidShape,
    align_pairs,
    nearest_vertices,
    pair_correspondences,
    rigid_shape,
)
from .upright import align_upright_pairs

__all__ = [
    "MATCHERS",
    "MatchData",
    "choose_matcher",
    "prepare_matching",
    "match_samples",
    "functional_pair_correspondences",
    "SPECTRAL_BASIS_SIZE",
]

log = get_logger("fmapflow.maps.initial")

#: The matchers: :func:`choose_matcher` picks one of the first two; ``"upright"`` is the
#: user's choice.
MATCHERS = ("rigid", "spectral", "upright")
#: Eigenpairs the spectral matcher wants (WKS descriptors over the whole basis).
SPECTRAL_BASIS_SIZE = 100
#: Default round-trip threshold per matcher (unit-area distance), chosen by measurement:
#: see :func:`match_samples`.
DEFAULT_ROUND_TRIP = {"spectral": 0.05, "rigid": None, "upright": None}


# --------------------------------------------------------------------------------------
# Choice of matcher
# --------------------------------------------------------------------------------------


def _organic_reason(shape: Shape) -> str | None:
    """Why a shape is not organic (None if it is a single-component manifold mesh)."""
    if shape.n_components != 1:
        return f"{shape.n_components} connected components"
    if not shape.is_manifold_mesh:
        return (f"non-manifold ({shape.n_nonmanifold_edges} edges, "
                f"{shape.n_nonmanifold_vertices} vertices)")
    return None


def choose_matcher(shapes: Sequence[Shape]) -> str:
    """The matcher for a collection: ``"spectral"`` or ``"rigid"``.

    ``"spectral"`` when every shape is a single-component manifold mesh (organic,
    near-isometric shapes: the intrinsic matcher applies); ``"rigid"`` as soon as one shape
    is a polygon soup, an assembly of parts or non-manifold (man-made shapes).  The reason
    is logged at INFO.

    Parameters
    ----------
    shapes : sequence of Shape

    Returns
    -------
    str
        One of :data:`MATCHERS`.

    Raises
    ------
    InputError
        If ``shapes`` is empty.
    """
    shapes = list(shapes)
    if not shapes:
        raise InputError("choose_matcher: no shapes given")
    bad = []
    for s in shapes:
        reason = _organic_reason(s)
        if reason is not None:
            bad.append((s.id, reason))
    if not bad:
        log.info("matcher: spectral (all %d shapes are single-component manifold meshes)",
                 len(shapes))
        return "spectral"
    sid, reason = bad[0]
    log.info("matcher: rigid (%d of %d shapes are not single-component manifold meshes, "
             "e.g. %s: %s)", len(bad), len(shapes), sid, reason)
    return "rigid"


# --------------------------------------------------------------------------------------
# Per-shape data
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MatchData:
    """Per-shape data of the initial matching (computed once per shape, picklable).

    Attributes
    ----------
    shape_id : str
    matcher : {"rigid", "spectral", "upright"}
    samples : ndarray of int64, shape (m,)
        The network's sample vertices (farthest-point samples).
    rigid : RigidShape or None
        Data of the rigid and upright matchers; its ``sample_ids`` are ``samples``.
    spectral : SpectralShape or None
        Data of the spectral matcher (``matcher == "spectral"``).
    n_vertices : int
    area : float
        Surface area in input units (round-trip distances are divided by its square root).
    prepare_seconds : float
        Wall time of :func:`prepare_matching`.
    """

    shape_id: str
    matcher: str
    samples: np.ndarray
    rigid: RigidShape | None
    spectral: sm.SpectralShape | None
    n_vertices: int = 0
    area: float = 1.0
    prepare_seconds: float = 0.0

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[0])


def _check_samples(shape: Shape, samples) -> np.ndarray:
    s = np.asarray(samples)
    if s.ndim != 1 or s.size == 0:
        raise InputError(f"shape {shape.id}: samples must be a non-empty 1-D array of vertex "
                         f"ids, got shape {s.shape}")
    if not np.issubdtype(s.dtype, np.integer):
        raise InputError(f"shape {shape.id}: samples must be integer vertex ids, got {s.dtype}")
    s = s.astype(np.int64)
    if s.min() < 0 or s.max() >= shape.n_vertices:
        raise InputError(f"shape {shape.id}: sample vertex ids must be in 0..{shape.n_vertices - 1}"
                         f", got {int(s.min())}..{int(s.max())}")
    return s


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
    matcher : {"rigid", "spectral", "upright"}
        See :func:`choose_matcher`; ``"upright"`` uses the rigid matcher's data.
    basis : Basis, optional
        spectral only: a cotangent eigenbasis of the shape with at least
        :data:`SPECTRAL_BASIS_SIZE` (100) eigenpairs; computed when omitted or smaller
        (the network's K = 30 basis is too small for the descriptors).  Ignored by rigid.
    seed : int
        Seed of the surface sampling (rigid) and of the refinement points (spectral).
    **options
        Keyword options of :func:`fmapflow.maps.rigid.rigid_shape` or
        :func:`fmapflow.maps.spectral_match.precompute_shape`.

    Returns
    -------
    MatchData

    Raises
    ------
    InputError
        Unknown matcher, bad samples.
    """
    if matcher not in MATCHERS:
        raise InputError(f"unknown matcher {matcher!r}: use one of {MATCHERS}")
    s = _check_samples(shape, samples)
    t0 = time.perf_counter()
    rigid = spectral = None
    if matcher in ("rigid", "upright"):
        rigid = rigid_shape(shape, sample_ids=s, seed=seed, **options)
    else:
        k_need = max(SPECTRAL_BASIS_SIZE, int(options.get("k_desc", SPECTRAL_BASIS_SIZE)))
        if basis is not None and (basis.K < k_need or basis.kind != "cotan"
                                  or basis.n_vertices != shape.n_vertices):
            log.debug("shape %s: the given basis (%s, K=%d) is not usable by the spectral "
                      "matcher: computing a cotan basis with %d eigenpairs", shape.id,
                      basis.kind, basis.K, k_need)
            basis = None
        if basis is None:
            from ..geometry.basis import compute_basis

            basis = compute_basis(shape, k=k_need, method="cotan", seed=seed)
        spectral = sm.precompute_shape(shape, basis, seed=seed, **options)
    dt = time.perf_counter() - t0
    log.debug("shape %s: %s matching data in %.2f s", shape.id, matcher, dt)
    return MatchData(
        shape_id=shape.id, matcher=matcher, samples=s, rigid=rigid, spectral=spectral,
        n_vertices=shape.n_vertices, area=float(shape.area), prepare_seconds=dt,
    )


# --------------------------------------------------------------------------------------
# Pair matching
# --------------------------------------------------------------------------------------


def _check_data_pairs(data: Sequence[MatchData], pairs) -> tuple[list[MatchData], np.ndarray]:
    data = list(data)
    if not data:
        raise InputError("no MatchData given")
    kinds = {d.matcher for d in data}
    if len(kinds) != 1:
        raise InputError(f"shapes were prepared for different matchers {sorted(kinds)}: "
                         "prepare every shape with the same matcher (see choose_matcher)")
    for k, d in enumerate(data):
        if not isinstance(d, MatchData):
            raise InputError(f"data[{k}] is a {type(d).__name__}, not MatchData")
        if d.samples.size == 0:
            raise InputError(f"shape {d.shape_id} (data[{k}]) has no samples")
    try:
        p = np.asarray(pairs)
    except Exception as exc:  # ragged input
        raise InputError(f"pairs is not an integer array ({exc})") from None
    if p.size == 0:
        p = p.reshape(0, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(f"pairs must have shape (P, 2), got {p.shape}")
    if p.size and not np.issubdtype(p.dtype, np.integer):
        raise InputError(f"pairs must hold integer indices into data, got dtype {p.dtype}")
    p = p.astype(np.int64)
    if p.size and (p.min() < 0 or p.max() >= len(data)):
        bad = int(np.flatnonzero((p < 0).any(axis=1) | (p >= len(data)).any(axis=1))[0])
        raise InputError(f"pair {bad} is ({p[bad, 0]}, {p[bad, 1]}): index out of range for "
                         f"{len(data)} shapes")
    self_pairs = np.flatnonzero(p[:, 0] == p[:, 1])
    if self_pairs.size:
        q = int(self_pairs[0])
        raise InputError(f"pair {q} is ({p[q, 0]}, {p[q, 1]}): a shape paired with itself")
    return data, p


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
        ``"auto"``: :data:`DEFAULT_ROUND_TRIP` of the matcher, chosen by measurement --
        spectral 0.05 (SHREC'07: the network improves most with it, see
        ``benchmarks/results/shrec07_network.json``), rigid None (on generated chairs the
        filter drops mostly correct correspondences between different chairs, whose
        counterparts legitimately lie off the round trip).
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
    data, pairs = _check_data_pairs(data, pairs)
    matcher = data[0].matcher
    if isinstance(round_trip, str):
        if round_trip != "auto":
            raise InputError(f"round_trip must be a number, None or 'auto', got {round_trip!r}")
        round_trip = DEFAULT_ROUND_TRIP[matcher]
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
    if matcher == "spectral":
        _match_spectral(data, pairs, out, dist, m, c, round_trip, options)
    elif matcher == "upright":
        _match_upright(data, pairs, out, dist, m, c, round_trip, options)
    else:
        _match_rigid(data, pairs, out, dist, m, c, round_trip, options)
    dt = time.perf_counter() - t0
    kept = float(np.mean(out[:, :m] >= 0))
    # a multi-level run calls this thousands of times: only big calls are worth a line
    (log.info if P >= 100 else log.debug)(
        "matched %d pairs (%s, %d candidate(s)) in %.2f s (%.1f ms/pair); %.0f%% of the "
        "primary correspondences kept (round trip %s)", P, matcher, c, dt, 1e3 * dt / P,
        100 * kept, round_trip)
    return (out, dist) if return_round_trip else out


def _match_spectral(data, pairs, out, dist, m, c, round_trip, options):
    options = dict(options)
    options.pop("n_candidates", None)
    cache: dict[tuple[int, int], list[sm.PairMatch]] = {}

    def get(i, j):
        key = (int(i), int(j))
        if key not in cache:
            cache[key] = sm.match_pair(data[i].spectral, data[j].spectral, n_candidates=c,
                                       **options)
        return cache[key]

    for p, (i, j) in enumerate(pairs):
        src, dst = data[i].spectral, data[j].spectral
        v = data[i].samples
        fwd = get(i, j)
        bwd = get(j, i) if round_trip is not None else None
        for k, match in enumerate(fwd[:c]):
            img = sm.map_vertices(match, src, dst, v)
            cols = slice(k * m, k * m + v.size)
            if bwd is not None and k < len(bwd):
                back = sm.map_vertices(bwd[k], dst, src, img)
                d = np.linalg.norm(src.points[back] - src.points[v], axis=1)
                dist[p, cols] = d
                img = np.where(d <= round_trip, img, -1)
            out[p, cols] = img


def _with_reverse(pairs: np.ndarray, round_trip) -> np.ndarray:
    """``pairs``, followed by the reverse pairs it lacks when the round trip needs them."""
    if round_trip is None:
        return pairs
    have = {(int(a), int(b)) for a, b in pairs}
    extra = sorted({(b, a) for a, b in have if (b, a) not in have})
    return np.concatenate([pairs, np.array(extra, dtype=np.int64)]) if extra else pairs


def _match_rigid(data, pairs, out, dist, m, c, round_trip, options):
    options = dict(options)
    max_distance = options.pop("max_distance", None)
    options.pop("k", None)
    shapes = [d.rigid for d in data]
    need = _with_reverse(pairs, round_trip)
    al = align_pairs(shapes, need, k=c, **options)
    row = {(int(a), int(b)): r for r, (a, b) in enumerate(need)}
    P = len(pairs)
    for k in range(c):
        corr = pair_correspondences(shapes, need, al, candidate=k, max_distance=max_distance)
        for p in range(P):
            i, j = int(pairs[p, 0]), int(pairs[p, 1])
            img = corr[p]
            cols = slice(k * m, k * m + img.size)
            if round_trip is not None:
                r = row[(j, i)]
                if al.valid[p, k] and al.valid[r, k]:
                    src = data[i]
                    back = al.alignment(r, k)
                    ok = img >= 0
                    pts = np.asarray(src.rigid.denormalize(src.rigid.sample_points))
                    d = np.full(img.size, np.inf)
                    # image vertex (input units of j) carried back by the reverse alignment
                    dst_v = shapes[j].denormalize(shapes[j].vertex_tree.data[img[ok]])
                    d[ok] = np.linalg.norm(back.apply(dst_v) - pts[ok], axis=1)
                    d /= np.sqrt(src.area)
                    dist[p, cols] = d
                    img = np.where(d <= round_trip, img, -1)
            out[p, cols] = img


def _match_upright(data, pairs, out, dist, m, c, round_trip, options):
    options = dict(options)
    max_distance = options.pop("max_distance", None)
    options.pop("k", None)
    shapes = [d.rigid for d in data]
    need = _with_reverse(pairs, round_trip)
    try:
        found = align_upright_pairs(shapes, need, k=c, **options)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    als = dict(zip(map(tuple, need.tolist()), found, strict=True))
    for p, (i, j) in enumerate(map(tuple, pairs.tolist())):
        src, dst = shapes[i], shapes[j]
        for k, al in enumerate(als[(i, j)][:c]):
            img = nearest_vertices(dst, al.apply(src.sample_points), max_distance=max_distance)
            cols = slice(k * m, k * m + img.size)
            back = als[(j, i)] if round_trip is not None else []
            if k < len(back):
                ok = img >= 0
                d = np.full(img.size, np.inf)
                d[ok] = np.linalg.norm(back[k].apply(dst.vertex_tree.data[img[ok]])
                                       - src.sample_points[ok], axis=1)
                d *= src.radius / np.sqrt(data[i].area)  # normalized -> unit-area distance
                dist[p, cols] = d
                img = np.where(d <= round_trip, img, -1)
            out[p, cols] = img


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
    data, pairs = _check_data_pairs(data, pairs)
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
