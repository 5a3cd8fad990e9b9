"""Tests of the inter-latent initial map, problem (12) of the paper (section 3.2)."""

from __future__ import annotations

import numpy as np
import pytest

from fmapflow.errors import InputError
from fmapflow.network.interlatent import (
    InterlatentResult,
    interlatent_map,
    interlatent_objective,
    interlatent_problem,
)


def planted(
    *, P=20, K=30, Ll=20, Lk=25, m=60, outliers=0.2, noise=0.0, zero_cols=0.0, seed=0
):
    """Planted (12): orthonormal-row Y's, a planted Xbar, D from (11), outlier columns."""
    rng = np.random.default_rng(seed)

    def orth_rows(L):
        Q, _ = np.linalg.qr(rng.standard_normal((K, K)))
        return Q[:, :L].T  # (L, K), orthonormal rows

    Xbar = rng.standard_normal((Ll, Lk)) / np.sqrt(Lk)
    Yp = np.stack([orth_rows(Ll).T for _ in range(P)])  # Y_{j,l}^+ (P, K, Ll)
    Ys = np.stack([orth_rows(Lk) for _ in range(P)])  # Y_{i,k} (P, Lk, K)
    C = rng.standard_normal((P, K, m))
    D = Yp @ Xbar @ Ys @ C  # eq. (11)
    D += noise * rng.standard_normal(D.shape)
    bad = rng.random((P, m)) < outliers
    D = np.where(bad[:, None, :], rng.standard_normal(D.shape) * np.sqrt(Lk), D)
    if zero_cols:
        keep = rng.random((P, m)) >= zero_cols
        C = C * keep[:, None, :]
        D = D * keep[:, None, :]
    return Yp, Ys, C, D, Xbar


def test_problem_builder_and_objective():
    Yp, Ys, C, D, Xbar = planted(P=4, outliers=0.0)
    A, B, D2 = interlatent_problem(Yp, Ys, C, D)
    assert A.shape == (4, 30, 20) and B.shape == (4, 25, 60) and D2.shape == (4, 30, 60)
    np.testing.assert_allclose(B, Ys @ C)
    assert interlatent_objective(Xbar, A, B, D2) < 1e-9
    X = np.zeros_like(Xbar)
    expected = np.linalg.norm(D, axis=1).sum()
    assert interlatent_objective(X, A, B, D2) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("outliers", [0.2, 0.4])
def test_irls_recovers_planted_map_despite_outliers(outliers):
    Yp, Ys, C, D, Xbar = planted(P=30, outliers=outliers, seed=1)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    # Least squares is pulled away by the outliers; the L2,1 fit is not.
    ls = np.linalg.lstsq(
        np.concatenate([np.kron(A[p], B[p].T) for p in range(A.shape[0])]),
        np.concatenate([D[p].ravel() for p in range(A.shape[0])]),
        rcond=None,
    )[0].reshape(Xbar.shape)
    assert np.abs(ls - Xbar).max() > 0.05
    res = interlatent_map(A, B, D, tol=1e-9)
    assert isinstance(res, InterlatentResult)
    assert res.method == "irls" and res.converged and res.X.shape == (20, 25)
    assert np.abs(res.X - Xbar).max() < 1e-7
    assert res.objective <= interlatent_objective(Xbar, A, B, D) * (1 + 1e-9)
    assert 0.0 <= res.gap <= 1e-9


def test_irls_matches_cvxpy_small():
    # Noisy data: the optimum is not the planted map, a real comparison of optima.
    Yp, Ys, C, D, _ = planted(P=3, K=12, Ll=8, Lk=10, m=20, outliers=0.3, noise=0.05, seed=2)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    ir = interlatent_map(A, B, D, tol=1e-8)
    cv = interlatent_map(A, B, D, method="cvxpy")
    assert ir.converged and cv.method == "cvxpy"
    assert abs(ir.objective - cv.objective) <= 1e-6 * cv.objective
    # The certificate holds: irls is within its gap of the conic optimum.
    assert ir.objective - cv.objective <= ir.gap * ir.objective + 1e-9 * cv.objective
    np.testing.assert_allclose(ir.X, cv.X, atol=1e-4)


