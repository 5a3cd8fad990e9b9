"""Result export (``fmapflow export``, StoredNetwork.export_pair / export_shape /
transfer_field / colour_field) and the co-segmentation picture (all faces, legend)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import fmapflow
from fmapflow.apps import export as E
from fmapflow.apps import render as R
from fmapflow.apps.coseg_io import render_labels, write_cosegmentation
from fmapflow.cli import main
from fmapflow.errors import InputError
from fmapflow.evaluation.datasets import read_seg
from fmapflow.geometry.mesh import read_trimesh
from fmapflow.workflow.plainfiles import write_plain_npz


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(store path, StoredNetwork) of a finished 4-chair run."""
    from fmapflow.synth.collection import write_collection
    from fmapflow.workflow.run import connect, run_collection

    d = tmp_path_factory.mktemp("export")
    write_collection(d, family="chairs", count=4, seed=0)
    store = d / "run.zarr"
    with connect(workers=1, dashboard=None) as client:
        run_collection(d / "shapes", store, client=client,
                       config=fmapflow.Config(levels=1, samples=20, basis_size=10))
    return store, fmapflow.open_store(store)


@pytest.fixture(scope="module")
def coseg(run, tmp_path_factory):
    """A ``fmapflow coseg`` folder of the run, with the faces each panel of coseg.png drew."""
    store, _ = run
    out = tmp_path_factory.mktemp("coseg")
    drawn, legends = [], []
    draw, figure = R.draw_faces, R.label_figure

    def draw_faces(ax, V, F, keep, col, **kw):
        drawn.append((len(F), len(keep)))
        return draw(ax, V, F, keep, col, **kw)

    def label_figure(*args, **kw):
        fig = figure(*args, **kw)
        legends.append([t.get_text() for t in fig.legends[0].get_texts()])
        return fig

    mp = pytest.MonkeyPatch()
    mp.setattr(R, "draw_faces", draw_faces)
    mp.setattr(R, "label_figure", label_figure)
    try:
        doc = write_cosegmentation(store, out=out)
    finally:
        mp.undo()
    return out, doc, (drawn, legends)


