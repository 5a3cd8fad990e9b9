"""The matcher registry and protocol (fmapflow.maps.registry / fmapflow.maps.matcher).

* the registry is the one list of matchers: Config, the CLI's --matcher choices and the
  workflow read it; unknown names are refused with the choices;
* the ``auto`` policy picks by the matchers' declared requirements;
* a matcher written outside the package (one class, one registration) runs through
  prepare/match and through a whole (threaded) workflow run;
* the single-level solve is exactly recovery (7) followed by extraction (8).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import fmapflow
from fmapflow.cli import build_parser
from fmapflow.config import Config
from fmapflow.errors import InputError
from fmapflow.geometry import shape_from_arrays
from fmapflow.maps import registry
from fmapflow.maps.initial import match_samples, prepare_matching
from fmapflow.maps.matcher import Matcher, Requirements
from fmapflow.maps.registry import (
    MATCHERS,
    ShapeFacts,
    TopologyPolicy,
    get_matcher,
    matcher_names,
    register_matcher,
)
from fmapflow.network.latent import extract_latent
from fmapflow.network.recovery import recover_maps
from fmapflow.network.solve import solve_single_level
from fmapflow.synth.planted import planted_network


class SameVertexMatcher(Matcher):
    """For collections of one mesh in several poses: vertex v -> vertex v."""

    name = "same-vertex"
    summary = "identity on vertex ids (meshes of one connectivity)"

    def prepare(self, shape, samples, *, basis=None, seed=0, **options):
        return {"n": shape.n_vertices}

    def match(self, data, pairs, out, dist, *, n_candidates, round_trip, options):
        for p, (i, j) in enumerate(pairs):
            s = data[i].samples
            out[p, : s.size] = np.where(s < data[j].payload["n"], s, -1)

    def dense_maps(self, data, pairs, vertices, *, options):
        return [np.where(v < data[j].payload["n"], v, -1) for (_, j), v in
                zip(pairs, vertices, strict=True)]


@pytest.fixture
def plugin(monkeypatch):
    monkeypatch.setattr(registry, "MATCHERS", dict(MATCHERS))
    register_matcher(SameVertexMatcher())
    return registry.MATCHERS["same-vertex"]


def test_the_registry_is_the_one_list():
    assert set(matcher_names()) == {"rigid", "spectral", "upright"}
    choices = next(a.choices for a in build_parser()._subparsers._group_actions[0]
                   .choices["run"]._actions if a.dest == "matcher")
    assert list(choices) == ["auto", *matcher_names()]
    for name in matcher_names():
        assert Config(matcher=name).matcher == name
        assert get_matcher(name).name == name


def test_unknown_names_are_refused_with_the_choices():
    with pytest.raises(InputError, match="rigid, spectral, upright"):
        get_matcher("icp")
    with pytest.raises(InputError, match="unknown matcher 'icp'"):
        Config(matcher="icp")
    with pytest.raises(ValueError):  # InputError is a ValueError
        Config(latent_graph="star")
    with pytest.raises(InputError, match="already registered"):
        register_matcher(get_matcher("rigid"))


def test_auto_picks_by_requirements():
    pol = TopologyPolicy()
    organic = [ShapeFacts("a", True), ShapeFacts("b", True)]
    assert pol.choose(organic) == "spectral"
    assert pol.choose([*organic, ShapeFacts("c", False, "2 connected components")]) == "rigid"
    # nothing in a mesh says "upright": such matchers are never picked
    assert TopologyPolicy(("upright", "rigid")).choose(organic) == "rigid"
    assert get_matcher("upright").requires == Requirements(upright=True)
    with pytest.raises(InputError, match="no shapes"):
        pol.choose([])


def test_a_plugin_matcher_runs_through_prepare_and_match(plugin):
    m = trimesh.creation.icosphere(subdivisions=2)
    shapes = [shape_from_arrays(m.vertices * s, m.faces, shape_id=str(k))
              for k, s in enumerate((1.0, 2.0))]
    samples = np.array([0, 5, 17, 40])
    data = [prepare_matching(s, samples, matcher="same-vertex") for s in shapes]
    assert data[0].matcher == "same-vertex" and data[0].payload == {"n": 162}
    out = match_samples(data, np.array([[0, 1], [1, 0]]))
    np.testing.assert_array_equal(out, np.stack([samples, samples]))
    assert Config(matcher="same-vertex").matcher == "same-vertex"


def test_a_plugin_matcher_runs_a_whole_workflow(plugin, tmp_path):
    from distributed import Client

    rng = np.random.default_rng(0)
    m = trimesh.creation.icosphere(subdivisions=3)
    shapes = tmp_path / "shapes"
    shapes.mkdir()
    for k in range(4):  # one mesh, slightly different poses: vertex v is vertex v
        v = m.vertices * (1 + 0.05 * k) + 0.005 * rng.standard_normal(m.vertices.shape)
        trimesh.Trimesh(v, m.faces, process=False).export(shapes / f"{k}.off")
    # a threaded client: the registration lives in this process only
    with Client(processes=False, n_workers=1, threads_per_worker=1,
                dashboard_address=None) as client:
        summary = fmapflow.run_collection(
            shapes, tmp_path / "run.zarr", client=client,
            config=Config(matcher="same-vertex", levels=1, basis_size=10, samples=40))
    assert summary["finished"]
    run = fmapflow.open_store(tmp_path / "run.zarr")
    assert run.config["matcher"] == "same-vertex"
    v = np.arange(0, 642, 7)
    got = run.transfer("0", "3", v)
    # vertex v lands on (or next to) vertex v: measure it on the sphere
    d = np.linalg.norm(m.vertices[got] - m.vertices[v], axis=1)
    assert np.median(d) < 0.15


def test_single_level_solve_is_recovery_then_extraction():
    pn = planted_network(8, basis_size=8, latent_dim=10, outlier_fraction=0.2, seed=3)
    res = solve_single_level(pn.corr, tol=1e-3, sigma_cut=0.1, mu=100.0, extraction_tol=1e-3)
    rec = recover_maps(pn.corr, tol=1e-3)
    lat = extract_latent(rec.X, pn.corr.basis_sizes, sigma_cut=0.1, mu=100.0, tol=1e-3)
    np.testing.assert_array_equal(res.recovery.X, rec.X)
    np.testing.assert_array_equal(res.Y, lat.Y)
    np.testing.assert_array_equal(res.Y_pinv, lat.Y_pinv)
    assert res.report["latent_dim"] == lat.latent_dim
