"""Upright alignment: support surfaces and a monotone height warp (fmapflow.maps.upright)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fmapflow.errors import InputError
from fmapflow.geometry import shape_from_arrays
from fmapflow.maps.initial import match_samples, prepare_matching
from fmapflow.maps.matcher import MatchData
from fmapflow.maps.rigid import (
    align_pair,
    rigid_correspondences,
    rigid_shape,
    rigid_shape_from_arrays,
    rigid_shapes_to_arrays,
)
from fmapflow.maps.upright import (
    HeightWarp,
    _fit_warp,
    _solve_warps,
    _warp_eval,
    _warp_inverse,
    align_upright,
    align_upright_pairs,
    support_heights,
)
from fmapflow.synth.chairs import LABEL, generate_shape

# a bar-chair-like warp of a chair's heights (+Y up, floor y = 0): the legs get much
# longer, the back shorter; slopes 1.9, 1.0, 0.5 (knots at the seat's underside and top)
SEAT = (0.45, 0.5)


def _bar_warp(y: np.ndarray, seat=SEAT) -> np.ndarray:
    lo, hi = seat
    return np.where(y < lo, 1.9 * y, np.where(y < hi, 1.9 * lo + (y - lo),
                                              1.9 * lo + (hi - lo) + 0.5 * (y - hi)))


def _table(height: float = 0.7):
    """A table: a top at ``height`` on four legs, subdivided (+Y up)."""
    parts = [trimesh.creation.box(extents=(1.2, 0.05, 0.8))]
    parts[0].apply_translation((0.0, height, 0.0))
    for x in (-0.55, 0.55):
        for z in (-0.35, 0.35):
            leg = trimesh.creation.box(extents=(0.05, height, 0.05))
            leg.apply_translation((x, height / 2, z))
            parts.append(leg)
    mesh = trimesh.util.concatenate(parts)
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.05)
    return np.asarray(v), np.asarray(f)


@pytest.fixture(scope="module")
def chair_and_bar_chair():
    """A generated four-leg chair and its planted bar-chair warp (same vertices).

    The chair is scaled to unit height so that the warp's knots sit at its seat.
    """
    g = generate_shape("chairs", 4, seed=0)
    v = np.asarray(g.vertices, dtype=float)
    v = (v - [0.0, v[:, 1].min(), 0.0]) / np.ptp(v[:, 1])
    seat = v[g.vertex_part == LABEL["seat"], 1]
    w = v.copy()
    w[:, 1] = _bar_warp(v[:, 1], seat=(seat.min(), seat.max()))
    w[:, [0, 2]] *= 0.8  # narrower, as bar chairs are
    src = rigid_shape(shape_from_arrays(v, g.faces, shape_id="chair"), seed=0)
    dst = rigid_shape(shape_from_arrays(w, g.faces, shape_id="bar"), seed=1)
    return g, v, w, src, dst


# ------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------


def test_height_warp_is_monotone_and_continuous():
    w = HeightWarp(np.array([0.0, 1.0, 2.0]), np.array([1.0, 3.0, 3.5]))
    np.testing.assert_allclose(w.slopes, [2.0, 0.5])
    y = np.linspace(-1.0, 3.0, 401)
    out = w(y)
    assert np.all(np.diff(out) > 0)
    # linear extension beyond the knots with the end slopes
    np.testing.assert_allclose(w(np.array([-1.0, 3.0])), [-1.0, 4.0])
    np.testing.assert_allclose(w.slope_at(np.array([-5.0, 0.5, 1.5, 9.0])), [2, 2, 0.5, 0.5])


def test_fit_warp_recovers_a_planted_warp():
    rng = np.random.default_rng(0)
    ya = rng.uniform(0.0, 1.0, 2000)
    knots = np.linspace(0.0, 1.0, 9)
    yb = _bar_warp(ya) + 0.3
    fit = _fit_warp(ya, yb, knots, min_slope=0.05, smoothness=0.0)
    # the planted kinks are not on the knots: the fit is close, not exact
    grid = np.linspace(0.0, 1.0, 101)
    assert np.max(np.abs(fit(grid) - _bar_warp(grid) - 0.3)) < 0.02
    # exactly representable: recovered to rounding
    truth = HeightWarp(knots, np.cumsum(np.r_[0.1, rng.uniform(0.1, 0.3, 8)]))
    fit = _fit_warp(ya, truth(ya), knots, min_slope=0.05, smoothness=0.0)
    np.testing.assert_allclose(fit.values, truth.values, atol=1e-8)
    # the slope bound holds even when the data ask for a fold
    fit = _fit_warp(ya, 1.0 - ya, knots, min_slope=0.05, smoothness=0.0)
    assert np.all(fit.slopes >= 0.05 - 1e-9)


def test_support_heights_find_a_table_top():
    v, f = _table(height=0.7)
    r = rigid_shape(shape_from_arrays(v, f, shape_id="table"), seed=0)
    top = (0.7 - r.center[1]) / r.radius  # normalized frame
    h = support_heights(r.points, r.normals, count=2)
    assert abs(h[0] - top) < 0.1
    # the floor-level leg ends face down: the second support is far below the top
    assert len(h) == 1 or h[1] < top - 0.5
    # no up-facing surface: nothing found
    assert support_heights(r.points, np.tile([1.0, 0.0, 0.0], (len(r.points), 1))).size == 0


# ------------------------------------------------------------------------------------------
# alignment
# ------------------------------------------------------------------------------------------


def test_upright_alignment_undoes_a_planted_height_warp(chair_and_bar_chair):
    g, v, w, src, dst = chair_and_bar_chair
    al = align_upright(src, dst)[0]
    # the samples land where the planted warp put them (normalized target frame)
    got = al.apply(src.sample_points)
    true = dst.normalize(w[src.sample_ids])
    err = np.linalg.norm(got - true, axis=1)
    assert np.median(err) < 0.05 and np.mean(err < 0.15) > 0.9
    # the best similarity cannot: the seat goes to the wrong height
    sim = align_pair(src, dst)
    err_sim = np.linalg.norm(dst.normalize(sim.apply(v[src.sample_ids])) - true, axis=1)
    assert np.median(err_sim) > 2 * np.median(err)
    # parts: nearly every sample on its own part, far more than the similarity's
    up_ids = match_samples(_data([src, dst], "upright"), np.array([[0, 1]]))[0]
    rig_ids = rigid_correspondences(src, dst, sim)
    part = g.vertex_part[src.sample_ids]
    acc_up = np.mean(g.vertex_part[up_ids] == part)
    acc_rig = np.mean(g.vertex_part[rig_ids] == part)
    assert acc_up > 0.9 and acc_up > acc_rig + 0.1


def test_upright_of_a_copy_is_the_identity():
    g = generate_shape("chairs", 2, seed=0)
    a = rigid_shape(shape_from_arrays(g.vertices, g.faces, shape_id="a"), seed=0)
    b = rigid_shape(shape_from_arrays(g.vertices, g.faces, shape_id="b"), seed=3)
    al = align_upright(a, b)[0]
    true = b.normalize(np.asarray(g.vertices)[a.sample_ids])
    err = np.linalg.norm(al.apply(a.sample_points) - true, axis=1)
    assert np.median(err) < 0.03
    # slopes are loosely determined where the surface is vertical (a back's plate: only
    # its top edge fixes its height): measured 0.97-1.24
    np.testing.assert_allclose(al.warp.slopes, 1.0, atol=0.3)
    assert abs(al.scale - 1.0) < 0.05


def _data(rigids, matcher):
    """MatchData-like inputs of match_samples from RigidShapes (via prepare_matching's
    dataclass)."""
    return [MatchData(shape_id=r.id, matcher=matcher, samples=r.sample_ids, payload=r,
                      n_vertices=r.n_vertices, area=r.area) for r in rigids]


def test_upright_matcher_round_trip_candidates_and_errors(chair_and_bar_chair):
    g, v, w, src, dst = chair_and_bar_chair
    shapes = [shape_from_arrays(v, g.faces, shape_id="chair"),
              shape_from_arrays(w, g.faces, shape_id="bar")]
    data = [prepare_matching(s, r.sample_ids, matcher="upright", seed=k)
            for k, (s, r) in enumerate(zip(shapes, (src, dst), strict=True))]
    assert data[0].matcher == "upright" and data[0].payload.normals is not None
    M, dist = match_samples(data, np.array([[0, 1]]), round_trip=0.05, n_candidates=2,
                            return_round_trip=True)
    m = len(src.sample_ids)
    assert M.shape == (1, 2 * m)
    # most round trips through the independently fitted reverse warp come back (measured
    # 0.75 within 0.05)
    assert np.nanmean(dist[0, :m] <= 0.05) > 0.6
    np.testing.assert_array_equal(M[0, :m] >= 0, dist[0, :m] <= 0.05)
    # rigid data without normals (older stores): a clear error naming the shape
    arrays = {k: a for k, a in rigid_shapes_to_arrays([src]).items() if k != "normals"}
    old = rigid_shape_from_arrays(arrays, 0, v, shape_id="chair")
    with pytest.raises(InputError, match="chair.*normals"):
        match_samples(_data([old, dst], "upright"), np.array([[0, 1]]))
    with pytest.raises(ValueError, match="up must be"):
        align_upright(src, dst, up=3)


# ------------------------------------------------------------------------------------------
# the batched fast path against the reference
# ------------------------------------------------------------------------------------------


def test_batched_warp_evaluation_and_inverse_agree_with_height_warp():
    rng = np.random.default_rng(2)
    B, k = 5, 8
    lo, step = rng.uniform(-1, 0, B), rng.uniform(0.1, 0.3, B)
    slopes = rng.uniform(0.05, 2.0, (B, k))
    values = rng.normal(size=(B, 1)) + np.concatenate(
        [np.zeros((B, 1)), np.cumsum(slopes * step[:, None], axis=1)], axis=1)
    y = rng.uniform(-2.0, 2.0, (B, 300))  # inside and beyond the knots
    got, sl = _warp_eval(y, lo, step, values, slopes)
    for b in range(B):
        w = HeightWarp(lo[b] + step[b] * np.arange(k + 1), values[b])
        np.testing.assert_allclose(got[b], w(y[b]), atol=1e-12)
        np.testing.assert_allclose(sl[b], w.slope_at(y[b]), atol=1e-12)
    np.testing.assert_allclose(_warp_inverse(got, lo, step, values, slopes), y, atol=1e-9)


def test_batched_warp_solver_matches_lsq_linear():
    """The closed form + Cholesky-NNLS solver against scipy's bounded least squares
    (_fit_warp), on weighted problems with inactive and active slope bounds."""
    rng = np.random.default_rng(3)
    B, m, k = 6, 400, 8
    lo, step = np.zeros(B), np.full(B, 1.0 / k)
    ya = rng.uniform(-0.1, 1.1, (B, m))
    yb = np.stack([_bar_warp(ya[0]), 1.0 - ya[1],  # a fold: bounds active
                   np.where(ya[2] < 0.5, 0.0, ya[2]),  # a flat piece: bounds active
                   *(rng.normal(size=(1, m)) * 0.01 + 2.0 * ya[3:] + 1.0)])
    w = (rng.random((B, m)) < 0.7).astype(float)
    for smoothness in (0.0, 0.1):
        values, slopes = _solve_warps(ya, yb, w, lo, step, k, min_slope=0.05,
                                      smoothness=smoothness)
        assert np.all(slopes >= 0.05 - 1e-9)
        for b in range(B):
            sel = w[b] > 0
            ref = _fit_warp(ya[b, sel], yb[b, sel], np.linspace(0.0, 1.0, k + 1),
                            min_slope=0.05, smoothness=smoothness)
            np.testing.assert_allclose(values[b], ref.values, atol=1e-6, err_msg=str(b))


def test_batched_alignment_agrees_with_the_reference(chair_and_bar_chair):
    g, v, w, src, dst = chair_and_bar_chair
    true = dst.normalize(w[src.sample_ids])
    ref = align_upright(src, dst)[0]
    fast = align_upright_pairs([src, dst], np.array([[0, 1], [1, 0]]), k=2)
    assert len(fast) == 2 and len(fast[0]) == 2
    err_ref = np.linalg.norm(ref.apply(src.sample_points) - true, axis=1)
    err_fast = np.linalg.norm(fast[0][0].apply(src.sample_points) - true, axis=1)
    # the same start wins, and the grid look-ups cost little accuracy
    assert fast[0][0].start == ref.start
    assert np.median(err_fast) < 0.05 and np.median(err_fast) < np.median(err_ref) + 0.02
    assert fast[0][0].residual <= fast[0][1].residual * 1.2 + 1e-12
    # the reverse pair undoes the warp: round trips come back
    back = fast[1][0].apply(fast[0][0].apply(src.sample_points))
    assert np.median(np.linalg.norm(back - src.sample_points, axis=1)) < 0.05
    with pytest.raises(ValueError, match="mode"):
        align_upright_pairs([src, dst], np.array([[0, 1]]), mode="exact")


def test_a_flat_shape_gets_finite_alignments_both_ways():
    """A shape without height (a panel lying on the floor) must not divide by zero."""
    import warnings

    m = trimesh.creation.box(extents=(1.0, 0.0, 1.0))
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=0.05)
    flat = rigid_shape(shape_from_arrays(v, f, shape_id="flat"), seed=0)
    g = generate_shape("chairs", 0, seed=0)
    chair = rigid_shape(shape_from_arrays(g.vertices, g.faces, shape_id="chair"), seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no 0/0 anywhere
        fast = align_upright_pairs([flat, chair], np.array([[0, 1], [1, 0]]))
        ref = [align_upright(flat, chair)[0], align_upright(chair, flat)[0]]
    for al in [a[0] for a in fast] + ref:
        assert np.isfinite(al.residual) and np.all(np.isfinite(al.warp.values))
        assert np.all(al.warp.slopes >= 0.05 - 1e-9)
