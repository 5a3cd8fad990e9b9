"""Evaluation metrics (section 4.1, Table 1), geodesics and plots."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from fmapflow.evaluation.geodesic import (
    geodesic_distances,
    heat_geodesics,
    mesh_graph_geodesics,
)
from fmapflow.evaluation.metrics import (
    KIM_THRESHOLDS,
    correspondence_errors,
    coseg_accuracy,
    kim_curve,
    rand_index,
    rand_index_error,
    segment_alignment_error,
    symmetric_correspondence_errors,
)
from fmapflow.evaluation.plots import plot_kim_curves

# ---------------------------------------------------------------- Kim et al. 2011 curves


def test_kim_curve_hand_made():
    errors = [0.0, 0.05, 0.1, 0.3, np.nan]
    f = kim_curve(errors, thresholds=[0.0, 0.05, 0.1, 0.25, 1.0])
    np.testing.assert_allclose(f, [1 / 5, 2 / 5, 3 / 5, 3 / 5, 4 / 5])  # NaN never counts
    assert kim_curve([], thresholds=[0.1]).tolist() == [0.0]


def test_kim_curve_default_thresholds_and_monotone():
    assert KIM_THRESHOLDS.shape == (26,) and KIM_THRESHOLDS[-1] == 0.25
    assert not KIM_THRESHOLDS.flags.writeable
    rng = np.random.default_rng(0)
    e = rng.exponential(0.08, size=(7, 36))
    f = kim_curve(e)
    assert f.shape == (26,)
    assert np.all(np.diff(f) >= 0) and 0 <= f[0] <= f[-1] <= 1
    brute = [(e.ravel() <= t).mean() for t in KIM_THRESHOLDS]
    np.testing.assert_allclose(f, brute)


def test_correspondence_errors_and_symmetric_variant():
    # A "target" with 6 vertices on a line: geodesic distance = |x_a - x_b|.
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    true = np.array([0, 5, 2])
    rows = np.abs(x[true][:, None] - x[None, :])
    area = 4.0
    pred = np.array([1, 0, 2])  # point 1 lands on its mirror (point 0's vertex)
    e = correspondence_errors(pred, true, rows, area)
    np.testing.assert_allclose(e, [1 / 2, 5 / 2, 0.0])
    es = symmetric_correspondence_errors(pred, true, rows, area, [[0, 1]])
    np.testing.assert_allclose(es, [1 / 2, 0.0, 0.0])  # the flip is forgiven, for diagnostics
    # Rows in the wrong order are caught.
    with pytest.raises(ValueError, match="not 0 at true_vertices"):
        correspondence_errors(pred, true, rows[::-1], area)
    with pytest.raises(ValueError, match="area"):
        correspondence_errors(pred, true, rows, 0.0)
    with pytest.raises(ValueError, match="more than one"):
        symmetric_correspondence_errors(pred, true, rows, area, [[0, 1], [1, 2]])


# ---------------------------------------------------------------- eq. (13)


def _sphere_basis(subdivisions=3, degree=4):
    """Mass-orthonormal polynomial basis on an icosphere (a smooth reduced space)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = m.vertices
    mass = np.zeros(len(V))
    np.add.at(mass, m.faces.ravel(), np.repeat(m.area_faces / 3, 3))
    cols = [
        V[:, 0] ** a * V[:, 1] ** b * V[:, 2] ** c
        for a, b, c in itertools.product(range(degree + 1), repeat=3)
        if a + b + c <= degree
    ]
    A = np.stack(cols, axis=1) * np.sqrt(mass)[:, None]
    Q, R = np.linalg.qr(A)
    keep = np.abs(np.diag(R)) > 1e-8 * np.abs(np.diag(R)).max()
    Phi = Q[:, keep] / np.sqrt(mass)[:, None]  # Phi^T M Phi = I
    return V, mass, Phi


def test_segment_alignment_error_exact_indicators():
    rng = np.random.default_rng(1)
    n = 40
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))  # a full orthonormal basis
    labels = rng.integers(0, 4, n)
    f = np.stack([(labels == s).astype(float) for s in range(4)], axis=1)
    coef = Q.T @ f
    e_id = segment_alignment_error(np.eye(n), coef, coef)
    np.testing.assert_allclose(e_id, 0.0, atol=1e-12)
    # Disjoint segments are orthogonal: error exactly 1.
    e_orth = segment_alignment_error(np.eye(n), coef[:, [0, 1]], coef[:, [2, 3]])
    np.testing.assert_allclose(e_orth, 1.0, atol=1e-12)
    # Scale-invariant, a scalar for 1-D input, 1 for a segment mapped to nothing.
    assert segment_alignment_error(3 * np.eye(n), coef[:, 0], 2 * coef[:, 0]) == pytest.approx(0)
    assert segment_alignment_error(np.zeros((n, n)), coef[:, 0], coef[:, 0]) == 1.0


