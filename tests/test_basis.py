"""Laplacians, eigenbases and the projection API."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.spatial import cKDTree

from fmapflow.geometry import (
    Basis,
    choose_method,
    compute_basis,
    cotan_laplacian,
    evaluate_at_vertices,
    face_indicators,
    face_integrals,
    knn_graph_laplacian,
    laplacian_eigenpairs,
    project,
    reconstruct,
    shape_from_arrays,
    surface_sample,
    vertex_functions,
)

# Spherical harmonics: eigenvalue l(l+1) with multiplicity 2l+1.
SPHERE_EVALS = np.concatenate([[l * (l + 1)] * (2 * l + 1) for l in range(5)])  # 25 values


@pytest.fixture(scope="module")
def sphere_cotan(icosphere4):
    return compute_basis(icosphere4, k=25, method="cotan")


@pytest.fixture(scope="module")
def sphere_knn(icosphere4):
    return compute_basis(icosphere4, k=25, method="knn")


@pytest.fixture(scope="module")
def soup_basis(box_soup):
    return compute_basis(box_soup, k=30)


@pytest.fixture(scope="module")
def torus_basis(torus):
    return compute_basis(torus, k=60)


def _gram(b: Basis) -> np.ndarray:
    return b.evecs.T @ (b.mass[:, None] * b.evecs)


# --- Laplacians ----------------------------------------------------------------------------


def test_cotan_laplacian_properties(icosphere3):
    W, mass = cotan_laplacian(icosphere3.vertices, icosphere3.faces)
    assert sp.issparse(W) and W.shape == (642, 642)
    assert abs(W - W.T).max() < 1e-12
    np.testing.assert_allclose(W @ np.ones(642), 0, atol=1e-10)
    np.testing.assert_allclose(mass.sum(), icosphere3.area)
    # Dirichlet energy of a linear function = its squared gradient times the area (exact for
    # P1 elements, the mesh is a closed polyhedron so z restricted to it is piecewise linear).
    z = icosphere3.vertices[:, 2]
    assert z @ W @ z > 0
    W2, m2 = cotan_laplacian(3.0 * icosphere3.vertices, icosphere3.faces)
    assert abs(W2 - W).max() < 1e-10  # scale invariant
    np.testing.assert_allclose(m2, 9.0 * mass)


def test_knn_laplacian_properties(icosphere3):
    W, mass = knn_graph_laplacian(icosphere3.vertices, k=8)
    n = icosphere3.n_vertices
    assert abs(W - W.T).max() < 1e-12
    np.testing.assert_allclose(W @ np.ones(n), 0, atol=1e-9)
    assert np.all(mass > 0)
    # Mass estimate pi h^2 / k is about the area.
    assert 0.5 < mass.sum() / icosphere3.area < 2.0
    Wb, _ = knn_graph_laplacian(icosphere3.vertices, k=8, weights="binary")
    assert set(np.unique(Wb.data[Wb.data < 0])) == {-1.0}
    with pytest.raises(ValueError):
        knn_graph_laplacian(icosphere3.vertices, weights="nope")


def test_knn_laplacian_disconnected_and_bridged():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    pts = np.vstack([a, a + [10.0, 0, 0]])  # two far-apart spheres
    for connect, zeros in [(False, 2), (True, 1)]:
        W, mass = knn_graph_laplacian(pts, k=10, connect=connect)
        evals, evecs = laplacian_eigenpairs(W, mass, 6)
        n_zero = int((evals < 1e-8 * evals[-1]).sum())
        assert n_zero == zeros
        np.testing.assert_allclose(evecs.T @ (mass[:, None] * evecs), np.eye(6), atol=1e-10)


# --- bases ---------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["sphere_cotan", "sphere_knn", "soup_basis"])
def test_mass_orthonormal_and_sorted(request, which):
    b = request.getfixturevalue(which)
    np.testing.assert_allclose(_gram(b), np.eye(b.K), atol=1e-10)
    np.testing.assert_allclose(b.mass.sum(), 1.0, rtol=1e-12)
    assert np.all(np.diff(b.evals) >= 0)
    assert abs(b.evals[0]) < 1e-8
    assert b.evals[1] > 1e-3
    # The constant function is the first eigenvector (unit area: value 1).
    np.testing.assert_allclose(b.evecs[:, 0], 1.0, atol=1e-6)
    assert b.points.shape == (b.n_points, 3) and b.mass.shape == (b.n_points,)


def test_sphere_spectrum_cotan(icosphere4, sphere_cotan):
    b = sphere_cotan
    assert b.kind == "cotan" and b.n_points == icosphere4.n_vertices == 2562
    np.testing.assert_allclose(b.points, icosphere4.vertices)
    # Back to the unit sphere: eigenvalues at unit area times 1/area.
    ev = b.evals * b.scale**2
    rel = np.abs(ev[1:] - SPHERE_EVALS[1:]) / SPHERE_EVALS[1:]
    assert rel.max() < 0.012  # measured 0.67% (l=4) on the subdivision-4 icosphere
    # Multiplicities 1, 3, 5, 7, 9: the spread inside a cluster is far below the gaps.
    start = 0
    for l in range(5):
        group = ev[start : start + 2 * l + 1]
        assert np.ptp(group) < 0.01 * (2 * l + 2)
        start += 2 * l + 1


def test_sphere_spectrum_knn(sphere_knn):
    # The calibrated kNN graph Laplacian approximates the same spectrum, more loosely.
    ev = sphere_knn.evals * sphere_knn.scale**2
    rel = np.abs(ev[1:] - SPHERE_EVALS[1:]) / SPHERE_EVALS[1:]
    assert rel.max() < 0.12  # measured 5.3-5.7% over seeds
    assert sphere_knn.n_points == 4000 and sphere_knn.n_vertices == 2562


@pytest.fixture(scope="module")
def sphere_budget(icosphere4):
    return compute_basis(icosphere4, k=25, method="knn", max_points=2000)


def test_point_budget_basis_invariants(icosphere4, sphere_budget):
    # 2562 vertices + 1438 samples exceed the budget: the graph is on <= 2000 evenly spread
    # samples only; the vertices carry extended values and no mass.
    b = sphere_budget
    nv = icosphere4.n_vertices
    assert b.n_vertices == nv and 1800 <= b.n_points - nv <= 2000
    np.testing.assert_array_equal(b.mass[:nv], 0.0)
    np.testing.assert_allclose(_gram(b), np.eye(b.K), atol=1e-10)
    np.testing.assert_allclose(b.mass.sum(), 1.0, rtol=1e-12)
    np.testing.assert_allclose(b.evecs[:, 0], 1.0, atol=1e-6)  # extension keeps constants
    q = b.face_quadrature
    np.testing.assert_allclose(np.asarray(q.sum(axis=0)).ravel(), b.mass, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(q.sum(axis=1)).ravel(),
                               icosphere4.face_areas * b.scale**2, rtol=0.2)
    np.testing.assert_allclose(project(b, np.ones(nv)), np.eye(b.K)[0], atol=1e-10)
    # Nodes are spread: no two closer than the thinning radius.
    nodes = b.points[nv:]
    r = np.sqrt(icosphere4.area / (3 * 2000))
    assert len(cKDTree(nodes).query_pairs(0.99 * r)) == 0


def test_point_budget_sphere_spectrum_and_extension(icosphere4, sphere_budget):
    b = sphere_budget
    ev = b.evals * b.scale**2
    rel = np.abs(ev[1:] - SPHERE_EVALS[1:]) / SPHERE_EVALS[1:]
    assert rel.max() < 0.12  # measured 6.7% (4000 vertex+sample nodes: 5.8%)
    # l = 1 eigenfunctions are the coordinate functions; the extended vertex values of
    # that eigenspace must reproduce x, y, z at the vertices.
    V = icosphere4.vertices - icosphere4.vertices.mean(axis=0)
    E = b.evecs[: b.n_vertices, 1:4]
    coef, *_ = np.linalg.lstsq(E, V, rcond=None)
    resid = np.linalg.norm(E @ coef - V) / np.linalg.norm(V)
    assert resid < 0.05


def test_point_budget_only_above_the_budget(icosphere3):
    # 642 vertices + 1000 samples fit the budget: the ordinary basis, bit for bit.
    a = compute_basis(icosphere3, k=10, method="knn", seed=2, n_samples=1000)
    b = compute_basis(icosphere3, k=10, method="knn", seed=2, n_samples=1000, max_points=2000)
    np.testing.assert_array_equal(a.evecs, b.evecs)
    np.testing.assert_array_equal(a.mass, b.mass)


def test_auto_method(icosphere3, box_soup, soup_basis):
    assert choose_method(icosphere3) == "cotan"
    assert compute_basis(icosphere3, k=5).kind == "cotan"
    assert choose_method(box_soup) == "knn"
    assert soup_basis.kind == "knn"


def test_auto_method_tolerates_a_few_nonmanifold_edges(icosphere3):
    v, f = icosphere3.vertices, icosphere3.faces

    def with_fins(n):
        # Extra triangles on existing edges: each makes one edge non-manifold.
        fins = f[:n, :2]
        tips = v[fins].mean(axis=1) * 1.3
        ids = np.arange(len(v), len(v) + n)
        faces = np.vstack([f, np.column_stack([fins, ids])])
        return shape_from_arrays(np.vstack([v, tips]), faces, shape_id="fins")

    assert choose_method(with_fins(2)) == "cotan"
    many = with_fins(200)
    assert many.n_nonmanifold_edges > 0.01 * many.n_edges
    assert choose_method(many) == "knn"


def test_soup_basis(box_soup, soup_basis):
    b = soup_basis
    nv = box_soup.n_vertices
    assert b.n_vertices == nv and b.n_points == nv + 4000 - nv
    np.testing.assert_allclose(b.points[:nv], box_soup.vertices)
    # Samples lie on their faces.
    samples, faces = b.points[nv:], b.point_faces[nv:]
    assert np.all(b.point_faces[:nv] == -1) and faces.min() >= 0
    tri = box_soup.vertices[box_soup.faces[faces]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    off = np.einsum("ij,ij->i", samples - tri[:, 0], normal)
    assert np.abs(off).max() < 1e-12
    # One zero eigenvalue: the disjoint box is bridged to the rest.
    assert (b.evals < 1e-8).sum() == 1


def test_soup_basis_is_smooth(soup_basis):
    """Low eigenfunctions vary slowly between neighbouring points (vs a random function)."""
    b = soup_basis
    _, nbr = cKDTree(b.points).query(b.points, k=9)
    i, j = np.repeat(np.arange(b.n_points), 8), nbr[:, 1:].ravel()

    def roughness(f):
        return np.mean((f[i] - f[j]) ** 2) / np.sum(b.mass * f**2)

    rng = np.random.default_rng(0)
    random_level = np.median([roughness(rng.standard_normal(b.n_points)) for _ in range(5)])
    for kk in range(1, 6):
        assert roughness(b.evecs[:, kk]) < 0.02 * random_level
    # Roughness grows with frequency.
    assert roughness(b.evecs[:, 25]) > roughness(b.evecs[:, 1])


def test_cotan_on_disconnected_mesh(box_soup):
    b = compute_basis(box_soup, k=10, method="cotan")
    # Seven closed boxes: seven zero eigenvalues, still an orthonormal basis.
    assert (b.evals < 1e-8).sum() == 7
    np.testing.assert_allclose(_gram(b), np.eye(10), atol=1e-10)


def test_deterministic_and_sign_convention(icosphere3):
    a = compute_basis(icosphere3, k=12, method="knn", seed=3)
    b = compute_basis(icosphere3, k=12, method="knn", seed=3)
    np.testing.assert_array_equal(a.evecs, b.evecs)
    np.testing.assert_array_equal(a.mass, b.mass)
    big = np.abs(a.evecs).argmax(axis=0)
    assert np.all(a.evecs[big, np.arange(12)] > 0)


def test_unit_area_scaling(icosphere3):
    big = shape_from_arrays(5.0 * icosphere3.vertices, icosphere3.faces, shape_id="big")
    a = compute_basis(icosphere3, k=10, method="cotan")
    b = compute_basis(big, k=10, method="cotan")
    np.testing.assert_allclose(a.evals, b.evals, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(b.scale, a.scale / 5.0)
    np.testing.assert_allclose(b.points, big.vertices)


def test_small_mesh_gets_fewer_functions(tetra_arrays, caplog):
    s = shape_from_arrays(*tetra_arrays, shape_id="tet")
    with caplog.at_level(logging.WARNING, logger="fmapflow.geometry"):
        b = compute_basis(s, k=30, method="cotan")
    assert b.K == 4 and "only 4 basis functions" in caplog.text
    np.testing.assert_allclose(_gram(b), np.eye(4), atol=1e-10)


def test_arrays_round_trip(soup_basis):
    c = Basis.from_arrays(soup_basis.to_arrays())
    np.testing.assert_array_equal(c.evecs, soup_basis.evecs)
    assert c.kind == "knn" and c.n_vertices == soup_basis.n_vertices
    assert abs(c.face_quadrature - soup_basis.face_quadrature).max() == 0
    assert abs(c.interpolation - soup_basis.interpolation).max() == 0


# --- projection API ------------------------------------------------------------------------


def test_project_reconstruct(sphere_cotan, icosphere4):
    b = sphere_cotan
    coeffs = np.random.default_rng(0).standard_normal((b.K, 3))
    f = reconstruct(b, coeffs)
    assert f.shape == (b.n_points, 3)
    np.testing.assert_allclose(project(b, f), coeffs, atol=1e-10)
    np.testing.assert_allclose(project(b, f[:, 0]), coeffs[:, 0], atol=1e-10)
    np.testing.assert_allclose(evaluate_at_vertices(b, coeffs), f[: b.n_vertices])
    # z is (nearly) a first-order harmonic: its energy sits in coefficients 1..3.
    a = project(b, icosphere4.vertices[:, 2])
    assert np.sum(a[1:4] ** 2) > 0.999 * np.sum(a**2)


def _part_vertex_fraction(shape, basis, part):
    """P1-lumped version of a face-set indicator: the fraction of each vertex's mass in it."""
    area = np.where(part, shape.face_areas, 0.0) * basis.scale**2 / 3
    inside = np.bincount(shape.faces.ravel(), np.repeat(area, 3), minlength=shape.n_vertices)
    return inside / basis.mass


