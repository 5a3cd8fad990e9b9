"""The default solver of (12): iteratively reweighted least squares (IRLS) in numpy.

The entry point is :func:`fmapflow.network.interlatent.interlatent_map`; this module holds
the solver (:func:`_solve_irls`), the grouped normal equations (:class:`_Normal`) and the
duality-gap certificates.

Each iteration minimizes the weighted quadratic
``sum_p sum_c w_pc ||A_p X b_pc - d_pc||^2`` with ``w_pc = 1 / max(||r_pc||, eps)``; that
is the majorize-minimize step of the Huber-smoothed objective, so the smoothed objective
decreases monotonically.  ``eps`` is annealed by 10 per iteration from the median
residual down to a floor (1e-12 times the mean column norm of D).

Shared targets.  In the multi-level run the P = 60 pairs come from 8 x 8 shapes and
``A_p = Y_j^+`` depends only on the target shape j: exactly equal A_p's are grouped
(or given once, ``A`` of shape (J, K, L_l) with ``target``), so the normal operator
is ``X -> sum_j G_j X M_j`` with ``G_j = A_j^T A_j`` and
``M_j = sum_{t(p)=j} B_p W_p B_p^T`` -- J ~ 8 terms instead of P.

Linear solves (``linear_solver``).  "cholesky": the (L_l L_k)^2 normal matrix
``sum_j G_j (x) M_j`` is assembled and factored (~0.1 s per factorization at L = 40).
"cg" (the "auto" choice when L_l L_k > 400): matrix-free preconditioned conjugate
gradients on X, warm-started from the previous iterate, to relative residual 1e-13; the
preconditioner is the nearest Kronecker product ``G* (x) M*`` of the operator (exact for
J = 1), inverted by eigendecompositions; ~10-20 CG iterations of ~0.1 ms per IRLS step.

Stopping.  Once the relative objective change is below ``tol`` the duality gap is
certified (see ``interlatent_map``) with, cheapest first: the projection of ``W R`` onto
the dual equality, the same with the exactly fitted columns freed, and the tangent dual
of :func:`_tangent_gap` (unit residual directions corrected orthogonally to themselves, by
a Newton-type PCG solve), whose gap is of the order of the true -- quadratic --
suboptimality instead of the linear stationarity residual; it certifies tol = 1e-6
several iterations earlier on real inter-latent problems, where no column fits exactly.
Every candidate is a feasible dual point up to the residual of its linear solve, which is
charged to the gap (``||E||_F ||X||_F``).

Inter-latent problems of a multi-level run (P = 60, K = 30, L = 30-36, 8 targets) take
6-10 iterations to a certified tol = 1e-6; slowly converging cases (no column fits
exactly, tight tol) need ~25 iterations for tol = 1e-9.  Timings: benchmarks/README.md
("Inter-latent problem", bench_interlatent).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import scipy.linalg as sla

from ..errors import SolverError
from .linalg import col_norms, pcg

log = logging.getLogger("fmapflow.network")

#: Relative duality gap above which an unconverged solve is logged as a warning (below it,
#: at INFO: a stall at the eps floor that far from tol still gives a usable map).
WARN_GAP = 0.05


class _Normal:
    """Weighted normal equations of (12), grouped by distinct A.

    ``Au`` (J, K, L_l) are the distinct A's and ``t`` (P,) the index of each pair's, so
    that the normal operator is ``X -> sum_j G_j X M_j`` with ``G_j = Au_j^T Au_j`` and
    ``M_j = sum_{t(p) = j} B_p W_p B_p^T``.  In vec(X) (row-major, index a L_k + b) it is
    ``H = sum_j G_j (x) M_j``.
    """

    def __init__(self, Au: np.ndarray, t: np.ndarray, B: np.ndarray, D: np.ndarray):
        self.Au, self.t, self.B, self.D = Au, t, B, D
        self.J, _, self.Ll = Au.shape
        self.P, self.Lk = B.shape[0], B.shape[1]
        self.n = self.Ll * self.Lk
        self.G = Au.transpose(0, 2, 1) @ Au  # (J, L_l, L_l)
        self.Gflat = self.G.reshape(self.J, -1)
        self.Ggram = self.Gflat @ self.Gflat.T
        self.trG = np.trace(self.G, axis1=1, axis2=2)
        self.AtD = Au.transpose(0, 2, 1)[t] @ D  # (P, L_l, m)
        self.BT = np.ascontiguousarray(B.transpose(0, 2, 1))
        self.Auflat = Au.reshape(-1, self.Ll)  # (J K, L_l)
        self.ind = np.zeros((self.J, self.P))
        self.ind[t, np.arange(self.P)] = 1.0
        # B concatenated group by group, (L_k, P m), for one syrk per M_j.
        self.perm = np.argsort(t, kind="stable")
        self.Bcat = np.ascontiguousarray(B[self.perm].transpose(1, 0, 2).reshape(self.Lk, -1))
        m = B.shape[2]
        ends = np.cumsum(np.bincount(t, minlength=self.J)) * m
        self.spans = list(zip(np.r_[0, ends[:-1]].tolist(), ends.tolist(), strict=True))
        self.AtDcat = np.ascontiguousarray(
            self.AtD[self.perm].transpose(1, 0, 2).reshape(self.Ll, -1)
        )
        self._prec_G: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- the weighted system -----------------------------------------------------------
    def terms(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``M_j`` (J, L_k, L_k) and rhs ``sum_p A_p^T D_p W_p B_p^T`` (L_l, L_k)."""
        sw = np.sqrt(w[self.perm].ravel())
        Bs = self.Bcat * sw
        Mj = np.empty((self.J, self.Lk, self.Lk))
        for j, (a, b) in enumerate(self.spans):
            Bj = Bs[:, a:b]
            Mj[j] = Bj @ Bj.T
        rhs = (self.AtDcat * sw) @ Bs.T
        return Mj, rhs

    def ridge_delta(self, Mj: np.ndarray, ridge: float) -> float:
        tr = float(self.trG @ np.trace(Mj, axis1=1, axis2=2))
        return ridge * max(tr / self.n, np.finfo(float).tiny)

    def dense(self, Mj: np.ndarray) -> np.ndarray:
        """H (n, n): ``H[(a, b), (c, d)] = sum_j G_j[a, c] M_j[b, d]``."""
        Ll, Lk = self.Ll, self.Lk
        return (self.Gflat.T @ Mj.reshape(self.J, -1)).reshape(Ll, Ll, Lk, Lk).transpose(
            0, 2, 1, 3
        ).reshape(self.n, self.n)

    def apply(self, X: np.ndarray, Mj: np.ndarray, delta: float) -> np.ndarray:
        return ((self.G @ X) @ Mj).sum(axis=0) + delta * X

    def solve(
        self, Mj: np.ndarray, rhs: np.ndarray, delta: float, X0: np.ndarray, mode: str,
        cg_tol: float, stats: dict,
    ) -> np.ndarray:
        """Solve ``sum_j G_j X M_j + delta X = rhs`` (Cholesky of H, or PCG from X0)."""
        if mode == "cholesky":
            H = self.dense(Mj)
            x = sla.cho_solve(_factor_spd(H, delta), rhs.ravel(), check_finite=False)
            return x.reshape(self.Ll, self.Lk)
        return _cg(
            lambda X: self.apply(X, Mj, delta), rhs, X0, self.preconditioner(Mj, delta),
            cg_tol, stats,
        )

    def preconditioner(self, Mj: np.ndarray, delta: float):
        """Inverse of the nearest Kronecker product ``G* (x) M* + delta I`` of H.

        ``H = sum_j vec(G_j) vec(M_j)^T`` after the Van Loan-Pitsianis rearrangement, a
        rank-J matrix; ``G* = sum a_j G_j``, ``M* = sum b_j M_j`` is its best rank-1
        approximation (alternating least squares on the J x J Gram matrices), computed at
        the first call; later calls keep G* (and its eigendecomposition) and update
        ``M* = sum_j b_j M_j`` with the same b (the best M* for that G*).  One term
        (J = 1) is solved exactly; ``G* X M* + delta X = R`` costs one L_k x L_k
        eigendecomposition per system.
        """
        J = self.J
        if self._prec_G is not None:
            b, lam, Q = self._prec_G
        else:
            Mflat = Mj.reshape(J, -1)
            Mgram = Mflat @ Mflat.T
            a = np.ones(J)
            b = np.ones(J)
            for _ in range(4 if J > 1 else 1):
                b = self.Ggram @ a / max(float(a @ self.Ggram @ a), np.finfo(float).tiny)
                a = Mgram @ b / max(float(b @ Mgram @ b), np.finfo(float).tiny)
            lam, Q = np.linalg.eigh(np.tensordot(a, self.G, 1))
            # with G* fixed, the best M* for it is sum_j b_j M_j, b = Ggram a / a'Ggram a
            b = self.Ggram @ a / max(float(a @ self.Ggram @ a), np.finfo(float).tiny)
            self._prec_G = (b, lam, Q)
        sig, S = np.linalg.eigh(np.tensordot(b, Mj, 1))
        den = np.outer(np.maximum(lam, 0.0), np.maximum(sig, 0.0)) + delta
        den = np.maximum(den, 1e-14 * max(float(den.max()), np.finfo(float).tiny))
        QT, ST = Q.T, S.T

        def prec(R: np.ndarray) -> np.ndarray:
            return Q @ (((QT @ R) @ S) / den) @ ST

        return prec

    # -- residuals and the adjoint -----------------------------------------------------
    def residual(self, X: np.ndarray) -> np.ndarray:
        return self.apply_A(X) - self.D

    def apply_A(self, X: np.ndarray) -> np.ndarray:
        """``A_p X B_p`` for every p, (P, K, m)."""
        return (self.Au @ X)[self.t] @ self.B

    def adjoint(self, Gd: np.ndarray) -> np.ndarray:
        """``sum_p A_p^T Gd_p B_p^T`` (L_l, L_k)."""
        F = (self.ind @ (Gd @ self.BT).reshape(self.P, -1)).reshape(self.J, -1, self.Lk)
        return self.Auflat.T @ F.reshape(-1, self.Lk)


