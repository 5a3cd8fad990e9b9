"""The store's schema and its public read API (fmapflow.open_store -> StoredNetwork).

* every array of a finished two-level run carries the dimension names of the schema and
  every node opens as an ``xarray`` Dataset;
* the API's maps are the network's: ``functional_map = Y_t^+ Y_s``, ``transfer`` is the
  nearest neighbour of the mapped spectral coordinates (``conversion="embedding"``) or
  of the 20 nearest the one nearest to the matcher's alignment (``"guided"``), and by
  default in this rigid run (``"parts"``) the images do not depend on the vertices
  asked with them and map better than the embedding (and, these chairs being polygon
  soups, than ``"deformed"``, which stops before the part fit); ``pointwise_map`` agrees, the CLI
  prints the same ids; without its meshes the default falls back to the embedding;
* the stored basis is mass-orthonormal where the basis lives on the vertices only;
* stores of format version 1 (no mass, no dimension names) still read;
* the writers refuse arrays the schema does not know, or of the wrong dtype.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import zarr

import fmapflow
from fmapflow.config import Config
from fmapflow.errors import InputError
from fmapflow.maps.pairwise import align_shapes
from fmapflow.synth.collection import write_collection
from fmapflow.workflow import schema
from fmapflow.workflow.run import connect, run_collection
from fmapflow.workflow.store import RunStore

xr = pytest.importorskip("xarray")

K = 12


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("store_api")
    write_collection(root / "coll", family="chairs", count=8, seed=3)
    store = root / "run.zarr"
    with connect(workers=1, dashboard=None) as client:
        summary = run_collection(
            root / "coll" / "shapes", store, client=client,
            config=Config(levels=2, group_size=4, basis_size=K, samples=30,
                          interlatent_pairs=9))
    assert summary["finished"] and summary["levels"] == 2
    return store


def _arrays(group, path=""):
    for name, arr in group.arrays():
        yield f"{path}{name}", arr
    for name, sub in group.groups():
        yield from _arrays(sub, f"{path}{name}/")


def _spec_of(path: str):
    parts = path.split("/")
    if parts[0] == "shapes":
        return schema.SHAPES
    if parts[0] == "network":
        return schema.NETWORK
    if "init" in parts:
        return schema.INIT
    return schema.LEVEL1 if parts[1] == "1" else schema.UPPER


def test_every_array_has_the_schema_dimension_names(run):
    root = zarr.open_group(str(run), mode="r")
    seen = 0
    for path, arr in _arrays(root):
        node, name = path.rsplit("/", 1)
        spec = _spec_of(node).spec(name)
        dims = tuple(arr.metadata.dimension_names or ())
        assert len(dims) == arr.ndim, path
        if spec is not None:
            assert dims == spec.dims, path
            assert spec.dtype == "numeric" or arr.dtype == np.dtype(spec.dtype), path
        seen += 1
    assert seen > 40
    assert root.attrs["fmapflow"]["format_version"] == schema.FORMAT_VERSION


@pytest.mark.parametrize("group", ["shapes", "levels/1/0", "levels/2/0", "levels/2/0/init/0",
                                   "network/0"])
def test_every_node_opens_as_an_xarray_dataset(run, group):
    ds = xr.open_zarr(run, group=group, consolidated=False)
    assert len(ds.data_vars) >= 2
    if group == "levels/1/0":
        n = ds.sizes["member"]
        assert ds["Y"].dims == ("member", "latent", "eigen")
        assert ds["evecs"].dims == ("vertex", "eigen") and ds.sizes["eigen"] == K
        assert ds.sizes["member_bound"] == n + 1
        assert ds["mass"].dims == ("vertex",)


def test_functional_map_and_transfer_are_the_networks(run):
    st = fmapflow.open_store(run)
    a = st.ids[0]
    b = next(s for s in st.ids if st.group_of(s) != st.group_of(a))
    net = st.network
    ia, ib = net.index(a), net.index(b)
    X = st.functional_map(a, b)
    np.testing.assert_allclose(X, net.Y_pinv[ib] @ net.Y[ia], atol=1e-12)
    np.testing.assert_allclose(st.latent(a), net.Y[ia][:, :K])
    ba, bb = st.basis(a), st.basis(b)
    vids_a, vids_b = st.vertex_ids(a), st.vertex_ids(b)
    verts = vids_a[:: max(1, len(vids_a) // 50)]
    got = st.transfer(a, b, verts, conversion="embedding")
    # by hand: nearest target row to X applied to the source rows' spectral coordinates
    rows = np.searchsorted(vids_a, verts)
    mapped = ba.evecs[rows] @ X.T
    d = ((mapped[:, None, :] - bb.evecs[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(got, vids_b[np.argmin(d, axis=1)])
    dense = st.pointwise_map(a, b, conversion="embedding")
    np.testing.assert_array_equal(dense[verts], got)
    assert (dense[vids_a] >= 0).all()
    # guided: of the 20 nearest rows, the one nearest in space to where the run's matcher
    # sends the vertex
    assert st.point_conversion() == "parts"
    assert st.point_conversion("embedding") == "embedding"
    short = np.argsort(d, axis=1)[:, :20]
    mesh_a, mesh_b = st.mesh(a), st.mesh(b)
    prior = align_shapes(mesh_a, mesh_b, matcher=st.config["matcher"], vertices=verts,
                         samples=st.config["samples"], seed=st.config["seed"],
                         source_samples=st.samples(a), target_samples=st.samples(b))
    # the alignment is the matcher's: its nearest target vertices are `fmapflow match`
    near = np.linalg.norm(mesh_b.vertices[None] - prior[:, None], axis=-1).argmin(axis=1)
    np.testing.assert_array_equal(mesh_b.source_vertex_ids[near]
                                  if mesh_b.source_vertex_ids is not None else near,
                                  st.match(a, b, verts))
    pick = np.linalg.norm(mesh_b.vertices[short] - prior[:, None], axis=-1).argmin(axis=1)
    guided = st.transfer(a, b, verts, conversion="guided")
    np.testing.assert_array_equal(guided, vids_b[short[np.arange(len(verts)), pick]])
    np.testing.assert_array_equal(st.pointwise_map(a, b, conversion="guided")[verts], guided)
    # the default (parts: deformed, then part onto part): an image does not depend on the
    # vertices asked with it
    default = st.transfer(a, b, verts)
    np.testing.assert_array_equal(default, st.transfer(a, b, verts, conversion="parts"))
    np.testing.assert_array_equal(st.pointwise_map(a, b)[verts], default)
    np.testing.assert_array_equal(st.transfer(a, b, verts[::-3]), default[::-3])
    with pytest.raises(InputError, match="conversion"):
        st.transfer(a, b, verts, conversion="bogus")


def test_guided_point_maps_beat_the_embedding_alone(run):
    # measured on this run (8 chairs, K = 12), within 0.10 (same group / across groups):
    # deformed (the default then; now parts, see below) .874 / .771, guided .855 / .775,
    # embedding .810 / .659
    from fmapflow.demos.score import score_generated

    res = score_generated(run, run.parent / "coll" / "truth", n_pairs=20, n_vertices=200,
                          conversions=("guided",))
    for cat in ("same group", "across groups"):
        acc = {m: v["within_0.10"] for m, v in res[cat].items()}
        assert acc["network (guided)"] >= acc["network (embedding)"] + 0.03
        assert acc["network"] >= acc["network (embedding)"] + 0.03


def test_soups_are_mapped_part_to_part(run):
    # the generated chairs are polygon soups: the default conversion (parts) snaps each
    # part onto its counterpart, "deformed" stops before.  Measured on this run within
    # 0.05 (same group / across), before the bar rule: .809 / .497 against .571 / .342
    from fmapflow.demos.score import score_generated

    res = score_generated(run, run.parent / "coll" / "truth", n_pairs=12, n_vertices=200,
                          baseline=False, conversions=("deformed",))
    for cat in res:
        parts, smooth = (res[cat][m]["within_0.05"] for m in ("network", "network (deformed)"))
        assert parts >= smooth + 0.08, (cat, parts, smooth)
    # and it is a step of its own: these two soups' maps differ
    st = fmapflow.open_store(run)
    a, b = st.ids[0], st.ids[1]
    assert st.mesh(a).n_components > 1 and st.mesh(b).n_components > 1
    verts = st.vertex_ids(a)[::5]
    assert (st.transfer(a, b, verts) != st.transfer(a, b, verts, conversion="deformed")).any()


def test_parts_map_stages_are_the_two_conversions(run):
    # parts_map (the benchmarks' view of a pair) keeps the deformed map and the fit: they
    # must be what transfer gives by "deformed" and "parts", not a second implementation
    from fmapflow.workflow.conversion import parts_map

    st = fmapflow.open_store(run)
    a, b = st.ids[0], st.ids[2]
    pm = parts_map(st, a, b)
    rows = np.arange(st.basis(a).n_vertices)
    np.testing.assert_array_equal(pm.image, st.transfer_rows(a, b, rows))
    np.testing.assert_array_equal(pm.deformed, st.transfer_rows(a, b, rows,
                                                                conversion="deformed"))
    assert pm.fitted.any() and (pm.image[~pm.fitted] == pm.deformed[~pm.fitted]).all()
    assert pm.positions.shape == pm.placed.shape == (rows.size, 3) and pm.unit > 0
    # a shape onto itself is not fitted
    assert not parts_map(st, a, a).fitted.any()
    with pytest.raises(InputError, match="no shape 'nope'"):
        parts_map(st, a, "nope")


def test_without_meshes_point_maps_fall_back_to_the_embedding(run, monkeypatch, caplog):
    st = fmapflow.open_store(run)
    a, b = st.ids[0], st.ids[3]
    verts = st.vertex_ids(a)[:30]
    emb = st.transfer(a, b, verts, conversion="embedding")

    def gone(shape_id, *, check=False):
        raise InputError(f"shape {shape_id!r}: cannot reload its mesh: no such file")

    monkeypatch.setattr(st, "mesh", gone)
    with caplog.at_level("WARNING", logger="fmapflow"):
        np.testing.assert_array_equal(st.transfer(a, b, verts), emb)
        warned = len(caplog.records)
        np.testing.assert_array_equal(st.transfer(a, b, verts), emb)
    # one warning per unreadable shape, not per pair; every fallback counted
    assert warned == 2 and len(caplog.records) == 2 and st.conversion_fallbacks == 2
    assert "embedding alone" in caplog.text and "no such file" in caplog.text
    assert set(st.unreadable) == {a, b}
    with pytest.raises(InputError, match="guided conversion needs the input meshes"):
        st.transfer(a, b, verts, conversion="guided")
    with pytest.raises(InputError, match="deformed conversion needs the input meshes"):
        st.transfer(a, b, verts, conversion="deformed")
    with pytest.raises(InputError, match="parts conversion needs the input meshes"):
        st.transfer(a, b, verts, conversion="parts")


def test_the_cli_prints_the_api_ids(run, capsys):
    from fmapflow.cli import main

    st = fmapflow.open_store(run)
    a, b = st.ids[1], st.ids[2]
    assert main(["transfer", "--store", str(run), "--source", a, "--target", b,
                 "--vertices", "0,5,7"]) == 0
    printed = [int(x) for x in capsys.readouterr().out.split()]
    assert printed == st.transfer(a, b, [0, 5, 7]).tolist()
    assert main(["transfer", "--store", str(run), "--source", a, "--target", b,
                 "--vertices", "0,5,7", "--conversion", "embedding"]) == 0
    printed = [int(x) for x in capsys.readouterr().out.split()]
    assert printed == st.transfer(a, b, [0, 5, 7], conversion="embedding").tolist()


def test_stored_basis_is_nearly_mass_orthonormal(run):
    # generated chairs get kNN bases on surface samples, extended to the vertices: in the
    # lumped vertex areas the Gram matrix is the identity up to the extension's error
    st = fmapflow.open_store(run)
    for sid in st.ids:
        b = st.basis(sid)
        assert b.mass is not None and b.mass.shape == (b.n_vertices,)
        assert (b.mass >= 0).all() and abs(b.mass.sum() - 1.0) < 1e-9
        assert b.evals.shape == (K,)
        G = b.evecs.T @ (b.mass[:, None] * b.evecs)
        assert np.abs(G - np.eye(K)).max() < 0.1, sid  # measured 0.02-0.06


def test_vertex_mass_is_the_cotangent_basis_own():
    import trimesh

    from fmapflow.geometry import compute_basis
    from fmapflow.workflow.level1 import vertex_mass

    mesh = trimesh.creation.icosphere(subdivisions=2)
    b = compute_basis(mesh, k=8, method="cotan")
    m = vertex_mass(None, b)
    np.testing.assert_allclose(b.evecs.T @ (m[:, None] * b.evecs), np.eye(8), atol=1e-10)


def test_format_1_stores_still_read(run, tmp_path):
    old = tmp_path / "old.zarr"
    shutil.copytree(run, old)
    for mass in old.glob("levels/1/*/mass"):
        shutil.rmtree(mass)
    meta = json.loads((old / "zarr.json").read_text())
    meta["attributes"]["fmapflow"]["format_version"] = 1
    (old / "zarr.json").write_text(json.dumps(meta))
    new, st = fmapflow.open_store(run), fmapflow.open_store(old)
    a, b = st.ids[0], st.ids[3]
    assert st.basis(a).mass is None
    np.testing.assert_array_equal(st.transfer(a, b, [0, 1, 2]), new.transfer(a, b, [0, 1, 2]))
    meta["attributes"]["fmapflow"]["format_version"] = 99
    (old / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="format version 99"):
        fmapflow.open_store(old)


def test_unknown_shapes_and_vertices_are_named(run):
    st = fmapflow.open_store(run)
    with pytest.raises(InputError, match="no shape 'nope'"):
        st.basis("nope")
    with pytest.raises(InputError, match="out of range"):
        st.transfer(st.ids[0], st.ids[1], [10**9])


def test_writers_refuse_what_the_schema_does_not_know(run, tmp_path):
    copy = tmp_path / "w.zarr"
    shutil.copytree(run, copy)
    st = RunStore(copy, mode="r+")
    good = {"members": np.arange(2), "Y": np.zeros((2, 3, 4)), "Y_pinv": np.zeros((2, 4, 3))}
    st.write_node("network/9", schema.NETWORK, good, {})
    assert st.finished("network/9") is not None
    with pytest.raises(ValueError, match="no array 'extra'"):
        st.write_node("network/9", schema.NETWORK, {**good, "extra": np.zeros(2)}, {})
    with pytest.raises(ValueError, match="dtype float32"):
        st.write_node("network/9", schema.NETWORK,
                      {**good, "Y": np.zeros((2, 3, 4), np.float32)}, {})
    with pytest.raises(ValueError, match="missing arrays"):
        st.write_node("network/9", schema.NETWORK, {"members": np.arange(2)}, {})


@pytest.mark.parametrize("soup", [False, True])
def test_guided_point_maps_keep_file_ids_and_rows_apart(tmp_path, soup):
    # meshes whose file vertex 0 is unreferenced (cleaning drops it): file ids are rows + 1,
    # so a mix-up of the two index spaces in the guided conversion would show; as soups
    # (an ellipsoid and a box of other proportions beside it) the part fit runs too
    import trimesh

    folder = tmp_path / "shapes"
    folder.mkdir()
    rng = np.random.default_rng(4)
    for k in range(4):
        m = trimesh.creation.icosphere(subdivisions=2)
        m.vertices = m.vertices * (1.0 + 0.3 * rng.random(3))
        if soup:
            # the same subdivided box (vertex k of one is vertex k of all), stretched
            # differently along each axis
            box = trimesh.creation.box().subdivide().subdivide()
            box.vertices = box.vertices * (0.4 + 1.2 * rng.random(3)) + [2.5, 0.0, 0.0]
            m = trimesh.util.concatenate([m, box])
        v = np.vstack([[[9.0, 9.0, 9.0]], m.vertices])
        trimesh.Trimesh(v, m.faces + 1, process=False).export(folder / f"s{k}.off")
    store = tmp_path / "run.zarr"
    with connect(workers=1, dashboard=None) as client:
        run_collection(folder, store, client=client,
                       config=Config(levels=1, matcher="rigid", basis_size=10, samples=30,
                                     refine_size=0))
    st = fmapflow.open_store(store)
    assert st.point_conversion() == "parts"
    a, b = "s0", "s2"
    vids_a, vids_b = st.vertex_ids(a), st.vertex_ids(b)
    assert vids_a[0] == 1 and vids_b[0] == 1
    verts = vids_a[::7]
    rows = verts - 1
    X = st.functional_map(a, b)
    emb = st.basis(a).evecs[rows] @ X.T
    short = np.argsort(((emb[:, None] - st.basis(b).evecs[None]) ** 2).sum(-1), axis=1)[:, :20]
    mesh_a, mesh_b = st.mesh(a), st.mesh(b)
    prior = align_shapes(mesh_a, mesh_b, matcher="rigid", vertices=verts,
                         samples=st.config["samples"], seed=st.config["seed"],
                         source_samples=st.samples(a), target_samples=st.samples(b))
    pick = np.linalg.norm(mesh_b.vertices[short] - prior[:, None], axis=-1).argmin(axis=1)
    np.testing.assert_array_equal(st.transfer(a, b, verts, conversion="guided"),
                                  short[np.arange(len(verts)), pick] + 1)
    if not soup:  # shapes of one part: parts is deformed
        np.testing.assert_array_equal(st.transfer(a, b, verts),
                                      st.transfer(a, b, verts, conversion="deformed"))
    else:  # the box maps box to box onto the other box: vertex k onto vertex k
        assert mesh_a.n_parts == mesh_b.n_parts == 2
        n_box = len(trimesh.creation.box().subdivide().subdivide().vertices)
        box_a = np.arange(n_box) + 1 + len(vids_a) - n_box  # file ids of the box's vertices
        box_b = box_a - len(vids_a) + len(vids_b)
        def where(ids):  # target positions (subdividing repeats some points)
            return mesh_b.vertices[np.asarray(ids) - 1]

        size = np.linalg.norm(np.ptp(where(box_b), axis=0))

        def within(conversion, tol):
            got = where(st.transfer(a, b, box_a, conversion=conversion))
            return np.mean(np.linalg.norm(got - where(box_b), axis=1) <= tol * size)

        # measured: parts .88 exact and every vertex within 0.1 of the box's size (the
        # alignment's 3 degree rotation moves the rest to a neighbouring vertex of this
        # coarse grid); deformed .18 and .33 (the smooth field bends the box)
        assert within("parts", 1e-9) >= 0.8 and within("parts", 0.1) >= 0.99
        assert within("deformed", 1e-9) <= 0.5 and within("deformed", 0.1) <= 0.6
    with pytest.raises(InputError, match="removed"):
        st.transfer(a, b, [0])


def test_a_pair_the_matcher_refuses_falls_back_to_the_embedding(run, monkeypatch, caplog):
    st = fmapflow.open_store(run)
    a, b = st.ids[1], st.ids[2]
    verts = st.vertex_ids(a)[:25]
    emb = st.transfer(a, b, verts, conversion="embedding")

    def refuse(*args, **kwargs):
        raise InputError("no alignment of this pair")

    monkeypatch.setattr(st, "_match_meshes", refuse)
    with caplog.at_level("WARNING", logger="fmapflow"):
        np.testing.assert_array_equal(st.transfer(a, b, verts), emb)
    assert "no alignment of this pair" in caplog.text and st.conversion_fallbacks == 1
    with pytest.raises(InputError, match="no alignment"):
        st.transfer(a, b, verts, conversion="deformed")


def test_hierarchy_pairs_of_a_run_are_its_groups(run):
    # on a 2-level run "level 1" is score_generated's "same group", "level 2" the rest
    from fmapflow.demos.score import hierarchy_pairs, score_generated

    st = fmapflow.open_store(run)
    cats = hierarchy_pairs(st, 6, np.random.default_rng(0))
    assert list(cats) == ["level 1", "level 2"]
    group = {s: g for g, mem in enumerate(st.level1_groups) for s in mem}
    assert all(group[a] == group[b] for a, b in cats["level 1"])
    assert all(group[a] != group[b] for a, b in cats["level 2"])
    res = score_generated(run, run.parent / "coll" / "truth", pairs=cats, n_vertices=50,
                          baseline=False)
    assert set(res) == set(cats)
    assert all(res[c]["network"]["pairs"] == len(cats[c]) for c in cats)
