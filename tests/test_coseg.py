"""Co-segmentation (paper section 5.1): merging score (14), the spatial refinement, MRF
(15)-(17), generated chairs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fmapflow.apps.coseg import (
    alpha_expansion,
    brute_force_potts,
    consistent_parts,
    cosegment,
    cosine_silhouette,
    face_adjacency,
    group_presence,
    have_pymaxflow,
    latent_face_embedding,
    merge_exclusive_parts,
    merge_instances,
    merge_latent_functions,
    merging_score,
    potts_energy,
    prototype_unaries,
    shape_subspaces,
    spectral_signature,
    spherical_kmeans,
    unary_potentials,
)
from fmapflow.apps.mrf import _expansion_move, _mincut_pymaxflow, _mincut_scipy

BACKENDS = ["scipy"] + (["pymaxflow"] if have_pymaxflow() else [])
MINCUT = {"scipy": _mincut_scipy, "pymaxflow": _mincut_pymaxflow}

# --------------------------------------------------------------------------------------------
# (14) merging
# --------------------------------------------------------------------------------------------


def _planted(rng, N=20, noise=0):
    """Parts with planted presence patterns, 2-4 latent functions each, shuffled indices."""
    pres = {
        "common": np.ones(N, bool),
        "arm": rng.random(N) < 0.5,
        "leg": rng.random(N) < 0.6,
        "base": rng.random(N) < 0.3,
    }
    for k in ("arm", "leg", "base"):  # make sure patterns differ and are non-empty
        pres[k][rng.choice(N, 2, replace=False)] = [True, False]
    sizes = {"common": 4, "arm": 3, "leg": 2, "base": 3}
    cols, names = [], []
    for k, m in sizes.items():
        for _ in range(m):
            cols.append(pres[k].copy())
            names.append(k)
    S = np.stack(cols, axis=1)
    perm = rng.permutation(S.shape[1])
    S, names = S[:, perm], [names[p] for p in perm]
    for _ in range(noise):  # drop single entries (a latent function missed on one shape)
        s, l = rng.integers(N), rng.integers(S.shape[1])
        S[s, l] = False
    truth = sorted(
        (sorted(i for i, n in enumerate(names) if n == k) for k in sizes), key=lambda g: g[0]
    )
    return S, truth, pres


def test_merging_score_values():
    S = np.array([[1, 1, 1], [1, 1, 0], [1, 1, 0], [0, 0, 1]], bool)
    assert merging_score(S, [0], [1]) == 1.0  # always together
    assert merging_score(S, [0], [2]) == pytest.approx(1 / 3)
    assert merging_score(S, [0, 1], [2]) == pytest.approx(1 / 3)
    np.testing.assert_array_equal(group_presence(S, [[0, 1], [2]]),
                                  [[1, 1], [1, 0], [1, 0], [0, 1]])


@pytest.mark.parametrize("seed", range(5))
def test_merging_recovers_planted_parts(seed):
    rng = np.random.default_rng(seed)
    S, truth, pres = _planted(rng)
    groups = merge_latent_functions(S)
    assert groups == truth
    P = group_presence(S, groups)
    assert sorted(map(tuple, P.T)) == sorted(tuple(p) for p in pres.values())


@pytest.mark.parametrize("seed", range(5))
def test_merging_tolerates_a_missed_entry(seed):
    # one latent function missed on one of 20 shapes: its score with its part is >= 19/20
    rng = np.random.default_rng(100 + seed)
    S, truth, _ = _planted(rng, N=40, noise=1)
    assert merge_latent_functions(S) == truth


def test_merging_drops_absent_and_stops_at_threshold():
    S = np.array([[1, 0, 1], [1, 0, 0], [1, 0, 0], [1, 0, 0]], bool)
    assert merge_latent_functions(S) == [[0], [2]]  # score 1/4 < 0.9; column 1 is nowhere
    assert merge_latent_functions(S, threshold=0.2) == [[0, 2]]


# --------------------------------------------------------------------------------------------
# (16) subspaces and unaries
# --------------------------------------------------------------------------------------------


def test_subspaces_span_pinv_columns():
    rng = np.random.default_rng(0)
    K, L = 12, 6
    Yi = rng.normal(size=(L, K))
    Yp = np.linalg.pinv(Yi)  # (K, L)
    subs = shape_subspaces(Yp, [[0, 1], [2, 3, 4], [5]])
    assert [q.shape[1] for q in subs] == [2, 3, 1]
    # the latent functions of a group, carried to F_i by Y_i^+, lie in its subspace
    U = unary_potentials(Yp.T, subs)  # rows = functions Y_i^+ e_l
    for l, g in enumerate([0, 0, 1, 1, 1, 2]):
        assert U[l, g] < 1e-10
        assert np.all(U[l, np.arange(3) != g] > 1e-3)
    assert np.all((U >= 0) & (U <= 1 + 1e-12))


# --------------------------------------------------------------------------------------------
# (17) adjacency
# --------------------------------------------------------------------------------------------


def _cube():
    V = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    F = []
    for axis in range(3):
        for side in (0.0, 1.0):
            q = [i for i in range(8) if V[i, axis] == side]
            a, b, c, d = q  # square corners in binary order: a-b-d-c around
            F += [[a, b, d], [a, d, c]]
    return V, np.array(F)


def test_face_adjacency_dihedral_and_knn():
    V, F = _cube()
    e, w = face_adjacency(V, F)
    assert len(e) == 18  # 6 diagonals (coplanar) + 12 cube edges
    flat = -np.log(np.deg2rad(5.0) / np.pi)
    assert np.sum(np.isclose(w, flat)) == 6
    assert np.sum(np.isclose(w, np.log(2.0))) == 12  # 90 degrees: -log(1/2)
    # a soup: every triangle with its own vertices, shifted apart -> no shared edges
    rng = np.random.default_rng(0)
    Vs = np.concatenate([V[f] + rng.normal(scale=1e-3, size=(3, 3)) for f in F])
    Fs = np.arange(len(Vs)).reshape(-1, 3)
    e2, w2 = face_adjacency(Vs, Fs, knn=3, knn_weight=0.7)
    assert len(e2) >= len(Fs) * 3 // 2 and np.all(w2 == 0.7)
    assert np.all(e2[:, 0] < e2[:, 1])


# --------------------------------------------------------------------------------------------
# (15) solver vs brute force
# --------------------------------------------------------------------------------------------


def _random_mrf(rng, n, L=3):
    U = rng.random((n, L))
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    e = pairs[rng.random(len(pairs)) < 0.45]
    w = rng.random(len(e)) * rng.choice([0.2, 0.6, 1.5])
    return U, e, w


@pytest.mark.parametrize("backend", BACKENDS)
def test_expansion_moves_are_exact(backend):
    """Every single move is the brute-force best of all 2^n expansion moves."""
    rng = np.random.default_rng(1)
    for _ in range(40):
        n = int(rng.integers(2, 9))
        U, e, w = _random_mrf(rng, n)
        z = rng.integers(0, 3, n)
        for alpha in range(3):
            got = _expansion_move(U, e, w, z, alpha, MINCUT[backend])
            best = min(
                potts_energy(U, e, w, np.where(np.array(m, bool), alpha, z))
                for m in itertools.product([0, 1], repeat=n)
            )
            assert potts_energy(U, e, w, got) == pytest.approx(best, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_alpha_expansion_vs_brute_force(backend):
    """Final labelling: no expansion move improves it (checked by enumeration), energy
    <= 2 x the global minimum (the Potts bound for unaries >= 0), and in practice it is the
    global minimum on nearly every tiny graph (measured: 60/60 here)."""
    rng = np.random.default_rng(2)
    exact = 0
    trials = 60
    for _ in range(trials):
        n = int(rng.integers(2, 9))
        U, e, w = _random_mrf(rng, n)
        z = alpha_expansion(U, e, w, backend=backend)
        E = potts_energy(U, e, w, z)
        _, Eopt = brute_force_potts(U, e, w)
        assert Eopt - 1e-9 <= E <= 2 * Eopt + 1e-9
        for alpha in range(3):
            for m in itertools.product([0, 1], repeat=n):
                cand = np.where(np.array(m, bool), alpha, z)
                assert potts_energy(U, e, w, cand) >= E - 1e-9
        exact += E <= Eopt + 1e-9
    assert exact >= 0.9 * trials, exact


def test_backends_agree_on_a_larger_graph():
    if len(BACKENDS) < 2:
        pytest.skip("PyMaxflow not installed")
    rng = np.random.default_rng(3)
    n = 300
    U = rng.random((n, 4))
    e = np.unique(np.sort(rng.integers(0, n, (900, 2)), axis=1), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    w = rng.random(len(e)) * 0.5
    E = [potts_energy(U, e, w, alpha_expansion(U, e, w, backend=b)) for b in BACKENDS]
    assert E[0] == pytest.approx(E[1], rel=1e-6)
    assert E[0] < potts_energy(U, e, w, U.argmin(1))


def test_pymaxflow_and_scipy_fallback_agree_on_a_chair_face_graph(monkeypatch):
    """PyMaxflow (a dependency) and the scipy fallback that "auto" takes when it cannot be
    imported: the same labels and energy on the face graph of a generated chair (5112
    faces, noisy part unaries; measured: both recover every face's part)."""
    import sys

    import maxflow  # noqa: F401 - a regular dependency: fail loudly when missing

    import fmapflow.apps.mrf as mrf
    from fmapflow.synth.chairs import generate_shape

    g = generate_shape("chairs", 0, seed=0)
    e, w = face_adjacency(g.vertices, g.faces)
    lab = np.unique(g.face_labels, return_inverse=True)[1]
    L = int(lab.max()) + 1
    rng = np.random.default_rng(0)
    U = (np.arange(L)[None, :] != lab[:, None]) + 1.5 * rng.random((len(lab), L))
    assert have_pymaxflow()
    z_pm = alpha_expansion(U, e, w)  # "auto": PyMaxflow
    np.testing.assert_array_equal(z_pm, alpha_expansion(U, e, w, backend="pymaxflow"))

    calls = []

    def scipy_spy(*args):
        calls.append(1)
        return _mincut_scipy(*args)

    monkeypatch.setitem(sys.modules, "maxflow", None)  # import maxflow now fails
    monkeypatch.setattr(mrf, "_mincut_scipy", scipy_spy)
    assert not have_pymaxflow()
    z_sp = alpha_expansion(U, e, w)  # "auto": the scipy fallback
    assert calls
    np.testing.assert_array_equal(z_sp, z_pm)
    E = potts_energy(U, e, w, z_pm)
    assert potts_energy(U, e, w, z_sp) == pytest.approx(E, rel=1e-12)
    assert E < potts_energy(U, e, w, U.argmin(1))
    assert np.mean(z_pm != U.argmin(1)) > 0.1 and np.mean(z_pm == lab) > 0.99


# --------------------------------------------------------------------------------------------
# the chain on generated chairs
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def oracle_chairs():
    """6 generated chairs (seat+back on all; legs on 3, arms on 4, rails on 3, runners on 2,
    a swivel base on 1) and the network of their ground-truth point correspondences."""
    from fmapflow.geometry import compute_basis, sample_vertices, shape_from_arrays
    from fmapflow.maps.functional import point_correspondences
    from fmapflow.network import PairCorrespondences, solve_network
    from fmapflow.synth.chairs import generate_shape, true_correspondence

    gens = [generate_shape("chairs", i, seed=0) for i in range(6)]
    shapes = [shape_from_arrays(g.vertices, g.faces, shape_id=g.id) for g in gens]
    bases = [compute_basis(s, k=30) for s in shapes]
    samples = [sample_vertices(s, 100) for s in shapes]
    N = len(gens)
    pairs = np.array([(i, j) for i in range(N) for j in range(N) if i != j])
    C, D = [], []
    for i, j in pairs:  # oracle network: ground-truth point correspondences
        c, d = point_correspondences(
            bases[i], bases[j], samples[i],
            true_correspondence(gens[i], gens[j], vertices=samples[i]),
        )
        C.append(c)
        D.append(d)
    corr = PairCorrespondences.from_arrays(pairs, C, D, basis_sizes=[b.K for b in bases])
    net, _ = solve_network(corr)
    adj = [face_adjacency(g.vertices, g.faces, return_lengths=True) for g in gens]
    return gens, shapes, bases, net, adj


def _part_recall(labels, truth, areas):
    """Per true label: area fraction recalled under the global one-to-one matching."""
    from fmapflow.evaluation.metrics import coseg_label_matching

    match, W, pv, tv = coseg_label_matching(labels, truth, areas)
    r = np.array([int(np.flatnonzero(pv == a)[0]) for a in match], dtype=int)
    c = np.array([int(np.flatnonzero(tv == b)[0]) for b in match.values()], dtype=int)
    recall = np.zeros(len(tv))
    recall[c] = W[r, c] / W.sum(axis=0)[c]
    return dict(zip(tv.tolist(), recall, strict=True))


def test_cosegment_generated_chairs_paper_subspaces(oracle_chairs):
    """The paper's 5.1 as written (method="subspaces"): (14) merges always-co-present parts."""
    from fmapflow.evaluation.metrics import coseg_accuracy
    from fmapflow.geometry.basis import face_integrals

    gens, shapes, bases, net, adj = oracle_chairs
    N = len(gens)
    res = cosegment(net, [face_integrals(b) for b in bases],
                    [a[0] for a in adj], [a[1] for a in adj], method="subspaces")
    assert len(res.labels) == N
    for s in range(N):
        assert res.labels[s].shape == (gens[s].n_faces,)
        assert set(np.unique(res.labels[s])) <= set(np.flatnonzero(res.presence[s]))
    assert 3 <= len(res.groups) <= 12
    assert res.parts == [[g] for g in range(len(res.groups))]
    assert res.groups == merge_latent_functions(net.support(tol=0.1))

    areas = [s.face_areas for s in shapes]
    truth = [g.face_labels for g in gens]
    # parts present on exactly the same shapes cannot be told apart by (14) (the paper: a
    # homogeneous collection gives one segment); merge those ground-truth labels
    pattern = {}
    for lab in np.unique(np.concatenate(truth)):
        pattern.setdefault(tuple(lab in g.parts for g in gens), []).append(int(lab))
    merge = {lab: min(v) for v in pattern.values() for lab in v}
    ident = [np.vectorize(merge.get)(t) for t in truth]
    assert len(pattern) == 6  # seat+back, leg, arm, base, runner, rail
    acc_ident = coseg_accuracy(res.labels, ident, areas)
    acc_raw = coseg_accuracy(res.labels, truth, areas)
    base = coseg_accuracy([np.zeros(len(t), int) for t in ident], ident, areas)
    recall = _part_recall(res.labels, ident, areas)
    # measured: identifiable accuracy 0.78 (one-segment baseline 0.71), raw 0.48 against
    # the 7 true labels; seat and back in one segment
    assert acc_ident >= 0.74 and acc_ident >= base + 0.04, (acc_ident, base, res.groups)
    assert acc_raw >= 0.42, acc_raw
    assert np.mean(list(recall.values())) >= 0.25, recall


def test_cosegment_generated_chairs_refined(oracle_chairs):
    """method="refined": seat and back (always co-present) get separate, consistent labels."""
    from fmapflow.evaluation.metrics import coseg_accuracy
    from fmapflow.geometry.basis import face_integrals

    gens, shapes, bases, net, adj = oracle_chairs
    N = len(gens)
    areas = [s.face_areas for s in shapes]
    res = cosegment(net, [face_integrals(b) for b in bases],
                    [a[0] for a in adj], [a[1] for a in adj],
                    evals=[b.evals for b in bases], face_areas=areas,
                    edge_lengths=[a[2] for a in adj])
    truth = [g.face_labels for g in gens]
    P = res.n_parts
    assert 2 <= P <= 8 and res.prototypes is not None
    assert sorted(x for g in res.parts for x in g) == list(range(len(res.prototypes)))
    for s in range(N):
        assert res.labels[s].shape == (gens[s].n_faces,)
        assert set(np.unique(res.labels[s])) == set(np.flatnonzero(res.presence[s]))
        assert res.labels[s].min() >= 0 and res.labels[s].max() < P
    acc = coseg_accuracy(res.labels, truth, areas)
    acc_paper = coseg_accuracy(
        cosegment(net, [face_integrals(b) for b in bases], [a[0] for a in adj],
                  [a[1] for a in adj], method="subspaces", face_areas=areas,
                  edge_lengths=[a[2] for a in adj]).labels, truth, areas)
    recall = _part_recall(res.labels, truth, areas)
    # measured: 8 prototypes, none merged; accuracy 0.655 against the 7 true labels (the
    # paper's subspaces on the same MRF: 0.48); recall seat 0.59, back 0.93, leg 0.50
    # (the paper's subspaces: seat and back in one segment, back recall 0)
    assert acc >= 0.6 and acc >= acc_paper + 0.1, (acc, acc_paper, res.parts)
    assert recall[0] >= 0.5 and recall[1] >= 0.8, recall  # seat, back
    assert recall[2] >= 0.4, recall  # legs


def test_cosegment_rejects_unknown_options(oracle_chairs):
    from fmapflow.geometry.basis import face_integrals

    gens, shapes, bases, net, adj = oracle_chairs
    args = (net, [face_integrals(b) for b in bases], [a[0] for a in adj], [a[1] for a in adj])
    with pytest.raises(ValueError, match="merge_on"):
        cosegment(*args, merge_on="labels")
    with pytest.raises(ValueError, match="method"):
        cosegment(*args, method="kmeans")


def test_cosegment_labels_consistent_under_shape_order(oracle_chairs):
    """One set of prototypes serves every shape: permuting the shapes permutes the labels
    of each shape only through a single global relabelling (here: none)."""
    from fmapflow.geometry.basis import face_integrals

    gens, shapes, bases, net, adj = oracle_chairs
    areas = [s.face_areas for s in shapes]
    kw = dict(evals=[b.evals for b in bases], face_areas=areas,
              edge_lengths=[a[2] for a in adj])
    full = cosegment(net, [face_integrals(b) for b in bases], [a[0] for a in adj],
                     [a[1] for a in adj], **kw)
    part = cosegment(net, [face_integrals(b) for b in bases], [a[0] for a in adj],
                     [a[1] for a in adj], mrf_shapes=[1, 3], **kw)
    for s in range(len(gens)):
        if s in (1, 3):
            np.testing.assert_array_equal(part.labels[s], full.labels[s])
        else:
            assert np.all(part.labels[s] == -1)


# --------------------------------------------------------------------------------------------
# the refinement's building blocks
# --------------------------------------------------------------------------------------------


def _blobs(rng, centres, n, spread):
    X = np.concatenate([c + spread * rng.normal(size=(n, len(c))) for c in centres])
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return X, np.repeat(np.arange(len(centres)), n)


def test_spherical_kmeans_and_silhouette_find_planted_clusters():
    rng = np.random.default_rng(0)
    centres = np.eye(6)[:4] * 3 + 0.3
    X, truth = _blobs(rng, centres, 150, 0.4)
    C, lab, obj = spherical_kmeans(X, 4, seed=1)
    # same partition up to relabelling
    M = np.zeros((4, 4), int)
    np.add.at(M, (lab, truth), 1)
    assert (M.max(axis=1) == 150).all() and 0 < obj <= 1
    sil = {k: cosine_silhouette(X, spherical_kmeans(X, k, seed=1)[1]) for k in (2, 3, 4, 5, 6)}
    assert max(sil, key=sil.get) == 4, sil
    # consistent_parts reads the same number off "shapes" made of the blobs
    shapes = [np.concatenate([X[truth == 0][:40 + s], X[truth == 1][:30], X[truth == 2][:50],
                              X[truth == 3][:20 + s]]) for s in range(5)]
    Cp, info = consistent_parts(shapes, None, max_parts=7, samples_per_shape=200)
    assert len(Cp) == 4, info["silhouette"]
    # one structureless blob (isotropic in 20 dimensions): a single part
    one = [_blobs(rng, [np.ones(20)], 200, 0.05)[0] for _ in range(3)]
    C1, info1 = consistent_parts(one, None, max_parts=5)
    assert len(C1) == 1, info1["silhouette"]


def test_latent_face_embedding_is_consistent_across_a_planted_network():
    """Faces of corresponding parts on two shapes get the same latent coordinates."""
    rng = np.random.default_rng(0)
    K = 10
    Y1 = np.linalg.qr(rng.normal(size=(K, K)))[0]
    R = np.linalg.qr(rng.normal(size=(K, K)))[0]  # shape 2's basis = shape 1's, rotated
    Y2 = Y1 @ R.T
    f1 = rng.normal(size=(30, K))
    f2 = f1 @ R.T  # the same faces, expressed in shape 2's basis
    lam = np.linspace(0, 5, K)
    E1 = latent_face_embedding(Y1, f1)
    E2 = latent_face_embedding(Y2, f2)
    np.testing.assert_allclose(E1, E2, atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(E1, axis=1), 1.0)
    # heat smoothing damps the high frequencies (relative to the largest eigenvalue)
    Eh = latent_face_embedding(np.eye(K), np.ones((1, K)), evals=lam, heat=8.0)
    assert np.all(np.diff(np.abs(Eh[0])) < 0)
    U = prototype_unaries(E1, E1[:3])
    assert U.shape == (30, 3) and np.allclose(np.diag(U[:3]), 0) and U.min() >= -1e-12


def test_merge_instances_merges_alike_clusters_only():
    """Two clusters with the same signature distribution (instances) merge; a third with a
    shifted one does not; max_effect=0 merges nothing."""
    rng = np.random.default_rng(0)
    assign, sig, areas = [], [], []
    for _ in range(4):
        z = np.repeat([0, 1, 2], 200)
        H = rng.normal(size=(600, 4)) * 0.5
        H[z == 2] += 1.5  # a different part: large effect
        assign.append(z)
        sig.append(H)
        areas.append(rng.random(600) + 0.5)
    parts, effect, ratio = merge_instances(assign, sig, areas, 3)
    assert parts == [[0, 1], [2]], effect
    assert effect[0, 1] < 0.3 < effect[0, 2]
    assert ratio[0, 1] < 0.25
    assert merge_instances(assign, sig, areas, 3, max_effect=0.0)[0] == [[0], [1], [2]]
    # alike but not congruent (cluster 1 covers a third of cluster 0's area): kept apart
    areas2 = [np.where(z == 1, a / 3.0, a) for z, a in zip(assign, areas, strict=True)]
    parts2, _, ratio2 = merge_instances(assign, sig, areas2, 3)
    assert parts2 == [[0], [1], [2]] and ratio2[0, 1] > 1.0
    # unassigned faces (-1) count nowhere: the statistics of the assigned ones are kept
    assign3 = [np.where(np.arange(600) % 7 == 0, -1, z) for z in assign]
    parts3, effect3, _ = merge_instances(assign3, sig, areas, 3)
    assert parts3 == [[0, 1], [2]] and np.isfinite(effect3).all()
    assert abs(effect3[0, 2] - effect[0, 2]) < 0.3 * effect[0, 2]


def test_spectral_signature_is_scale_and_sign_invariant():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(20, 8))
    lam = np.linspace(0, 3, 8)
    H = spectral_signature(c, lam)
    np.testing.assert_allclose(spectral_signature(-3.0 * c, 7.0 * lam), H)
    assert H.shape == (20, 4) and np.all(H <= 1e-12)
    assert np.all(np.diff(H, axis=1) <= 1e-12)  # longer diffusion keeps less energy