def test_irls_matches_cvxpy_scs_small():
    Yp, Ys, C, D, _ = planted(P=2, K=10, Ll=6, Lk=8, m=15, outliers=0.3, noise=0.05, seed=3)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    ir = interlatent_map(A, B, D)
    cv = interlatent_map(A, B, D, method="cvxpy", solver="SCS", tol=1e-8)
    assert abs(ir.objective - cv.objective) <= 1e-4 * cv.objective


def test_zero_columns_are_harmless():
    Yp, Ys, C, D, Xbar = planted(P=20, outliers=0.2, zero_cols=0.3, seed=4)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    zero = (np.abs(B).sum(axis=1) == 0) & (np.abs(D).sum(axis=1) == 0)
    assert zero.mean() > 0.2
    res = interlatent_map(A, B, D, tol=1e-9)
    assert res.converged and np.isfinite(res.X).all()
    assert np.abs(res.X - Xbar).max() < 1e-7
    # Dropping the zero columns does not change the objective.
    keep = ~zero
    Ak = [A[p] for p in range(A.shape[0])]
    obj = sum(
        np.linalg.norm(Ak[p] @ res.X @ B[p][:, keep[p]] - D[p][:, keep[p]], axis=0).sum()
        for p in range(A.shape[0])
    )
    assert res.objective == pytest.approx(obj, rel=1e-12)


def test_unseen_latent_dimension_stays_at_anchor():
    # Latent dimension 0 of L_k is excited by no B_p: column 0 of X is undetermined.
    Yp, Ys, C, D, Xbar = planted(P=10, outliers=0.1, seed=5)
    Ys[:, 0, :] = 0.0
    D = Yp @ (Xbar @ Ys) @ C
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    res = interlatent_map(A, B, D, tol=1e-9)
    assert res.converged and np.isfinite(res.X).all()
    np.testing.assert_allclose(res.X[:, 0], 0.0, atol=1e-8)
    np.testing.assert_allclose(res.X[:, 1:], Xbar[:, 1:], atol=1e-7)
    x0 = np.full_like(Xbar, 0.5)
    res0 = interlatent_map(A, B, D, tol=1e-9, x0=x0)
    np.testing.assert_allclose(res0.X[:, 0], 0.5, atol=1e-6)
    np.testing.assert_allclose(res0.X[:, 1:], Xbar[:, 1:], atol=1e-7)


def test_consistent_data_exact_fit():
    Yp, Ys, C, D, Xbar = planted(P=5, outliers=0.0, seed=6)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    res = interlatent_map(A, B, D)
    assert res.converged and res.iterations <= 3
    np.testing.assert_allclose(res.X, Xbar, atol=1e-9)


def test_warm_start_reduces_iterations():
    Yp, Ys, C, D, _ = planted(P=30, outliers=0.2, noise=0.01, seed=7)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    cold = interlatent_map(A, B, D, tol=1e-8)
    # A neighbouring problem (slightly perturbed data) warm-started from this solution.
    D2 = D + 1e-4 * np.random.default_rng(8).standard_normal(D.shape)
    cold2 = interlatent_map(A, B, D2, tol=1e-8)
    warm2 = interlatent_map(A, B, D2, tol=1e-8, x0=cold.X)
    assert warm2.converged and cold2.converged
    assert warm2.iterations < cold2.iterations
    assert warm2.objective == pytest.approx(cold2.objective, rel=1e-7)


def test_max_iter_reports_not_converged(caplog):
    Yp, Ys, C, D, _ = planted(P=10, outliers=0.3, noise=0.05, seed=9)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    res = interlatent_map(A, B, D, max_iter=1, tol=1e-12)
    assert not res.converged and res.iterations == 1
    assert "max_iter" in caplog.text


