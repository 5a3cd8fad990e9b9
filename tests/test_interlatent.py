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