def test_face_integrals_cotan_exact(torus, torus_basis):
    b = torus_basis
    fi = face_integrals(b, torus)
    assert fi.shape == (torus.n_faces, b.K)
    # Exact for P1: area * mean of the three corner values.
    f = torus.faces[7]
    expect = torus.face_areas[7] * b.scale**2 * b.evecs[f].mean(axis=0)
    np.testing.assert_allclose(fi[7], expect, rtol=1e-12)
    # The whole surface projects to the constant function.
    np.testing.assert_allclose(fi.sum(0), np.eye(b.K)[0], atol=1e-10)
    # A face set's coefficients are the projection of its lumped vertex indicator.
    part = torus.vertices[torus.faces].mean(axis=1)[:, 0] > 0.5
    chi = _part_vertex_fraction(torus, b, part)
    np.testing.assert_allclose(fi[part].sum(0), project(b, chi), atol=1e-12)


def test_part_reconstruction_improves_with_k(torus, torus_basis):
    b = torus_basis
    part = torus.vertices[torus.faces].mean(axis=1)[:, 0] > 0.5
    chi = _part_vertex_fraction(torus, b, part)
    a = face_integrals(b, torus)[part].sum(0)
    norm = np.sqrt(np.sum(b.mass * chi**2))
    errors = []
    for K in (10, 30, 60):
        rec = b.evecs[:, :K] @ a[:K]
        errors.append(np.sqrt(np.sum(b.mass * (chi - rec) ** 2)) / norm)
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.6 * errors[0]
    assert errors[2] < 0.25


