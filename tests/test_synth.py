"""Tests of the synthetic collection generator (fmapflow.synth.chairs / .collection)."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from fmapflow.errors import InputError
from fmapflow.synth import chairs as ch
from fmapflow.synth import collection as col
from fmapflow.synth.chairs import (
    ARM,
    BACK,
    LEG,
    PART_LABELS,
    SEAT,
    STYLES,
    generate_shape,
    sample_params,
    shape_from_params,
    shape_id,
    true_correspondence,
)
from fmapflow.synth.collection import (
    is_complete,
    load_truth,
    read_manifest,
    read_seg,
    shape_paths,
    write_collection,
)

FIELDS = ("vertices", "faces", "face_labels", "vertex_part", "vertex_local", "vertex_instance",
          "vertex_instance_local")


@pytest.fixture(scope="module")
def chairs() -> list[ch.GeneratedShape]:
    return [generate_shape("chairs", i, seed=11) for i in range(80)]


@pytest.fixture(scope="module")
def mixed() -> list[ch.GeneratedShape]:
    return [generate_shape("mixed", i, seed=12) for i in range(90)]


def _same(a: ch.GeneratedShape, b: ch.GeneratedShape) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in FIELDS) and (
        a.params == b.params and a.pose == b.pose
    )


def _coverage(a: ch.GeneratedShape, b: ch.GeneratedShape, label: int, *, edges: float,
              refine: bool = True) -> float:
    """Fraction of b's vertices of ``label`` lying within ``edges`` target edge lengths of
    an image of a vertex of a (canonical positions, chairs: 0.03 units per edge)."""
    m = a.true_map_to(b, refine=refine)
    cb = b.canonical_vertices()
    images = np.unique(m[a.vertex_part == label])
    d, _ = cKDTree(cb[images]).query(cb[b.vertex_part == label])
    return float((d < edges * ch.FAMILIES[b.family][2] + 1e-9).mean())


# --------------------------------------------------------------------------- determinism


def test_same_seed_and_index_give_identical_shapes():
    for fam in ("chairs", "stools", "tables", "mixed"):
        assert _same(generate_shape(fam, 5, seed=3), generate_shape(fam, 5, seed=3))


def test_other_index_or_seed_gives_another_shape():
    a = generate_shape("chairs", 5, seed=3)
    for b in (generate_shape("chairs", 6, seed=3), generate_shape("chairs", 5, seed=4)):
        assert a.params != b.params
        assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)


def test_shape_does_not_depend_on_the_other_indices():
    alone = generate_shape("chairs", 7, seed=2)
    chunk = list(col.iter_shapes("chairs", start=5, count=4, seed=2))
    assert [s.id for s in chunk] == ["chair_000005", "chair_000006", "chair_000007",
                                     "chair_000008"]
    assert _same(alone, chunk[2])


def test_pose_options_change_only_the_pose():
    a = generate_shape("chairs", 9, seed=1)
    b = generate_shape("chairs", 9, seed=1, yaw_jitter_deg=0.0, scale_range=(1.0, 1.0))
    assert a.params == b.params
    assert np.array_equal(a.vertex_local, b.vertex_local)
    assert b.pose == {"scale": 1.0, "yaw_deg": 0.0}
    np.testing.assert_allclose(a.canonical_vertices(), b.vertices, atol=1e-12)
    assert abs(a.pose["yaw_deg"]) <= 3.0 and 0.8 <= a.pose["scale"] <= 1.25


def test_mixed_collection_agrees_with_single_family_collections(mixed):
    by_family = Counter(s.family for s in mixed)
    assert set(by_family) == {"chairs", "stools", "tables"}
    for s in mixed[:12]:
        assert s.id == shape_id(s.family, s.index)
        assert _same(s, generate_shape(s.family, s.index, seed=12))


def test_params_rebuild_the_shape():
    g = generate_shape("tables", 4, seed=8)
    params = json.loads(json.dumps(g.params))  # as read back from a manifest
    assert _same(shape_from_params(params, pose=g.pose, name=g.id, index=4, seed=8), g)


# --------------------------------------------------------------------------- labels


def test_labels_and_truth_are_valid(mixed):
    for s in mixed:
        n, m = s.n_vertices, s.n_faces
        assert s.faces.shape == (m, 3) and s.face_labels.shape == (m,)
        assert s.vertex_part.shape == (n,) and s.vertex_local.shape == (n, 3)
        assert s.vertex_instance.shape == (n,)
        assert set(np.unique(s.face_labels)) <= set(PART_LABELS)
        # every vertex of a face carries the face's label (primitives are never welded)
        assert (s.vertex_part[s.faces] == s.face_labels[:, None]).all()
        assert set(np.unique(s.vertex_part)) == set(np.unique(s.face_labels))
        assert np.isfinite(s.vertices).all()
        for loc in (s.vertex_local, s.vertex_instance_local):
            assert (loc >= 0).all() and (loc <= 1).all()
        for label in s.parts:
            loc = s.vertex_local[s.vertex_part == label]
            # the part box is tight: every axis spans [0, 1]
            np.testing.assert_allclose(loc.min(0), 0, atol=1e-9)
            np.testing.assert_allclose(loc.max(0), 1, atol=1e-9)
            inst = s.vertex_instance[s.vertex_part == label]
            assert np.array_equal(np.unique(inst), np.arange(inst.max() + 1))
            iloc = s.vertex_instance_local[s.vertex_part == label]
            for i in range(inst.max() + 1):
                np.testing.assert_allclose(iloc[inst == i].min(0), 0, atol=1e-9)
                np.testing.assert_allclose(iloc[inst == i].max(0), 1, atol=1e-9)


def test_meshes_are_closed_outward_polygon_soups(mixed):
    for s in mixed:
        V, F = s.vertices, s.faces
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        key, rkey = e[:, 0] * len(V) + e[:, 1], e[:, 1] * len(V) + e[:, 0]
        assert np.unique(key).size == key.size, "a directed edge is used twice"
        assert np.isin(rkey, key).all(), "open boundary or inconsistent orientation"
        area = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        assert area.min() > 1e-10
        assert np.bincount(F.ravel(), minlength=len(V)).min() > 0
        # each closed primitive encloses positive volume: normals point outward
        adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(V),) * 2)
        ncomp, comp = connected_components(adj, directed=False)
        vol = np.zeros(ncomp)
        np.add.at(vol, comp[F[:, 0]],
                  np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])))
        assert (vol > 0).all()
        assert ncomp >= len(s.parts)  # a soup of several pieces


def test_canonical_frame_and_part_layout(chairs):
    for s in chairs:
        c = s.canonical_vertices()
        assert abs(c[:, 1].min()) < 1e-9  # standing on the floor
        part_mean = {p: c[s.vertex_part == p].mean(0) for p in s.parts}
        assert part_mean[BACK][2] < part_mean[SEAT][2]  # the back is behind (-Z)
        assert part_mean[BACK][1] > part_mean[SEAT][1]
        if LEG in s.parts:
            assert part_mean[LEG][1] < part_mean[SEAT][1]
            if s.params["leg_count"] == 4:
                inst = s.vertex_instance[s.vertex_part == LEG]
                leg = c[s.vertex_part == LEG]
                centre = np.array([leg[inst == k].mean(0)[[0, 2]] for k in range(4)])
                # documented order: front +X, back +X, back -X, front -X
                assert np.array_equal(np.sign(centre), [[1, 1], [1, -1], [-1, -1], [-1, 1]])
        if ARM in s.parts:
            inst = s.vertex_instance[s.vertex_part == ARM]
            x = c[s.vertex_part == ARM][:, 0]
            assert (x[inst == 0] > 0).all() and (x[inst == 1] < 0).all()


def test_chairs_are_reasonably_sampled(chairs):
    n = np.array([s.n_vertices for s in chairs])
    assert 1500 <= np.median(n) <= 6000
    assert n.min() >= 800 and n.max() <= 8000


# --------------------------------------------------------------------------- correspondence


def test_true_images_stay_on_the_same_part(mixed):
    for a, b in zip(mixed[:30], mixed[30:60], strict=True):
        plain, refined = a.true_map_to(b, refine=False), a.true_map_to(b)
        shared = np.isin(a.vertex_part, b.parts)
        for m in (plain, refined):
            assert (m[~shared] == -1).all()
            assert (m[shared] >= 0).all()
            assert np.array_equal(b.vertex_part[m[shared]], a.vertex_part[shared])
        # refining moves a vertex within the instance that the part-local coordinates
        # choose; the two differ only where instances tie exactly (a centre leg midway
        # between two legs, two rails ending on one leg axis), and then the refined
        # instance holds one of the nearest vertices too
        moved = np.flatnonzero(shared & (b.vertex_instance[plain] != b.vertex_instance[refined]))
        for v in moved:
            same = (b.vertex_part == a.vertex_part[v]) & (
                b.vertex_instance == b.vertex_instance[refined[v]])
            best = np.linalg.norm(b.vertex_local[same] - a.vertex_local[v], axis=1).min()
            assert best <= np.linalg.norm(b.vertex_local[plain[v]] - a.vertex_local[v]) + 1e-9


def test_identical_parameters_give_the_identity(chairs):
    for s in chairs[:10]:
        # same structure, other pose: the truth must not see the pose
        t = shape_from_params(s.params, pose={"scale": 1.7, "yaw_deg": -2.0})
        for refine in (False, True):
            m = s.true_map_to(t, refine=refine)
            # coincident vertices of one part may swap; positions must agree exactly
            np.testing.assert_allclose(t.canonical_vertices()[m], s.canonical_vertices(),
                                       atol=1e-9)
            assert (m == np.arange(s.n_vertices)).mean() > 0.99


def test_no_left_right_or_front_back_flip(chairs):
    checked = 0
    for a in chairs[:25]:
        for b in chairs[25:50]:
            m = a.true_map_to(b, refine=bool(len(b.id) % 2))
            ca, cb = a.canonical_vertices(), b.canonical_vertices()
            for label in (ARM, LEG):
                sel = (a.vertex_part == label) & (m >= 0) & (np.abs(ca[:, 0]) > 0.05)
                assert np.array_equal(np.sign(ca[sel, 0]), np.sign(cb[m[sel], 0]))
                checked += int(sel.sum())
            both4 = a.params.get("leg_count") == 4 == b.params.get("leg_count")
            if both4 and a.params["seat_shape"] == "box" == b.params["seat_shape"]:
                sel = a.vertex_part == LEG
                # four legs map leg to leg: same canonical instance (front/back, +X/-X)
                assert np.array_equal(a.vertex_instance[sel], b.vertex_instance[m[sel]])
    assert checked > 10_000


def test_images_cover_the_target_part(chairs, mixed):
    # same structure, other proportions: each part's images cover the target part
    plain = []
    for s in chairs[:30]:
        q = dict(s.params)
        for key, f in (("seat_width", 1.12), ("seat_depth", 0.9), ("back_height", 1.15),
                       ("leg_thickness", 1.3), ("seat_thickness", 0.8), ("arm_height", 1.1)):
            if key in q:
                q[key] *= f
        q["back_recline_deg"] += 4
        t = shape_from_params(q)
        for label in s.parts:
            for a, b in ((s, t), (t, s)):
                # no hole in the images wider than the sampling ...
                assert _coverage(a, b, label, edges=1.5) == 1.0, (s.id, PART_LABELS[label])
                # ... and nearly every target vertex is an image or next to one
                assert _coverage(a, b, label, edges=1.0) > 0.9, (s.id, PART_LABELS[label])
                plain.append(_coverage(a, b, label, edges=1.0, refine=False))
    # the plain protocol covers too, less tightly (a thin leg in the box of all legs)
    assert min(plain) > 0.75 and np.median(plain) > 0.95
    # any two shapes: with the same instance layout (two arms; legs of the same count
    # under the same seat shape) every target instance is hit, and the images spread
    # over the target part box
    for a, b in zip(mixed[:40], mixed[40:80], strict=True):
        m = a.true_map_to(b)
        for label in set(a.parts) & set(b.parts):
            img = m[a.vertex_part == label]
            layout = ("leg_count", "seat_shape", "top_shape")
            if label == ARM or (label == LEG and all(
                a.params.get(k) == b.params.get(k) for k in layout
            )):
                ib = np.unique(b.vertex_instance[b.vertex_part == label])
                assert np.array_equal(np.unique(b.vertex_instance[img]), ib)
            spread = np.ptp(b.vertex_local[img], axis=0)
            assert spread.min() > 0.5, (a.id, b.id, PART_LABELS[label])


# --------------------------------------------------------------------------- variation


def test_parts_are_present_or_absent_across_the_collection(chairs, mixed):
    styles = Counter(s.style for s in chairs)
    assert set(styles) == set(STYLES["chairs"])
    has = {label: sum(label in s.parts for s in chairs) for label in PART_LABELS}
    n = len(chairs)
    for label in ("arm", "leg", "base", "runner", "rail", "headrest"):
        k = has[ch.LABEL[label]]
        assert 0 < k < n, f"{label} on {k}/{n} chairs"
    assert has[SEAT] == has[BACK] == n
    assert has[ch.LABEL["tabletop"]] == 0
    assert {3, 4} <= {s.params["leg_count"] for s in chairs if LEG in s.parts}
    for s in mixed:
        if s.family == "stools":
            assert BACK not in s.parts  # stools lack backs: partial similarity
        if s.family == "tables":
            assert ch.TABLETOP in s.parts and SEAT not in s.parts
    # proportions vary
    widths = [s.params["seat_width"] for s in chairs]
    assert np.std(widths) > 0.02


# --------------------------------------------------------------------------- files


def test_collection_layout(tmp_path):
    summary = write_collection(tmp_path, family="chairs", count=5, seed=4)
    assert (summary.written, summary.skipped) == (5, 0)
    ids = [f"chair_{i:06d}" for i in range(5)]
    assert sorted(p.stem for p in (tmp_path / "shapes").glob("*.obj")) == ids
    labels = json.loads((tmp_path / "labels.json").read_text())["labels"]
    assert {int(k): v for k, v in labels.items()} == PART_LABELS
    manifest = read_manifest(tmp_path)
    assert list(manifest["shapes"]) == ids
    trimesh = pytest.importorskip("trimesh")
    for i, sid in enumerate(ids):
        g = generate_shape("chairs", i, seed=4)
        entry = manifest["shapes"][sid]
        assert entry["family"] == "chairs" and entry["style"] == g.style
        assert entry["params"] == g.params and entry["shape"] == f"shapes/{sid}.obj"
        mesh = trimesh.load(tmp_path / entry["shape"], process=False)
        assert np.array_equal(mesh.faces, g.faces)  # vertex and face order preserved
        np.testing.assert_allclose(mesh.vertices, g.vertices, atol=1e-6)
        seg = read_seg(tmp_path / entry["labels"])
        assert np.array_equal(seg, g.face_labels)
        truth = load_truth(tmp_path / entry["truth"])
        assert np.array_equal(truth["part"], g.vertex_part)
        assert np.array_equal(truth["local"], g.vertex_local)
        assert np.array_equal(truth["instance"], g.vertex_instance)
        assert np.array_equal(truth["instance_local"], g.vertex_instance_local)
        assert truth["meta"]["style"] == g.style and truth["meta"]["seed"] == 4
    # the truth files alone give the ground-truth map
    a, b = (load_truth(shape_paths(tmp_path, s)["truth"]) for s in ids[:2])
    ga, gb = generate_shape("chairs", 0, seed=4), generate_shape("chairs", 1, seed=4)
    for refine in (False, True):
        m = true_correspondence(a, b, refine=refine)
        assert np.array_equal(m, ga.true_map_to(gb, refine=refine))
    some = np.array([5, 0, 17, 3])
    assert np.array_equal(true_correspondence(a, b, vertices=some), m[some])
    plain_only = {"part": a["part"], "local": a["local"]}
    assert np.array_equal(true_correspondence(plain_only, b, refine=False),
                          ga.true_map_to(gb, refine=False))
    with pytest.raises(InputError, match="instance"):
        true_correspondence(plain_only, b)


def test_chunks_equal_a_single_run(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    write_collection(one, family="mixed", count=6, seed=9)
    write_collection(two, family="mixed", start=3, count=3, seed=9)
    write_collection(two, family="mixed", start=0, count=3, seed=9)
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    for rel in files:
        assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel


def _write_chunk(args) -> int:
    out, start, count = args
    return write_collection(out, family="chairs", start=start, count=count, seed=5).written


def test_parallel_chunks_share_one_folder(tmp_path):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    chunks = [(tmp_path, 0, 3), (tmp_path, 3, 3), (tmp_path, 6, 3)]
    with ProcessPoolExecutor(3, mp_context=mp.get_context("fork")) as pool:
        assert list(pool.map(_write_chunk, chunks)) == [3, 3, 3]
    # the manifest merge is locked: no chunk's entries are lost
    assert list(read_manifest(tmp_path)["shapes"]) == [f"chair_{i:06d}" for i in range(9)]
    assert all(is_complete(tmp_path, f"chair_{i:06d}") for i in range(9))


def test_rerun_skips_existing_shapes(tmp_path):
    write_collection(tmp_path, count=4, seed=0)
    obj = shape_paths(tmp_path, "chair_000002")["shape"]
    stamp = obj.stat().st_mtime_ns
    again = write_collection(tmp_path, count=6, seed=0)
    assert (again.written, again.skipped) == (2, 4)
    assert obj.stat().st_mtime_ns == stamp
    assert len(read_manifest(tmp_path)["shapes"]) == 6
    forced = write_collection(tmp_path, count=2, seed=0, overwrite=True)
    assert (forced.written, forced.skipped) == (2, 0)


def test_leftover_temp_files_and_partial_shapes_are_not_shapes(tmp_path):
    write_collection(tmp_path, count=3, seed=0)
    paths = shape_paths(tmp_path, "chair_000001")
    # a killed run: the .obj was still a temp file, the other two files were done
    text = paths["shape"].read_text()
    paths["shape"].unlink()
    temp = paths["shape"].with_name(f".{paths['shape'].name}.4242.deadbeef.tmp")
    temp.write_text(text[: len(text) // 2])
    assert not is_complete(tmp_path, "chair_000001")
    summary = write_collection(tmp_path, count=3, seed=0)
    assert (summary.written, summary.skipped) == (1, 2)
    assert paths["shape"].read_text() == text
    assert sorted(p.name for p in (tmp_path / "shapes").glob("*.obj")) == [
        "chair_000000.obj", "chair_000001.obj", "chair_000002.obj"]


def test_interrupted_run_leaves_no_partial_file(tmp_path, monkeypatch):
    real = col.obj_text
    calls = {"n": 0}

    def failing(shape):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(shape)

    monkeypatch.setattr(col, "obj_text", failing)
    with pytest.raises(KeyboardInterrupt):
        write_collection(tmp_path, count=5, seed=0)
    monkeypatch.setattr(col, "obj_text", real)
    assert not is_complete(tmp_path, "chair_000002")
    assert not list(tmp_path.rglob("*.tmp"))
    # what was finished is recorded
    assert list(read_manifest(tmp_path)["shapes"]) == ["chair_000000", "chair_000001"]
    summary = write_collection(tmp_path, count=5, seed=0)
    assert (summary.written, summary.skipped) == (3, 2)


def test_other_generator_settings_are_refused(tmp_path):
    write_collection(tmp_path, count=2, seed=0)
    with pytest.raises(InputError, match="generator settings"):
        write_collection(tmp_path, count=2, seed=1)
    # the manifest lost (killed run): the truth files still tell
    (tmp_path / "manifest.json").unlink()
    with pytest.raises(InputError, match="generator settings"):
        write_collection(tmp_path, count=2, seed=1)
    summary = write_collection(tmp_path, count=2, seed=1, overwrite=True)
    assert summary.written == 2
    assert read_manifest(tmp_path)["generator"]["seed"] == 1


def test_bad_options():
    with pytest.raises(InputError, match="unknown shape family"):
        generate_shape("sofas", 0, seed=0)
    with pytest.raises(InputError):
        generate_shape("chairs", -1, seed=0)
    with pytest.raises(InputError):
        sample_params("chairs", 0, seed=0, scale_range=(2.0, 1.0))
    with pytest.raises(InputError):
        write_collection("/nonexistent-unused", count=-1, seed=0)
    with pytest.raises(InputError):
        write_collection("/nonexistent-unused", count=2, start=ch.MAX_INDEX, seed=0)


# --------------------------------------------------------------------------- throughput


def test_throughput_sanity():
    """A batch of every family stays small (bounded work per shape) and reuses the
    cached primitive topology; the timing itself is in benchmarks/bench_generate.py."""
    ch._unit_box.cache_clear()
    sizes = [generate_shape("mixed", i, seed=21).n_faces for i in range(150)]
    assert max(sizes) < 20_000
    info = ch._unit_box.cache_info()
    assert info.hits > 2 * info.misses