def test_segment_alignment_error_reduced_basis_and_gram():
    V, mass, Phi = _sphere_basis()
    top = (V[:, 2] > 0.5).astype(float)
    bottom = (V[:, 2] < -0.5).astype(float)
    ft, fb = Phi.T @ (mass * top), Phi.T @ (mass * bottom)  # projections (section 2.1)
    K = Phi.shape[1]
    assert segment_alignment_error(np.eye(K), ft, ft) == pytest.approx(0.0, abs=1e-12)
    e = segment_alignment_error(np.eye(K), ft, fb)
    assert abs(e - 1.0) < 0.1  # far-apart segments: ~orthogonal even after projection
    # A non-orthonormal basis B = Phi T: coefficients change, the error does not with gram.
    rng = np.random.default_rng(2)
    T = rng.standard_normal((K, K)) + 3 * np.eye(K)
    Ti = np.linalg.inv(T)
    gram = T.T @ T
    e2 = segment_alignment_error(np.eye(K), Ti @ ft, Ti @ fb, gram=gram)
    assert e2 == pytest.approx(e, abs=1e-9)


# ---------------------------------------------------------------- co-segmentation (Table 1)


def test_coseg_accuracy_label_permutation_and_hand_example():
    true = [np.array([1, 1, 2, 2, 3]), np.array([1, 2, 3, 3])]
    areas = [np.ones(5), np.array([1.0, 1.0, 1.0, 1.0])]
    perm = {1: 7, 2: 5, 3: 9}
    pred = [np.vectorize(perm.get)(t) for t in true]
    assert coseg_accuracy(pred, true, areas) == pytest.approx(1.0)
    # One shape: areas 1,1,1,1, truth [1,1,2,2], prediction [5,5,5,7]: 5->1 (2), 7->2 (1).
    assert coseg_accuracy([[5, 5, 5, 7]], [[1, 1, 2, 2]], None) == pytest.approx(0.75)
    # Area weighting flips the best matching: 5->2 covers area 6 of 10 (7 then matches
    # nothing it overlaps), better than 5->1, 7->2 (2 + 2).
    assert coseg_accuracy([[5, 5, 5, 7]], [[1, 1, 2, 2]], [[1, 1, 6, 2]]) == pytest.approx(0.6)


def test_coseg_accuracy_collection_vs_per_shape_and_label_counts():
    true = [np.array([1, 1, 2, 2]), np.array([1, 1, 2, 2])]
    pred = [np.array([0, 0, 1, 1]), np.array([1, 1, 0, 0])]  # labels swapped on shape 2
    assert coseg_accuracy(pred, true, None, per_shape=True) == pytest.approx(1.0)
    assert coseg_accuracy(pred, true, None) == pytest.approx(0.5)
    # More predicted labels than true ones: the extra label counts as wrong.
    assert coseg_accuracy([[0, 0, 1, 2]], [[1, 1, 2, 2]], None) == pytest.approx(0.75)
    # Fewer: the unmatched true label is lost.
    assert coseg_accuracy([[0, 0, 0, 0, 1, 1]], [[1, 1, 2, 2, 3, 3]], None) == pytest.approx(4 / 6)
    # Each shape counts equally whatever its scale.
    a = coseg_accuracy(pred, true, [np.ones(4), np.ones(4)], per_shape=True)
    b = coseg_accuracy(pred, true, [np.ones(4), 1e3 * np.ones(4)], per_shape=True)
    assert a == b
    with pytest.raises(ValueError, match="labels"):
        coseg_accuracy([[1, 2]], [[1]], None)


# ---------------------------------------------------------------- Rand index


def _rand_brute(a, b, w):
    num = den = 0.0
    for p, q in itertools.combinations(range(len(a)), 2):
        agree = (a[p] == a[q]) == (b[p] == b[q])
        num += w[p] * w[q] * agree
        den += w[p] * w[q]
    return num / den