def test_input_errors():
    Yp, Ys, C, D, Xbar = planted(P=3, K=8, Ll=4, Lk=5, m=6, seed=10)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    with pytest.raises(InputError, match="same number of pairs"):
        interlatent_map(A[:2], B, D)
    with pytest.raises(InputError, match=r"D must be \(P, K, m\)"):
        interlatent_map(A, B, D[:, :-1])
    with pytest.raises(InputError, match="3-d"):
        interlatent_map(A[0], B, D)
    bad = B.copy()
    bad[1, 2, 3] = np.nan
    with pytest.raises(InputError, match="B has NaN"):
        interlatent_map(A, bad, D)
    with pytest.raises(InputError, match="x0 must be"):
        interlatent_map(A, B, D, x0=Xbar.T)
    with pytest.raises(InputError, match="unknown method"):
        interlatent_map(A, B, D, method="admm")
    with pytest.raises(InputError, match="unknown cvxpy solver"):
        interlatent_map(A, B, D, method="cvxpy", solver="ECOS")
    with pytest.raises(InputError, match="tol"):
        interlatent_map(A, B, D, tol=0.0)
    with pytest.raises(InputError, match="K differs"):
        interlatent_problem(Yp, Ys[:, :, :-1], C, D)
    with pytest.raises(InputError, match="X must be"):
        interlatent_objective(Xbar.T, A, B, D)


# -- shared target shapes: grouped A's and the matrix-free (CG) solver --------------------


def structured(*, S=3, T=3, P=None, K=10, L=12, m=15, outliers=0.2, noise=0.0, seed=0):
    """(12) as in the multi-level run: pairs of S source x T target shapes, A_p = Y_j^+ of
    the target (one per target shape), latent dimension L > K (Y_j is L x K)."""
    rng = np.random.default_rng(seed)

    def latent():
        Q, _ = np.linalg.qr(rng.standard_normal((L, K)))
        return Q * rng.uniform(0.5, 2.0, K)  # (L, K), not orthonormal

    Xbar = rng.standard_normal((L, L)) / np.sqrt(L)
    Yp = np.stack([np.linalg.pinv(latent()) for _ in range(T)])  # (T, K, L)
    Ys = np.stack([latent() for _ in range(S)])  # (S, L, K)
    pairs = np.array([(a, b) for a in range(S) for b in range(T)])
    if P is not None:
        pairs = pairs[np.sort(rng.choice(len(pairs), P, replace=False))]
    src, tgt = pairs[:, 0], pairs[:, 1]
    C = rng.standard_normal((len(pairs), K, m))
    B = Ys[src] @ C
    D = Yp[tgt] @ Xbar @ B + noise * rng.standard_normal((len(pairs), K, m))
    bad = rng.random((len(pairs), m)) < outliers
    D = np.where(bad[:, None, :], rng.standard_normal(D.shape) * np.sqrt(K), D)
    return Yp, tgt, B, D, Xbar


def test_shared_targets_are_grouped_and_target_argument_agrees():
    Yp, tgt, B, D, _ = structured(noise=0.05, seed=11)
    A = Yp[tgt]  # stacked, as interlatent_task builds it
    auto = interlatent_map(A, B, D, tol=1e-9, linear_solver="cg")
    assert auto.groups == 3 and auto.converged and auto.cg_iterations > 0
    given = interlatent_map(Yp, B, D, target=tgt, tol=1e-9, linear_solver="cg")
    assert given.groups == 3
    np.testing.assert_allclose(given.X, auto.X, atol=1e-9)
    # target=arange(P) turns the grouping off; the old dense path gives the same optimum.
    dense = interlatent_map(
        A, B, D, target=np.arange(len(tgt)), tol=1e-9, linear_solver="cholesky"
    )
    assert dense.groups == len(tgt) and dense.converged
    assert abs(dense.objective - auto.objective) <= 1e-9 * dense.objective
    np.testing.assert_allclose(dense.X, auto.X, atol=1e-6)
    assert interlatent_objective(auto.X, Yp, B, D, target=tgt) == pytest.approx(
        interlatent_objective(auto.X, A, B, D), rel=1e-13
    )


