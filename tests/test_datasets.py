"""Benchmark-data loaders: small-format parsers (always) and the shared data (when present).

The real-data tests read ``../shared/data`` (or ``$FMAPFLOW_DATA``) in place and skip when
it is absent; nothing is copied.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import trimesh

from fmapflow.errors import InputError
from fmapflow.evaluation import datasets as ds
from fmapflow.evaluation.geodesic import geodesic_distances
from fmapflow.evaluation.metrics import correspondence_errors, symmetric_correspondence_errors

# ---------------------------------------------------------------- parsers (no data needed)


@pytest.mark.parametrize(
    ("text", "counts"),
    [
        ("OFF\n4 2 6\n", (4, 2)),  # nonzero edge count
        ("OFF 4 2 0\n", (4, 2)),  # counts on the keyword line
        ("# made by hand\nNOFF\n\n# c\n7 3 0\n", (7, 3)),
        ("COFF\n5 1\n", (5, 1)),
    ],
)
def test_off_counts(tmp_path, text, counts):
    p = tmp_path / "m.off"
    p.write_text(text + "0 0 0\n")
    assert ds.off_counts(p) == counts


@pytest.mark.parametrize(
    ("text", "msg"), [("PLY\n", "not an OFF file"), ("OFF\nx 2 0\n", r"m\.off:2: bad OFF"),
                      ("OFF\n", "no vertex/face counts")]
)
def test_off_counts_bad(tmp_path, text, msg):
    p = tmp_path / "m.off"
    p.write_text(text)
    with pytest.raises(InputError, match=msg):
        ds.off_counts(p)
    with pytest.raises(InputError, match="cannot open"):
        ds.off_counts(tmp_path / "none.off")


def test_read_seg(tmp_path):
    p = tmp_path / "a.seg"
    p.write_text("1\n2\n2\n\n3\n")
    np.testing.assert_array_equal(ds.read_seg(p, n_faces=4), [1, 2, 2, 3])
    with pytest.raises(InputError, match=r"a\.seg: 4 labels but the mesh has 5 faces"):
        ds.read_seg(p, n_faces=5)
    p.write_text("1\n2.5\n")
    with pytest.raises(InputError, match=r"a\.seg:2: segment label '2.5' is not an integer"):
        ds.read_seg(p)
    p.write_text("1\n2 3\n")
    with pytest.raises(InputError, match=r"a\.seg:2: expected one"):
        ds.read_seg(p)
    p.write_text("")
    with pytest.raises(InputError, match="empty"):
        ds.read_seg(p)


def test_read_vts_and_sym(tmp_path):
    v = tmp_path / "points.vts"
    v.write_text("  3 0.1 0.2 0.3\n0 1 2 3\n")
    ids, xyz = ds.read_vts(v, n_vertices=4)
    np.testing.assert_array_equal(ids, [3, 0])
    assert xyz.shape == (2, 3)
    with pytest.raises(InputError, match=r"points\.vts:1: vertex id 3 out of range"):
        ds.read_vts(v, n_vertices=3)
    v.write_text("1 0.1 0.2\n")
    with pytest.raises(InputError, match=r"points\.vts:1: expected"):
        ds.read_vts(v)

    s = tmp_path / "points.sym"
    s.write_text("0 1\n2 3 \n\n4\n")
    np.testing.assert_array_equal(ds.read_sym(s, n_points=5), [[0, 1], [2, 3]])
    with pytest.raises(InputError, match="exactly once"):
        ds.read_sym(s, n_points=6)
    s.write_text("0: one end\n")
    with pytest.raises(InputError, match=r"points\.sym:1:"):
        ds.read_sym(s)


def test_symmetry_from_names():
    names = ["left eye", "nose", "right eye", "tip of front left leg", "tip of front right leg",
             "junction of head and neck (left side)", "junction of head and nect (right side)"]
    np.testing.assert_array_equal(ds.symmetry_from_names(names), [[0, 2], [3, 4], [5, 6]])
    assert ds.symmetry_from_names(["a", "b"]).shape == (0, 2)


def test_data_root_overrides(tmp_path, monkeypatch):
    monkeypatch.setenv(ds.ENV_VAR, str(tmp_path))
    assert ds.data_root() == tmp_path
    assert ds.data_root(tmp_path) == tmp_path
    monkeypatch.setenv(ds.ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(InputError, match="FMAPFLOW_DATA"):
        ds.data_root()
    with pytest.raises(InputError, match="does not exist"):
        ds.data_root(tmp_path / "missing")


# ---------------------------------------------------------------- the shared data


@pytest.fixture(scope="module")
def root():
    try:
        r = ds.data_root()
    except InputError as exc:
        pytest.skip(f"shared benchmark data unavailable: {exc}")
    if r is None:
        pytest.skip(
            "shared benchmark data not found (set $FMAPFLOW_DATA or place it at "
            "../shared/data beside the checkout)"
        )
    return r


def _need(root, sub):
    if not (root / sub).is_dir():
        pytest.skip(f"{root / sub} not present in the benchmark data folder")
    return root


@pytest.mark.data
@pytest.mark.parametrize("name", sorted(ds.SHREC07_CLASSES))
def test_shrec07_class(root, name):
    _need(root, f"shrec07/{name}")
    cls = ds.shrec07_class(name, root)
    n_points = ds.SHREC07_CLASSES[name]
    assert len(cls.shapes) == 20 and cls.n_points == n_points == len(cls.point_names)
    ids = [int(i) for i in cls.ids]
    assert ids == sorted(ids) and len(set(ids)) == 20
    pts = cls.points()
    assert pts.shape == (20, n_points)
    for s in cls.shapes:
        assert s.points.min() >= 0 and s.points.max() < s.n_vertices
        assert s.mesh_path.name == "mesh.off" and s.mesh_path.parent.name == s.id
        assert len(s.seg_paths) >= 5
        assert all(p.name.startswith(f"{s.id}_") for p in s.seg_paths)
    # Symmetric pairs: disjoint, in range, each pairing a "left" with a "right" point.
    sym = cls.sym_pairs
    assert sym.ndim == 2 and sym.shape[1] == 2 and len(sym) > 0
    assert np.unique(sym).size == sym.size and sym.max() < n_points
    for a, b in sym:
        words = set(re.findall(r"[a-z]+", f"{cls.point_names[a]} {cls.point_names[b]}".lower()))
        assert {"left", "right"} <= words, (cls.point_names[a], cls.point_names[b])
    assert cls.shape(cls.ids[3]) is cls.shapes[3]


@pytest.mark.data
def test_shrec07_human_symmetry_file_agrees_with_names(root):
    _need(root, "shrec07/human")
    cls = ds.shrec07_class("human", root)
    assert cls.sym_source.endswith("points.sym")  # human/1 ships a complete file
    np.testing.assert_array_equal(cls.sym_pairs, ds.symmetry_from_names(cls.point_names))
    assert len(cls.sym_pairs) == 14


@pytest.mark.data
@pytest.mark.parametrize("name", sorted(ds.SHREC07_CLASSES))
def test_shrec07_points_are_zero_based_and_segs_match_faces(root, name):
    _need(root, f"shrec07/{name}")
    cls = ds.shrec07_class(name, root)
    for s in cls.shapes[:2]:
        mesh = trimesh.load(s.mesh_path, process=False)
        assert (len(mesh.vertices), len(mesh.faces)) == (s.n_vertices, s.n_faces)
        # The stored coordinates are those of vertex `id` (0-based), not `id - 1`.
        np.testing.assert_allclose(mesh.vertices[s.points], s.point_xyz, atol=1e-5)
        for seg in s.read_segs():  # parsed and checked against the OFF face count
            assert seg.shape == (s.n_faces,)
    for s in cls.shapes:  # every file, cheaply: one label per line
        for p in s.seg_paths:
            data = p.read_bytes()
            assert data.count(b"\n") + (not data.endswith(b"\n")) == s.n_faces, p


@pytest.mark.data
def test_shrec07_protocol_on_real_pair(root):
    """Mapping ground truth to ground truth scores 0; a left/right flip is an error."""
    _need(root, "shrec07/human")
    cls = ds.shrec07_class("human", root)
    tgt = cls.shapes[1]
    mesh = trimesh.load(tgt.mesh_path, process=False)
    rows = geodesic_distances(mesh.vertices, mesh.faces, tgt.points)
    assert correspondence_errors(tgt.points, tgt.points, rows, mesh.area).max() == 0.0
    flipped = tgt.points.copy()
    a, b = cls.sym_pairs[:, 0], cls.sym_pairs[:, 1]
    flipped[a], flipped[b] = tgt.points[b], tgt.points[a]
    e = correspondence_errors(flipped, tgt.points, rows, mesh.area)
    assert np.all(e[a] > 0.02)  # e.g. the two feet, hands, ears are far apart
    es = symmetric_correspondence_errors(flipped, tgt.points, rows, mesh.area, cls.sym_pairs)
    assert es.max() == 0.0


@pytest.mark.data
def test_coseg_chairs(root):
    _need(root, "coseg_chairs")
    c = ds.coseg_chairs(root)
    assert len(c) == 22 and len(set(c.ids)) == 22
    assert [int(i) for i in c.ids] == sorted(int(i) for i in c.ids)
    for lab, nf, path in zip(c.labels, c.n_faces, c.mesh_paths, strict=True):
        assert lab.shape == (nf,)
        assert set(np.unique(lab)) <= {1, 2, 3}
        assert path.suffix == ".off"
    assert set(np.unique(np.concatenate(c.labels))) == {1, 2, 3}
    mesh = trimesh.load(c.mesh_paths[0], process=False)
    assert len(mesh.faces) == c.n_faces[0]


@pytest.mark.data
def test_camel_gallop(root):
    _need(root, "camel_gallop")
    c = ds.camel_gallop(root)
    assert len(c.ids) == 10 and c.ids[0] == "camel-gallop-01"
    assert len(c.maps) == 30
    pos = {s: k for k, s in enumerate(c.ids)}
    for (a, b), m in c.maps.items():
        assert a != b
        assert m.shape == (c.n_vertices[pos[a]],)
        assert m.min() >= 0 and m.max() < c.n_vertices[pos[b]]
    P = c.pairs()
    assert P.shape == (30, 2) and (P[:, 0] != P[:, 1]).all()
