"""Rigid (similarity) alignment and nearest-neighbour correspondences (fmapflow.maps.rigid)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from fmapflow.geometry import shape_from_arrays
from fmapflow.maps.rigid import (
    RIGID_ARRAY_NAMES,
    START_LABELS,
    Alignment,
    _fit_similarity,
    _Stack,
    align_pair,
    align_pair_candidates,
    align_pairs,
    axis_rotations,
    pair_correspondences,
    rigid_correspondences,
    rigid_shape,
    rigid_shape_from_arrays,
    rigid_shapes_to_arrays,
    surface_moments,
)
from fmapflow.synth.chairs import LABEL, generate_shape, true_correspondence

# ------------------------------------------------------------------------------------------
# helpers and fixtures
# ------------------------------------------------------------------------------------------


def _rigid(vertices, faces, sid: str, seed: int = 0):
    return rigid_shape(shape_from_arrays(vertices, faces, shape_id=sid), seed=seed)


def _moved_copy(vertices, faces, *, rotation, scale, shift, seed):
    """A re-tessellated (midpoint subdivision), vertex-permuted, slightly jittered copy
    under ``x -> scale * rotation @ x + shift``.

    Returns the copy's vertices and faces and, for every original vertex, its index in the
    copy (subdivision keeps the original vertices first).
    """
    v, f = trimesh.remesh.subdivide(vertices, faces)
    assert np.array_equal(v[: len(vertices)], vertices)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(v))
    new_index = np.argsort(perm)
    size = np.linalg.norm(np.ptp(vertices, axis=0))
    v = v[perm] + rng.normal(scale=1e-3 * size, size=v.shape)
    return scale * v @ rotation.T + shift, new_index[f], new_index[: len(vertices)]


def _box_assembly():
    """An asymmetric assembly of trimesh primitives (no proper rotational symmetry)."""
    parts = [
        trimesh.creation.box(extents=(1.0, 0.1, 0.6)),  # a slab
        trimesh.creation.box(extents=(0.1, 0.8, 0.6)),  # a wall at one end
        trimesh.creation.cylinder(radius=0.08, height=0.5),  # a post off-centre
    ]
    parts[1].apply_translation((0.45, 0.35, 0.0))
    parts[2].apply_translation((-0.3, 0.0, 0.45))
    parts.append(trimesh.creation.box(extents=(0.2, 0.2, 0.2)))
    parts[3].apply_translation((-0.4, 0.3, -0.2))
    mesh = trimesh.util.concatenate(parts)
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.08)
    return np.asarray(v), np.asarray(f)


ROTATIONS = {
    "small-yaw": Rotation.from_euler("y", 2.0, degrees=True).as_matrix(),
    "x90": Rotation.from_euler("x", 90.0, degrees=True).as_matrix(),
    "y180": Rotation.from_euler("y", 180.0, degrees=True).as_matrix(),
    "random-1": Rotation.random(random_state=1).as_matrix(),
    "random-2": Rotation.random(random_state=2).as_matrix(),
}


@pytest.fixture(scope="module")
def chairs():
    """Six generated chairs (sled, swivel, four-leg styles), their RigidShapes."""
    gens = [generate_shape("chairs", i, seed=0) for i in range(6)]
    return gens, [_rigid(g.vertices, g.faces, g.id) for g in gens]


def _rotation_angle(R1, R2) -> float:
    c = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------


def test_surface_moments_exact():
    # unit square in z = 0: centroid (1/2, 1/2, 0), variances 1/12
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    area, c, cov = surface_moments(v, np.array([[0, 1, 2], [0, 2, 3]]))
    assert area == pytest.approx(1.0)
    np.testing.assert_allclose(c, [0.5, 0.5, 0.0], atol=1e-15)
    np.testing.assert_allclose(cov, np.diag([1 / 12, 1 / 12, 0.0]), atol=1e-15)
    # surface of the cube [-1, 1]^3: E[x^2] = 2/6 * 1 + 4/6 * 1/3 = 5/9
    box = trimesh.creation.box(extents=(2, 2, 2))
    area, c, cov = surface_moments(box.vertices, box.faces)
    assert area == pytest.approx(24.0)
    np.testing.assert_allclose(c, 0.0, atol=1e-14)
    np.testing.assert_allclose(cov, np.eye(3) * 5 / 9, atol=1e-14)


def test_axis_rotations_group():
    R = axis_rotations()
    assert R.shape == (24, 3, 3)
    np.testing.assert_array_equal(R[0], np.eye(3))
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    keys = {tuple(m.ravel()) for m in R}
    assert len(keys) == 24
    # closed under products: the rotation group of the cube
    assert all(tuple((a @ b).ravel()) in keys for a in R for b in R)
    T = axis_rotations(tilted=True)
    assert T.shape == (96, 3, 3)
    np.testing.assert_allclose(np.linalg.det(T), 1.0)
    np.testing.assert_allclose(np.einsum("cji,cjk->cik", T, T), np.broadcast_to(np.eye(3),
                                                                               T.shape), atol=1e-12)
    gaps = np.einsum("aij,bij->ab", T, T)  # trace(A^T B) = 1 + 2 cos(angle)
    np.fill_diagonal(gaps, -1.0)
    assert gaps.max() < 3.0 - 1e-6  # all 96 distinct


def test_fit_similarity_matches_trimesh_procrustes():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(200, 3))
    R = Rotation.random(random_state=4).as_matrix()
    b = 1.7 * a @ R.T + [0.3, -2.0, 1.0]
    w = (rng.random(200) > 0.3).astype(float)
    sq = lambda x: np.einsum("ni,ni->n", x, x)[None]  # noqa: E731
    Rf, s, t = _fit_similarity(a[None], b[None], w[None], None, sq(a), sq(b))
    M = trimesh.registration.procrustes(a, b, weights=w, reflection=False, scale=True,
                                        return_cost=False)
    np.testing.assert_allclose(s[0] * Rf[0], M[:3, :3], atol=1e-10)
    np.testing.assert_allclose(t[0], M[:3, 3], atol=1e-10)
    # noisy pairs: the same fit as trimesh's (weighted Kabsch, scale sqrt(var b / var a)),
    # symmetric (b onto a gives exactly the inverse), where the least-squares (Umeyama)
    # scales of the two directions multiply to less than 1 (regression dilution)
    bn = b + rng.normal(scale=0.5, size=b.shape)
    Rf, s, t = _fit_similarity(a[None], bn[None], w[None], None, sq(a), sq(bn))
    Rb, sb, _ = _fit_similarity(bn[None], a[None], w[None], None, sq(bn), sq(a))
    M = trimesh.registration.procrustes(a, bn, weights=w, reflection=False, scale=True,
                                        return_cost=False)
    np.testing.assert_allclose(s[0] * Rf[0], M[:3, :3], atol=1e-8)
    np.testing.assert_allclose(t[0], M[:3, 3], atol=1e-8)
    np.testing.assert_allclose(Rb[0], Rf[0].T, atol=1e-8)
    assert s[0] * sb[0] == pytest.approx(1.0, abs=1e-12)

    def least_squares_scale(x, y, R):
        xc = x - np.average(x, axis=0, weights=w)
        yc = y - np.average(y, axis=0, weights=w)
        return np.sum(w * np.einsum("ni,ni->n", yc, xc @ R.T)) / np.sum(w * sq(xc)[0])

    assert least_squares_scale(a, bn, Rf[0]) * least_squares_scale(bn, a, Rb[0]) < 0.95
    # a reflection is never returned
    Rf, _, _ = _fit_similarity(a[None], (a * [1, 1, -1])[None], np.ones((1, 200)), None,
                               sq(a), sq(a))
    assert np.linalg.det(Rf[0]) == pytest.approx(1.0)


def test_rigid_shape_frame_and_grid(chairs):
    _, rs = chairs
    r = rs[0]
    assert r.sample_ids.shape == (60,) and r.points.shape == (1024, 3)
    np.testing.assert_allclose(r.axes.T @ r.axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(r.axes) == pytest.approx(1.0)
    assert r.variances.sum() == pytest.approx(1.0)
    assert np.all(np.diff(r.variances) <= 0)
    # the random sample is centred with unit RMS radius up to sampling error
    assert np.linalg.norm(r.points.mean(axis=0)) < 0.1
    assert np.sqrt(np.mean(np.sum(r.points**2, axis=1))) == pytest.approx(1.0, abs=0.1)
    np.testing.assert_allclose(r.denormalize(r.normalize(r.center + 1.0)), r.center + 1.0)
    # grid look-ups: near-exact nearest points for queries near and far from the surface
    st = _Stack([r])
    rng = np.random.default_rng(0)
    z = np.concatenate([r.points[:300] + rng.normal(scale=0.05, size=(300, 3)),
                        rng.uniform(-2.5, 2.5, size=(300, 3))])[None]
    exact = r.tree.query(z[0])[0]
    for mode, tol in (("grid", 0.05), ("descent", 0.01)):
        j = st.nearest(np.array([0]), z, mode)[0]
        excess = np.linalg.norm(z[0] - r.points[j], axis=1) - exact
        assert excess.min() >= -1e-12 and excess.mean() < tol, mode


# ------------------------------------------------------------------------------------------
# the same shape, moved, scaled and re-tessellated
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rot", sorted(ROTATIONS))
@pytest.mark.parametrize("kind", ["chair", "boxes"])
def test_moved_copy_correspondences(kind, rot):
    if kind == "chair":
        g = generate_shape("chairs", 4, seed=0)  # four legs, arms, back: no proper symmetry
        v, f = g.vertices, g.faces
    else:
        v, f = _box_assembly()
    R = ROTATIONS[rot]
    v2, f2, image = _moved_copy(v, f, rotation=R, scale=1.7, shift=np.array([0.3, -2.0, 5.0]),
                                seed=7)
    src, dst = _rigid(v, f, "a"), _rigid(v2, f2, "b", seed=11)
    al = align_pair(src, dst)
    ids = rigid_correspondences(src, dst, al)
    err = np.linalg.norm(v2[ids] - v2[image[src.sample_ids]], axis=1) / np.sqrt(dst.area)
    assert np.mean(err < 0.02) > 0.95, (al, np.sort(err)[-5:])
    assert al.scale == pytest.approx(1.7, rel=0.03)
    assert _rotation_angle(al.rotation, R) < 3.0
    np.testing.assert_allclose(al.apply(v), v2[image], atol=0.05 * dst.radius)


def test_rigid_mode_keeps_unit_scale():
    g = generate_shape("chairs", 3, seed=0)
    R = ROTATIONS["random-1"]
    v2, f2, image = _moved_copy(g.vertices, g.faces, rotation=R, scale=1.0,
                                shift=np.array([1.0, 0.0, 0.0]), seed=1)
    src, dst = _rigid(g.vertices, g.faces, "a"), _rigid(v2, f2, "b", seed=2)
    al = align_pair(src, dst, allow_scale=False)
    assert al.scale == pytest.approx(1.0, abs=1e-12)
    assert _rotation_angle(al.rotation, R) < 3.0
    ids = rigid_correspondences(src, dst, al)
    err = np.linalg.norm(v2[ids] - v2[image[src.sample_ids]], axis=1) / np.sqrt(dst.area)
    assert np.mean(err < 0.02) > 0.95


# ------------------------------------------------------------------------------------------
# different chairs
# ------------------------------------------------------------------------------------------


def test_different_chairs_parts_and_sides(chairs):
    gens, rs = chairs
    pairs = np.array([(i, j) for i in range(6) for j in range(6) if i != j])
    al = align_pairs(rs, pairs)
    corr = pair_correspondences(rs, pairs, al)
    hits = total = lateral = same_side = legs = same_leg = 0
    per_pair = []
    for (i, j), ids in zip(pairs, corr, strict=True):
        sid = rs[i].sample_ids
        truth = true_correspondence(gens[i], gens[j], vertices=sid)
        has = truth >= 0  # the sample's part exists on the target
        part = gens[i].vertex_part[sid]
        right = gens[j].vertex_part[ids] == part
        hits += int(np.sum(right & has))
        total += int(has.sum())
        per_pair.append(np.mean(right[has]))
        # left/right: arms and legs on the right part land on the true image's side
        cx = gens[j].canonical_vertices()[:, 0]
        m = has & right & np.isin(part, [LABEL["arm"], LABEL["leg"]]) & (np.abs(cx[truth]) > 0.05)
        lateral += int(m.sum())
        same_side += int(np.sum(np.sign(cx[ids[m]]) == np.sign(cx[truth[m]])))
        m = has & right & (part == LABEL["leg"])
        legs += int(m.sum())
        same_leg += int(np.sum(gens[j].vertex_instance[ids[m]]
                               == gens[j].vertex_instance[truth[m]]))
    # measured: 0.87 of the samples on the right part, every pair above 0.67; sides and
    # leg instances all right (145 lateral samples, 74 leg samples)
    assert hits / total > 0.8
    assert min(per_pair) > 0.5
    assert lateral > 50 and same_side / lateral > 0.95
    assert legs > 30 and same_leg / legs > 0.9
    # the batched path agrees with the single-pair one
    for p in (0, 7, 29):
        i, j = pairs[p]
        np.testing.assert_array_equal(
            corr[p], rigid_correspondences(rs[i], rs[j], al.alignment(p))
        )


def test_rigid_data_round_trip_gives_the_same_alignments(chairs):
    # The workflow stores the representatives' rigid data and rebuilds it in the
    # inter-latent tasks: the rebuilt data must align exactly like the original.
    gens, rs = chairs
    arrays = rigid_shapes_to_arrays(rs[:4])
    assert all(a.dtype.kind in "if" for a in arrays.values())
    assert sorted(arrays) == sorted([*RIGID_ARRAY_NAMES, "normals"])
    back = [rigid_shape_from_arrays(arrays, k, gens[k].vertices, shape_id=gens[k].id)
            for k in range(4)]
    for a, b in zip(rs[:4], back, strict=True):
        for name in ("center", "axes", "variances", "points", "neighbors", "grid", "grid_lo",
                     "grid_dims", "sample_ids", "sample_points"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        # normals are stored in float32 (only their direction matters)
        np.testing.assert_allclose(a.normals, b.normals, atol=1e-6)
        assert (a.area, a.radius, a.grid_step, a.n_vertices) == (
            b.area, b.radius, b.grid_step, b.n_vertices)
        assert b.neighbors.dtype == a.neighbors.dtype and b.grid.dtype == a.grid.dtype
    pairs = np.array([(0, 1), (1, 2), (3, 0), (2, 3)])
    np.testing.assert_array_equal(
        pair_correspondences(rs[:4], pairs, align_pairs(rs[:4], pairs)),
        pair_correspondences(back, pairs, align_pairs(back, pairs)),
    )
    with pytest.raises(ValueError, match="vertices"):
        rigid_shape_from_arrays(arrays, 0, gens[0].vertices[:-1], shape_id="x")
    # data of an older version (no normals) still loads, without normals
    old = {k: v for k, v in arrays.items() if k != "normals"}
    assert rigid_shape_from_arrays(old, 1, gens[1].vertices).normals is None


def test_candidates_are_distinct_and_sorted(chairs):
    _, rs = chairs
    cands = align_pair_candidates(rs[3], rs[4], k=3, candidates="dense")
    assert 1 <= len(cands) <= 3
    assert all(isinstance(a, Alignment) for a in cands)
    assert cands[0].init == "identity" and cands[0].start in START_LABELS
    for a in cands:
        assert np.linalg.det(a.rotation) == pytest.approx(1.0)
        assert a.scale > 0 and np.isfinite(a.residual)
    for x in range(len(cands)):
        for y in range(x):
            a, b = cands[x], cands[y]
            assert (_rotation_angle(a.rotation, b.rotation) >= 20.0
                    or abs(np.log(a.scale / b.scale)) >= np.log(1.15) - 1e-9
                    or np.linalg.norm(a.translation - b.translation) >= 0.15 * rs[4].radius - 1e-9)
    res = align_pairs(rs, np.array([[3, 4], [4, 3]]), k=2, candidates="dense")
    assert res.rotation.shape == (2, 2, 3, 3) and res.valid.shape == (2, 2)
    assert res.valid[:, 0].all()
    ident = align_pair(rs[3], rs[4], candidates="identity")
    assert ident.init == "identity"
    given = align_pair(rs[3], rs[4], candidates=np.eye(3)[None])
    assert given.init == "given:0"


# ------------------------------------------------------------------------------------------
# partial similarity
# ------------------------------------------------------------------------------------------


def test_chair_without_back_and_arms():
    g = generate_shape("chairs", 4, seed=0)
    keep = ~np.isin(g.face_labels, [LABEL["back"], LABEL["arm"]])
    used = np.unique(g.faces[keep])
    remap = np.full(g.n_vertices, -1)
    remap[used] = np.arange(used.size)
    R = ROTATIONS["small-yaw"]  # a stool-like remnant is 4-fold symmetric: stay upright
    v2 = 0.6 * g.vertices[used] @ R.T + [1.0, 2.0, 3.0]
    full = _rigid(g.vertices, g.faces, "chair")
    part = _rigid(v2, remap[g.faces[keep]], "stool")
    # remnant -> chair: every sample has its counterpart
    ids = rigid_correspondences(part, full)
    err = np.linalg.norm(g.vertices[ids] - g.vertices[used[part.sample_ids]], axis=1)
    assert np.mean(err / np.sqrt(full.area) < 0.05) > 0.9
    # chair -> remnant: seat, legs and rails land on their counterparts, the back and the
    # arms have none; a distance threshold marks most of those as "no counterpart"
    ids, dist = rigid_correspondences(full, part, return_distance=True)
    true = remap[full.sample_ids]
    has = true >= 0
    assert 20 < has.sum() < 60
    err = np.linalg.norm(v2[ids[has]] - v2[true[has]], axis=1) / np.sqrt(part.area)
    assert np.mean(err < 0.05) > 0.9
    marked = rigid_correspondences(full, part, max_distance=0.2)
    assert np.mean(marked[~has] < 0) > 0.6 and np.mean(marked[has] < 0) < 0.1
    np.testing.assert_array_equal(marked < 0, dist > 0.2)
    np.testing.assert_array_equal(marked[marked >= 0], ids[marked >= 0])


def test_swivel_chair_and_swivel_stool_share_seat_and_base():
    c = generate_shape("chairs", 1, seed=0)  # swivel chair: seat, back, arms, base
    s = generate_shape("stools", 0, seed=0)  # swivel stool: seat, base
    assert c.style == "swivel" and s.style == "swivel_stool"
    rc, rs_ = _rigid(c.vertices, c.faces, "c"), _rigid(s.vertices, s.faces, "s")
    for a, b, ga, gb in ((rc, rs_, c, s), (rs_, rc, s, c)):
        ids = rigid_correspondences(a, b)
        truth = true_correspondence(ga, gb, vertices=a.sample_ids)
        has = truth >= 0
        # measured 0.91 (chair -> stool) and 0.85 (stool -> chair)
        assert np.mean(gb.vertex_part[ids[has]] == ga.vertex_part[a.sample_ids[has]]) > 0.75


# ------------------------------------------------------------------------------------------
# errors and edge cases
# ------------------------------------------------------------------------------------------


def test_bad_options_raise(chairs):
    _, rs = chairs
    with pytest.raises(ValueError, match="trim"):
        align_pair(rs[0], rs[1], trim=1.0)
    with pytest.raises(ValueError, match="lookup"):
        align_pair(rs[0], rs[1], lookup="fast")
    with pytest.raises(ValueError, match="candidates"):
        align_pair(rs[0], rs[1], candidates="many")
    with pytest.raises(ValueError, match="rotations"):
        align_pair(rs[0], rs[1], candidates=np.diag([1.0, 1.0, -1.0])[None])
    with pytest.raises(ValueError, match="starts"):
        align_pair(rs[0], rs[1], starts="everywhere")
    with pytest.raises(IndexError):
        align_pairs(rs, np.array([[0, 6]]))
    g = generate_shape("chairs", 0, seed=0)
    small = rigid_shape(shape_from_arrays(g.vertices, g.faces, shape_id="x"), n_points=500)
    with pytest.raises(ValueError, match="n_points"):
        align_pair(rs[0], small)
    with pytest.raises(ValueError, match="other pairs"):
        pair_correspondences(rs, np.array([[0, 1]]), align_pairs(rs, np.array([[1, 0]])))


def test_empty_and_second_candidate(chairs):
    _, rs = chairs
    empty = align_pairs(rs, np.zeros((0, 2), dtype=int), k=2)
    assert len(empty) == 0 and empty.rotation.shape == (0, 2, 3, 3)
    pairs = np.array([[0, 1], [2, 3]])
    al = align_pairs(rs, pairs, k=2, candidates="dense")
    second = pair_correspondences(rs, pairs, al, candidate=1)
    for p in range(2):
        if al.valid[p, 1]:
            assert second[p].shape == (60,) and (second[p] >= 0).all()
        else:
            assert (second[p] == -1).all()
