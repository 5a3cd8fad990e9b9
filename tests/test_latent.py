"""Latent basis extraction (paper section 3.1, eq. 8-9; supplemental section 2)."""

from __future__ import annotations

import numpy as np
import pytest

from fmapflow.errors import InputError
from fmapflow.network.latent import (
    _balance,
    _colmask,
    _Linearization,
    extract_latent,
    initial_latent,
    joint_diagonalize,
    latent_maps,
    latent_objective,
    pinv_differential,
)
from fmapflow.network.pinv import _frames
from fmapflow.synth.planted import planted_network


def planted_X(N, K, L, *, presence=0.8, spread=0.0, seed=0, variable_k=False):
    """Planted network and its exact padded map matrix X (block row j, column i = X_ij)."""
    ks = K
    if variable_k:
        ks = np.random.default_rng(seed + 100).integers(K - 3, K + 1, N)
    net = planted_network(
        N, basis_size=ks, latent_dim=L, presence=presence, row_scale_spread=spread,
        seed=seed, n_corr=2,
    )
    ks = net.corr.basis_sizes
    Kp = int(ks.max())
    P = np.linalg.pinv(net.Y)  # (N, Kp, L): exact pinv of the planted (row-orthogonal) maps
    X = P.reshape(N * Kp, L) @ np.swapaxes(net.Y, 0, 1).reshape(L, N * Kp)
    return net, X, ks


def map_errors(res, X, ks):
    """Per-pair relative errors ||Y_j^+ Y_i - X_ij|| / ||X_ij|| (absolute for zero maps)."""
    N, Kp = len(ks), int(ks.max())
    M = res.Y_pinv.reshape(N * Kp, -1) @ np.swapaxes(res.Y, 0, 1).reshape(res.latent_dim, -1)
    E = np.sqrt((((M - X) ** 2).reshape(N, Kp, N, Kp)).sum((1, 3)))
    T = np.sqrt(((X**2).reshape(N, Kp, N, Kp)).sum((1, 3)))
    return np.where(T > 1e-9, E / np.maximum(T, 1e-9), E)


def same_support(S, T):
    """Supports equal up to a permutation of the latent functions."""
    return sorted(map(tuple, S.T.astype(int))) == sorted(map(tuple, T.T.astype(int)))


def max_row_cosine(res):
    """Largest |cos| between two present rows of any Y_i."""
    G = res.Y @ np.swapaxes(res.Y, 1, 2)
    n = np.sqrt(np.einsum("nii->ni", G))
    C = np.abs(G) / np.maximum(n[:, :, None] * n[:, None, :], 1e-300)
    both = res.support[:, :, None] & res.support[:, None, :]
    off = both & ~np.eye(G.shape[1], dtype=bool)[None]
    return float(C[off].max()) if off.any() else 0.0


# ------------------------------------------------------------------------------------------
# Proposition 1 (pseudo-inverse differential)
# ------------------------------------------------------------------------------------------


def _rank_deficient(rng, n, m, r):
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    V, _ = np.linalg.qr(rng.standard_normal((m, m)))
    S = np.zeros((n, m))
    S[np.arange(r), np.arange(r)] = rng.uniform(0.5, 2.0, r)
    return U, S, V


@pytest.mark.parametrize("n,m,r", [(6, 4, 2), (4, 7, 3), (5, 5, 5), (8, 6, 6), (9, 9, 1)])
def test_pinv_differential_matches_finite_differences(n, m, r):
    rng = np.random.default_rng(n * 100 + m * 10 + r)
    U, S, V = _rank_deficient(rng, n, m, r)
    A = U @ S @ V.T
    D = rng.standard_normal((n, m))
    D[r:, r:] = 0.0  # D22 = 0: a rank-preserving direction
    dA = U @ D @ V.T
    t = 1e-6
    fd = (np.linalg.pinv(A + t * dA, rcond=1e-8) - np.linalg.pinv(A - t * dA, rcond=1e-8)) / (
        2 * t
    )
    dP = pinv_differential(A, dA)
    assert dP.shape == (m, n)
    assert np.linalg.norm(dP - fd) <= 1e-6 * max(1.0, np.linalg.norm(fd))