def test_shared_targets_cg_matches_cvxpy():
    # Noisy data, no column fits exactly: the optimum is a smooth point, certified by the
    # tangent dual (the default tol) within 1e-4 of the conic optimum.
    Yp, tgt, B, D, _ = structured(S=2, T=3, P=5, K=8, L=10, m=12, noise=0.05, seed=12)
    ir = interlatent_map(Yp, B, D, target=tgt, linear_solver="cg")
    ir9 = interlatent_map(Yp, B, D, target=tgt, linear_solver="cg", tol=1e-9)
    cv = interlatent_map(Yp[tgt], B, D, method="cvxpy")
    assert ir.converged and ir9.converged and 0.0 <= ir9.gap <= 1e-9 and ir.gap <= 1e-6
    assert abs(ir.objective - cv.objective) <= 1e-4 * cv.objective
    assert abs(ir9.objective - cv.objective) <= 1e-7 * cv.objective
    for res in (ir, ir9):  # the certificates hold
        assert res.objective - cv.objective <= res.gap * res.objective + 1e-9 * cv.objective
    np.testing.assert_allclose(ir9.X, cv.X, atol=1e-4)


def test_cg_and_dense_agree_on_planted_problem():
    Yp, Ys, C, D, Xbar = planted(P=20, Ll=15, Lk=15, outliers=0.2, noise=0.02, seed=13)
    A, B, D = interlatent_problem(Yp, Ys, C, D)
    cg = interlatent_map(A, B, D, tol=1e-9, linear_solver="cg")
    ch = interlatent_map(A, B, D, tol=1e-9, linear_solver="cholesky")
    assert cg.converged and ch.converged and cg.groups == 20
    assert abs(cg.objective - ch.objective) <= 1e-9 * ch.objective
    np.testing.assert_allclose(cg.X, ch.X, atol=1e-6)


def test_shared_targets_planted_recovery_at_run_size():
    # The multi-level run's size: 8 x 8 shapes, P = 60 pairs, K = 30, L = 40, m = 60.
    Yp, tgt, B, D, Xbar = structured(S=8, T=8, P=60, K=30, L=40, m=60, outliers=0.2, seed=14)
    res = interlatent_map(Yp[tgt], B, D, tol=1e-9)  # auto: grouped, CG
    assert res.groups == 8 and res.cg_iterations > 0
    assert res.converged and 0.0 <= res.gap <= 1e-9
    assert np.abs(res.X - Xbar).max() < 1e-7


def test_shared_targets_noisy_run_size_converges_quickly():
    Yp, tgt, B, D, Xbar = structured(
        S=8, T=8, P=60, K=30, L=40, m=60, outliers=0.2, noise=0.01, seed=15
    )
    res = interlatent_map(Yp[tgt], B, D)
    assert res.converged and res.gap <= 1e-6 and res.iterations <= 15
    assert np.abs(res.X - Xbar).max() < 0.05


def test_target_and_linear_solver_errors():
    Yp, tgt, B, D, _ = structured(seed=16)
    with pytest.raises(InputError, match="target must be an integer array"):
        interlatent_map(Yp, B, D, target=tgt[:-1])
    with pytest.raises(InputError, match="target must be an integer array"):
        interlatent_map(Yp, B, D, target=tgt.astype(float))
    with pytest.raises(InputError, match="target entries"):
        interlatent_map(Yp, B, D, target=tgt + 1)
    with pytest.raises(InputError, match="unknown linear_solver"):
        interlatent_map(Yp, B, D, target=tgt, linear_solver="lu")