def _cg(op, b: np.ndarray, x: np.ndarray, prec, tol: float, stats: dict) -> np.ndarray:
    """PCG on matrices from x to ``||r|| <= tol ||b||``, counting iterations in ``stats["cg"]``.

    Stops early when the residual stagnates (no new minimum for 20 iterations) and returns
    the iterate of least residual; recomputes the residual every 50 iterations.
    """
    x, k = pcg(op, b, prec=prec, x0=x, rtol=tol, stall=20, refresh_every=50)
    stats["cg"] = stats.get("cg", 0) + k
    return x


def _factor_spd(H: np.ndarray, delta: float):
    """Cholesky factor of ``H + delta I`` (H is overwritten), growing delta if needed."""
    n = H.shape[0]
    diag = np.arange(n)
    base = H[diag, diag].copy()
    scale = max(float(base.mean()), np.finfo(float).tiny)
    for _ in range(10):
        H[diag, diag] = base + delta
        try:
            return sla.cho_factor(H, lower=False, check_finite=False, overwrite_a=False)
        except np.linalg.LinAlgError:
            delta = max(delta * 100.0, 1e-14 * scale)
    raise SolverError("interlatent irls: the normal equations are not positive definite")


def _solve_irls(
    nrm: _Normal,
    *,
    tol: float,
    max_iter: int,
    x0: np.ndarray | None,
    ridge: float,
    level: int,
    mode: str,
    eps_decay: float = 0.1,
    eps_min_rel: float = 1e-12,
    cg_tol: float = 1e-13,
) -> tuple[np.ndarray, int, bool, float, int]:
    """IRLS with eps continuation and a duality-gap stop (see ``interlatent_map``).

    Step: ``X+ = argmin sum w_pc ||A_p X b_pc - d_pc||^2 + delta ||X - X_prev||^2`` with
    ``w = 1/max(||r||, eps)``, then ``eps <- max(eps_decay eps, eps_min)``; the step is
    solved by Cholesky of the dense normal matrix or by PCG warm-started at X_prev
    (``mode``), to relative residual ``cg_tol``.

    Stop: the gap of the dual point ``G = W R+`` (its residual in the dual equality
    accounted for, see :func:`_gap`), then -- once it, or eps reaching its floor, and the
    relative objective change are below ``tol`` -- the certified gap of
    :func:`_certified_gap` (normally once).  Three failed certifications at the eps floor
    stop the loop with ``converged=False``.  Returns (X, iterations, converged, gap, CG
    iterations).
    """
    Ll, Lk = nrm.Ll, nrm.Lk
    B, D = nrm.B, nrm.D
    P, m = B.shape[0], B.shape[2]
    stats: dict = {}
    dnorm = col_norms(D)
    live = (dnorm > 0) | (col_norms(B) > 0)
    nz = dnorm > 0
    # Scale of the data: mean norm of the non-zero columns of D (1 if D == 0).
    dscale = float(dnorm[nz].mean()) if nz.any() else 1.0
    eps_min = eps_min_rel * dscale
    tiny = np.finfo(float).tiny
    if x0 is None:
        # Least-squares start (unit weights); the ridge keeps unseen components at 0.
        Mj, rhs0 = nrm.terms(np.ones((P, m)))
        d0 = nrm.ridge_delta(Mj, ridge)
        X = nrm.solve(Mj, rhs0, d0, np.zeros((Ll, Lk)), mode, cg_tol, stats)
    else:
        X = x0.copy()
    R = nrm.residual(X)
    r = col_norms(R)
    # Start eps at a typical residual of the live columns.
    eps = max(float(np.median(r[live])) if live.any() else 0.0, eps_min)
    f_prev = float(r.sum())
    gap = math.inf
    converged = False
    stalled = 0
    best = math.inf
    # Certify once the relative objective change is below ``trigger``; the (costlier)
    # tangent certificate once it is below ``tangent_trigger`` (it is typically ~30 times
    # the change, measured on real inter-latent problems).
    trigger, tangent_trigger = tol, tol / 20.0
    it = 0
    for it in range(1, max_iter + 1):
        X, R, r, w = _irls_step(nrm, X, r, eps, ridge, mode, cg_tol, stats)
        f = float(r.sum())
        change = abs(f_prev - f) / max(f, tiny)
        f_prev = f
        if f <= 1e-13 * dscale * P * m:
            # Exact fit (consistent data): optimal, the relative gap is meaningless.
            converged, gap = True, 0.0
            break
        # Cheap gap (a trigger only): G = W R is dual feasible up to the ridge term and
        # the solve residual, which are ignored here.
        G = R * w[:, None, :]
        gap = _gap(nrm, f, G, None)
        if it == 1 or it % 10 == 0:
            log.log(
                level, "irls it %3d: objective %.12g gap %.2e change %.2e eps %.2e",
                it, f, gap, change, eps,
            )
        if change <= trigger:
            stuck = eps <= eps_min and stalled >= 2  # before giving up, try it anyway
            gap, tgap = _certify(
                nrm, f, G, R, r, X, live=live, eps=eps, dscale=dscale, tol=tol,
                tangent=change <= tangent_trigger or stuck, ridge=ridge, mode=mode,
                stats=stats,
            )
            if tgap is not None:
                # It shrinks like the objective change: retry once that has fallen by
                # tgap / tol.
                tangent_trigger = change * tol / max(tgap, tol)
            if gap <= tol:
                converged = True
                break
            # Stalled: at the eps floor without halving the certified gap.
            stalled = stalled + 1 if (eps <= eps_min and gap > 0.5 * best) else 0
            best = min(best, gap)
            if stalled >= 3 and stuck:
                break
        eps = max(eps * eps_decay, eps_min)
    if not converged:
        # A stall at the eps floor with a small certified gap is a usable initial map
        # (12): worth a warning only when the certificate leaves much on the table.
        log.log(
            logging.WARNING if not gap <= WARN_GAP else logging.INFO,
            "interlatent irls stopped after %d iterations (max_iter=%d) before "
            "convergence (gap %.2e, tol %.1e)", it, max_iter, gap, tol,
        )
    return X, it, converged, gap, stats.get("cg", 0)