def test_pinv_differential_drops_d22_and_batches():
    rng = np.random.default_rng(3)
    U, S, V = _rank_deficient(rng, 6, 5, 3)
    A = U @ S @ V.T
    D = rng.standard_normal((6, 5))
    D22 = np.zeros_like(D)
    D22[3:, 3:] = D[3:, 3:]
    # The D22 part makes the pinv jump (rank change): it is not differentiable there, and
    # the differential ignores it.
    assert np.allclose(pinv_differential(A, U @ D @ V.T), pinv_differential(A, U @ (D - D22) @ V.T))
    jump = np.linalg.pinv(A + 1e-6 * U @ D22 @ V.T, rcond=1e-12) - np.linalg.pinv(A)
    assert np.linalg.norm(jump) > 1e3
    stack = np.stack([A, 2 * A])
    dstack = np.stack([U @ D @ V.T, U @ D @ V.T])
    batched = pinv_differential(stack, dstack)
    assert np.allclose(batched[0], pinv_differential(A, dstack[0]))
    assert np.allclose(batched[1], pinv_differential(2 * A, dstack[1]))


def test_frame_differential_equals_proposition_1():
    """The entrywise frame form used by Gauss-Newton equals the matrix formula."""
    rng = np.random.default_rng(5)
    net, X, ks = planted_X(4, 8, 8, presence=0.7, spread=0.3, seed=2, variable_k=True)
    Y = net.Y + 0.01 * rng.standard_normal(net.Y.shape) * _colmask(ks, net.Y.shape[2])
    lin = _Linearization(Y, X, _colmask(ks, Y.shape[2]), 100.0, 1e-2)
    D = lin.project(rng.standard_normal(Y.shape))
    dY = lin.to_original(D)
    E = np.swapaxes(lin.Vt, 1, 2) @ lin._T(D) @ np.swapaxes(lin.U, 1, 2)
    ref = pinv_differential(lin.Y, dY)
    assert np.allclose(E, ref, atol=1e-10)
    # Admissible perturbations keep padded columns at zero.
    assert not np.any(dY * (1 - _colmask(ks, Y.shape[2])) > 1e-12)


def test_gauss_newton_system_matches_finite_differences():
    """Right-hand side = -1/2 gradient of (8); block-diagonal curvature = ||J_i d_i||^2."""
    rng = np.random.default_rng(7)
    mu = 100.0
    net, X, ks = planted_X(5, 6, 8, presence=0.7, spread=0.3, seed=4)
    colmask = _colmask(ks, net.Y.shape[2])
    Y = net.Y + 0.05 * rng.standard_normal(net.Y.shape)
    Y = _frames(Y, 1e-2).trunc
    Xn = 0.9 * X + 0.01 * rng.standard_normal(X.shape)
    lin = _Linearization(Y, Xn, colmask, mu, 1e-2)
    lin.prepare()

    def residual(Yv):
        fr = _frames(Yv, 1e-2)
        R = Xn - fr.pinv.reshape(-1, Yv.shape[1]) @ np.swapaxes(Yv, 0, 1).reshape(Yv.shape[1], -1)
        G = Yv @ np.swapaxes(Yv, 1, 2)
        iu = np.triu_indices(Yv.shape[1], 1)
        return np.concatenate([R.ravel(), np.sqrt(mu) * G[:, iu[0], iu[1]].ravel()])

    D = lin.project(rng.standard_normal(Y.shape))
    dY = lin.to_original(D)
    t = 1e-6
    r0 = residual(lin.Y)
    Jd = (residual(lin.Y + t * dY) - residual(lin.Y - t * dY)) / (2 * t)
    # <b, D> = -<rho, d rho / dt> = -1/2 d(8)/dt: b is the Gauss-Newton right-hand side.
    assert np.isclose(np.vdot(lin.b, D), -np.vdot(r0, Jd), rtol=1e-5)
    # Curvature of one shape alone: there is no cross term, so block-diagonal = exact.
    for i in range(Y.shape[0]):
        Di = np.zeros_like(D)
        Di[i] = D[i]
        dYi = lin.to_original(Di)
        Jdi = (residual(lin.Y + t * dYi) - residual(lin.Y - t * dYi)) / (2 * t)
        assert np.isclose(np.vdot(Di, lin.hess(Di, 0.0)), np.vdot(Jdi, Jdi), rtol=1e-5)


