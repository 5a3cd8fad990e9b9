"""Exploring a run store with shape differences: fmapflow.apps.explore / render, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmapflow.apps import explore as E
from fmapflow.apps.render import render_gallery, scatter_plot
from fmapflow.config import Config
from fmapflow.errors import InputError
from fmapflow.workflow.store import RunStore
from fmapflow.workflow.stored import open_store

K = 20


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, list[str]]:
    from fmapflow.synth.collection import write_collection
    from fmapflow.workflow import connect, run_collection

    root = tmp_path_factory.mktemp("explore")
    write_collection(root / "coll", family="mixed", count=9, seed=0)
    store = root / "run.zarr"
    # dashboard=None: no fight over port 8787 with another cluster on the box
    with connect(workers=1, dashboard=None) as client:
        summary = run_collection(root / "coll" / "shapes", store, client=client,
                                 config=Config(levels=1, basis_size=K, samples=40))
    assert summary["finished"]
    return store, list(RunStore(store).meta["shapes"]["ids"])


def _basis(store, sid):
    return open_store(store).basis(sid)


# -- region functions ---------------------------------------------------------------------
def test_whole_shape_region_is_the_constant(run):
    store, ids = run
    reg = E.load_region(store, ids[0])
    assert reg.kind == "whole" and reg.area_fraction == pytest.approx(1.0)
    assert reg.g.shape == (K,) and np.linalg.norm(reg.g) == pytest.approx(1.0)
    f = _basis(store, ids[0]).evecs @ reg.g_raw
    np.testing.assert_allclose(f, 1.0, atol=1e-6)  # the constant lies in the basis span
    np.testing.assert_allclose(E.region_function(store, ids[0]), reg.g)


def test_face_vertex_and_part_regions(run):
    store, ids = run
    sid = ids[0]
    small = E.load_region(store, sid, faces=[0, 1, 2, 3])
    assert small.kind == "faces" and small.face_mask.sum() == 4
    assert 0 < small.area_fraction < 0.05
    vert = E.load_region(store, sid, vertices=small.faces[small.face_mask].ravel())
    assert vert.kind == "vertices" and vert.face_mask.sum() >= 4
    part = E.load_region(store, sid, part=0)  # labels/<id>.seg of the generated collection
    assert part.kind == "part" and 0.05 < part.area_fraction < 0.95
    for r in (small, vert, part):
        assert np.all(np.isfinite(r.g)) and np.linalg.norm(r.g) == pytest.approx(1.0)
    # different regions give different functions
    assert abs(small.g @ part.g) < 0.999


def test_region_errors(run):
    store, ids = run
    sid = ids[0]
    cases = [
        (dict(), "nope", "no shape 'nope'"),
        (dict(faces=[]), sid, "empty"),
        (dict(vertices=[]), sid, "empty"),
        (dict(faces=[0, 10**7]), sid, "out of range"),
        (dict(vertices=[-1]), sid, "out of range"),
        (dict(faces=[1], vertices=[1]), sid, "at most one"),
        (dict(part=999), sid, "empty"),
        (dict(faces=["a"]), sid, "integer"),
    ]
    for kw, shape, msg in cases:
        with pytest.raises(InputError, match=msg):
            E.region_function(store, shape, **kw)
    with pytest.raises(InputError, match="no such run store"):
        E.retrieve(Path(store).parent / "missing.zarr", sid)


# -- applications -------------------------------------------------------------------------
@pytest.mark.parametrize("region", [None, {"faces": [0, 1, 2, 3]}, {"part": 0}])
def test_retrieval_ranks_every_other_shape_once(run, region):
    store, ids = run
    q = ids[3]
    res = E.retrieve(store, q, region, top=None)
    got = [r["id"] for r in res["results"]]
    assert sorted(got) == sorted(s for s in ids if s != q)
    scores = [r["score"] for r in res["results"]]
    assert np.all(np.diff(scores) >= 0) and np.all(np.isfinite(scores))
    assert [r["rank"] for r in res["results"]] == list(range(1, len(ids)))
    json.dumps(res)  # JSON-able
    assert set(res["seconds"]) == {"open", "region", "rank"}
    top = E.retrieve(store, q, region, top=3)
    assert [r["id"] for r in top["results"]] == got[:3]


def test_whole_and_small_region_rank_differently(run):
    store, ids = run
    whole = E.retrieve(store, ids[0], None, top=None)
    small = E.retrieve(store, ids[0], {"faces": [0, 1, 2, 3]}, top=None)
    assert [r["score"] for r in whole["results"]] != [r["score"] for r in small["results"]]


def test_interpolation_and_classes(run):
    store, ids = run
    a, b = ids[0], ids[-1]
    res = E.interpolate_shapes(store, a, b, None, t=0.5, top=None)
    got = [r["id"] for r in res["results"]]
    assert sorted(got) == sorted(set(ids) - {a, b})
    assert np.all(np.diff([r["distance"] for r in res["results"]]) >= 0)
    assert len(res["all"]["line_position"]) == len(ids) - 2
    json.dumps(res)
    with pytest.raises(InputError, match="different"):
        E.interpolate_shapes(store, a, a, None, t=0.5)

    c = E.classify_shapes(store, landmarks=3, k=3, seed=0)
    assert set(c["labels"]) == set(ids) and set(c["labels"].values()) <= {0, 1, 2}
    assert len(c["landmarks"]) == 3 and len(set(c["landmarks"])) == 3
    assert sorted(s for cl in c["classes"] for s in cl) == sorted(ids)
    assert np.asarray(c["embedding"]["points"]).shape == (len(ids), 2)
    assert E.classify_shapes(store, landmarks=3, k=3, seed=0)["labels"] == c["labels"]
    json.dumps(c)
    with pytest.raises(InputError, match="k must be"):
        E.classify_shapes(store, k=len(ids) + 1)


# -- rendering ----------------------------------------------------------------------------
def test_written_figures_are_nontrivial(run, tmp_path):
    store, ids = run
    out = tmp_path / "out"
    E.write_retrieval(store, ids[0], {"part": 0}, top=4, out=out)
    E.write_interpolation(store, ids[0], ids[1], {"faces": [0, 1, 2]}, t=2.0, top=3, out=out)
    E.write_classes(store, k=2, out=out)
    for name in ("retrieval.png", "interpolation.png", "interpolation_plot.png",
                 "classes.png"):
        p = out / name
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000, name
    for name in ("retrieval.json", "interpolation.json", "classes.json"):
        json.loads((out / name).read_text())
    assert len(json.loads((out / "retrieval.json").read_text())["results"]) == 4


def test_render_gallery_subsamples_big_meshes(tmp_path):
    import trimesh

    big = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    small = trimesh.creation.box()
    p = render_gallery([big, (small.vertices, small.faces)], ["big", "box"],
                       tmp_path / "g.png", highlight=np.arange(100), max_faces=2000)
    assert p.stat().st_size > 10_000
    with pytest.raises(InputError, match="titles"):
        render_gallery([small], ["a", "b"], tmp_path / "x.png")
    with pytest.raises(InputError, match="out of range"):
        render_gallery([small], ["a"], tmp_path / "x.png", highlight=[10**6])
    q = scatter_plot(np.random.default_rng(0).normal(size=(20, 2)), [i % 3 for i in range(20)],
                     tmp_path / "s.png", names=[str(i) for i in range(20)])
    assert q.stat().st_size > 10_000
    with pytest.raises(InputError, match="labels"):
        scatter_plot(np.zeros((3, 2)), [0, 1], tmp_path / "s2.png")


# -- command line -------------------------------------------------------------------------
def _cli(*args):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MPLBACKEND")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    return subprocess.run([sys.executable, "-m", "fmapflow.cli", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=120)


def test_cli_retrieve_and_errors(run, tmp_path):
    store, ids = run
    out = tmp_path / "cli"
    r = _cli("explore", "retrieve", "--store", store, "--query", ids[2], "--faces", "0,1,2",
             "--top", "5", "--out", out)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "retrieval.json").read_text())
    assert res["query"] == ids[2] and len(res["results"]) == 5
    assert (out / "retrieval.png").stat().st_size > 10_000

    bad = _cli("explore", "retrieve", "--store", store, "--query", "no_such_shape",
               "--out", tmp_path / "bad", "--no-plot")
    assert bad.returncode == 1 and "no shape 'no_such_shape'" in bad.stderr
    rng = _cli("explore", "interpolate", "--store", store, "--a", ids[0], "--b", ids[1],
               "--vertices", "0,99999999", "--out", tmp_path / "bad", "--no-plot")
    assert rng.returncode == 1 and "out of range" in rng.stderr
    cls = _cli("explore", "classify", "--store", store, "--k", "2", "--out", out, "--no-plot")
    assert cls.returncode == 0, cls.stderr
    assert set(json.loads((out / "classes.json").read_text())["labels"]) == set(ids)


# -- the curvature measure ------------------------------------------------------------------
def test_curvature_measures_are_psd_cached_and_used(run, monkeypatch):
    store, ids = run
    H = E.shape_measures(store, measure="curvature")
    N = len(ids)
    assert H.shape == (N, K, K)
    np.testing.assert_allclose(H, np.swapaxes(H, 1, 2), atol=1e-12)
    assert np.linalg.eigvalsh(H).min() > 0  # the floor keeps flat parts in the measure
    assert RunStore(store).finished("apps/measures/curvature") is not None
    # cached: a second call reads the store instead of the meshes
    import fmapflow.geometry as G

    def boom(*a, **k):
        raise AssertionError("recomputed")

    monkeypatch.setattr(G, "mean_curvature", boom)
    np.testing.assert_array_equal(E.shape_measures(store, measure="curvature"), H)
    res = E.retrieve(store, ids[0], None, top=None, measure="curvature")
    assert res["measure"] == "curvature"
    assert sorted(r["id"] for r in res["results"]) == sorted(ids[1:])
    area = E.retrieve(store, ids[0], None, top=None)
    assert [r["id"] for r in res["results"]] != [r["id"] for r in area["results"]] or \
        not np.allclose([r["score"] for r in res["results"]],
                        [r["score"] for r in area["results"]])
    with pytest.raises(InputError, match="unknown measure"):
        E.shape_measures(store, measure="volume")


def test_uniform_curvature_gives_the_area_measure(run, monkeypatch, tmp_path):
    # w = 1 everywhere: H_i is the vertex-area Gram matrix of the basis, the identity for
    # a mass-orthonormal basis (up to the kNN basis' surface samples)
    import shutil

    store, ids = run
    copy = tmp_path / "run.zarr"
    shutil.copytree(store, copy)
    shutil.rmtree(copy / "apps", ignore_errors=True)  # measures another test cached
    monkeypatch.setattr(E, "mean_curvature", lambda V, F: np.ones(len(V)))
    H = E.shape_measures(copy, measure="curvature")
    net = open_store(copy).network
    assert len(net.shape_ids) == H.shape[0] == len(ids)
    # relative to the vertex quadrature of the area measure: the identity to round-off
    assert np.abs(H - np.eye(K)[None]).max() < 1e-8


def _creatures(folder: Path, n: int = 7) -> Path:
    """Manifold "creatures" (an ellipsoid with a head, a tail and four legs as Gaussian
    bumps on an icosphere) whose leg and head heights vary: near-isometric shapes."""
    import trimesh

    folder.mkdir()
    rng = np.random.default_rng(3)
    dirs = np.array([(1.0, 0.0, 0.3), (-1.0, 0.0, 0.1), (0.5, 0.6, -0.6), (0.5, -0.6, -0.6),
                     (-0.5, 0.6, -0.6), (-0.5, -0.6, -0.6), (0.7, 0.45, 0.55)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    base = np.array([0.9, 0.5, 0.7, 0.5, 0.6, 0.45, 0.3])
    for k in range(n):
        m = trimesh.creation.icosphere(subdivisions=3)
        u = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
        heights = base * (0.6 + 0.8 * rng.random(len(base)))
        r = 1.0 + np.exp(-0.5 * ((1.0 - u @ dirs.T) / 0.05) ** 2) @ heights
        trimesh.Trimesh(u * r[:, None] * [1.6, 1.0, 0.8], m.faces).export(
            folder / f"creature{k}.off")
    return folder


@pytest.mark.parametrize("matcher", ["auto", "spectral"])
def test_refined_run_is_explored_at_its_basis_size(run, tmp_path, matcher):
    """A refined run is explored at the basis size (application_network: a single-level
    run's solution before the refinement): regions and measures at K, differences that
    rank the shapes.
    With the spectral matcher (near-isometric: step 4) the refined maps are orthogonal and
    their own area differences the identity, so through them nothing would rank."""
    from fmapflow.apps.differences import roi_retrieval
    from fmapflow.config import refined_orthogonal
    from fmapflow.workflow import connect, run_collection

    store, ids = run
    src = Path(RunStore(store).meta["shapes"]["paths"][0]).parent
    if matcher == "spectral":
        # the matcher of near-isometric shapes gets some: on the generated soups its
        # refined maps mix low and high frequencies and the coarse view keeps 4 of 30
        # latent functions, too few to rank anything (scores .995 +- .001)
        src = _creatures(tmp_path / "creatures")
        ids = sorted(p.stem for p in src.iterdir())
    refined = tmp_path / "refined.zarr"
    with connect(workers=1, dashboard=None) as client:
        run_collection(src, refined, client=client,
                       config=Config(levels=1, basis_size=K, samples=40, refine_size=30,
                                     refine_step=5, refine_points=150, matcher=matcher))
    st = open_store(refined)
    whole = st.network
    assert whole.K == 30
    assert refined_orthogonal(st.config) == (matcher == "spectral")
    if matcher == "spectral":
        np.testing.assert_allclose(whole.Y_pinv, np.swapaxes(whole.Y, 1, 2), atol=1e-12)
        X = whole.map(ids[0], ids[1])
        np.testing.assert_allclose(X.T @ X, np.eye(30), atol=1e-8)  # D_ij = I
        g = np.zeros(30)
        g[0] = 1.0
        flat = roi_retrieval(whole, None, ids[0], g, top=None)
        assert np.max(np.abs(flat.scores)) < 1e-8
    net = E.application_network(refined)
    assert net.K == K and E.application_network(refined, "all").K == 30
    with pytest.raises(InputError, match="latent must be one of"):
        E.application_network(refined, "fine")
    reg = E.load_region(refined, ids[0], faces=list(range(40)))
    assert reg.g.shape == (K,)
    D = [np.linalg.norm(net.map(ids[0], s).T @ net.map(ids[0], s) - np.eye(K))
         for s in ids[1:]]
    assert min(D) > 0.05  # not the identity
    out = E.retrieve(refined, ids[0], {"faces": list(range(40))}, top=None)
    scores = [r["score"] for r in out["results"]]
    # measured: 0.48-0.66 (auto, chairs), 0.068-0.097 (spectral, creatures); the whole
    # spectral network: all 0
    assert len(scores) == len(ids) - 1 and min(scores) > 0.02
    assert max(scores) - min(scores) > 0.05 * max(scores)
    assert np.allclose(sorted(scores), sorted(roi_retrieval(net, None, ids[0], reg.g,
                                                            top=None).scores))
    # the curvature measure is built for the same K
    assert E.shape_measures(refined, measure="curvature").shape == (len(ids), K, K)
