"""Mean curvature from the cotangent Laplacian: fmapflow.geometry.mean_curvature."""

from __future__ import annotations

import numpy as np
import trimesh

from fmapflow.geometry import mean_curvature


def test_sphere_has_curvature_one_over_radius():
    s = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    h = mean_curvature(s.vertices, s.faces)
    assert abs(np.median(h) - 0.5) < 0.005
    assert np.all(np.abs(h - 0.5) < 0.1)


def test_scaling_and_soup_seams():
    b = trimesh.creation.box(extents=(1.0, 2.0, 3.0)).subdivide().subdivide()
    welded = mean_curvature(b.vertices, b.faces)
    # the same box as a soup: every face has its own vertex copies
    V = b.vertices[b.faces].reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    soup = mean_curvature(V, F)
    np.testing.assert_allclose(soup, welded[b.faces.ravel()], rtol=1e-9, atol=1e-9)
    # flat face interiors have none; edges and corners do; |H| scales as 1 / length
    assert np.isclose(np.percentile(welded, 25), 0.0, atol=1e-9)
    assert welded.max() > 1.0
    np.testing.assert_allclose(mean_curvature(3.0 * b.vertices, b.faces), welded / 3.0,
                               rtol=1e-9, atol=1e-12)


def test_open_boundary_vertices_get_zero():
    # a flat square: every vertex is interior-flat (0) or on the boundary (set to 0)
    grid = trimesh.creation.box().subdivide()
    keep = grid.face_normals[:, 2] > 0.9  # the top face only, an open patch
    top = trimesh.Trimesh(grid.vertices, grid.faces[keep], process=True)
    h = mean_curvature(top.vertices, top.faces)
    np.testing.assert_allclose(h, 0.0, atol=1e-9)
