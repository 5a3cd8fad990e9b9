"""compute_basis accepts a trimesh.Trimesh as well as a fmapflow Shape."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fmapflow.errors import InputError
from fmapflow.geometry import compute_basis, shape_from_arrays


@pytest.mark.parametrize("method", ["auto", "knn"])
def test_trimesh_basis_equals_shape_basis(method):
    mesh = trimesh.creation.icosphere(subdivisions=3)
    shape = shape_from_arrays(mesh.vertices, mesh.faces, shape_id="ico3")
    kw = {"k": 12, "method": method, "seed": 1, "n_samples": 300}
    a = compute_basis(mesh, **kw)
    b = compute_basis(shape, **kw)
    assert a.kind == b.kind == ("cotan" if method == "auto" else "knn")
    for name in ("evecs", "evals", "mass", "points", "point_faces"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.face_quadrature != b.face_quadrature).nnz == 0
    assert (a.interpolation != b.interpolation).nnz == 0
    assert a.scale == b.scale
    assert a.n_vertices == mesh.vertices.shape[0]


@pytest.mark.parametrize("bad", [{"vertices": [], "faces": []}, np.zeros((4, 3)), "mesh.obj"])
def test_wrong_type_is_an_input_error_naming_it(bad):
    with pytest.raises(InputError, match=type(bad).__name__):
        compute_basis(bad, k=5)