# ------------------------------------------------------------------------------------------
# Building blocks
# ------------------------------------------------------------------------------------------


def test_joint_diagonalize_recovers_common_rotation():
    rng = np.random.default_rng(0)
    L, N = 9, 12
    O, _ = np.linalg.qr(rng.standard_normal((L, L)))
    Dg = rng.random((N, L)) * (rng.random((N, L)) < 0.7)
    A = O[None] @ (Dg[:, :, None] * np.eye(L)[None]) @ O.T[None]
    for warm in (True, False):
        Oh, sweeps = joint_diagonalize(A, warm_start=warm)
        P = np.abs(Oh.T @ O)  # a permutation matrix if O is recovered up to sign/order
        assert np.allclose(np.sort(P, axis=1)[:, -1], 1.0, atol=1e-8)
        B = Oh.T[None] @ A @ Oh[None]
        assert np.abs(B - np.einsum("nii->ni", B)[:, :, None] * np.eye(L)).max() < 1e-9
        assert sweeps >= 1


def test_joint_diagonalize_stops_on_a_plateau_not_before_convergence():
    """Noisy, not exactly jointly diagonalizable input plateaus: the objective rule (rtol,
    on by default above DENSE_MAX_L) stops it early at nearly the objective of all the
    sweeps; on exactly diagonalizable input it does not cut the convergence short."""
    rng = np.random.default_rng(3)
    N, L = 12, 70
    Q = np.linalg.qr(rng.standard_normal((L, L)))[0]
    A = np.stack([Q @ np.diag(rng.random(L)) @ Q.T for _ in range(N)])
    R = 0.05 * rng.standard_normal((N, L, L))
    A = A + R + np.swapaxes(R, 1, 2)

    def off(O):
        B = O.T[None] @ A @ O[None]
        return float(np.sum(B**2) - np.sum(np.einsum("nii->ni", B) ** 2))

    O_full, s_full = joint_diagonalize(A, rtol=0.0, max_sweeps=80)
    O_fast, s_fast = joint_diagonalize(A, max_sweeps=80)
    assert s_fast < 0.75 * s_full
    assert off(O_full) <= off(O_fast) <= 1.01 * off(O_full)
    # below DENSE_MAX_L the default is the tol rule alone (level-1 outputs unchanged)
    small = A[:, :24, :24]
    a, b = joint_diagonalize(small, max_sweeps=40), joint_diagonalize(small, rtol=0.0,
                                                                      max_sweeps=40)
    assert a[1] == b[1] and np.array_equal(a[0], b[0])
    # exactly diagonalizable: the tol rule ends it, at the same rotation as without rtol
    D = np.stack([Q @ np.diag(rng.random(L)) @ Q.T for _ in range(N)])
    O1, s1 = joint_diagonalize(D, warm_start=False)
    O2, s2 = joint_diagonalize(D, warm_start=False, rtol=0.0)
    assert s1 == s2 and np.allclose(O1, O2, atol=1e-12)


def test_latent_maps_threshold():
    rng = np.random.default_rng(1)
    U, S, V = _rank_deficient(rng, 5, 4, 4)
    S[3, 3] = 1e-5  # below rank_tol * sigma_max: treated as zero
    Y = (U @ S @ V.T)[None]
    S0 = S.copy()
    S0[3, 3] = 0
    assert np.allclose(latent_maps(Y)[0], np.linalg.pinv(U @ S0 @ V.T))
    assert np.allclose(latent_maps(Y, rank_tol=1e-8)[0], np.linalg.pinv(Y[0]))


def test_objective_is_zero_on_truth_and_init_finds_L():
    net, X, ks = planted_X(6, 8, 10, presence=0.8, seed=1)
    data, pen = latent_objective(X, net.Y, np.linalg.pinv(net.Y))
    assert data < 1e-20 and pen < 1e-20
    Y0, sigma = initial_latent(X, ks)
    assert Y0.shape == (6, 10, 8) and sigma.shape == (10,)
    # (9) is exact up to an invertible mixing: the maps from its pinvs are already exact
    # for planted data, where the mixing is orthogonal within groups of equal sigma.
    data0, _ = latent_objective(X, Y0, latent_maps(Y0))
    assert data0 < 1e-16 * np.vdot(X, X)


