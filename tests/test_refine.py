"""Consistent refinement (Consistent ZoomOut) of map networks: planted collections with
known dense maps, exact consistency, and two implementations of the synchronization."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fmapflow.errors import InputError
from fmapflow.geometry import compute_basis
from fmapflow.geometry.mesh import shape_from_arrays
from fmapflow.geometry.sampling import farthest_point_sample
from fmapflow.network.linalg import polar_factor
from fmapflow.network.refine import (
    consistent_zoomout,
    latent_pointmap,
    refine_members,
    refine_sizes,
    synchronize,
)

K0, K1, N = 12, 30, 5
TOL = 0.03  # unit-area distance counted as correct (edges are ~0.04)


def _blob() -> trimesh.Trimesh:
    """An asymmetric closed surface (no intrinsic symmetry to confuse the maps)."""
    m = trimesh.creation.icosphere(subdivisions=3)
    v = m.vertices * [1.0, 1.4, 0.7]
    v = v + 0.25 * np.exp(-8 * np.sum((m.vertices - [0.6, 0.6, 0.5]) ** 2, axis=1))[:, None] * v
    v = v + 0.15 * np.exp(-10 * np.sum((m.vertices - [-0.7, 0.1, -0.7]) ** 2, axis=1))[:, None] * v
    return trimesh.Trimesh(v, m.faces, process=False)


@pytest.fixture(scope="module")
def planted():
    """N isometric copies (rotated, vertices permuted) of one blob with their true maps,
    bases, and a noisy consistent network at K0 (latent space = shape 0's K0 functions)."""
    rng = np.random.default_rng(0)
    base = _blob()
    n = len(base.vertices)
    perms, bases, shapes = [], [], []
    for i in range(N):
        p = np.arange(n) if i == 0 else rng.permutation(n)  # new vertex k = old vertex p[k]
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        inv = np.argsort(p)
        s = shape_from_arrays(base.vertices[p] @ R.T, inv[base.faces], shape_id=f"s{i}")
        perms.append(p)
        shapes.append(s)
        bases.append(compute_basis(s, k=K1 + 5))
    Y, Yp = [], []
    for i in range(N):
        # true functional map i -> 0 at K0: pull-back through the true map 0 -> i
        T0i = np.argsort(perms[i])[perms[0]]  # vertex of i for every vertex of 0
        ev0, evi = np.asarray(bases[0].evecs), np.asarray(bases[i].evecs)
        X = ev0[:, :K0].T @ (np.asarray(bases[0].mass)[:, None] * evi[T0i, :K0])
        X = X + 0.15 * rng.normal(size=X.shape) / np.sqrt(K0)
        Y.append(X)
        Yp.append(np.linalg.pinv(X))
    truth = {(i, j): np.argsort(perms[j])[perms[i]] for i in range(N) for j in range(N)}
    return {"shapes": shapes, "bases": bases, "Y": np.stack(Y), "Yp": np.stack(Yp),
            "truth": truth}


def _accuracy(planted, pmap) -> float:
    """Fraction of vertices mapped within TOL sqrt(area) of their true image."""
    out = []
    for i in range(N):
        for j in range(N):
            if i == j:
                continue
            sj = planted["shapes"][j]
            pred, true = pmap(i, j), planted["truth"][(i, j)]
            d = np.linalg.norm(sj.vertices[pred] - sj.vertices[true], axis=1)
            out.append(np.mean(d <= TOL * np.sqrt(sj.area)))
    return float(np.mean(out))


def _pairs():
    return np.array([(i, j) for i in range(N) for j in range(N) if i != j])


def test_refinement_recovers_dense_maps_better_than_its_input(planted):
    B, Y, Yp = planted["bases"], planted["Y"], planted["Yp"]
    ev = [np.asarray(b.evecs) for b in B]
    before = _accuracy(planted, lambda i, j: latent_pointmap(ev[i], Yp[i][:K0], ev[j],
                                                             Yp[j][:K0]))
    pts = [farthest_point_sample(s.vertices, 300, seed=0) for s in planted["shapes"]]
    res = consistent_zoomout([e[p] for e, p in zip(ev, pts, strict=True)], Y, Yp, _pairs(),
                             k_end=K1, step=6)
    assert res.sizes == [18, 24, 30] and res.K == K1 and res.latent_dim == K1
    after = _accuracy(planted, lambda i, j: latent_pointmap(ev[i], res.Y_pinv[i], ev[j],
                                                            res.Y_pinv[j]))
    # measured: 86 % -> 98 % of the vertices within TOL; the wrong ones at least 4x fewer
    assert 1 - after < (1 - before) / 4, (before, after)
    assert after > 0.95, after
    # the refitted maps agree better with the synchronized ones as K grows
    assert res.residuals[-1] < 0.5


def test_refined_network_is_cycle_consistent_to_round_off(planted):
    ev = [np.asarray(b.evecs)[::7] for b in planted["bases"]]
    res = consistent_zoomout(ev, planted["Y"], planted["Yp"], _pairs(), k_end=20, step=8)
    X = {(i, j): res.Y_pinv[j] @ res.Y[i] for i in range(N) for j in range(N)}
    for i, j, k in [(0, 1, 2), (3, 1, 4), (2, 4, 0)]:
        assert np.allclose(X[(k, i)] @ X[(j, k)] @ X[(i, j)], np.eye(20), atol=1e-8)


def test_synchronize_recovers_consistent_maps_exactly():
    rng = np.random.default_rng(3)
    k = 6
    A = rng.normal(size=(N, k, k))
    pairs = _pairs()[::2]  # a sparse, connected graph
    C = np.stack([A[j] @ np.linalg.inv(A[i]) for i, j in pairs])
    B = synchronize(C, pairs, N, k)
    for i, j in [(0, 3), (4, 1), (2, 2)]:
        assert np.allclose(B[j] @ np.linalg.inv(B[i]), A[j] @ np.linalg.inv(A[i]), atol=1e-8)


def test_members_refinement_equals_the_shape_refinement_with_one_shape_per_member(planted):
    """refine_members with one representative per member and Y_a^+ = I is the shape-level
    refinement at a fixed size (same point maps, fits, weights and eigenproblem) up to the
    shape level's final orthogonalization (its step 4: the polar factors of the bases)."""
    ev = [np.asarray(b.evecs)[::5, :K0] for b in planted["bases"]]
    A0 = planted["Yp"]  # (N, K0, K0): the members' current maps into the group
    pairs = _pairs()
    one = consistent_zoomout(ev, planted["Y"], A0, pairs, sizes=[K0])
    Ybar, Ybar_pinv, _ = refine_members(ev, [np.eye(K0)] * N, np.arange(N), A0, pairs,
                                        latent_dim=K0, rounds=1)
    Q = polar_factor(Ybar_pinv)
    for i, j in [(0, 1), (3, 2), (4, 0)]:
        assert np.allclose(Q[j] @ Q[i].T, one.Y_pinv[j] @ one.Y[i], atol=1e-6)


def test_members_refinement_keeps_the_maps_within_members():
    rng = np.random.default_rng(5)
    K, n_rep = 8, 3
    owner = np.repeat(np.arange(3), n_rep)
    evecs = [rng.normal(size=(60, K)) for _ in owner]
    Yp = [rng.normal(size=(K, K)) for _ in owner]
    pairs = np.array([(a, b) for a in range(9) for b in range(9) if owner[a] != owner[b]])
    Ybar, Ybar_pinv, _ = refine_members(evecs, Yp, owner, rng.normal(size=(3, K, K)), pairs,
                                        latent_dim=K)
    # shapes a, b of one member: (Ybar Y_b)^+ (Ybar Y_a) = Y_b^+ Y_a
    a, b = 0, 2
    Ya, Yb = np.linalg.inv(Yp[a]), np.linalg.inv(Yp[b])
    through = np.linalg.pinv(Ybar[0] @ Yb) @ (Ybar[0] @ Ya)
    assert np.allclose(through, Yp[b] @ Ya, atol=1e-8)


def test_refine_sizes_and_bad_input(planted):
    assert refine_sizes(30, 60, 10) == [40, 50, 60]
    assert refine_sizes(30, 55, 10) == [40, 50, 55]
    assert refine_sizes(30, 30, 10) == []
    ev = [np.asarray(b.evecs)[::9, :20] for b in planted["bases"]]
    with pytest.raises(InputError, match="needs"):
        consistent_zoomout(ev, planted["Y"], planted["Yp"], _pairs(), k_end=30)
    with pytest.raises(InputError, match="pairs"):
        consistent_zoomout(ev, planted["Y"], planted["Yp"], [(0, 0)], k_end=20)
    with pytest.raises(InputError, match="conversion"):
        consistent_zoomout(ev, planted["Y"], planted["Yp"], _pairs(), k_end=20,
                           conversion="nope")


def test_refinement_defaults_follow_the_matcher_and_the_meshes():
    from fmapflow.config import Config, refinement_defaults

    assert refinement_defaults(Config(matcher="spectral"), [True, True]) == (60, "gap")
    assert refinement_defaults(Config(matcher="spectral", levels=3), [True]) == (60, "gap")
    # rigid: refined in single-level runs only (levels unresolved: not refined)
    assert refinement_defaults(Config(matcher="rigid"), [True, True]) == (0, "gap")
    assert refinement_defaults(Config(matcher="rigid", levels=1), [True]) == (60, "gap")
    # ... of manifold meshes: not on polygon soups
    assert refinement_defaults(Config(matcher="rigid", levels=1), [True, False]) == (0, "cut")
    assert refinement_defaults(Config(matcher="rigid", levels=2), [False]) == (0, "cut")
    assert refinement_defaults(Config(matcher="upright"), [True, False]) == (0, "cut")
    assert refinement_defaults(Config(matcher="upright", levels=1), [True]) == (0, "gap")
    assert refinement_defaults(Config(matcher="rigid", levels=1, refine_size=0),
                               [True]) == (0, "gap")
    assert refinement_defaults(Config(matcher="rigid", refine_size=45, latent_rank="cut"),
                               [True]) == (45, "cut")
    with pytest.raises(InputError, match="latent rank"):
        Config(latent_rank="elbow")
    with pytest.raises(InputError, match="refine_step"):
        Config(refine_step=0)


def test_gauge_alignment_keeps_the_maps_and_returns_to_the_reference():
    from fmapflow.network.refine import align_gauge

    rng = np.random.default_rng(4)
    A = rng.normal(size=(40, 6))
    Q = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    out = align_gauge(A @ Q, 3.0 * A)
    assert np.allclose(out, 3.0 * A, atol=1e-10)


def test_polar_factor_is_scipys_and_nearest_orthogonal():
    """polar_factor against scipy.linalg.polar (the library reference), square and wide."""
    import scipy.linalg

    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 6, 6))
    A[1] = A[1] @ np.diag([1, 1, 1, 1, 1, 1e-5])  # ill-conditioned, as refined bases are
    Q = polar_factor(A)
    for a, q in zip(A, Q, strict=True):
        np.testing.assert_allclose(q, scipy.linalg.polar(a)[0], atol=1e-10)
        np.testing.assert_allclose(q @ q.T, np.eye(6), atol=1e-12)
        # no orthogonal matrix is nearer: random rotations of q are farther
        for _ in range(5):
            R = scipy.linalg.expm(0.1 * (lambda m: m - m.T)(rng.normal(size=(6, 6))))
            assert np.linalg.norm(a - q @ R) > np.linalg.norm(a - q)
    W = polar_factor(rng.normal(size=(2, 3, 5)))
    np.testing.assert_allclose(W @ np.swapaxes(W, 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)),
                               atol=1e-12)


