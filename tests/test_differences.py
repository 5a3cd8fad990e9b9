"""Shape difference operators (paper section 5.2, eqs. 18-21, Appendix B)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from fmapflow.apps.differences import (
    area_inner_products,
    classify,
    conformal_inner_product,
    curvature_inner_product,
    difference_descriptors,
    difference_vectors,
    interpolate,
    latent_inner_products,
    network_difference,
    reverse_shape_difference,
    roi_retrieval,
    shape_difference,
)
from fmapflow.errors import InputError
from fmapflow.network.mapnet import MapNetwork
from fmapflow.synth.planted import planted_network


def _net(Y, ks=None) -> MapNetwork:
    Y = np.asarray(Y, dtype=float)
    N, L, K = Y.shape
    ks = np.full(N, K) if ks is None else np.asarray(ks)
    Yp = np.zeros((N, K, L))
    for i in range(N):
        Yp[i, : ks[i]] = np.linalg.pinv(Y[i, :, : ks[i]])
    return MapNetwork(Y=Y, Y_pinv=Yp, basis_sizes=ks.astype(np.int64))


def _planted(**kw) -> MapNetwork:
    p = planted_network(kw.pop("n", 6), n_corr=2, **kw)
    return _net(p.Y, p.corr.basis_sizes)


def _spd(rng, K):
    A = rng.standard_normal((K, K))
    return A @ A.T + K * np.eye(K)


def _fake_basis(rng, n=200, K=6):
    """Mass-orthonormal random basis: evecs.T @ diag(mass) @ evecs == I."""
    mass = rng.random(n) + 0.5
    mass /= mass.sum()
    Q, _ = np.linalg.qr(rng.standard_normal((n, K)))
    return SimpleNamespace(
        evecs=Q / np.sqrt(mass)[:, None],
        mass=mass,
        evals=np.r_[-1e-14, np.sort(rng.random(K - 1)) * 10 + 0.5],
    )


def test_identity_difference_on_full_rank_maps():
    rng = np.random.default_rng(0)
    net = _planted(n=4, basis_size=5, latent_dim=5, presence=1.0, row_scale_spread=0.3)
    H = np.stack([_spd(rng, 5) for _ in range(4)])
    for i in range(4):
        X = net.map(i, i)
        np.testing.assert_allclose(shape_difference(X), np.eye(5), atol=1e-10)
        np.testing.assert_allclose(shape_difference(X, H[i], H[i]), np.eye(5), atol=1e-10)
        np.testing.assert_allclose(network_difference(net, H, i, i), np.eye(5), atol=1e-10)
    np.testing.assert_array_equal(area_inner_products(5), np.eye(5))


def test_area_difference_is_inner_product_change():
    # <f, D g>_{H_i} == <X f, X g>_{H_j}, for a rank-deficient map.
    rng = np.random.default_rng(1)
    X = rng.standard_normal((4, 6)) @ np.diag([1, 1, 1, 0, 0, 0.0]) @ rng.standard_normal((6, 6))
    Hi, Hj = _spd(rng, 6), _spd(rng, 4)
    D = shape_difference(X, Hi, Hj)
    f, g = rng.standard_normal((2, 6))
    assert np.isclose(f @ Hi @ D @ g, (X @ f) @ Hj @ (X @ g))
    assert D.shape == (6, 6) and np.linalg.matrix_rank(D) == 3


def test_inverse_identity_21_on_planted_partial_network():
    net = _planted(
        n=5,
        basis_size=np.array([6, 5, 6, 4, 6]),
        latent_dim=8,
        presence=0.7,
        row_scale_spread=0.4,
        seed=3,
    )
    pinv = np.linalg.pinv
    for i, j in [(0, 1), (1, 3), (2, 4), (3, 0)]:
        X = net.map(i, j)
        np.testing.assert_allclose(net.map(j, i), pinv(X), atol=1e-10)  # X_ji = X_ij^+
        Dij = shape_difference(X)
        Dji = shape_difference(net.map(j, i))
        np.testing.assert_allclose(reverse_shape_difference(X), Dji, atol=1e-10)
        # (21): D_ij^+ = X_ij^+ D_ji X_ij  and  D_ji^+ = X_ij D_ij X_ij^+
        np.testing.assert_allclose(pinv(Dij), pinv(X) @ Dji @ X, atol=1e-8)
        np.testing.assert_allclose(pinv(Dji), X @ Dij @ pinv(X), atol=1e-8)


def test_full_rank_inverse_with_general_inner_products():
    # Rustamov et al.: D_ji = X D_ij^{-1} X^{-1} for invertible X and any H.
    rng = np.random.default_rng(2)
    X = rng.standard_normal((5, 5)) + 3 * np.eye(5)
    Hi, Hj = _spd(rng, 5), _spd(rng, 5)
    Dij, Dji = shape_difference(X, Hi, Hj), reverse_shape_difference(X, Hi, Hj)
    np.testing.assert_allclose(Dji, X @ np.linalg.inv(Dij) @ np.linalg.inv(X), atol=1e-9)


def test_composition_appendix_b():
    net = _planted(n=5, basis_size=6, latent_dim=8, presence=0.7, row_scale_spread=0.3, seed=5)
    X12, X23 = net.map(0, 1), net.map(1, 2)
    D12, D23 = shape_difference(X12), shape_difference(X23)
    D13 = shape_difference(X23 @ X12)  # difference of the composed map
    # D_13 equals D_23 D_12 up to the generalized similarity given by X_12
    np.testing.assert_allclose(D13, X12.T @ D23 @ np.linalg.pinv(X12).T @ D12, atol=1e-9)
    # Full similarity: the composed map is the network map, X_13 = X_23 X_12.
    full = _planted(n=3, basis_size=5, latent_dim=5, presence=1.0, row_scale_spread=0.3)
    X12, X23 = full.map(0, 1), full.map(1, 2)
    np.testing.assert_allclose(
        shape_difference(full.map(0, 2)),
        X12.T @ shape_difference(X23) @ np.linalg.inv(X12).T @ shape_difference(X12),
        atol=1e-9,
    )


@pytest.mark.parametrize("kind", ["area", "conformal"])
def test_latent_form_equals_pairwise(kind):
    rng = np.random.default_rng(4)
    ks = np.array([6, 5, 6, 4, 6])
    net = _planted(n=5, basis_size=ks, latent_dim=8, presence=0.7, row_scale_spread=0.4, seed=7)
    if kind == "area":
        H = [_spd(rng, k) for k in ks]
    else:
        H = [np.diag(np.r_[0.0, np.sort(rng.random(k - 1)) + 0.1]) for k in ks]
    HL = latent_inner_products(net, H, kind=kind)
    assert HL.shape == (5, 8, 8)
    for i in range(5):
        g = rng.standard_normal(ks[i])
        V = difference_vectors(net, H, i, g, kind=kind)
        assert V.shape == (5, ks[i])
        for j in range(5):
            D = shape_difference(net.map(i, j), H[i], H[j], kind=kind)
            np.testing.assert_allclose(network_difference(net, H, i, j, kind=kind), D, atol=1e-9)
            np.testing.assert_allclose(V[j], D @ g, atol=1e-9)
    # H=None is the area measure, a stacked (N, K, K) array is the same as the list.
    g = rng.standard_normal(ks[0])
    np.testing.assert_allclose(
        difference_vectors(net, None, 0, g), difference_vectors(net, np.eye(6), 0, g)
    )
    shared = _spd(rng, 6)  # one (K, K) for all: shape i uses its leading K_i block
    blocks = [shared[:k, :k] for k in ks]
    np.testing.assert_allclose(
        difference_vectors(net, shared, 3, g[:4], targets=[4, 0]),
        difference_vectors(net, blocks, 3, g[:4])[[4, 0]],
    )
    np.testing.assert_allclose(
        latent_inner_products(net, shared, shapes=[1]), latent_inner_products(net, blocks)[[1]]
    )
    stack = np.zeros((5, 6, 6))
    for n, Hn in enumerate(H):
        stack[n, : ks[n], : ks[n]] = Hn
    np.testing.assert_allclose(
        difference_vectors(net, stack, 0, g, kind=kind), difference_vectors(net, H, 0, g, kind=kind)
    )


def _two_families(seed=0, n_per=6):
    """Family A: latents 0..5 at unit scale.  Family B: latent 5 absent, latents 3-4 doubled."""
    rng = np.random.default_rng(seed)
    L = K = 6
    Y = np.zeros((2 * n_per, L, K))
    fam = np.repeat([0, 1], n_per)
    for n in range(2 * n_per):
        Q, _ = np.linalg.qr(rng.standard_normal((K, K)))
        s = 1 + 0.05 * rng.standard_normal(L)
        if fam[n] == 1:
            s[3:5] *= 2.0
            s[5] = 0.0
        Y[n] = s[:, None] * Q
    perm = rng.permutation(2 * n_per)  # families interleaved in index order
    return _net(Y[perm]), fam[perm]


def test_retrieval_ranks_same_family_first():
    net, fam = _two_families()
    rng = np.random.default_rng(1)
    for q in range(net.n_shapes):
        res = roi_retrieval(net, None, q, rng.standard_normal(6))
        assert q not in res.order and len(res.order) == net.n_shapes - 1
        assert np.all(np.diff(res.scores) >= 0)
        n_same = int((fam == fam[q]).sum()) - 1
        assert np.all(fam[res.order[:n_same]] == fam[q])
    top = roi_retrieval(net, None, 0, np.ones(6), top=3, exclude_query=False)
    assert len(top.order) == 3 and top.order[0] == 0 and top.scores[0] < 1e-12


def test_vectorized_retrieval_equals_loop():
    rng = np.random.default_rng(3)
    ks = np.array([6, 5, 6, 4, 6, 5, 6])
    net = _planted(n=7, basis_size=ks, latent_dim=8, presence=0.7, row_scale_spread=0.4, seed=11)
    H = [_spd(rng, k) for k in ks]
    q, g = 2, rng.standard_normal(6)
    res = roi_retrieval(net, H, q, g)
    loop = {
        j: np.linalg.norm(shape_difference(net.map(q, j), H[q], H[j]) @ g - g)
        for j in range(7)
        if j != q
    }
    expect = sorted(loop, key=lambda j: (loop[j], j))
    np.testing.assert_array_equal(res.order, expect)
    np.testing.assert_allclose(res.scores, [loop[j] for j in expect], atol=1e-9)


def test_interpolation_finds_the_middle_shape():
    # Latent 0 scaled by s_j: D_aj g = g + (1/s_j^2 - 1) c, so with s_a = 1, s_b = 2 shape j
    # sits at t = (1 - 1/s_j^2) / (3/4): s^2 = 1.6 at t = 1/2, s = 3 at t = 32/27.
    rng = np.random.default_rng(6)
    scales = [1.0, 2.0, np.sqrt(1.6), 3.0, 0.8]
    Y = []
    for s in scales:
        Q, _ = np.linalg.qr(rng.standard_normal((4, 4)))
        Y.append(np.diag([s, 1, 1, 1]) @ Q)
    net = _net(np.stack(Y))
    g = rng.standard_normal(4)
    mid = interpolate(net, None, 0, 1, g, t=0.5, top=2)
    assert mid.order[0] == 2 and mid.distances[0] < 1e-9
    assert np.isclose(mid.line_position[0], 0.5) and mid.line_distance[0] < 1e-9
    np.testing.assert_allclose(mid.point, 0.5 * (g + difference_vectors(net, None, 0, g)[1]))
    ext = interpolate(net, None, 0, 1, g, t=32 / 27)
    assert ext.order[0] == 3 and ext.distances[0] < 1e-9
    assert 0 not in ext.order and 1 not in ext.order and len(ext.order) == 3
    with pytest.raises(InputError):
        interpolate(net, None, 0, 0, g, t=0.5)
    with pytest.raises(InputError):
        interpolate(net, None, 0, 1, g, t=float("nan"))


def test_descriptors_and_classification():
    net, fam = _two_families(seed=2, n_per=5)
    rng = np.random.default_rng(0)
    landmarks = [0, 3, 7]
    gs = [rng.standard_normal(6) for _ in landmarks]
    desc = difference_descriptors(net, None, landmarks, gs)
    assert desc.shape == (net.n_shapes, 18)
    np.testing.assert_allclose(desc[:, 6:12], difference_vectors(net, None, 3, gs[1]))
    labels, centroids = classify(desc, 2, seed=0)
    assert centroids.shape == (2, 18)
    # The clusters are the families (up to relabeling), and the seed makes it repeatable.
    assert len({(a, b) for a, b in zip(labels, fam, strict=True)}) == 2
    np.testing.assert_array_equal(labels, classify(desc, 2, seed=0)[0])


def test_inner_product_builders():
    rng = np.random.default_rng(8)
    b = _fake_basis(rng)
    np.testing.assert_allclose(curvature_inner_product(b, np.ones(200)), np.eye(6), atol=1e-10)
    w = rng.random(200)
    H = curvature_inner_product(b, w)
    f = rng.standard_normal(6)
    vals = b.evecs @ f
    assert np.isclose(f @ H @ f, np.sum(b.mass * w * vals**2))
    C = conformal_inner_product(b)
    assert C[0, 0] == 0.0 and np.allclose(np.diag(C)[1:], b.evals[1:])
    # The conformal kind tolerates the kernel of the Dirichlet form (constants).
    D = shape_difference(np.eye(6), C, C, kind="conformal")
    np.testing.assert_allclose(D, np.diag([0, 1, 1, 1, 1, 1.0]), atol=1e-12)
    for bad in (np.ones(7), -w, np.r_[np.nan, w[1:]], np.ones((200, 1))):
        with pytest.raises(InputError):
            curvature_inner_product(b, bad)


def test_bad_input():
    net = _planted(n=3, basis_size=4, latent_dim=4, presence=1.0)
    g = np.ones(4)
    with pytest.raises(InputError):
        shape_difference(np.ones(3))  # not 2-D
    with pytest.raises(InputError):
        shape_difference(np.ones((3, 4)), np.eye(3), None)  # H_i must be (K_i, K_i)
    with pytest.raises(InputError):
        shape_difference(np.ones((4, 4)), np.diag([1, 1, 1, 0.0]))  # area: not PD
    with pytest.raises(InputError):
        shape_difference(np.ones((4, 4)), np.triu(np.ones((4, 4))))  # not symmetric
    with pytest.raises(InputError):
        shape_difference(np.full((4, 4), np.nan))
    with pytest.raises(InputError):
        shape_difference(np.eye(4), kind="bogus")
    with pytest.raises(InputError):
        shape_difference(np.eye(4), kind="conformal")  # needs H
    with pytest.raises(InputError):
        area_inner_products(0)
    with pytest.raises(InputError):
        roi_retrieval(net, None, 0, np.ones(5))  # wrong length
    with pytest.raises(InputError):
        roi_retrieval(net, None, 7, g)  # unknown shape
    with pytest.raises(InputError):
        roi_retrieval(net, None, "x", g)  # no ids
    with pytest.raises(InputError):
        roi_retrieval(net, None, 0, g, top=0)
    with pytest.raises(InputError):
        roi_retrieval(net, np.eye(3), 0, g)  # H of the wrong size
    with pytest.raises(InputError):
        roi_retrieval(net, [np.eye(4)] * 2, 0, g)  # one H per shape
    with pytest.raises(InputError):
        difference_vectors(net, None, 0, g, targets=[])
    with pytest.raises(InputError):
        difference_descriptors(net, None, [0, 1], [g])
    with pytest.raises(InputError):
        classify(np.ones((3, 2)), 4)
    with pytest.raises(InputError):
        classify(np.ones(3), 1)