@pytest.fixture(scope="module")
def pairs_export(run, tmp_path_factory):
    store, st = run
    a, b, c, d = st.ids[:4]
    out = tmp_path_factory.mktemp("pairs")
    assert main(["export", "--store", str(store), "--out", str(out),
                 "--pairs", f"{a}:{b},{c}:{d}", "--ply"]) == 0
    return out, [(a, b), (c, d)]


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_pair_files_hold_the_maps(run, pairs_export):
    _, st = run
    out, pairs = pairs_export
    for a, b in pairs:
        z = _load(out / "maps" / f"{a}__{b}.npz")
        assert set(z) == {"pointmap", "fmap", "source", "target", "source_vertices",
                          "target_vertices"}
        assert all(v.dtype.kind != "O" for v in z.values())
        assert str(z["source"]) == a and str(z["target"]) == b
        assert z["source"].dtype.kind == "U" and z["source"].shape == ()
        n_a = len(read_trimesh(st.shape_path(a)).vertices)
        assert int(z["source_vertices"]) == n_a and z["source_vertices"].dtype.kind == "i"
        assert int(z["target_vertices"]) == len(read_trimesh(st.shape_path(b)).vertices)
        pm = st.pointwise_map(a, b)
        assert z["pointmap"].shape == pm.shape == (n_a,)  # one entry per file vertex
        np.testing.assert_array_equal(z["pointmap"], pm)
        np.testing.assert_allclose(z["fmap"], st.functional_map(a, b))
        assert z["fmap"].shape == (10, 10)
        with open(out / "maps" / f"{a}__{b}.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        assert rows[0] == ["source_vertex", "target_vertex"]
        body = np.array(rows[1:], dtype=np.int64)
        np.testing.assert_array_equal(body[:, 0], np.arange(n_a))
        np.testing.assert_array_equal(body[:, 1], z["pointmap"])
    assert (out / "transfer.png").stat().st_size > 0
    doc = json.loads((out / "export.json").read_text())
    assert doc["n_pairs"] == 2 and doc["template"] == pairs[0][0]
    assert doc["conversion"] == st.point_conversion()


def test_shape_files(run, pairs_export):
    _, st = run
    out, pairs = pairs_export
    files = sorted(p.stem for p in (out / "shapes").glob("*.npz"))
    assert files == sorted({s for p in pairs for s in p})
    sid = pairs[0][1]
    z = _load(out / "shapes" / f"{sid}.npz")
    assert {"evecs", "evals", "mass", "vertex_ids", "latent"} <= set(z)
    b = st.basis(sid)
    np.testing.assert_allclose(z["evecs"], b.evecs, rtol=1e-6)
    np.testing.assert_allclose(z["evals"], b.evals)
    np.testing.assert_allclose(z["mass"], b.mass)
    np.testing.assert_array_equal(z["vertex_ids"], st.vertex_ids(sid))
    np.testing.assert_allclose(z["latent"], st.latent(sid))


def test_ply_has_one_colour_per_file_vertex(run, pairs_export):
    _, st = run
    out, pairs = pairs_export
    template = pairs[0][0]
    for sid in st.ids:
        m = trimesh.load(out / "meshes" / f"{sid}.ply", process=False)
        fm = read_trimesh(st.shape_path(sid))
        assert m.visual.kind == "vertex"
        assert len(m.visual.vertex_colors) == len(fm.vertices) == len(m.vertices)
        np.testing.assert_allclose(m.vertices, fm.vertices, atol=1e-6)  # file order
        np.testing.assert_array_equal(m.faces, fm.faces)
    m = trimesh.load(out / "meshes" / f"{template}.ply", process=False)
    want = np.round(st.colour_field(template) * 255)
    np.testing.assert_array_equal(m.visual.vertex_colors[:, :3], want)
    other = trimesh.load(out / "meshes" / f"{pairs[0][1]}.ply", process=False)
    assert np.ptp(other.visual.vertex_colors[:, :3], axis=0).min() > 50  # a field, not flat


def test_transfer_to_itself_is_the_basis_projection(run):
    _, st = run
    t = st.ids[0]
    f = st.colour_field(t)
    assert f.shape == (st.file_vertex_count(t), 3)
    assert np.nanmin(f) >= 0 and np.nanmax(f) <= 1
    g = st.transfer_field(t, t, f)
    b, rows = st.basis(t), st.vertex_ids(t)
    proj = b.evecs @ (b.evecs.T @ (b.mass[:, None] * f[rows]))  # Phi Phi^+ f
    np.testing.assert_allclose(g[rows], proj, atol=1e-8)
    err, base = np.linalg.norm(g[rows] - f[rows]), np.linalg.norm(f[rows] - f[rows].mean(0))
    assert err < 0.5 * base  # a smooth field is mostly in the basis
    one = st.transfer_field(t, st.ids[1], f[:, 0])  # 1-D values give 1-D values
    assert one.shape == (st.file_vertex_count(st.ids[1]),)
    with pytest.raises(InputError, match="values"):
        st.transfer_field(t, t, f[:10])


def test_to_exports_every_other_shape(run, tmp_path):
    store, st = run
    target = st.ids[2]
    assert main(["export", "--store", str(store), "--out", str(tmp_path), "--to", target]) == 0
    names = sorted(p.name for p in (tmp_path / "maps").glob("*.npz"))
    assert names == sorted(f"{s}__{target}.npz" for s in st.ids if s != target)
    assert len(names) == len(st.ids) - 1
    assert len(list((tmp_path / "shapes").glob("*.npz"))) == len(st.ids)
    assert (tmp_path / "transfer.png").is_file()
    assert not (tmp_path / "meshes").exists()  # no --ply


def test_all_needs_yes_above_the_threshold(run, tmp_path, monkeypatch, caplog):
    store, st = run
    monkeypatch.setattr(E, "ALL_CONFIRM_BYTES", 1000)
    args = ["export", "--store", str(store), "--out", str(tmp_path), "--all"]
    with caplog.at_level("INFO", logger="fmapflow"):
        assert main(args) == 1
    text = caplog.text
    assert "about" in text and "--yes" in text
    assert not (tmp_path / "maps").exists()
    assert main([*args, "--yes"]) == 0
    n = len(st.ids)
    assert len(list((tmp_path / "maps").glob("*.npz"))) == n * (n - 1)
    assert (tmp_path / "transfer.png").is_file()
    est = json.loads((tmp_path / "export.json").read_text())["estimate_bytes"]
    written = sum(p.stat().st_size for p in tmp_path.rglob("*")
                  if p.is_file() and p.suffix in (".npz", ".csv"))
    assert 0.5 * written < est < 2 * written


def test_selection_errors(run, tmp_path):
    store, st = run
    base = ["export", "--store", str(store), "--out", str(tmp_path)]
    assert main([*base, "--pairs", f"{st.ids[0]}-{st.ids[1]}"]) == 1
    assert main([*base, "--pairs", f"{st.ids[0]}:nosuch"]) == 1
    assert main([*base, "--to", "nosuch"]) == 1
    with pytest.raises(InputError, match="nothing to export"):
        E.export_run(store, tmp_path)
    with pytest.raises(SystemExit):  # --to and --all exclude each other
        main([*base, "--to", st.ids[0], "--all"])


def test_npz_writer_refuses_pickles(tmp_path):
    with pytest.raises(InputError, match="pickle"):
        write_plain_npz(tmp_path / "x.npz", {"a": np.array([{"x": 1}], dtype=object)})
    p = write_plain_npz(tmp_path / "y.npz", {"a": np.arange(3), "s": np.array("id")})
    assert str(_load(p)["s"]) == "id"


def test_coseg_png_draws_every_face_with_a_legend(coseg):
    out, doc, (drawn, legends) = coseg
    assert (out / "coseg.png").is_file()
    assert len(drawn) == len(doc["segmented"])
    assert all(k == n for n, k in drawn)  # every face, not 4000 of them
    assert any(n > R.MAX_FACES for n, _ in drawn)  # meshes that used to be subsampled
    names = doc["part_names"]  # a generated collection: parts named from its ground truth
    assert legends == [[names[str(k)] for k in range(doc["n_parts"])]]


def test_render_labels_legend(run, coseg, tmp_path):
    _, st = run
    out, doc, _ = coseg
    sid = st.ids[0]
    m = st.mesh(sid)
    lab = read_seg(out / f"{sid}.seg")
    names = {0: "seat", "1": "legs"}
    fig = R.label_figure([(m.vertices, m.faces)], [lab], [sid], n_labels=doc["n_parts"],
                         names=names)
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    present = sorted(int(x) for x in np.unique(lab) if x >= 0)
    want = {0: "seat", 1: "legs"}
    assert texts == [want.get(k, f"part {k}") for k in present]
    a = render_labels([(m.vertices, m.faces)], [lab], [sid], tmp_path / "a.png",
                      n_labels=doc["n_parts"], names=names)
    b = render_labels([(m.vertices, m.faces)], [lab], [sid], tmp_path / "b.png",
                      n_labels=doc["n_parts"])
    assert a.read_bytes() != b.read_bytes()


def test_subsample_keeps_every_part():
    lab = np.r_[np.zeros(100_000, int), np.ones(50, int), np.full(5000, 2)]
    keep = R.subsample_parts(lab, 20_000, seed=0)
    counts = np.bincount(lab[keep], minlength=3)
    assert counts[1] == 50 and counts[2] >= R.MIN_PART_FACES and len(keep) <= 21_000
    np.testing.assert_array_equal(R.subsample_parts(lab[:100], 20_000), np.arange(100))


def test_export_coseg_meshes(run, coseg, tmp_path):
    store, st = run
    out, doc, _ = coseg
    sid = st.ids[1]
    assert main(["export", "--store", str(store), "--out", str(tmp_path), "--shapes", sid,
                 "--coseg", str(out)]) == 0
    m = trimesh.load(tmp_path / "meshes" / f"{sid}.coseg.ply", process=False)
    lab = read_seg(out / f"{sid}.seg")
    assert m.visual.kind == "face" and len(m.visual.face_colors) == len(lab)
    raw = m.metadata["_ply_raw"]["face"]["data"]["label"]
    np.testing.assert_array_equal(np.asarray(raw).ravel(), lab)
    pal = np.round(R.label_palette(doc["n_parts"]) * 255)
    np.testing.assert_array_equal(m.visual.face_colors[lab >= 0, :3], pal[lab[lab >= 0]])
    assert (tmp_path / "transfer.png").is_file()
