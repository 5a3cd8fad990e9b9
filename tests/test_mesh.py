"""Shape loading, validation, topology checks and collections."""

from __future__ import annotations

import dataclasses
import json
import logging
import re

import numpy as np
import pytest
import trimesh

from fmapflow.errors import InputError, ShapeError
from fmapflow.geometry import (
    Shape,
    load_collection,
    load_shape,
    shape_from_arrays,
    shape_id_from_path,
    sort_shape_ids,
)

TETRA_V = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
TETRA_F = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]


# --- loading -------------------------------------------------------------------------------


def test_load_off(tmp_path, write_off):
    p = write_off(tmp_path / "12.off", TETRA_V, TETRA_F, edges=6)
    s = load_shape(p)
    assert s.id == "12"
    assert s.path == str(p)
    assert s.vertices.shape == (4, 3) and s.vertices.dtype == np.float64
    assert s.faces.dtype == np.int64
    np.testing.assert_array_equal(s.faces, TETRA_F)
    np.testing.assert_allclose(s.area, 1.5 + np.sqrt(3) / 2)
    assert s.n_vertices == 4 and s.n_faces == 4
    assert s.source_face_ids is None and s.source_vertex_ids is None


def test_noff_header_with_normals(tmp_path):
    p = tmp_path / "n.off"
    rows = [f"{x} {y} {z} 0 0 1" for x, y, z in TETRA_V]
    p.write_text(
        "NOFF\n4 4 6\n"
        + "\n".join(rows)
        + "\n"
        + "\n".join("3 " + " ".join(map(str, f)) for f in TETRA_F)
        + "\n"
    )
    s = load_shape(p)
    np.testing.assert_allclose(s.vertices, TETRA_V)
    assert s.n_faces == 4


def test_shape_id_rules(tmp_path, write_off):
    assert shape_id_from_path("DIR/12.off") == "12"
    assert shape_id_from_path("human/7/mesh.off") == "7"
    p = write_off(tmp_path / "fourleg" / "381" / "mesh.off", TETRA_V, TETRA_F)
    assert load_shape(p).id == "381"
    assert load_shape(p, shape_id="x").id == "x"


@pytest.mark.parametrize("ext", ["obj", "ply", "stl"])
def test_other_formats(tmp_path, ext):
    m = trimesh.creation.icosphere(subdivisions=1)
    p = tmp_path / f"ball.{ext}"
    m.export(p)
    s = load_shape(p)
    assert s.id == "ball"
    # STL stores triangles separately (they stay split: see the parts test), so check area
    # only.
    np.testing.assert_allclose(s.area, m.area, rtol=1e-5)


def test_glb_scene_is_concatenated(tmp_path):
    a = trimesh.creation.box()
    b = trimesh.creation.icosphere(subdivisions=1)
    b.apply_translation((3, 0, 0))
    p = tmp_path / "scene.glb"
    trimesh.Scene([a, b]).export(p)
    s = load_shape(p)
    np.testing.assert_allclose(s.area, a.area + b.area, rtol=1e-5)
    assert s.n_components == 2


def test_shape_is_immutable(icosphere3):
    with pytest.raises(dataclasses.FrozenInstanceError):
        icosphere3.id = "other"
    with pytest.raises(ValueError):
        icosphere3.vertices[0, 0] = 1.0


# --- bad inputs ----------------------------------------------------------------------------

