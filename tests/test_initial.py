"""Automatic initial correspondences (fmapflow.maps.initial): both matchers, the network chain.

* a mesh and a re-tessellated, vertex-permuted, rotated, translated and scaled copy: the
  automatic correspondences are nearly all right (rigid: a generated chair; spectral: an
  asymmetric organic "creature" and, when the shared data exist, a SHREC'07 shape);
* two different generated chairs: most samples land on the right part;
* bad input raises InputError;
* the full chain on generated chairs: match_samples -> functional_pair_correspondences ->
  recover_maps -> extract_latent is better than the initial maps against the ground truth.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from fmapflow.errors import InputError
from fmapflow.evaluation.datasets import data_root
from fmapflow.geometry import compute_basis, load_shape, sample_vertices, shape_from_arrays
from fmapflow.maps.correspondence import least_squares_map
from fmapflow.maps.initial import (
    MatchData,
    functional_pair_correspondences,
    match_samples,
    prepare_matching,
)
from fmapflow.maps.pointmap import fmap_to_pointmap
from fmapflow.maps.probe import choose_matcher
from fmapflow.network import MapNetwork, PairCorrespondences, extract_latent, recover_maps
from fmapflow.synth.chairs import LABEL, generate_shape, true_correspondence

# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def _moved_copy(vertices, faces, *, seed, subdivide=True):
    """Subdivided (optionally), vertex-permuted copy under a random similarity transform.

    Returns the copy's vertices and faces, and the copy index of every original vertex
    (subdivision keeps the original vertices first).
    """
    if subdivide:
        v, f = trimesh.remesh.subdivide(vertices, faces)
    else:
        v, f = np.array(vertices), np.array(faces)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(v))  # copy vertex u is subdivided vertex perm[u]
    new_index = np.argsort(perm)
    R = Rotation.random(random_state=seed).as_matrix()
    scale = 0.5 + 2.0 * rng.random()
    v = scale * v[perm] @ R.T + rng.normal(size=3) * 3.0
    return v, new_index[f], new_index[: len(vertices)]


def _creature():
    """An asymmetric organic shape: a bumpy ellipsoid (head, tail, uneven legs, an ear)."""
    bumps = [((1.0, 0.0, 0.3), 0.9), ((-1.0, 0.0, 0.1), 0.5), ((0.5, 0.6, -0.6), 0.8),
             ((0.5, -0.6, -0.6), 0.45), ((-0.5, 0.6, -0.6), 0.7), ((-0.5, -0.6, -0.6), 0.5),
             ((0.0, 0.0, 1.0), 0.25), ((0.7, 0.45, 0.55), 0.35)]
    m = trimesh.creation.icosphere(subdivisions=4)
    u = np.asarray(m.vertices, dtype=float)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = np.ones(len(u))
    for d, h in bumps:
        d = np.asarray(d) / np.linalg.norm(d)
        r += h * np.exp(-((1.0 - u @ d) / 0.04) ** 2 * 0.5)
    return u * r[:, None] * np.array([1.6, 1.0, 0.8]), np.asarray(m.faces)


def _unit_errors(shape, pred, true):
    """Euclidean error on the target / sqrt(target area)."""
    return np.linalg.norm(shape.vertices[pred] - shape.vertices[true], axis=1) / np.sqrt(shape.area)


def _pair_check(a, b, truth, matcher, **options):
    """Match a -> b and b -> a with both matchers' data; errors of the kept samples."""
    sa, sb = sample_vertices(a, 60), sample_vertices(b, 60)
    data = [prepare_matching(a, sa, matcher=matcher), prepare_matching(b, sb, matcher=matcher)]
    M = match_samples(data, np.array([[0, 1]]), **options)
    assert M.shape == (1, 60) and M.dtype == np.int64
    ok = M[0] >= 0
    return _unit_errors(b, M[0][ok], truth[sa[ok]]), ok, data


# ------------------------------------------------------------------------------------------
# 1. the same shape, moved and re-tessellated
# ------------------------------------------------------------------------------------------


