"""``fmapflow match``: the pairwise map of the run's matcher alone, without the network."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import fmapflow
from fmapflow.cli import main
from fmapflow.config import Config
from fmapflow.errors import InputError
from fmapflow.geometry import load_shape, sample_vertices
from fmapflow.maps.initial import dense_maps, prepare_matching
from fmapflow.maps.pairwise import match_shapes
from fmapflow.synth.chairs import generate_shape
from fmapflow.synth.collection import write_collection
from fmapflow.workflow.run import connect, run_collection


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("match")
    write_collection(root / "coll", family="chairs", count=4, seed=2)
    store = root / "run.zarr"
    with connect(workers=1, dashboard=None) as client:
        run_collection(root / "coll" / "shapes", store, client=client,
                       config=Config(levels=1, samples=30, basis_size=10, matcher="rigid"))
    return root, store


def test_two_meshes_give_the_matchers_map(tmp_path):
    c = generate_shape("chairs", 3, seed=0)
    g = trimesh.Trimesh(c.vertices, c.faces, process=False)
    R = Rotation.from_euler("xyz", [10, 40, -20], degrees=True).as_matrix()
    perm = np.random.default_rng(0).permutation(len(g.vertices))  # copy v = original perm[v]
    inv = np.argsort(perm)
    moved = trimesh.Trimesh(1.7 * g.vertices[perm] @ R.T + 0.5, inv[g.faces], process=False)
    g.export(tmp_path / "a.off")
    moved.export(tmp_path / "b.off")
    a, b = load_shape(tmp_path / "a.off"), load_shape(tmp_path / "b.off")
    img, name = match_shapes(a, b, matcher="rigid")
    assert name == "rigid" and img.shape == (a.n_vertices,)
    assert np.mean(img == inv) > 0.95  # a moved copy: every vertex finds itself
    # exactly the matcher's dense map
    data = [prepare_matching(s, sample_vertices(s, 60), matcher="rigid") for s in (a, b)]
    np.testing.assert_array_equal(img, dense_maps(data, [[0, 1]])[0])
    # the command prints the same ids
    assert main(["-q", "match", str(tmp_path / "a.off"), str(tmp_path / "b.off"),
                 "--matcher", "rigid", "--vertices", "0,5,9"]) == 0


def test_the_cli_prints_the_maps_ids(tmp_path, capsys):
    g = trimesh.creation.icosphere(subdivisions=2)
    g.export(tmp_path / "a.off")
    g.export(tmp_path / "b.off")
    assert main(["-q", "match", str(tmp_path / "a.off"), str(tmp_path / "b.off"),
                 "--matcher", "rigid", "--vertices", "0,5,9"]) == 0
    assert capsys.readouterr().out.split() == ["0", "5", "9"]


def test_on_a_store_it_is_the_runs_matcher(run, capsys):
    root, store = run
    st = fmapflow.open_store(store)
    a, b = st.ids[0], st.ids[2]
    got = st.match(a, b, [0, 10, 20])
    # the run's matcher on its stored samples, by hand
    ref, name = match_shapes(st.mesh(a), st.mesh(b), matcher="rigid", vertices=[0, 10, 20],
                             source_samples=st.samples(a), target_samples=st.samples(b))
    assert name == "rigid"
    np.testing.assert_array_equal(got, ref)
    assert main(["-q", "match", "--store", str(store), "--source", a, "--target", b,
                 "--vertices", "0,10,20"]) == 0
    assert [int(x) for x in capsys.readouterr().out.split()] == got.tolist()
    # transfer's options, transfer's output format: the network's map for comparison
    assert main(["-q", "transfer", "--store", str(store), "--source", a, "--target", b,
                 "--vertices", "0,10,20"]) == 0
    assert len(capsys.readouterr().out.split()) == 3


def test_bad_requests_are_named(run):
    root, store = run
    st = fmapflow.open_store(store)
    with pytest.raises(InputError, match="out of range"):
        st.match(st.ids[0], st.ids[1], [10**8])
    assert main(["-q", "match", "--store", str(store), "--source", st.ids[0]]) == 1
    assert main(["-q", "match", str(root / "coll" / "shapes" / f"{st.ids[0]}.obj")]) == 1


def test_repeated_matches_reuse_the_prepared_shapes(run, monkeypatch):
    """The store's match keeps the matcher's per-shape data of recent shapes: the same
    answers as a fresh preparation, each shape prepared once, and a bounded cache."""
    import fmapflow.maps.pairwise as pairwise
    import fmapflow.workflow.stored as stored

    _, store = run
    st = fmapflow.open_store(store)
    ids = st.ids
    fresh = {(a, b): fmapflow.open_store(store).match(a, b, [0, 7, 30])
             for a in ids for b in ids if a != b}
    calls = []
    real = pairwise.prepare_matching

    def counting(shape, *args, **kw):
        calls.append(shape.id)
        return real(shape, *args, **kw)

    monkeypatch.setattr(pairwise, "prepare_matching", counting)
    monkeypatch.setattr(stored, "MATCH_CACHE_SHAPES", 3)
    limit = stored.match_cache_limit(st.config["matcher"])
    assert limit in (3, 24)  # 24: a matcher without an eigenbasis (small data)
    for (a, b), ref in fresh.items():
        np.testing.assert_array_equal(st.match(a, b, [0, 7, 30]), ref)
        assert len(st._match_cache) <= limit
    assert len(calls) < 2 * len(fresh)  # reused, not prepared twice per call