def _irls_step(
    nrm: _Normal, X: np.ndarray, r: np.ndarray, eps: float, ridge: float, mode: str,
    cg_tol: float, stats: dict,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One reweighted, ridge-anchored least-squares step from X (residual norms r).

    Returns the new X, its residuals R (P, K, m) and column norms r (P, m), and the
    weights w (P, m) of the step.
    """
    w = 1.0 / np.maximum(r, eps)
    Mj, rhs = nrm.terms(w)
    delta = nrm.ridge_delta(Mj, ridge)
    X = nrm.solve(Mj, rhs + delta * X, delta, X, mode, cg_tol, stats)
    R = nrm.residual(X)
    return X, R, col_norms(R), w


def _certify(
    nrm: _Normal, f: float, G: np.ndarray, R: np.ndarray, r: np.ndarray, X: np.ndarray, *,
    live: np.ndarray, eps: float, dscale: float, tol: float, tangent: bool, ridge: float,
    mode: str, stats: dict,
) -> tuple[float, float | None]:
    """Certified relative gap at X: the certificates of the module docstring, cheapest first.

    Each is a valid bound; the next is tried only while the best is above ``tol``, the
    tangent one only if ``tangent``.  Returns the best gap and the tangent gap (None when
    it was not computed).
    """
    gap = _certified_gap(nrm, f, G, X, np.ones(r.shape, dtype=bool), ridge, mode, stats)
    if gap > tol:
        gap = min(gap, _certified_gap(nrm, f, G, X, live & (r <= eps), ridge, mode, stats))
    tgap = None
    if gap > tol and tangent:
        free = ~live | (r <= max(eps, 1e-8 * dscale))
        tgap = _tangent_gap(nrm, f, R, r, X, free, ridge, stats)
        gap = min(gap, tgap)
    return gap, tgap


def _gap(nrm: _Normal, f: float, G: np.ndarray, X: np.ndarray | None) -> float:
    """Relative duality gap of (12) at primal value f for the dual direction G.

    The dual of (12) is ``max -<G, D>`` over ``||g_pc|| <= 1`` and
    ``E(G) = sum_p A_p^T G_p B_p^T = 0``; G is scaled into the balls here.  Given X, a
    residual E != 0 (round-off, solve tolerance) enters the Lagrangian bound
    ``f(X*) >= -<G, D> + <E, X*>`` as ``-||E||_F ||X||_F`` (X* ~ X to first order);
    ``X=None`` ignores it.
    """
    s = max(1.0, float(col_norms(G).max()))
    dual = -float(np.einsum("pkm,pkm->", G, nrm.D))
    if X is not None:
        dual -= float(np.linalg.norm(nrm.adjoint(G))) * float(np.linalg.norm(X))
    return max(f - dual / s, 0.0) / max(f, np.finfo(float).tiny)


def _certified_gap(
    nrm: _Normal, f: float, G: np.ndarray, X: np.ndarray, mask: np.ndarray, ridge: float,
    mode: str, stats: dict,
) -> float:
    """Relative gap of a dual point made feasible by a least-norm correction.

    The columns in ``mask`` are replaced by ``g_pc = (G_p - A_p Lam B_p)_c`` (masked
    columns of G first zeroed unless every column is masked), where Lam solves
    ``sum_{c in mask} (A_p^T A_p) Lam (b_pc b_pc^T) = sum_p A_p^T G_p B_p^T``, so that
    ``sum_p A_p^T G_p B_p^T = 0`` up to the solve residual, which :func:`_gap` accounts
    for; it then scales G into the unit balls.
    With every column masked this is the orthogonal projection of G onto the dual
    equality (right when eps is above round-off), with the columns in the quadratic
    region of the smoothing masked it recomputes their duals from the others (right when
    their residuals are at round-off and ``r / eps`` is noise).
    """
    if not mask.any():
        return math.inf
    Gm = G.copy()
    if not mask.all():
        Gm[np.broadcast_to(mask[:, None, :], G.shape)] = 0.0
    S = nrm.adjoint(Gm)
    Mj, _ = nrm.terms(mask.astype(float))
    delta = nrm.ridge_delta(Mj, ridge)
    Lam = nrm.solve(Mj, S, delta, np.zeros_like(S), mode, 1e-15, stats)
    Gm -= nrm.apply_A(Lam) * mask[:, None, :]
    return _gap(nrm, f, Gm, X)


def _tangent_gap(
    nrm: _Normal, f: float, R: np.ndarray, r: np.ndarray, X: np.ndarray, free: np.ndarray,
    ridge: float, stats: dict, cg_tol: float = 1e-11,
) -> float:
    """Relative gap of the dual point ``u_pc = r_pc / ||r_pc||`` corrected in the tangent
    spaces of the unit spheres.

    The columns not in ``free`` start at their unit residual directions ``u_pc`` (the
    subgradient of (12) at X), the ``free`` ones (residual ~ 0, dual anywhere in the ball)
    at 0.  The correction ``g_pc = u_pc - P_pc (A_p Lam B_p)_c`` with
    ``P_pc = I - u_pc u_pc^T`` (identity on free columns) makes
    ``sum_p A_p^T G_p B_p^T = 0``: Lam solves the Newton-type system
    ``sum_p A_p^T P_p(A_p Lam B_p) B_p^T = sum_p A_p^T U_p B_p^T`` by PCG (operator: the
    unit-weight Kronecker sum minus a term of rank one per column, through two
    (L, P m) products).  As the correction is orthogonal to u_pc,
    ``||g_pc||^2 = 1 + ||delta_pc||^2``: scaling into the balls costs only
    O(||delta||^2), so this gap is of the order of the (quadratic) suboptimality instead
    of the (linear) stationarity residual of :func:`_certified_gap`.
    """
    keep = ~free
    U = np.where(keep[:, None, :], R / np.where(keep, r, 1.0)[:, None, :], 0.0)
    # A_p^T U_p in the grouped column order of nrm.Bcat, (L_l, P m).
    Ut = (nrm.Au.transpose(0, 2, 1)[nrm.t] @ U)[nrm.perm]
    Ut = np.ascontiguousarray(Ut.transpose(1, 0, 2).reshape(nrm.Ll, -1))
    Bcat, BcatT = nrm.Bcat, nrm.Bcat.T
    Mj, _ = nrm.terms(np.ones_like(r))
    delta = nrm.ridge_delta(Mj, ridge)

    def op(V: np.ndarray) -> np.ndarray:
        sc = np.einsum("ac,ac->c", Ut, V @ Bcat)
        return nrm.apply(V, Mj, delta) - (Ut * sc) @ BcatT

    E = nrm.adjoint(U)
    Lam = _cg(op, E, np.zeros_like(E), nrm.preconditioner(Mj, delta), cg_tol, stats)
    Y = nrm.apply_A(Lam)
    G = U - (Y - U * np.einsum("pkm,pkm->pm", U, Y)[:, None, :])
    return _gap(nrm, f, G, X)