def test_refined_bases_are_orthogonal_and_transfer_functions(planted):
    """Step 4: the refined latent bases are orthogonal up to one common scale, and their
    maps carry smooth functions close to the true maps' images.  (On these isometric
    copies the bases before step 4 are already nearly orthogonal, condition 1.16, and
    carry them a little better, 0.02-0.05; on real collections they are not, condition
    1e3-1e4: benchmarks/README.md.)"""
    B = planted["bases"]
    ev = [np.asarray(b.evecs) for b in B]
    pts = [farthest_point_sample(s.vertices, 300, seed=0) for s in planted["shapes"]]
    res = consistent_zoomout([e[p] for e, p in zip(ev, pts, strict=True)], planted["Y"],
                             planted["Yp"], _pairs(), k_end=K1, step=6)
    c = np.linalg.norm(res.Y_pinv[0]) / np.sqrt(K1)
    for a, y in zip(res.Y_pinv, res.Y, strict=True):
        np.testing.assert_allclose(a.T @ a, c**2 * np.eye(K1), atol=1e-10)
        np.testing.assert_allclose(y, a.T / c**2, atol=1e-8)
    rng = np.random.default_rng(1)
    errs = []
    for i, j in [(0, 1), (2, 3), (4, 0), (1, 3)]:
        # the true functional map i -> j at K1 and a smooth function (decaying spectrum)
        T = planted["truth"][(j, i)]  # vertex of i for every vertex of j
        Xt = ev[j][:, :K1].T @ (np.asarray(B[j].mass)[:, None] * ev[i][T, :K1])
        f = rng.normal(size=K1) / (1.0 + np.arange(K1))
        X = res.Y_pinv[j] @ res.Y[i]
        errs.append(np.linalg.norm(X @ f - Xt @ f) / np.linalg.norm(Xt @ f))
    # measured: relative errors 0.055-0.071
    assert max(errs) < 0.12, errs


def test_orthogonal_maps_follow_the_matchers_isometry_assumption():
    from fmapflow.config import Config, refined_orthogonal

    assert refined_orthogonal(Config(matcher="spectral"))
    assert refined_orthogonal({"matcher": "spectral"})
    assert not refined_orthogonal(Config(matcher="rigid"))
    assert not refined_orthogonal(Config(matcher="upright"))
    assert not refined_orthogonal(Config(matcher="auto"))  # unresolved: no assumption