def test_face_integrals_knn(box_soup, soup_basis):
    b = soup_basis
    fi = face_integrals(b, box_soup)
    # Quadrature rows sum to the face areas (unit-area scaling), columns to the masses.
    q = b.face_quadrature
    np.testing.assert_allclose(np.asarray(q.sum(axis=0)).ravel(), b.mass, rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(q.sum(axis=1)).ravel(), box_soup.face_areas * b.scale**2, rtol=0.01
    )
    np.testing.assert_allclose(fi.sum(0), np.eye(b.K)[0], atol=1e-10)
    # The seat indicator, reconstructed, is high on the seat and low far from it.
    centers = box_soup.vertices[box_soup.faces].mean(axis=1)
    seat = (np.abs(centers[:, 2] - 0.5) < 0.051) & (np.abs(centers[:, :2]).max(axis=1) < 0.5)
    rec = reconstruct(b, fi[seat].sum(0))
    on_seat = (np.abs(b.points[:, 2] - 0.5) < 0.051) & (np.abs(b.points[:, :2]).max(axis=1) < 0.3)
    far = b.points[:, 2] > 1.1
    assert rec[on_seat].mean() > 0.6 and np.abs(rec[far]).mean() < 0.2


def test_face_indicators(torus, torus_basis):
    b = torus_basis
    x = torus.vertices[torus.faces].mean(axis=1)[:, 0]
    labels = np.digitize(x, [-0.5, 0.5])  # 0, 1, 2
    ind = face_indicators(b, torus, labels)
    assert ind.shape == (b.K, 3)
    fi = face_integrals(b, torus)
    for lab in range(3):
        np.testing.assert_allclose(ind[:, lab], fi[labels == lab].sum(0), atol=1e-12)
    np.testing.assert_allclose(ind.sum(axis=1), np.eye(b.K)[0], atol=1e-10)
    ind2 = face_indicators(b, torus, labels, label_values=[2, 7, 0])
    np.testing.assert_allclose(ind2[:, 0], ind[:, 2])
    np.testing.assert_allclose(ind2[:, 1], 0)
    np.testing.assert_allclose(ind2[:, 2], ind[:, 0])