def test_balance_keeps_maps():
    net, X, ks = planted_X(5, 8, 10, presence=0.7, spread=0.5, seed=3)
    Y = net.Y * np.exp(np.random.default_rng(0).standard_normal(10))[None, :, None]
    Yb = _balance(Y, 1e-2)
    d0, _ = latent_objective(X, Y, latent_maps(Y))
    d1, _ = latent_objective(X, Yb, latent_maps(Yb))
    assert d0 < 1e-18 and d1 < 1e-18
    p = np.sum(latent_maps(Yb) ** 2, axis=(0, 1))
    q = np.sum(Yb**2, axis=(0, 2))
    assert np.allclose(p, q)


# ------------------------------------------------------------------------------------------
# Extraction on planted networks
# ------------------------------------------------------------------------------------------

EXACT_CASES = [
    # N, K, L, presence, row_scale_spread, seed, variable K
    (2, 8, 8, 0.8, 0.0, 0, False),
    (2, 10, 6, 0.9, 0.4, 1, True),
    (5, 6, 12, 0.7, 0.0, 2, False),
    (8, 12, 16, 0.9, 0.0, 3, True),
    (12, 12, 16, 0.9, 0.0, 0, True),  # plain GN from (9) fails here (see below)
    (12, 10, 14, 0.8, 0.3, 4, False),
    (20, 8, 12, 0.7, 0.5, 5, True),
    (30, 12, 16, 0.8, 0.0, 6, False),
    (30, 6, 8, 0.9, 0.3, 7, True),
]


@pytest.mark.parametrize("N,K,L,presence,spread,seed,variable_k", EXACT_CASES)
def test_exact_planted_network_is_recovered(N, K, L, presence, spread, seed, variable_k):
    net, X, ks = planted_X(
        N, K, L, presence=presence, spread=spread, seed=seed, variable_k=variable_k
    )
    res = extract_latent(X, ks)
    assert res.latent_dim == L
    assert res.Y.shape == (N, L, int(ks.max())) and res.Y_pinv.shape == (N, int(ks.max()), L)
    assert np.mean(map_errors(res, X, ks)) < 1e-3
    assert np.max(map_errors(res, X, ks)) < 1e-6
    np.testing.assert_array_equal(res.ranks, net.support.sum(1))
    assert same_support(res.support, net.support)
    # Absent latent functions come out as (numerically) zero rows, present ones are not.
    norms = np.linalg.norm(res.Y, axis=2)
    rel = norms / norms.max(axis=1, keepdims=True)
    assert rel[~res.support].max(initial=0) < 1e-6
    assert rel[res.support].min() > 0.1
    assert max_row_cosine(res) < 1e-6
    # Padded columns stay zero.
    assert not np.any(res.Y * (1 - _colmask(ks, res.Y.shape[2])))


def test_cycle_consistency_on_shared_support():
    """X_jk X_ij = X_ik on the latent functions shared by i, j and k (Definition 2)."""
    net, X, ks = planted_X(10, 10, 14, presence=0.8, spread=0.3, seed=11)
    res = extract_latent(X, ks)
    true_pinv = np.linalg.pinv(net.Y)
    rng = np.random.default_rng(0)
    for _ in range(20):
        i, j, k = rng.choice(10, 3, replace=False)
        Xij = res.Y_pinv[j] @ res.Y[i]
        Xjk = res.Y_pinv[k] @ res.Y[j]
        Xik = res.Y_pinv[k] @ res.Y[i]
        shared = net.support[j].astype(float)
        # The direct map restricted to the truly shared part of F_i.
        Xik_shared = true_pinv[k] @ (shared[:, None] * net.Y[i])
        assert np.allclose(Xjk @ Xij, Xik_shared, atol=1e-8)
        assert np.allclose(Xjk @ Xij, Xik @ (res.Y_pinv[i] @ res.Y[j]) @ Xij, atol=1e-8)