def test_moved_chair_rigid():
    g = generate_shape("chairs", 4, seed=0)
    v2, f2, image = _moved_copy(g.vertices, g.faces, seed=3)
    a = shape_from_arrays(g.vertices, g.faces, shape_id="a")
    b = shape_from_arrays(v2, f2, shape_id="b")
    assert choose_matcher([a, b]) == "rigid"  # a chair is an assembly of closed parts
    e, ok, data = _pair_check(a, b, image, "rigid")
    assert ok.all()  # rigid default: no round-trip filter
    assert np.mean(e < 0.02) > 0.95, np.sort(e)[-5:]
    # the data are picklable and give the same result after a round trip through pickle
    data2 = pickle.loads(pickle.dumps(data))
    np.testing.assert_array_equal(match_samples(data, [[0, 1]]), match_samples(data2, [[0, 1]]))


def test_moved_creature_spectral():
    V, F = _creature()
    v2, f2, image = _moved_copy(V, F, seed=5)
    a = shape_from_arrays(V, F, shape_id="a")
    b = shape_from_arrays(v2, f2, shape_id="b")
    assert choose_matcher([a, b]) == "spectral"
    e, ok, data = _pair_check(a, b, image, "spectral")
    # the round trip (computed for the missing reverse pair) keeps nearly everything here
    assert ok.mean() > 0.9
    assert np.mean(e < 0.05) > 0.9, np.sort(e)[-5:]
    assert isinstance(pickle.loads(pickle.dumps(data[0])), MatchData)


@pytest.mark.skipif(data_root() is None or not (data_root() / "shrec07").is_dir(),
                    reason="shared SHREC'07 data (../shared/data/shrec07) not present")
def test_moved_shrec07_shape_spectral():
    mesh = load_shape(data_root() / "shrec07" / "fourleg" / "381" / "mesh.off")
    # permuted and moved only (a subdivided copy of a 10k-vertex mesh takes too long here)
    v2, f2, image = _moved_copy(mesh.vertices, mesh.faces, seed=2, subdivide=False)
    b = shape_from_arrays(v2, f2, shape_id="b")
    e, ok, _ = _pair_check(mesh, b, image, "spectral", round_trip=None)
    assert ok.all()
    assert np.mean(e < 0.05) > 0.8, np.sort(e)[-5:]


# ------------------------------------------------------------------------------------------
# 2. different chairs
# ------------------------------------------------------------------------------------------


def test_different_chairs_same_parts():
    gens = [generate_shape("chairs", i, seed=1) for i in range(4)]
    shapes = [shape_from_arrays(g.vertices, g.faces, shape_id=g.id) for g in gens]
    samples = [sample_vertices(s, 60) for s in shapes]
    data = [prepare_matching(s, x, matcher="rigid") for s, x in zip(shapes, samples, strict=True)]
    pairs = np.array([(i, j) for i in range(4) for j in range(4) if i != j])
    M = match_samples(data, pairs)
    right = total = 0
    for p, (i, j) in enumerate(pairs):
        truth = true_correspondence(gens[i], gens[j], vertices=samples[i])
        has = (truth >= 0) & (M[p] >= 0)
        part = gens[i].vertex_part[samples[i]]
        right += int(np.sum(gens[j].vertex_part[M[p][has]] == part[has]))
        total += int(has.sum())
    assert (M >= 0).all()  # rigid default: nothing dropped
    assert right / total > 0.8, right / total
    # seats are the largest part: they must essentially always be found
    seat = [gens[i].vertex_part[samples[i]] == LABEL["seat"] for i, _ in pairs]
    hit = [gens[j].vertex_part[M[p]][s] == LABEL["seat"] for p, ((_, j), s) in
           enumerate(zip(pairs, seat, strict=True))]
    assert np.mean(np.concatenate(hit)) > 0.9


# ------------------------------------------------------------------------------------------
# 3. bad input
# ------------------------------------------------------------------------------------------