BAD_CASES = {
    "garbage": "this is not a mesh\n at all \n",
    "zero_faces": "OFF\n4 0 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n",
    "nan": "OFF\n4 2 0\n0 0 0\n1 nan 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n",
    "out_of_range": "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 7\n",
    "three_vertices": "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
    "all_degenerate": "OFF\n4 2 0\n0 0 0\n1 0 0\n2 0 0\n3 0 0\n3 0 1 2\n3 1 2 3\n",
    "truncated": "OFF\n4 4 0\n0 0 0\n1 0 0\n",
}
BAD_REASONS = {
    "garbage": "cannot read",
    "zero_faces": "no faces",
    "nan": "non-finite",
    "out_of_range": "(out of range|outside the range)",
    "three_vertices": "3 referenced vertices",
    "all_degenerate": "degenerate",
    "truncated": "cannot read",
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_file_raises_shape_error(tmp_path, case):
    p = tmp_path / f"{case}.off"
    p.write_text(BAD_CASES[case])
    with pytest.raises(ShapeError) as info:
        load_shape(p)
    assert info.value.path == str(p)
    assert str(p) in str(info.value)
    assert re.search(BAD_REASONS[case], info.value.reason)


def test_missing_file(tmp_path):
    p = tmp_path / "nope.off"
    with pytest.raises(ShapeError, match="not found") as info:
        load_shape(p)
    assert info.value.path == str(p)


def test_empty_obj(tmp_path):
    p = tmp_path / "empty.obj"
    p.write_text("# nothing here\n")
    with pytest.raises(ShapeError) as info:
        load_shape(p)
    assert info.value.path == str(p)


def test_in_memory_errors(tetra_arrays):
    v, f = tetra_arrays
    with pytest.raises(ShapeError, match="in-memory"):
        shape_from_arrays(v, f[:, :2], shape_id="x")
    with pytest.raises(ShapeError, match="out of range"):
        shape_from_arrays(v, f - 1, shape_id="x")
    v2 = v.copy()
    v2[0, 0] = np.inf
    with pytest.raises(ShapeError, match="non-finite"):
        shape_from_arrays(v2, f, shape_id="x")


def test_some_degenerate_faces_dropped(tmp_path, caplog, write_off):
    # A tetrahedron plus two zero-area faces (one collinear, one with a repeated index).
    v = [*TETRA_V, [2, 0, 0]]
    f = [TETRA_F[0], [0, 1, 4], *TETRA_F[1:], [1, 1, 2]]
    p = write_off(tmp_path / "d.off", v, f)
    with caplog.at_level(logging.WARNING, logger="fmapflow.geometry"):
        s = load_shape(p)
    assert s.n_faces == 4
    np.testing.assert_array_equal(s.source_face_ids, [0, 2, 3, 4])
    # Vertex 4 was only used by the degenerate face: removed.
    assert s.n_vertices == 4
    np.testing.assert_array_equal(s.source_vertex_ids, [0, 1, 2, 3])
    np.testing.assert_array_equal(s.map_vertex_ids([3, 4]), [3, -1])
    labels = np.array([10, 11, 12, 13, 14, 15])
    np.testing.assert_array_equal(s.map_face_values(labels), [10, 12, 13, 14])
    assert "degenerate" in caplog.text and "unreferenced" in caplog.text


def test_mostly_degenerate_rejected(tmp_path, write_off):
    v = [*TETRA_V, [2, 0, 0], [3, 0, 0]]
    f = [TETRA_F[0], [0, 1, 4], [1, 4, 5], [0, 4, 5]]
    p = write_off(tmp_path / "m.off", v, f)
    with pytest.raises(ShapeError, match="3 of 4 faces are degenerate"):
        load_shape(p)


def test_unreferenced_vertices_removed(tetra_arrays):
    v, f = tetra_arrays
    v = np.vstack([[9, 9, 9], v])
    s = shape_from_arrays(v, f + 1, shape_id="u")
    assert s.n_vertices == 4
    np.testing.assert_allclose(s.vertices, v[1:])
    np.testing.assert_array_equal(s.map_vertex_ids([0, 1, 4]), [-1, 0, 3])


# --- topology ------------------------------------------------------------------------------


def test_topology_of_closed_mesh(icosphere3):
    s = icosphere3
    assert s.is_manifold_mesh and s.is_oriented
    assert s.n_components == 1
    assert s.n_boundary_edges == 0 and s.n_nonmanifold_edges == 0
    assert s.n_edges == 3 * s.n_faces // 2


def test_topology_of_soup(box_soup):
    # Each box is a closed manifold, the assembly has 7 separate pieces.
    assert box_soup.is_manifold_mesh
    assert box_soup.n_components == 7
    comp = box_soup.component_labels
    f = box_soup.faces
    assert comp.dtype == np.int64 and not comp.flags.writeable
    assert (comp[f] == comp[f[:, :1]]).all() and len(np.unique(comp)) == 7
    # the parts are the components (pieces of many faces: nothing is welded, although
    # the back's lower edge coincides with the seat's)
    np.testing.assert_array_equal(box_soup.part_labels, comp)
    assert box_soup.n_parts == 7


def test_a_mesh_split_per_triangle_is_one_part(tmp_path):
    # STL keeps every triangle's corners apart: as many components as faces; such a file
    # is welded along coincident edges into one part
    m = trimesh.creation.icosphere(subdivisions=1)
    p = tmp_path / "ball.stl"
    m.export(p)
    s = load_shape(p)
    assert s.n_components == s.n_faces == len(m.faces)
    assert s.n_parts == 1 and (s.part_labels == 0).all()
    # two such balls apart are two parts
    two = trimesh.util.concatenate([m, m.copy().apply_translation([3.0, 0, 0])])
    two.export(tmp_path / "two.stl")
    assert load_shape(tmp_path / "two.stl").n_parts == 2


def test_nonmanifold_edge(tetra_arrays):
    v, f = tetra_arrays
    v = np.vstack([v, [[1, 1, 1]]])
    f = np.vstack([f, [[0, 1, 4]]])  # a fin on edge (0, 1): three faces there
    s = shape_from_arrays(v, f, shape_id="fin")
    assert s.n_nonmanifold_edges == 1
    assert not s.is_manifold_mesh


def test_nonmanifold_vertex(tetra_arrays):
    # Two tetrahedra touching at one vertex (a "bow tie"): the second is the point
    # reflection of the first through its vertex 3, which both share.
    v, f = tetra_arrays
    c = v[3]
    v2 = np.vstack([v, 2 * c - v[:3]])
    remap = np.array([4, 5, 6, 3])
    s = shape_from_arrays(v2, np.vstack([f, remap[f]]), shape_id="bowtie")
    assert s.n_nonmanifold_edges == 0
    assert s.n_nonmanifold_vertices == 1
    assert not s.is_manifold_mesh
    assert s.n_components == 1


def test_orientation_not_required(icosphere3):
    f = icosphere3.faces.copy()
    f[0] = f[0, ::-1]
    s = shape_from_arrays(icosphere3.vertices, f, shape_id="flip")
    assert s.is_manifold_mesh and not s.is_oriented


def test_open_mesh_is_manifold():
    m = trimesh.creation.icosphere(subdivisions=2)
    keep = m.triangles_center[:, 2] < 0.5  # cut a cap off
    s = shape_from_arrays(m.vertices, m.faces[keep], shape_id="open")
    assert s.is_manifold_mesh and s.n_boundary_edges > 0


# --- collections ---------------------------------------------------------------------------


def _good(write_off, tmp_path, name):
    m = trimesh.creation.icosphere(subdivisions=1)
    return write_off(tmp_path / name, m.vertices, m.faces)


def test_collection_sets_bad_shapes_aside(tmp_path, caplog, capsys, write_off):
    _good(write_off, tmp_path, "b.off")
    _good(write_off, tmp_path, "sub/a.off")
    (tmp_path / "c.off").write_text("garbage\n")
    (tmp_path / "d.off").write_text(BAD_CASES["nan"])
    (tmp_path / "notes.txt").write_text("ignored")
    with caplog.at_level(logging.WARNING, logger="fmapflow.geometry"):
        coll = load_collection(tmp_path)
    assert coll.ids == ["a", "b"]
    assert list(coll.paths) == ["a", "b", "c", "d"]
    assert [(i, r.split(" ")[0]) for i, _, r in coll.failures] == [("c", "cannot"), ("d", "vertex")]
    assert coll.failures[0][1] == str(tmp_path / "c.off")
    assert "c.off" in caplog.text
    assert capsys.readouterr().out == ""


def test_collection_class_id_layout(tmp_path, write_off):
    for cls, sid in [("human", "2"), ("human", "10"), ("fourleg", "381")]:
        _good(write_off, tmp_path, f"{cls}/{sid}/mesh.off")
        (tmp_path / cls / sid / "points.vts").write_text("0 0 0 0\n")
    coll = load_collection(tmp_path)
    assert coll.ids == ["2", "10", "381"]  # all-integer ids: numeric order
    assert not coll.failures


def test_duplicate_ids(tmp_path, write_off):
    a = _good(write_off, tmp_path, "x/7.off")
    b = _good(write_off, tmp_path, "y/7.obj")
    with pytest.raises(InputError) as info:
        load_collection(tmp_path)
    assert str(a) in str(info.value) and str(b) in str(info.value)


def test_json_manifest(tmp_path, write_off):
    _good(write_off, tmp_path, "meshes/one.off")
    _good(write_off, tmp_path, "meshes/two.off")
    man = tmp_path / "list.json"
    man.write_text(json.dumps({"s1": "meshes/one.off", "s2": "meshes/two.off", "s3": "gone.off"}))
    coll = load_collection(man)
    assert coll.ids == ["s1", "s2"]
    assert coll.failures[0][0] == "s3" and "not found" in coll.failures[0][2]
    man.write_text('{"s1": "meshes/one.off", "s1": "meshes/two.off"}')
    with pytest.raises(InputError, match="duplicate"):
        load_collection(man)


def test_csv_and_text_manifest(tmp_path, write_off):
    _good(write_off, tmp_path, "m/one.off")
    _good(write_off, tmp_path, "m/two.off")
    man = tmp_path / "list.csv"
    man.write_text("id,path\n# comment\nB,m/one.off\nA,m/two.off\n")
    coll = load_collection(man)
    assert coll.ids == ["A", "B"]
    assert coll.shapes[0].path == str(tmp_path / "m/two.off")
    txt = tmp_path / "list.txt"
    txt.write_text("A m/one.off\nA m/two.off\n")
    with pytest.raises(InputError, match="duplicate shape id 'A'"):
        load_collection(txt)


def test_id_order():
    assert sort_shape_ids(["10", "2", "1"]) == ["1", "2", "10"]
    assert sort_shape_ids(["b10", "b2", "a"]) == ["a", "b10", "b2"]


def test_synthetic_manifest(tmp_path, write_off):
    _good(write_off, tmp_path, "shapes/chair_000002.off")
    _good(write_off, tmp_path, "shapes/chair_000001.off")
    man = {
        "format": "x",
        "shapes": {
            "chair_000002": {"shape": "shapes/chair_000002.off", "labels": "l.seg"},
            "chair_000001": {"shape": "shapes/chair_000001.off", "labels": "l.seg"},
        },
    }
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    coll = load_collection(tmp_path / "manifest.json")
    assert coll.ids == ["chair_000001", "chair_000002"]


def test_lazy_collection(tmp_path, write_off):
    _good(write_off, tmp_path, "a.off")
    _good(write_off, tmp_path, "b.off")
    (tmp_path / "c.off").write_text("garbage")
    coll = load_collection(tmp_path, lazy=True)
    assert coll.shapes == [] and list(coll.paths) == ["a", "b", "c"]
    ids = [s.id for s in coll.iter_load()]
    assert ids == ["a", "b"]
    assert [f[0] for f in coll.failures] == ["c"]
    assert coll.load("b").id == "b"
    assert [s.id for s in coll.load_all().shapes] == ["a", "b"]
    assert len(coll.failures) == 1


def test_soup_fixture_round_trip(tmp_path, write_off, box_soup):
    p = write_off(tmp_path / "soup.off", box_soup.vertices, box_soup.faces)
    s = load_shape(p)
    assert isinstance(s, Shape) and s.n_components == 7