def test_joint_diagonalization_is_needed():
    """Plain GN from (9) has to find the common un-mixing rotation through the penalty alone,
    shape by shape; on partial networks with tied singular values it stalls in a wrong
    local minimum or converges far too slowly, while the un-mixing step is exact at once.

    Which of the two happens depends on the basis LAPACK returns inside the tied singular
    subspaces, i.e. on the BLAS build and CPU (on one machine all three cases stall, on an
    AMD EPYC one converges slowly and one ends just below 1e-3): every case must end its
    50 GN iterations at least 1e4 times less accurate than the un-mixing, and one must stall
    outright."""
    failures = 0
    for N, K, L, presence, spread, seed, variable_k in [
        (12, 12, 16, 0.9, 0.0, 0, True),
        (5, 12, 16, 0.9, 0.0, 0, False),
        (30, 12, 8, 0.9, 0.0, 1, True),
    ]:
        net, X, ks = planted_X(
            N, K, L, presence=presence, spread=spread, seed=seed, variable_k=variable_k
        )
        jd = extract_latent(X, ks, init="jd")
        svd = extract_latent(X, ks, init="svd", max_iter=50)
        assert np.max(map_errors(jd, X, ks)) < 1e-10 and same_support(jd.support, net.support)
        bad = np.mean(map_errors(svd, X, ks)) > 1e-3 or not same_support(
            svd.support, net.support
        )
        failures += bad
        assert np.all(np.diff(svd.objective) <= 0)
        assert np.mean(map_errors(svd, X, ks)) > 1e4 * max(np.max(map_errors(jd, X, ks)), 1e-14)
    assert failures >= 1


@pytest.mark.parametrize("spread", [0.0, 0.3])
def test_noisy_network_is_denoised(spread):
    net, X, ks = planted_X(12, 10, 14, presence=0.8, spread=spread, seed=21)
    noise = 1e-3 * np.random.default_rng(0).standard_normal(X.shape)
    res = extract_latent(X + noise, ks)
    # Error of the noisy input itself, per pair (the factorization should average it out).
    N, K = 12, 10
    E_in = np.sqrt(((noise**2).reshape(N, K, N, K)).sum((1, 3)))
    T = np.sqrt(((X**2).reshape(N, K, N, K)).sum((1, 3)))
    err_in = np.mean(np.where(T > 1e-9, E_in / np.maximum(T, 1e-9), E_in))
    err = np.mean(map_errors(res, X, ks))
    assert err < 0.5 * err_in
    assert res.latent_dim == 14 and same_support(res.support, net.support)
    assert np.all(np.diff(res.objective) <= 0)
    assert res.converged


def test_shrunk_noisy_network():
    """X* = 0.9 X + noise, as a nuclear-norm solver would return.

    ``Y_j^+ Y_i`` is invariant to a scaling of Y, so a uniform shrinkage cannot be fitted:
    with equal row norms the extraction undoes it (error at the noise level).  With unequal
    row norms across shapes (row_scale_spread > 0), (8) can fit part of the shrinkage by
    compressing the per-shape row scales, so its minimizer is biased towards the shrunk
    input; the error then stays well below the 10 % error of the input, and the structure
    (L, ranks, support, orthogonal rows) is still exact.
    """
    rng = np.random.default_rng(1)
    for spread, tol in [(0.0, 3e-3), (0.3, 0.07)]:
        net, X, ks = planted_X(12, 10, 14, presence=0.8, spread=spread, seed=31)
        res = extract_latent(0.9 * X + 1e-3 * rng.standard_normal(X.shape), ks)
        assert np.mean(map_errors(res, X, ks)) < tol
        assert res.latent_dim == 14
        np.testing.assert_array_equal(res.ranks, net.support.sum(1))
        assert same_support(res.support, net.support)
        assert max_row_cosine(res) < 1e-3
        assert np.all(np.diff(res.objective) <= 0) and len(res.objective) >= 2