def test_face_adjacency_lengths_and_convex_factor():
    V, F = _cube()
    # orient every triangle outwards (the convexity test needs consistent orientation)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    inward = np.sum(n * (V[F].mean(axis=1) - 0.5), axis=1) < 0
    F = np.where(inward[:, None], F[:, ::-1], F)
    e, w, ln = face_adjacency(V, F, return_lengths=True)
    diag = np.isclose(w, -np.log(np.deg2rad(5.0) / np.pi))
    np.testing.assert_allclose(ln[diag], np.sqrt(2.0))  # the squares' diagonals
    np.testing.assert_allclose(ln[~diag], 1.0)  # the cube's edges
    # every cube edge is convex: eta scales the angle down, the weight up
    e2, w2 = face_adjacency(V, F, convex_factor=0.2)
    np.testing.assert_array_equal(e2, e)
    np.testing.assert_allclose(w2[~diag], -np.log(0.2 * 0.5))


# --- variants of one part on different shapes (merge_exclusive) ----------------------------


def _chain_shape(parts: list[int], sizes: list[int]):
    """Faces in a path, blocks of faces labelled ``parts`` in order (each touches the
    next): labels (F,), adjacency (F-1, 2)."""
    lab = np.concatenate([np.full(n, p) for p, n in zip(parts, sizes, strict=True)])
    e = np.stack([np.arange(len(lab) - 1), np.arange(1, len(lab))], axis=1)
    return lab.astype(np.int64), e