def test_bad_input():
    g = generate_shape("chairs", 0, seed=0)
    s = shape_from_arrays(g.vertices, g.faces, shape_id="c")
    V, F = _creature()
    o = shape_from_arrays(V, F, shape_id="o")
    smp = sample_vertices(s, 20)
    d = prepare_matching(s, smp, matcher="rigid")
    with pytest.raises(InputError, match="unknown matcher"):
        prepare_matching(s, smp, matcher="icp")
    with pytest.raises(InputError, match="non-empty"):
        prepare_matching(s, np.array([], dtype=int), matcher="rigid")
    with pytest.raises(InputError, match="sample vertex ids"):
        prepare_matching(s, np.array([0, s.n_vertices]), matcher="rigid")
    with pytest.raises(InputError, match="no shapes"):
        choose_matcher([])
    do = prepare_matching(o, sample_vertices(o, 20), matcher="spectral")
    with pytest.raises(InputError, match="different matchers"):
        match_samples([d, do], [[0, 1]])
    with pytest.raises(InputError, match="out of range"):
        match_samples([d, d], [[0, 2]])
    with pytest.raises(InputError, match="itself"):
        match_samples([d, d], [[1, 1]])
    with pytest.raises(InputError, match=r"\(P, 2\)"):
        match_samples([d, d], [0, 1])
    with pytest.raises(InputError, match="n_candidates"):
        match_samples([d, d], [[0, 1]], n_candidates=0)
    b = compute_basis(s, k=10)
    with pytest.raises(InputError, match="bases for"):
        functional_pair_correspondences([b], [d, d], [[0, 1]], np.zeros((1, 20), dtype=int))
    with pytest.raises(InputError, match="matches must have shape"):
        functional_pair_correspondences([b, b], [d, d], [[0, 1]], np.zeros((1, 7), dtype=int))


# ------------------------------------------------------------------------------------------
# 4. the full chain on generated chairs
# ------------------------------------------------------------------------------------------


def test_chain_network_beats_initial_maps():
    N = 8
    gens = [generate_shape("chairs", i, seed=3) for i in range(N)]
    shapes = [shape_from_arrays(g.vertices, g.faces, shape_id=g.id) for g in gens]
    matcher = choose_matcher(shapes)
    assert matcher == "rigid"
    bases = [compute_basis(s, k=30) for s in shapes]
    samples = [sample_vertices(s, 60) for s in shapes]
    data = [prepare_matching(s, x, matcher=matcher) for s, x in zip(shapes, samples, strict=True)]
    pairs = np.array([(i, j) for i in range(N) for j in range(N) if i != j])
    M = match_samples(data, pairs)
    C, D = functional_pair_correspondences(bases, data, pairs, M)
    assert C.shape == D.shape == (len(pairs), 30, 60)
    corr = PairCorrespondences.from_arrays(pairs, C, D, basis_sizes=[b.K for b in bases])
    rec = recover_maps(corr)
    lat = extract_latent(rec.X, corr.basis_sizes)
    net = MapNetwork(Y=lat.Y, Y_pinv=lat.Y_pinv, basis_sizes=corr.basis_sizes)
    rng = np.random.default_rng(0)
    init, final = [], []
    for p, (i, j) in enumerate(pairs):
        verts = rng.choice(shapes[i].n_vertices, 200, replace=False)
        truth = true_correspondence(gens[i], gens[j], vertices=verts)
        has = truth >= 0
        ev_i = bases[i].evecs[: shapes[i].n_vertices][verts[has]]
        ev_j = bases[j].evecs[: shapes[j].n_vertices]
        for X, acc in ((least_squares_map(corr.C[p], corr.D[p]), init), (net.map(i, j), final)):
            pred = fmap_to_pointmap(X, ev_i, ev_j, method="nn")
            acc.append(_unit_errors(shapes[j], pred, truth[has]))
    init, final = np.concatenate(init), np.concatenate(final)
    # the network is more accurate than the pairwise maps it was built from (measured on
    # this collection: 0.87 against 0.82 of the points within 0.1)
    assert np.mean(final < 0.1) > np.mean(init < 0.1) + 0.03, (np.mean(final < 0.1),
                                                               np.mean(init < 0.1))
    assert np.median(final) < np.median(init)