def test_padding_is_ignored_and_inputs_validated():
    net, X, ks = planted_X(6, 8, 10, presence=0.8, seed=2, variable_k=True)
    Kp = int(ks.max())
    pad = ~(np.arange(Kp)[None, :] < ks[:, None]).ravel()
    Xg = X.copy()
    Xg[pad, :] = 7.0
    Xg[:, pad] = -3.0
    a, b = extract_latent(X, ks), extract_latent(Xg, ks)
    assert np.allclose(a.Y_pinv @ a.Y[:1], b.Y_pinv @ b.Y[:1])
    with pytest.raises(InputError, match="padded"):
        extract_latent(X[:-1, :-1], ks)
    Xn = X.copy()
    Xn[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        extract_latent(Xn, ks)
    with pytest.raises(InputError, match="init"):
        extract_latent(X, ks, init="random")
    with pytest.raises(InputError, match="zero"):
        extract_latent(np.zeros_like(X), ks)


def test_result_fields_and_determinism():
    net, X, ks = planted_X(8, 8, 10, presence=0.8, spread=0.2, seed=9)
    Xn = 0.95 * X + 1e-3 * np.random.default_rng(2).standard_normal(X.shape)
    a = extract_latent(Xn, ks)
    b = extract_latent(Xn, ks)
    assert np.array_equal(a.Y, b.Y)
    assert a.iterations == len(a.objective) - 1 >= 1
    assert a.support.shape == (8, 10) and a.support.dtype == bool
    assert a.singular_values.shape == (10,) and a.time > 0
    assert np.allclose(a.Y_pinv, latent_maps(a.Y))


def test_bad_options():
    net, X, ks = planted_X(3, 6, 6, presence=0.9, seed=0)
    for kw in ({"mu": -1.0}, {"rank_tol": 0.0}, {"gamma": 0.0}, {"sigma_cut": 1.5}):
        with pytest.raises(InputError):
            extract_latent(X, ks, **kw)


def test_gap_rank_finds_the_largest_drop_after_the_smooth_head():
    from fmapflow.network.latent import gap_rank

    s = np.array([10.0, 1.0, 0.95, 0.9, 0.85, 0.5, 0.45])
    assert gap_rank(s, 1) == 1  # 10 -> 1 is the largest drop overall
    assert gap_rank(s, 2) == 5  # from position 2 on: 0.85 -> 0.5
    assert gap_rank(s[:3], 5) == 3  # nothing to compare: keep all


@pytest.mark.parametrize("kw", [
    {"latent_dim": 10, "presence": 1.0, "outlier_fraction": 0.2},
    {"latent_dim": 14, "presence": 0.8, "outlier_fraction": 0.2},  # partial: L > K
    {"latent_dim": 8, "presence": 1.0, "outlier_fraction": 0.3},
])
def test_latent_dimension_from_the_spectral_gap_is_the_planted_rank(kw):
    from fmapflow.network.solve import solve_single_level

    for seed in range(2):
        pn = planted_network(12, basis_size=10, seed=seed, **kw)
        # a low cut lets noise values in; the gap still stops at the planted rank
        res = solve_single_level(pn.corr, latent_rank="gap", sigma_cut=0.02)
        assert res.latent.latent_dim == kw["latent_dim"]


def test_latent_rank_rule_is_validated():
    net, X, ks = planted_X(4, 5, 5, presence=1.0)
    with pytest.raises(InputError, match="rank"):
        initial_latent(X, ks, rank="elbow")


def test_joint_diagonalization_updates_agree():
    """The dense-product and the row-update rounds are two implementations of one sweep."""
    rng = np.random.default_rng(8)
    L = 23
    Q = np.linalg.qr(rng.normal(size=(L, L)))[0]
    E = [1e-2 * rng.normal(size=(L, L)) for _ in range(4)]
    A = np.stack([Q @ np.diag(rng.random(L)) @ Q.T + e + e.T for e in E])
    Od, sd = joint_diagonalize(A, update="dense", warm_start=False)
    Op, sp = joint_diagonalize(A, update="pairs", warm_start=False)
    assert sd == sp and np.allclose(Od, Op, atol=1e-12)
    assert np.allclose(Op.T @ Op, np.eye(L), atol=1e-12)
    with pytest.raises(ValueError, match="update"):
        joint_diagonalize(A, update="fast")
