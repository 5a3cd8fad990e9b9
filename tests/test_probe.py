"""Dense point maps of the matchers and the matcher probe behind ``matcher="auto"``.

* every matcher's dense map agrees with its sample matches at the samples;
* on copies of one chair a matcher that maps to random vertices scores far below rigid
  alignment, and the probe picks rigid even when the random one is "cheaper";
* two equally good matchers: the cheaper one is kept (the margin);
* a run with ``matcher="auto"`` stores the probe's scores and its choice.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import fmapflow
from fmapflow.config import Config
from fmapflow.errors import InputError
from fmapflow.geometry import sample_vertices, shape_from_arrays
from fmapflow.maps import registry
from fmapflow.maps.initial import dense_maps, match_samples, prepare_matching
from fmapflow.maps.matcher import Matcher
from fmapflow.maps.matcher_rigid import RigidMatcher
from fmapflow.maps.probe import ProbePolicy, probe_matchers, spread_indices
from fmapflow.maps.registry import MATCHERS, ShapeFacts, register_matcher
from fmapflow.synth.chairs import generate_shape


@pytest.fixture(scope="module")
def chairs():
    """Four copies of one generated chair, each scaled, rotated about +Y and moved."""
    g = generate_shape("chairs", 0, seed=0)
    out = []
    for k in range(4):
        R = Rotation.from_euler("y", 20 * k, degrees=True).as_matrix()
        v = (1 + 0.2 * k) * g.vertices @ R.T + np.array([0.3 * k, 0.0, -0.1 * k])
        out.append(shape_from_arrays(v, g.faces, shape_id=f"c{k}"))
    return out


class RandomMatcher(Matcher):
    """Every vertex to a random vertex: the worst matcher there is."""

    name = "random"
    summary = "random vertices (a test's straw man)"

    def prepare(self, shape, samples, *, basis=None, seed=0, **options):
        return shape.n_vertices

    def match(self, data, pairs, out, dist, *, n_candidates, round_trip, options):
        rng = np.random.default_rng(0)
        for p, (i, j) in enumerate(pairs):
            out[p, : data[i].n_samples] = rng.integers(data[j].payload, size=data[i].n_samples)

    def dense_maps(self, data, pairs, vertices, *, options):
        rng = np.random.default_rng(1)
        return [rng.integers(data[j].payload, size=len(v)) for (i, j), v in zip(pairs, vertices,
                                                                              strict=True)]


@pytest.fixture
def random_matcher(monkeypatch):
    monkeypatch.setattr(registry, "MATCHERS", dict(MATCHERS))
    register_matcher(RandomMatcher())


@pytest.mark.parametrize("matcher", ["rigid", "upright"])
def test_dense_maps_agree_with_the_sample_matches(chairs, matcher):
    data = [prepare_matching(s, sample_vertices(s, 40), matcher=matcher) for s in chairs[:2]]
    pairs = np.array([[0, 1], [1, 0]])
    M = match_samples(data, pairs)
    D = dense_maps(data, pairs)
    assert [len(d) for d in D] == [chairs[0].n_vertices, chairs[1].n_vertices]
    for p, (i, _) in enumerate(pairs):
        np.testing.assert_array_equal(D[p][data[i].samples], M[p])
    # copies of one mesh: nearly every vertex finds itself
    assert np.mean(D[0] == np.arange(chairs[0].n_vertices)) > 0.9
    sub = dense_maps(data, pairs[:1], vertices=[np.array([3, 1, 4])])
    np.testing.assert_array_equal(sub[0], D[0][[3, 1, 4]])
    with pytest.raises(InputError, match="source vertex ids"):
        dense_maps(data, pairs[:1], vertices=[np.array([10**7])])


def test_the_probe_tells_a_good_matcher_from_a_bad_one(chairs, random_matcher):
    scores = {s.matcher: s for s in probe_matchers(chairs, ["random", "rigid"], cycles=4)}
    assert scores["rigid"].cycle > 0.9 and scores["random"].cycle < 0.1
    assert scores["rigid"].score > 5 * scores["random"].score
    facts = [ShapeFacts(s.id, False) for s in chairs]
    pol = ProbePolicy(["random", "rigid"], cycles=4)  # "random" first: the cheaper one
    assert pol.choose(facts, chairs) == "rigid"
    assert pol.last["chosen"] == "rigid" and len(pol.last["scores"]) == 2


def test_equally_good_matchers_keep_the_cheaper(chairs, monkeypatch):
    # the same matcher under two names scores the same: the first listed (cheaper) stays
    monkeypatch.setattr(registry, "MATCHERS", dict(MATCHERS))

    class RigidAgain(RigidMatcher):
        name = "rigid-again"

    register_matcher(RigidAgain())
    facts = [ShapeFacts(s.id, False) for s in chairs]
    assert ProbePolicy(["rigid", "rigid-again"], cycles=4).choose(facts, chairs) == "rigid"
    assert ProbePolicy(["rigid-again", "rigid"], cycles=4).choose(facts, chairs) == \
        "rigid-again"


def test_non_manifold_collections_never_try_spectral(chairs):
    pol = ProbePolicy()
    assert "spectral" not in pol.candidates([ShapeFacts("a", False), ShapeFacts("b", True)])
    assert "spectral" in pol.candidates([ShapeFacts("a", True)])
    # fewer than 3 shapes: the topology decides
    assert pol.choose([ShapeFacts("a", False)], chairs[:2]) == "rigid"


def test_spread_indices_reach_the_extremes():
    x = np.arange(100, dtype=float)[:, None]
    idx = spread_indices(x, 4, seed=5)
    assert len(set(idx)) == 4 and min(np.diff(idx)) >= 20  # spread, not clumped
    assert 0 in idx or 99 in idx  # farthest-point steps reach an end
    assert spread_indices(x[:2], 5) == [0, 1]


def test_an_auto_run_keeps_the_probe_in_the_store(tmp_path):
    from fmapflow.synth.collection import write_collection

    write_collection(tmp_path / "coll", family="chairs", count=5, seed=1)
    store = tmp_path / "run.zarr"
    summary = fmapflow.run_collection(tmp_path / "coll" / "shapes", store, workers=1,
                                      config=Config(levels=1, samples=20, basis_size=8))
    assert summary["finished"]
    st = fmapflow.run_status(store)
    probe = st["matcher_probe"]
    assert st["config"]["matcher"] == probe["matcher"] == probe["chosen"]
    assert probe["matcher"] in ("rigid", "upright")
    assert {s["matcher"] for s in probe["scores"]} == {"rigid", "upright"}
    assert len(probe["shapes"]) == 5 and probe["seconds"] > 0


def _fixed_probe(monkeypatch, **scores):
    """The probe made to return these scores; (facts, shapes) of three manifold shapes."""
    from types import SimpleNamespace

    import fmapflow.maps.probe as probe

    def fake(shapes, names, **kw):
        return [probe.ProbeScore(n, 0.5, 0.5, 0.1, scores[n], 3, 0.0) for n in names]

    monkeypatch.setattr(probe, "probe_matchers", fake)
    return ([ShapeFacts(str(k), True) for k in range(3)],
            [SimpleNamespace(id=str(k)) for k in range(3)])


def test_a_refined_matcher_needs_no_margin(monkeypatch):
    """The probe scores pairwise maps; a matcher whose runs are refined (spectral) wins on
    the higher score alone, another dearer one only by the margin."""
    facts, shapes = _fixed_probe(monkeypatch, rigid=0.144, upright=0.15, spectral=0.157)
    assert ProbePolicy(["rigid", "upright"]).choose(facts, shapes) == "rigid"
    assert ProbePolicy(["rigid", "spectral"]).choose(facts, shapes) == "spectral"
    assert ProbePolicy(["rigid", "upright", "spectral"]).choose(facts, shapes) == "spectral"


def test_the_refinement_a_run_would_give_weighs_the_probe(monkeypatch):
    """A matcher whose network the run would refine counts ``refine_gain`` more: the probe
    scores pairwise maps.  The SHREC'07 airplanes' probe on this machine (rigid 0.1631,
    upright 0.1956: x1.20, above the 15 % margin) chose the unrefined upright matcher,
    and the run fell from .845 (rigid, refined) to .652 within 0.10."""
    facts, shapes = _fixed_probe(monkeypatch, rigid=0.1631, upright=0.1956, spectral=0.17)
    pol = ProbePolicy(["rigid", "upright"])
    assert pol.choose(facts, shapes) == "upright"  # nobody refined: the plain margin
    assert pol.choose(facts, shapes, refined=lambda n: n == "rigid") == "rigid"
    assert pol.last["refined"] == ["rigid"]
    # both refined, or neither: the comparison is the plain one
    assert pol.choose(facts, shapes, refined=lambda n: True) == "upright"
    assert ProbePolicy(["rigid", "upright"], refine_gain=0.0).choose(
        facts, shapes, refined=lambda n: n == "rigid") == "upright"
    # a refined dearer matcher (spectral) still needs only the higher lifted score
    both = ProbePolicy(["rigid", "spectral"])
    assert both.choose(facts, shapes, refined=lambda n: True) == "spectral"
    assert both.choose(facts, shapes, refined=lambda n: n == "rigid") == "rigid"


def test_the_probe_task_knows_which_matchers_the_run_refines(monkeypatch):
    """probe_task asks fmapflow.config.refinement_defaults: rigid is refined in a single
    level of manifold meshes, not at two levels nor on soups; upright never."""
    import fmapflow.maps.probe as probe
    from fmapflow.workflow import level1

    seen = {}

    def choose(facts, shapes, *, refined=None):
        seen.update({n: refined(n) for n in ("rigid", "upright", "spectral")})
        return "rigid"

    monkeypatch.setattr(probe.AUTO, "choose", choose)
    run = getattr(level1.probe_task, "__wrapped__", level1.probe_task)
    for levels, manifold, want in [(1, [True] * 4, {"rigid": True, "upright": False}),
                                   (2, [True] * 4, {"rigid": False, "upright": False}),
                                   (1, [True, False, True, True],
                                    {"rigid": False, "upright": False})]:
        seen.clear()
        cfg = asdict(Config(levels=levels))
        assert run([], manifold, cfg)["matcher"] == "rigid"
        assert {k: seen[k] for k in want} == want