def test_merge_exclusive_parts_joins_variants_only():
    # back(1) - seat(0) - support, where the support is legs (2) on shapes 0-3 and a
    # swivel base (3) on shapes 4-7: two variants of one part.  A headrest (4) on the
    # back of shapes 0-5 and a foot ring (5) below the base of shapes 6-7 never meet on a
    # shape either, but they touch different parts: not merged.
    shapes = []
    for s in range(8):
        support = 2 if s < 4 else 3
        order = ([4] if s < 6 else []) + [1, 0, support] + ([5] if s >= 6 else [])
        shapes.append(_chain_shape(order, [10] * len(order)))
    labels = [lab for lab, _ in shapes]
    adj = [e for _, e in shapes]
    groups = merge_exclusive_parts(labels, adj)
    assert groups == [[0], [1], [2, 3], [4], [5]]
    # a part split in two that both appear on every shape is never merged by this rule
    split = [np.where(lab == 1, np.where(np.arange(lab.size) % 2 == 0, 1, 6), lab)
             for lab in labels]
    assert [1, 6] not in merge_exclusive_parts(split, adj)
    # overlap above the bound: legs and base together on half of the base's shapes
    both = [_chain_shape([1, 0, 2, 3] if s in (4, 5) else [1, 0, 2 if s < 4 else 3],
                         [10] * (4 if s in (4, 5) else 3)) for s in range(8)]
    assert [2, 3] not in merge_exclusive_parts([b[0] for b in both], [b[1] for b in both])
    # areas: a sliver below min_fraction does not count as presence
    tiny = [lab.copy() for lab in labels]
    areas = [np.ones(lab.size) for lab in labels]
    for s in (4, 5, 6, 7):
        tiny[s][-1] = 2 if tiny[s][-1] == 3 else tiny[s][-1]
        areas[s][-1] = 1e-3
    assert [2, 3] in merge_exclusive_parts(tiny, adj, areas)
