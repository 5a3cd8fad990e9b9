"""The paper's solver of (7): ADMM on the dual of its SDP form (Supplemental section 1).

The alternating direction augmented Lagrangian method of Wen, Goldfarb, Yin 2010 on the
dual of the SDP form of (7), with a full eigendecomposition of the 2M x 2M matrix per
iteration.  Slow (seconds per iteration at the paper's size; benchmarks/README.md,
"Low-rank recovery"); the paper-faithful baseline.  The derivation is in :func:`_solve_sdp`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

from ..data import PairCorrespondences
from ..linalg import col_norms
from .common import RecoveryResult, _Blocks, _data_term, _sqnorm, _valid_index, log, objective


def _solve_sdp(
    corr: PairCorrespondences,
    lam: float,
    *,
    tol: float,
    max_iter: int,
    level: int,
    eps: float = 0.0,
    mu0: float = 0.1,
    mu_factor: float = 1.1,
    mu_max: float = 1.0,
    inner_max_iter: int = 20,
    inner_tol: float = 1e-8,
) -> RecoveryResult:
    """Alternating direction augmented Lagrangian method on the dual of the SDP form of (7).

    Derivation (our notation; M = N K, Xbar symmetric 2M x 2M).  With
    ``||X||_* = min 1/2 <I, Xbar>`` over ``Xbar = [[W1, X], [X^T, W2]] >= 0`` (Supplemental
    eq. 1), (7) divided by lam is

        min  sum_{p,k} ||y_pk|| + lam' <I, Xbar>   s.t.  A_p(Xbar) c_pk - d_pk = y_pk,
             Xbar >= 0,                                   lam' = 1 / (2 lam),

    where ``A_p(Xbar)`` is the block (j, M + i) of Xbar, i.e. X_ij.  In the space of
    symmetric matrices the adjoint is ``A_p^*(H) = (E_j H F_i^T + F_i H^T E_j^T) / 2``: H/2
    in block (j, M+i) and H^T/2 in block (M+i, j).  The Lagrangian (multipliers z_pk for
    the equalities, S >= 0 for the cone) gives the dual (Supplemental eq. 4)

        min sum <z_pk, d_pk>  s.t.  S = G(Z) := lam' I + sum_p A_p^*(Z_p C_p^T),
        ||z_pk|| <= 1,  S >= 0,

    whose augmented Lagrangian with multiplier Xbar and penalty 1/(2 mu) is minimized
    alternately (Wen et al. 2010):

    * Z-step (Supplemental eq. 6), separable per pair because the blocks A_p^* touches are
      disjoint:  ``min <Z_p, D_p - X_p C_p> + 1/(4 mu) ||2 S_p - Z_p C_p^T||_F^2`` over
      column norms <= 1, with S_p the block (j, M+i) of S.  (The factor 1/(4 mu) and the 2
      come from the symmetric adjoint: the pair appears in two blocks, each with H/2.)
      Solved by FISTA with adaptive restart (O'Donoghue & Candes 2015) on all pairs at
      once, projected onto the balls column-wise, warm-started from the previous Z (the
      paper used a barrier method on the dual of this QP).  The step is inexact: at most
      ``inner_max_iter`` (20) FISTA steps.  Measured: 20 steps give the same outer
      iteration count and optimum (to 1e-7) as 200, at a tenth of the cost; the inner
      problem changes little between outer iterations, so the warm start carries the
      accuracy (inexact ADMM).
    * S- and Xbar-step (Supplemental eq. 7): ``W = G(Z) - mu Xbar``;  with the full
      eigendecomposition ``W = W_+ + W_-``:  ``S = W_+``,  ``Xbar <- -W_- / mu``.
    * ``mu <- min(mu_factor * mu, mu_max)`` (paper: mu0 = 0.1, factor 1.1, no cap).  The
      cap is ours: 1/mu is the step of the multiplier Xbar, and with mu growing without
      bound the steps form a convergent geometric series and Xbar freezes before the
      optimum (with ``mu_max = 1`` X converges where without the cap it stalls
      percent-level off).
      The supplemental calls mu "decaying" while its rule grows it; we follow the rule.

    Stopping: relative dual infeasibility ``||S - G(Z)|| / (1 + ||G(Z)||)`` and relative
    duality gap ``|p - d| / (1 + |p| + |d|)`` (primal p = sum ||X_p C_p - D_p||_{2,1} +
    lam' tr Xbar, dual d = -sum <Z_p, D_p>) both below ``tol``.  They are reported as
    ``primal_residual`` and ``dual_residual`` respectively (named after the ADMM on the
    dual problem: the first is the residual of its equality constraint).
    """
    sp = _SdpProblem(corr, lam, eps)
    M = sp.M
    Xbar = np.zeros((2 * M, 2 * M))
    S = np.zeros((2 * M, 2 * M))
    Z = np.zeros_like(sp.C)
    mu = float(mu0)
    hist = {
        k: []
        for k in (
            "objective", "dual_objective", "primal_residual", "dual_residual", "mu",
            "inner_iterations",
        )
    }
    converged = False
    rp = gap = math.nan
    it = 0
    for it in range(1, max_iter + 1):
        Z, n_inner = sp.z_step(Z, Xbar, S, mu, max_iter=inner_max_iter, tol=inner_tol)
        G = sp.dual_matrix(Z)
        Xbar_new, S = sp.cone_step(G, Xbar, mu)
        # Dual infeasibility of (4): ||S - G|| = mu ||Xbar_new - Xbar||.
        rp = mu * math.sqrt(_sqnorm(Xbar_new - Xbar)) / (1.0 + math.sqrt(_sqnorm(G)))
        Xbar = Xbar_new
        pobj, dobj = sp.objectives(Xbar, Z)
        gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        hist["objective"].append(lam * pobj)
        hist["dual_objective"].append(lam * dobj)
        hist["primal_residual"].append(rp)
        hist["dual_residual"].append(gap)
        hist["mu"].append(mu)
        hist["inner_iterations"].append(n_inner)
        if it % 10 == 0 or it == 1:
            log.log(
                level,
                "sdp it %4d: p %.8g d %.8g  infeas %.2e gap %.2e  mu %.3g inner %d",
                it, lam * pobj, lam * dobj, rp, gap, mu, n_inner,
            )
        if rp <= tol and gap <= tol:
            converged = True
            break
        mu = min(mu * mu_factor, mu_max)
    if not converged:
        log.warning(
            "sdp stopped at max_iter=%d before convergence (infeas %.2e, gap %.2e)",
            max_iter, rp, gap,
        )
    X = np.array(Xbar[:M, M:])
    return RecoveryResult(
        X=X,
        objective=objective(X, corr, lam, trace_weight=eps),
        iterations=it,
        converged=converged,
        primal_residual=rp,
        dual_residual=gap,
        history={k: np.asarray(v) for k, v in hist.items()},
        time=0.0,
        method="sdp",
        lam=lam,
        basis_sizes=corr.basis_sizes.copy(),
    )


class _SdpProblem:
    """Constant data of the SDP-ADMM and its three steps (see :func:`_solve_sdp`)."""

    def __init__(self, corr: PairCorrespondences, lam: float, eps: float):
        N, K = corr.n_shapes, corr.K
        self.M = M = N * K
        self.eps = eps
        C = corr.C
        self.C, self.D = C, corr.D
        self.CT = np.ascontiguousarray(C.transpose(0, 2, 1))
        self.blk = _Blocks(corr)
        valid = _valid_index(corr)
        # Rows/columns of Xbar that belong to a basis (the eigendecomposition is cut to
        # them), and the diagonal of its X block.
        self.idx = np.arange(2 * M) if valid is None else np.concatenate([valid, M + valid])
        self.dv = np.arange(M) if valid is None else valid
        self.lamp = 1.0 / (2.0 * lam)
        # Lipschitz constants of the Z-step gradients: ||C_p||_2^2 / (2 mu).
        c2 = np.linalg.norm(C, ord=2, axis=(1, 2)) ** 2
        self.c2 = np.maximum(c2, 1e-300)[:, None, None]

    def z_step(
        self, Z: np.ndarray, Xbar: np.ndarray, S: np.ndarray, mu: float, *, max_iter: int,
        tol: float,
    ) -> tuple[np.ndarray, int]:
        """The ball-constrained QP of the Z-step, warm-started at Z (Supplemental eq. 6)."""
        M, blk = self.M, self.blk
        Xp = blk.gather(Xbar[:M, M:])
        Sp = blk.gather(S[:M, M:])
        return _ball_qp(
            Z, self.D - Xp @ self.C, 2.0 * Sp, self.C, self.CT, mu, self.c2,
            max_iter=max_iter, tol=tol,
        )

    def dual_matrix(self, Z: np.ndarray) -> np.ndarray:
        """``G(Z) = lam' I + sum_p A_p^*(Z_p C_p^T)`` (with the trace tie-break), 2M x 2M."""
        M, dv, lamp, eps = self.M, self.dv, self.lamp, self.eps
        H = Z @ self.CT  # (P, K, K): Z_p C_p^T
        G = np.zeros((2 * M, 2 * M))
        G[np.diag_indices(2 * M)] = lamp
        g12 = np.zeros((M, M))
        self.blk.scatter(g12, 0.5 * H)
        G[:M, M:] = g12
        G[M:, :M] = g12.T
        if eps:
            # -eps tr(X) = -(eps/2) <J, Xbar>: the cost lam' I becomes lam' (I - eps J).
            G[dv, M + dv] -= lamp * eps
            G[M + dv, dv] -= lamp * eps
        return G

    def cone_step(
        self, G: np.ndarray, Xbar: np.ndarray, mu: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """S- and Xbar-step (Supplemental eq. 7): ``S = W_+``, ``Xbar_new = -W_- / mu``."""
        idx = self.idx
        W = G - mu * Xbar
        Wv = W[np.ix_(idx, idx)]
        w, Q = sla.eigh(Wv, overwrite_a=True, check_finite=False)
        neg = w < 0
        Qn = Q[:, neg]
        Xnew_v = -(Qn * (w[neg] / mu)) @ Qn.T
        Xbar_new = np.zeros_like(Xbar)
        Xbar_new[np.ix_(idx, idx)] = Xnew_v
        # S = W_+ = W - W_- = W + mu Xbar_new (outside idx, W is lam' I and PSD).
        return Xbar_new, W + mu * Xbar_new

    def objectives(self, Xbar: np.ndarray, Z: np.ndarray) -> tuple[float, float]:
        """Primal value at Xbar and dual value at Z, both of (7) divided by lam."""
        M, dv = self.M, self.dv
        Xp = self.blk.gather(Xbar[:M, M:])
        pobj = _data_term(Xp, self.C, self.D) + self.lamp * (
            float(np.trace(Xbar)) - 2.0 * self.eps * float(Xbar[dv, M + dv].sum())
        )
        dobj = -float(np.einsum("pkm,pkm->", Z, self.D))
        return pobj, dobj


def _project_balls(Z: np.ndarray) -> np.ndarray:
    """Project every column of stacked (P, K, m) onto the unit 2-norm ball."""
    nrm = col_norms(Z)
    return Z / np.maximum(nrm, 1.0)[:, None, :]


def _ball_qp(
    Z0: np.ndarray,
    B: np.ndarray,
    T: np.ndarray,
    C: np.ndarray,
    CT: np.ndarray,
    mu: float,
    c2: np.ndarray,
    *,
    max_iter: int,
    tol: float,
) -> tuple[np.ndarray, int]:
    """Solve ``min <Z, B> + 1/(4 mu) ||T - Z C^T||^2 s.t. ||z_k|| <= 1`` for all pairs.

    Accelerated projected gradient (FISTA) with gradient-based adaptive restart; step
    ``2 mu / ||C_p||_2^2`` per pair.  Stops when the relative step
    ``||Z+ - Z|| / max(1, ||Z||)`` is below ``tol``.

    Parameters
    ----------
    Z0 : (P, K, m) warm start.  B : (P, K, m) linear term.  T : (P, K, K).
    C : (P, K, m), CT : (P, m, K).  c2 : (P, 1, 1) squared spectral norms of C_p.

    Returns
    -------
    Z : (P, K, m), and the number of iterations used.
    """
    lin = B - (T @ C) / (2.0 * mu)  # constant part of the gradient
    step = 2.0 * mu / c2
    x = _project_balls(Z0)
    y = x
    t = 1.0
    used = 0
    for k in range(1, max_iter + 1):
        used = k
        grad = lin + ((y @ CT) @ C) / (2.0 * mu)
        x_new = _project_balls(y - step * grad)
        dx = x_new - x
        # Restart when the momentum points uphill (O'Donoghue & Candes 2015).
        if float(np.einsum("pkm,pkm->", y - x_new, dx)) > 0.0:
            t = 1.0
            y = x_new
        else:
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            y = x_new + ((t - 1.0) / t_new) * dx
            t = t_new
        x = x_new
        if math.sqrt(_sqnorm(dx)) <= tol * max(1.0, math.sqrt(_sqnorm(x))):
            break
    return x, used
