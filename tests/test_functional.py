"""Functional correspondences from point and part correspondences on real bases."""

from __future__ import annotations

import json

import numpy as np

from fmapflow.cli import main
from fmapflow.geometry import compute_basis, shape_from_arrays
from fmapflow.maps.correspondence import least_squares_map
from fmapflow.maps.functional import part_correspondences, point_correspondences
from fmapflow.synth.chairs import generate_shape


def _chair_and_basis(index=0, k=20):
    g = generate_shape("chairs", index, seed=7)
    s = shape_from_arrays(g.vertices, g.faces, shape_id=g.id)
    return g, s, compute_basis(s, k=k, seed=0)


def test_point_correspondences_identity_recover_identity_map():
    g, s, b = _chair_and_basis()
    verts = np.random.default_rng(0).choice(s.n_vertices, 60, replace=False)
    C, D = point_correspondences(b, b, verts, verts)
    # Normalization: equal column norms of C, largest singular value 1.
    norms = np.linalg.norm(C, axis=0)
    assert np.allclose(norms, norms[0]) and np.isclose(np.linalg.norm(C, 2), 1.0)
    X = least_squares_map(C, D)
    assert np.allclose(X, np.eye(b.K), atol=1e-8)


def test_points_without_counterpart_map_to_zero():
    g, s, b = _chair_and_basis()
    verts = np.arange(10)
    img = verts.copy()
    img[:3] = -1
    C, D = point_correspondences(b, b, verts, img)
    assert np.all(D[:, :3] == 0) and np.all(np.linalg.norm(D[:, 3:], axis=0) > 0)


def test_dropped_matches_are_left_out():
    g, s, b = _chair_and_basis()
    verts = np.random.default_rng(1).choice(s.n_vertices, 40, replace=False)
    img = verts.copy()
    img[:5] = -1
    C, D = point_correspondences(b, b, verts, img, missing="drop")
    assert not C[:, :5].any() and not D[:, :5].any()
    # exactly the correspondences of the kept matches alone
    C2, D2 = point_correspondences(b, b, verts[5:], img[5:])
    np.testing.assert_allclose(C[:, 5:], C2, atol=1e-12)
    np.testing.assert_allclose(D[:, 5:], D2, atol=1e-12)


def test_part_correspondences_between_two_chairs():
    ga, sa, ba = _chair_and_basis(0)
    gb, sb, bb = _chair_and_basis(1)
    C, D = part_correspondences(ba, bb, ga.face_labels, gb.face_labels)
    parts = np.unique(ga.face_labels)
    assert C.shape == (ba.K, parts.size) and D.shape == (bb.K, parts.size)
    # A part present on the source but absent on the target maps to the zero function.
    absent = ~np.isin(parts, gb.face_labels)
    assert np.all(D[:, absent] == 0)
    assert np.all(np.linalg.norm(D[:, ~absent], axis=0) > 0)
    # Self-correspondence of part indicators: the indicators are reproduced exactly.
    C2, D2 = part_correspondences(ba, ba, ga.face_labels, ga.face_labels)
    assert np.allclose(C2, D2)


def test_cli_generate_writes_the_documented_layout(tmp_path):
    out = tmp_path / "chairs"
    assert main(["-q", "generate", "--family", "chairs", "--count", "3", "--seed", "5",
                 "--out", str(out)]) == 0
    ids = sorted(p.stem for p in (out / "shapes").glob("*.obj"))
    assert len(ids) == 3
    for sid in ids:
        n_faces = sum(1 for line in (out / "shapes" / f"{sid}.obj").open() if line[:2] == "f ")
        labels = (out / "labels" / f"{sid}.seg").read_text().split()
        assert len(labels) == n_faces
        with np.load(out / "truth" / f"{sid}.npz", allow_pickle=False) as z:
            assert z["local"].min() >= 0 and z["local"].max() <= 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(manifest["shapes"]) == ids
