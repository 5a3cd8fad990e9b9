"""Tests of the low-rank recovery solvers of problem (7) (fmapflow.network.recovery).

All problems are small (the file runs in well under a minute on one core); the paper-size
timings are in benchmarks/bench_recovery.py.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from fmapflow.errors import InputError, SolverError
from fmapflow.network.data import PairCorrespondences, default_lambda
from fmapflow.network.recovery import (
    AdmmState,
    RecoveryResult,
    embed_shapes,
    graph_blocks,
    map_block,
    objective,
    recover_maps,
)
from fmapflow.network.recovery.svt import _svt
from fmapflow.synth.planted import planted_network


def _true_blocks(net) -> np.ndarray:
    """True X_ij of every graph pair, zero-padded to (P, K, K)."""
    corr = net.corr
    K, ks = corr.K, corr.basis_sizes
    out = np.zeros((corr.n_pairs, K, K))
    for p, (i, j) in enumerate(corr.pairs):
        out[p, : ks[j], : ks[i]] = net.map(i, j)
    return out


def _true_X(net) -> np.ndarray:
    corr = net.corr
    N, K, ks = corr.n_shapes, corr.K, corr.basis_sizes
    X = np.zeros((N * K, N * K))
    for i in range(N):
        for j in range(N):
            X[j * K : j * K + ks[j], i * K : i * K + ks[i]] = net.map(i, j)
    return X


def _rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _with_inlier_noise(corr: PairCorrespondences, level: float, seed: int = 1):
    """D + Gaussian noise of relative size ``level`` per column."""
    rng = np.random.default_rng(seed)
    dn = np.linalg.norm(corr.D, axis=1, keepdims=True)
    D = corr.D + level * dn * rng.standard_normal(corr.D.shape) / np.sqrt(corr.K)
    return PairCorrespondences(pairs=corr.pairs, C=corr.C, D=D, basis_sizes=corr.basis_sizes)


# ------------------------------------------------------------------------------------------
# The objective
# ------------------------------------------------------------------------------------------


def test_objective_matches_its_definition():
    net = planted_network(4, basis_size=np.array([3, 4, 4, 2]), latent_dim=4, n_corr=5,
                          outlier_fraction=0.2, seed=4)
    corr = net.corr
    rng = np.random.default_rng(0)
    X = rng.standard_normal((4 * 4, 4 * 4))
    lam = 0.37
    # (7) is defined on the matrix whose padding is zero; objective() ignores the padding.
    Xz = np.zeros_like(X)
    for i in range(4):
        for j in range(4):
            Ki, Kj = corr.basis_sizes[i], corr.basis_sizes[j]
            Xz[j * 4 : j * 4 + Kj, i * 4 : i * 4 + Ki] = X[j * 4 : j * 4 + Kj, i * 4 : i * 4 + Ki]
    nuc = np.linalg.svd(Xz, compute_uv=False).sum()
    data = 0.0
    for p, (i, j) in enumerate(corr.pairs):
        Ki, Kj = corr.basis_sizes[i], corr.basis_sizes[j]
        Xij = X[j * 4 : j * 4 + Kj, i * 4 : i * 4 + Ki]
        data += np.linalg.norm(Xij @ corr.C[p, :Ki] - corr.D[p, :Kj], axis=0).sum()
    assert objective(X, corr, lam) == pytest.approx(nuc + lam * data, rel=1e-12)
    # map_block cuts the padding, graph_blocks keeps it.
    i, j = corr.pairs[0]
    assert map_block(X, corr.basis_sizes, i, j).shape == (corr.basis_sizes[j], corr.basis_sizes[i])
    assert np.array_equal(graph_blocks(X, corr)[0], X[j * 4 : j * 4 + 4, i * 4 : i * 4 + 4])


def test_truncated_svt_equals_dense_svt():
    rng = np.random.default_rng(3)
    n, r = 200, 12
    A = rng.standard_normal((n, r)) @ rng.standard_normal((r, n)) * 3
    A += 0.05 * rng.standard_normal((n, n))
    tau = 2.0
    dense = _svt(A, tau, None, rng=rng, dense=True)
    # A poor start (random, too small) must still reach the dense result: growth + passes.
    basis = rng.standard_normal((n, 5))
    for _ in range(30):
        trunc = _svt(A, tau, basis, rng=rng)
        basis = trunc.basis
    assert trunc.s.size == dense.s.size == r
    np.testing.assert_allclose(trunc.s, dense.s, rtol=1e-10)
    assert _rel(trunc.Z, dense.Z) < 1e-10


# ------------------------------------------------------------------------------------------
# admm and sdp reach the CVXPY optimum
# ------------------------------------------------------------------------------------------

SMALL = {
    "complete-K4": dict(n_shapes=4, basis_size=4, latent_dim=5, n_corr=6, outlier_fraction=0.2),
    "complete-unequal-K": dict(n_shapes=5, basis_size=np.array([4, 3, 4, 3, 4]), latent_dim=4,
                               n_corr=7, outlier_fraction=0.3),
    "knn-unequal-K": dict(n_shapes=5, basis_size=np.array([3, 4, 5, 4, 3]), latent_dim=5,
                          n_corr=8, outlier_fraction=0.25, pairs="knn", degree=2),
    "complete-K3-scaled-rows": dict(n_shapes=3, basis_size=3, latent_dim=4, n_corr=5,
                                    outlier_fraction=0.0, row_scale_spread=0.3),
}


@pytest.fixture(scope="module")
def cvxpy_refs():
    """CVXPY/Clarabel optima of the SMALL instances (solved once per module)."""
    out = {}
    for name, kw in SMALL.items():
        corr = planted_network(**kw, seed=1).corr
        out[name] = (corr, recover_maps(corr, method="cvxpy"))
    return out


@pytest.mark.parametrize("name", list(SMALL))
@pytest.mark.parametrize("method", ["admm", "sdp"])
def test_solvers_reach_cvxpy_optimum(cvxpy_refs, name, method):
    corr, ref = cvxpy_refs[name]
    assert ref.converged
    res = recover_maps(corr, method=method, tol=1e-6, max_iter=20000)
    assert res.converged, (res.primal_residual, res.dual_residual)
    gap = (res.objective - ref.objective) / ref.objective
    # The interior-point optimum is accurate to ~1e-9: a first-order method may sit above
    # it by its tolerance (measured 4e-9 .. 2e-6), never noticeably below.
    assert -1e-7 < gap < 1e-4
    assert res.objective == pytest.approx(
        objective(res.X, corr, res.lam, trace_weight=res.trace_weight), rel=1e-10
    )
    # The graph blocks are pinned by the data (measured agreement 1.5e-6 .. 4e-5).  The
    # diagonal and off-graph blocks see only the nuclear norm and on these tiny graphs
    # the minimizer is not unique there (measured up to 5e-2 apart at equal objective),
    # so the whole X is compared loosely.
    assert _rel(graph_blocks(res.X, corr), graph_blocks(ref.X, corr)) < 1e-3
    assert _rel(res.X, ref.X) < 0.1
    assert res.lam == ref.lam == default_lambda(corr)


# ------------------------------------------------------------------------------------------
# Planted partial-similarity networks
# ------------------------------------------------------------------------------------------

PLANTED = dict(basis_size=10, latent_dim=12, presence=0.75, n_corr=30, seed=3)
# Solutions compared with each other (or with the truth at the 1e-5 level) use a tighter
# tolerance than the default 1e-4, so that two runs agree to ~1e-6 and the bounds test the
# property, not the stopping rule.
TIGHT = 1e-5


@pytest.mark.parametrize("outliers", [0.0, 0.1, 0.2, 0.3])
def test_planted_recovery_is_exact_with_clean_inliers(outliers):
    """Noise-free inliers, outliers up to 30 %: (7) recovers the planted X exactly.

    Its minimizer is then the truth itself (the RPCA exact-recovery regime: the L2,1 term
    has a dead zone at zero residual), so the only error left is the ADMM stopping rule
    (relative residuals 1e-4 by default; measured map errors 4e-6 .. 1.2e-5 here, and
    3e-7 .. 1e-6 at tol 1e-5).  In particular the nuclear norm does NOT shrink X in this
    regime: the best scalar fit of the recovered blocks to the true ones is 1 to the same
    accuracy.
    """
    net = planted_network(16, outlier_fraction=outliers, **PLANTED)
    corr = net.corr
    L = net.Y.shape[1]
    res = recover_maps(corr)
    assert res.converged
    Xp, Tp = graph_blocks(res.X, corr), _true_blocks(net)
    err = _rel(Xp, Tp)
    logging.getLogger("fmapflow.network").info("outliers %.1f: map error %.2e", outliers, err)
    assert err < 1e-4
    scale = float(np.sum(Xp * Tp) / np.sum(Tp * Tp))
    assert abs(scale - 1.0) < 1e-4
    # The diagonal blocks (no data, only the nuclear norm) come out right as well.
    assert _rel(res.X, _true_X(net)) < 1e-4
    tight = recover_maps(corr, tol=TIGHT)
    assert _rel(graph_blocks(tight.X, corr), Tp) < 1e-5
    # Numerical rank = latent dimension, with a clear gap.
    s = np.linalg.svd(res.X, compute_uv=False)
    assert res.rank == L
    assert s[L - 1] > 0.1 * s[0]
    assert s[L] < 1e-8 * s[0]


def test_planted_recovery_with_noisy_inliers_shrinks_but_keeps_the_gap():
    """2 % Gaussian noise on the inliers: now the nuclear norm shrinks X.

    Measured (this instance): maps 1.1 % too small in the best-scale sense, map error
    1.3 % (the order of the noise), and the noise is absorbed partly by small extra
    singular values, 300x below the latent ones, so the latent dimension is still read off
    a gap.  The L2,1 weight cannot separate noise from signal the way it separates outliers.
    """
    net = planted_network(16, outlier_fraction=0.2, **PLANTED)
    corr = _with_inlier_noise(net.corr, 0.02)
    L = net.Y.shape[1]
    res = recover_maps(corr)
    assert res.converged
    Xp, Tp = graph_blocks(res.X, corr), _true_blocks(net)
    scale = float(np.sum(Xp * Tp) / np.sum(Xp * Xp))  # Tp ~ scale * Xp
    assert 1.0 < scale < 1.05  # shrunk, by at most a few percent
    assert _rel(Xp, Tp) < 0.05
    s = np.linalg.svd(res.X, compute_uv=False)
    assert s[L - 1] > 100 * s[L]


@pytest.fixture(scope="module")
def planted16():
    net = planted_network(16, outlier_fraction=0.2, **PLANTED)
    return net, recover_maps(net.corr, tol=TIGHT)


def test_single_precision_reaches_the_same_solution(planted16):
    """precision="single" keeps the per-pair arrays in float32 (~20 % faster at N = 30).

    Its accuracy floor is ~1e-7 relative, well below the default tolerance 1e-5.
    """
    net, ref = planted16
    res = recover_maps(net.corr, precision="single", tol=TIGHT)
    assert res.converged
    assert res.X.dtype == np.float64
    assert _rel(res.X, ref.X) < 1e-4
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    assert _rel(graph_blocks(res.X, net.corr), _true_blocks(net)) < 5e-5


def test_warm_start_from_own_state_stops_at_once(planted16):
    net, cold = planted16
    again = recover_maps(net.corr, warm_start=cold, tol=TIGHT)
    assert again.converged
    assert again.iterations <= 5  # the first residual test already passes
    assert _rel(again.X, cold.X) < 1e-6
    # The state carries the iteration: E = R a, V = R b column-wise.
    st = cold.state
    assert isinstance(st, AdmmState)
    assert st.E.shape == st.V.shape == net.corr.C.shape


def test_warm_and_cold_start_agree(planted16):
    net, cold = planted16
    corr = net.corr
    rng = np.random.default_rng(7)
    # From a perturbed matrix (duals unknown).
    X0 = cold.X + 0.05 * rng.standard_normal(cold.X.shape)
    warm = recover_maps(corr, warm_start=X0, tol=TIGHT)
    assert warm.converged
    assert _rel(warm.X, cold.X) < 5e-5
    assert warm.objective == pytest.approx(cold.objective, rel=1e-5)
    # From the solution of a smaller network (shapes 0..11), embedded.
    keep = np.arange(12)
    sel = np.flatnonzero(np.isin(corr.pairs, keep).all(axis=1))
    sub = PairCorrespondences(pairs=corr.pairs[sel], C=corr.C[sel], D=corr.D[sel],
                              basis_sizes=corr.basis_sizes[keep])
    small = recover_maps(sub)
    warm2 = recover_maps(corr, warm_start=embed_shapes(small.X, keep, 16, corr.K), tol=TIGHT)
    assert warm2.converged
    assert _rel(warm2.X, cold.X) < 5e-5


def test_padding_stays_zero_with_unequal_basis_sizes():
    ks = np.array([6, 8, 5, 8, 7, 4, 8, 6])
    net = planted_network(8, basis_size=ks, latent_dim=6, presence=0.8, n_corr=16,
                          outlier_fraction=0.1, seed=5)
    corr = net.corr
    K = corr.K
    pad = np.ones(8 * K, dtype=bool)
    for i, k in enumerate(ks):
        pad[i * K : i * K + k] = False
    for method, kw in [("admm", {}), ("sdp", {"max_iter": 300})]:
        res = recover_maps(corr, method=method, **kw)
        assert np.all(res.X[pad] == 0.0) and np.all(res.X[:, pad] == 0.0), method
        assert _rel(graph_blocks(res.X, corr), _true_blocks(net)) < 1e-3, method
        for i, j in corr.pairs[:3]:
            assert res.map(i, j).shape == (ks[j], ks[i])


def test_permuting_shapes_permutes_blocks(planted16):
    net, res = planted16
    corr = net.corr
    N, K = corr.n_shapes, corr.K
    perm = np.random.default_rng(2).permutation(N)  # shape i -> position perm[i]
    pcorr = PairCorrespondences(pairs=perm[corr.pairs], C=corr.C, D=corr.D,
                                basis_sizes=corr.basis_sizes[np.argsort(perm)])
    pres = recover_maps(pcorr, tol=TIGHT)
    assert pres.objective == pytest.approx(res.objective, rel=1e-6)
    X4 = res.X.reshape(N, K, N, K)
    P4 = pres.X.reshape(N, K, N, K)
    # Block (j, i) of X is block (perm[j], perm[i]) of the permuted solution.
    assert _rel(P4[np.ix_(perm, range(K), perm, range(K))], X4) < 5e-5


def test_tiny_lambda_gives_zero():
    """Below lambda_zero the nuclear norm wins: X* = 0 and the objective is lam sum ||d||."""
    corr = planted_network(6, basis_size=5, latent_dim=5, n_corr=10, seed=2).corr
    lam = 1e-3
    res = recover_maps(corr, lam=lam)
    assert res.converged and res.rank == 0
    assert np.all(res.X == 0)
    dsum = np.linalg.norm(corr.D, axis=1).sum()
    assert res.objective == pytest.approx(lam * dsum, rel=1e-12)


def test_max_iter_is_reported_honestly(caplog):
    corr = planted_network(10, basis_size=8, latent_dim=9, n_corr=20, outlier_fraction=0.2,
                           seed=0).corr
    with caplog.at_level(logging.WARNING, logger="fmapflow.network"):
        res = recover_maps(corr, max_iter=7)
    assert isinstance(res, RecoveryResult)
    assert not res.converged and res.iterations == 7
    assert "max_iter" in caplog.text
    for key in ("objective", "primal_residual", "dual_residual", "rho", "rank"):
        assert res.history[key].shape == (7,)
    sdp = recover_maps(corr, method="sdp", max_iter=3)
    assert not sdp.converged and sdp.iterations == 3 and sdp.history["mu"].shape == (3,)


def test_errors_are_clear():
    small = planted_network(3, basis_size=3, latent_dim=3, n_corr=4, seed=0).corr
    big = planted_network(7, basis_size=10, latent_dim=8, n_corr=12, seed=0).corr
    with pytest.raises(SolverError, match="small problems"):
        recover_maps(big, method="cvxpy")
    with pytest.raises(InputError, match="unknown method"):
        recover_maps(small, method="magic")
    with pytest.raises(InputError, match="warm_start"):
        recover_maps(small, method="sdp", warm_start=np.zeros((9, 9)))
    with pytest.raises(InputError, match="shape"):
        recover_maps(small, warm_start=np.zeros((4, 4)))
    with pytest.raises(InputError, match="lam"):
        recover_maps(small, lam=-1.0)
    with pytest.raises(InputError, match="unknown option.*mu0"):
        recover_maps(small, method="admm", mu0=0.1)