def test_rand_index_known_values():
    a = [0, 0, 1, 1]
    assert rand_index(a, a) == 1.0
    assert rand_index(a, [5, 5, 3, 3]) == 1.0  # label values do not matter
    assert rand_index(a, [0, 0, 0, 1]) == pytest.approx(0.5)  # 3 of 6 pairs agree
    assert rand_index([0, 0, 0], [1, 2, 3]) == 0.0
    assert rand_index_error(a, [0, 0, 0, 1]) == pytest.approx(0.5)


def test_rand_index_matches_pairwise_definition():
    rng = np.random.default_rng(3)
    a = rng.integers(0, 4, 60)
    b = rng.integers(0, 6, 60)
    w = rng.random(60)
    assert rand_index(a, b) == pytest.approx(_rand_brute(a, b, np.ones(60)), rel=1e-12)
    assert rand_index(a, b, w) == pytest.approx(_rand_brute(a, b, w), rel=1e-12)
    perm = rng.permutation(60)
    assert rand_index(a[perm], b[perm], w[perm]) == pytest.approx(rand_index(a, b, w))
    assert rand_index(a, b) == pytest.approx(rand_index(b, a))


# ---------------------------------------------------------------- geodesics


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)  # 2562 vertices
    V = np.asarray(m.vertices)
    src = np.random.default_rng(4).choice(len(V), 6, replace=False)
    Vn = V / np.linalg.norm(V, axis=1, keepdims=True)
    exact = np.arccos(np.clip(Vn[src] @ Vn.T, -1.0, 1.0))
    return V, np.asarray(m.faces), src, exact


def _rel(d, exact):
    mask = exact > 0.1  # relative error is meaningless right at the source
    return np.abs(d - exact)[mask] / exact[mask]


@pytest.mark.parametrize(
    ("method", "mean_bound", "p95_bound"),
    # Measured on this sphere: edges 0.068/0.127, unfolded 0.015/0.028, heat 0.010/0.019.
    [("edges", 0.08, 0.15), ("unfolded", 0.02, 0.035), ("heat", 0.013, 0.025)],
)
def test_geodesics_on_unit_sphere(sphere, method, mean_bound, p95_bound):
    V, F, src, exact = sphere
    d = geodesic_distances(V, F, src, method=method)
    assert d.shape == (len(src), len(V))
    np.testing.assert_array_equal(d[np.arange(len(src)), src], 0.0)
    rel = _rel(d, exact)
    assert rel.mean() < mean_bound
    assert np.quantile(rel, 0.95) < p95_bound


def test_unfolded_edges_only_shorten_graph_paths(sphere):
    V, F, src, _ = sphere
    plain = mesh_graph_geodesics(V, F, src)
    unf = mesh_graph_geodesics(V, F, src, unfold=True)
    assert np.all(unf <= plain + 1e-12) and np.mean(unf < plain - 1e-9) > 0.5