def test_vertex_functions(torus, torus_basis):
    b = torus_basis
    ids = np.array([0, 100, 500])
    raw = vertex_functions(b, ids, smoothing=0.0)
    np.testing.assert_allclose(raw, b.evecs[ids].T)
    smooth = vertex_functions(b, ids)
    assert smooth.shape == (b.K, 3)
    np.testing.assert_allclose(smooth[-1], raw[-1] * np.exp(-1.0))
    # The smoothed indicator peaks at (or right next to) its vertex.
    vals = evaluate_at_vertices(b, smooth)
    peak = vals.argmax(axis=0)
    dist = np.linalg.norm(torus.vertices[peak] - torus.vertices[ids], axis=1)
    assert dist.max() < 0.2
    with pytest.raises(IndexError):
        vertex_functions(b, [b.n_points])


def test_vertex_values_on_knn_basis(box_soup, soup_basis):
    # Values given only at the vertices are interpolated to the samples of a kNN basis.
    b = soup_basis
    np.testing.assert_allclose(project(b, np.ones(b.n_vertices)), np.eye(b.K)[0], atol=1e-10)
    z = box_soup.vertices[:, 2]
    pts, faces, bary = surface_sample(box_soup, 10, seed=0)
    assert project(b, z).shape == (b.K,)
    np.testing.assert_allclose(b.interpolation @ z, b.points[:, 2], atol=1e-12)
    with pytest.raises(ValueError):
        project(b, np.ones(7))


def test_knn_basis_on_welded_duplicates():
    # A soup with every triangle's vertices split (as exported by many tools).
    m = trimesh.creation.box()
    v = m.vertices[m.faces].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    s = shape_from_arrays(v, f, shape_id="split")
    assert s.n_components == 12
    b = compute_basis(s, k=10, n_samples=600)
    assert b.kind == "knn"
    np.testing.assert_allclose(_gram(b), np.eye(10), atol=1e-10)
    # Coincident vertices get identical eigenfunction values.
    same = np.all(v[0] == v, axis=1)
    assert same.sum() > 1
    ev = b.evecs[: b.n_vertices]
    np.testing.assert_allclose(ev[same], np.broadcast_to(ev[0], ev[same].shape))
    np.testing.assert_allclose(b.mass[: b.n_vertices][same], b.mass[0])
