"""Surface sampling and farthest-point sampling."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from fmapflow.geometry import (
    farthest_point_sample,
    sample_vertices,
    shape_from_arrays,
    surface_sample,
)


def test_surface_sample_on_surface(icosphere3):
    pts, faces, bary = surface_sample(icosphere3, 5000, seed=1)
    assert pts.shape == (5000, 3) and faces.shape == (5000,) and bary.shape == (5000, 3)
    assert faces.dtype == np.int64
    assert np.all(bary >= 0)
    np.testing.assert_allclose(bary.sum(1), 1.0)
    tri = icosphere3.vertices[icosphere3.faces[faces]]
    np.testing.assert_allclose(np.einsum("ni,nij->nj", bary, tri), pts, atol=1e-14)
    # On the polyhedron inscribed in the unit sphere: radius between inradius and 1.
    r = np.linalg.norm(pts, axis=1)
    assert r.max() <= 1 + 1e-12 and r.min() > 0.98


def test_surface_sample_is_area_weighted():
    # Two triangles of areas 1/2 and 3/2.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 1, 0]], float)
    s = shape_from_arrays(v, [[0, 1, 2], [3, 4, 5]], shape_id="two")
    _, faces, bary = surface_sample(s, 40_000, seed=0)
    assert abs(np.mean(faces == 0) - 0.25) < 0.01
    # Uniform inside a triangle: each barycentric coordinate has mean 1/3.
    np.testing.assert_allclose(bary.mean(0), 1 / 3, atol=0.01)


def test_surface_sample_seeded(icosphere3):
    a = surface_sample(icosphere3, 100, seed=5)
    b = surface_sample(icosphere3, 100, seed=5)
    c = surface_sample(icosphere3, 100, seed=6)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_fps_spreads_points():
    pts = np.random.default_rng(0).random((3000, 3))
    idx = farthest_point_sample(pts, 60, seed=0)
    assert len(np.unique(idx)) == 60
    fps_min = pdist(pts[idx]).min()
    rand_min = [
        pdist(pts[np.random.default_rng(s).choice(3000, 60, replace=False)]).min()
        for s in range(20)
    ]
    assert fps_min > 2 * max(rand_min)


def test_fps_greedy_property():
    pts = np.random.default_rng(1).random((500, 2))
    idx = farthest_point_sample(pts, 10, start=7)
    assert idx[0] == 7
    # Every new sample is the farthest point from the ones before it.
    for t in range(1, 10):
        d = np.min(np.linalg.norm(pts[:, None] - pts[idx[:t]][None], axis=2), axis=1)
        assert d[idx[t]] == pytest.approx(d.max())


def test_fps_deterministic():
    pts = np.random.default_rng(2).random((400, 3))
    np.testing.assert_array_equal(
        farthest_point_sample(pts, 30, seed=4), farthest_point_sample(pts, 30, seed=4)
    )
    assert farthest_point_sample(pts, 30, seed=4)[0] != farthest_point_sample(pts, 30, seed=5)[0]
    with pytest.raises(ValueError):
        farthest_point_sample(pts, 401)
    assert farthest_point_sample(pts, 0).shape == (0,)


def test_sample_vertices(icosphere3, tetra_arrays, caplog):
    idx = sample_vertices(icosphere3)
    assert idx.shape == (60,) and len(np.unique(idx)) == 60
    assert idx.max() < icosphere3.n_vertices
    np.testing.assert_array_equal(idx, sample_vertices(icosphere3, seed=0))
    tet = shape_from_arrays(*tetra_arrays, shape_id="tet")
    with caplog.at_level(logging.WARNING, logger="fmapflow.geometry"):
        assert sorted(sample_vertices(tet, 60)) == [0, 1, 2, 3]
    assert "only 4 vertices" in caplog.text