def test_heat_method_needs_intrinsic_delaunay_on_obtuse_meshes():
    # A triangular lattice stretched 6x along x: triangles with ~160 degree angles, and the
    # exact geodesic distance is the Euclidean one (flat, convex domain).
    nx = ny = 30
    P = np.array([(i + 0.5 * (j % 2), j * np.sqrt(3) / 2) for j in range(ny) for i in range(nx)])
    F = Delaunay(P).simplices
    V = np.c_[6.0 * P[:, 0], P[:, 1], np.zeros(len(P))]
    src = np.array([0, len(P) // 2 + nx // 2, len(P) - 1])
    exact = np.linalg.norm(V[src][:, None] - V[None], axis=2)
    mask = exact > 2.0
    err = {
        "idt": heat_geodesics(V, F, src),
        "raw": heat_geodesics(V, F, src, intrinsic_delaunay=False),
    }
    rel = {k: (np.abs(d - exact)[mask] / exact[mask]).mean() for k, d in err.items()}
    assert rel["idt"] < 0.03 < 0.3 < rel["raw"]
    # both back-ends (measured: potpourri3d 0.0099 / 0.64, fmapflow 0.023 / 0.64)
    for backend, bound in (("potpourri3d", 0.015), ("fmapflow", 0.03)):
        idt = heat_geodesics(V, F, src, backend=backend)
        raw = heat_geodesics(V, F, src, backend=backend, intrinsic_delaunay=False)
        r_idt = (np.abs(idt - exact)[mask] / exact[mask]).mean()
        r_raw = (np.abs(raw - exact)[mask] / exact[mask]).mean()
        assert r_idt < bound and r_raw > 0.3, (backend, r_idt, r_raw)


def test_heat_backends_agree(sphere):
    """potpourri3d (the default where importable) against the implementation kept here as
    the reference: the same distances on the icosphere (measured: 1.2e-4 apart at most, on
    distances up to pi; both 0.0099 mean relative error), and the same handling of
    sources, components and vertices in no face."""
    V, F, src, exact = sphere
    pp = heat_geodesics(V, F, src, backend="potpourri3d")
    fm = heat_geodesics(V, F, src, backend="fmapflow")
    assert np.abs(pp - fm).max() < 1e-3
    np.testing.assert_array_equal(heat_geodesics(V, F, src), pp)  # "auto"
    for d in (pp, fm):
        assert _rel(d, exact).mean() < 0.011
    # two components and a vertex in no face: inf off the source's component, 0 at it
    a = trimesh.creation.icosphere(subdivisions=2)
    b = a.copy()
    b.apply_translation([5, 0, 0])
    m = trimesh.util.concatenate([a, b])
    Vm = np.vstack([m.vertices, [[9.0, 9.0, 9.0]]])
    n_a = len(a.vertices)
    srcs = [0, n_a + 3]
    got = {k: heat_geodesics(Vm, m.faces, srcs, backend=k) for k in ("potpourri3d", "fmapflow")}
    for d in got.values():
        np.testing.assert_array_equal(d[[0, 1], srcs], 0.0)
        assert np.isinf(d[0, n_a:]).all() and np.isinf(d[1, :n_a]).all()
        assert np.isinf(d[:, -1]).all() and np.all(d[np.isfinite(d)] >= 0)
    fin = np.isfinite(got["fmapflow"])
    np.testing.assert_array_equal(np.isfinite(got["potpourri3d"]), fin)
    assert np.abs(got["potpourri3d"][fin] - got["fmapflow"][fin]).max() < 0.02
    with pytest.raises(ValueError, match="backend"):
        heat_geodesics(V, F, src, backend="gc")


def test_heat_falls_back_without_potpourri3d(sphere, monkeypatch):
    import sys

    from fmapflow.evaluation.geodesic import have_potpourri3d

    V, F, src, _ = sphere
    assert have_potpourri3d()  # a regular dependency
    monkeypatch.setitem(sys.modules, "potpourri3d", None)  # import potpourri3d now fails
    assert not have_potpourri3d()
    np.testing.assert_array_equal(heat_geodesics(V, F, src),
                                  heat_geodesics(V, F, src, backend="fmapflow"))


def test_geodesics_disconnected_components_and_bad_input():
    a = trimesh.creation.icosphere(subdivisions=1)
    b = a.copy()
    b.apply_translation([5, 0, 0])
    m = trimesh.util.concatenate([a, b])
    for method in ("edges", "unfolded", "heat"):
        d = geodesic_distances(m.vertices, m.faces, [0], method=method)
        n_a = len(a.vertices)
        assert np.isfinite(d[0, :n_a]).all() and np.isinf(d[0, n_a:]).all()
    with pytest.raises(ValueError, match="sources"):
        geodesic_distances(m.vertices, m.faces, [len(m.vertices)])
    with pytest.raises(ValueError, match="unknown geodesic method"):
        geodesic_distances(m.vertices, m.faces, [0], method="exact")


def test_errors_pipeline_on_sphere(sphere):
    """Geodesic rows from the true vertices feed correspondence_errors directly."""
    V, F, src, exact = sphere
    rows = geodesic_distances(V, F, src)
    area = 4 * np.pi
    e0 = correspondence_errors(src, src, rows, area)
    np.testing.assert_array_equal(e0, 0.0)
    far = np.argmax(exact, axis=1)  # antipodes: pi / sqrt(4 pi) = 0.886
    e = correspondence_errors(far, src, rows, area)
    np.testing.assert_allclose(e, np.pi / np.sqrt(area), rtol=0.03)


# ---------------------------------------------------------------- plots


def test_plot_kim_curves_writes_png(tmp_path):
    t = KIM_THRESHOLDS
    curves = {"ours": (t, kim_curve(np.linspace(0, 0.2, 50))), "baseline": (t, t * 2)}
    out = plot_kim_curves(curves, tmp_path / "sub" / "kim.png", title="test")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    with pytest.raises(ValueError, match="no curves"):
        plot_kim_curves({}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="thresholds"):
        plot_kim_curves({"bad": (t, t[:-1])}, tmp_path / "x.png")
