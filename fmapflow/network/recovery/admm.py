"""The default solver of (7): a two-block ADMM on the splitting X = Z, E = X C - D.

A two-block ADMM (Boyd et al. 2011) on the splitting ``X = Z`` (nuclear norm on Z) and
``E_p = X_p C_p - D_p`` (L2,1 on E).  The X-update is a batched K x K solve per pair, the
E-update a column-wise group soft-threshold and the Z-update a singular value thresholding
computed with a warm-started truncated SVD (one block subspace-iteration pass per
iteration, growing the rank when needed; :mod:`.svt`).  The data constraints are
equilibrated (per-column penalties), with over-relaxation and residual balancing of rho;
stopping on Boyd's primal/dual residual tests.  About 35-45 iterations at the paper's size
(N = K = 30; timings in benchmarks/README.md, "Low-rank recovery").  The iteration is
:func:`_solve_admm`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import InputError
from ..data import PairCorrespondences
from ..linalg import col_norms
from .common import RecoveryResult, _Blocks, _data_term, _sqnorm, _valid_index, log
from .svt import _oversample, _svt, _SvtOut

__all__ = ["AdmmState"]


@dataclass
class AdmmState:
    """Everything needed to restart the ADMM where it stopped (see ``warm_start``).

    The E-side variables are stored as the solver keeps them: every column of ``E_p`` and
    of ``V_p`` is a multiple of the same column of ``R_p`` (the argument of the last
    group soft-threshold), ``E = R * a`` and ``V = R * b`` column-wise.

    Attributes
    ----------
    Z : ndarray, shape (N K, N K)
        The low-rank copy of X (the iterate that is returned as ``RecoveryResult.X``).
    U : ndarray, shape (N K, N K)
        Scaled dual of the constraint X = Z.
    R : ndarray, shape (P, K, m)
        Last argument of the E-update.
    a, b : ndarray, shape (P, m)
        Column coefficients of E and V on R.
    rho : float
        Penalty parameter the duals are scaled with.
    basis : ndarray, shape (M, k) or None
        Approximate right singular subspace of the last SVT argument (M = sum K_i), used to
        warm-start the truncated SVD.
    """

    Z: np.ndarray
    U: np.ndarray
    R: np.ndarray
    a: np.ndarray
    b: np.ndarray
    rho: float
    basis: np.ndarray | None = None

    @property
    def E(self) -> np.ndarray:
        """Residual copies ``E_p ~ X_p C_p - D_p``, shape (P, K, m)."""
        return self.R * self.a[:, None, :]

    @property
    def V(self) -> np.ndarray:
        """Scaled dual of the constraint ``X_p C_p - D_p = E_p``, shape (P, K, m)."""
        return self.R * self.b[:, None, :]


def _solve_admm(
    corr: PairCorrespondences,
    lam: float,
    *,
    tol: float,
    max_iter: int,
    warm_start,
    rank_hint: int | None,
    level: int,
    eps: float = 0.0,
    rho: float | None = None,
    kappa: float = 1.0,
    alpha: float = 1.6,
    atol: float | None = None,
    adapt_every: int = 20,
    balance: float = 3.0,
    check_every: int = 5,
    svd: str = "auto",
    precision: str = "double",
    seed: int = 0,
) -> RecoveryResult:
    """ADMM for (7): splitting X = Z (nuclear norm), E_p = X_p C_p - D_p (L2,1).

    Scaled form (Boyd et al. 2011, section 3.1.1) of
    ``min ||Z||_* + lam ||E||_{2,1}  s.t.  X - Z = 0,  P_G(X) C - E = D``, with penalty
    ``rho`` on the first constraint and ``rho w_pl`` on column l of pair p of the second,
    ``w_pl = kappa / ||c_pl||^2`` (the data rows are equilibrated to the unit row norm of
    the X = Z rows, as Ruiz scaling in OSQP/SCS would do; measured on planted networks this
    halves the iteration count against a single rho).  With ``W_p = diag(w_p)``:

    * X-update (least squares, separable by block):
      ``X_p (I + C_p W_p C_p^T) = (Z - U)_p + (E + D - V)_p W_p C_p^T`` on graph blocks,
      ``X = Z - U`` elsewhere.  ``(I + C_p W_p C_p^T)^{-1}`` is formed once.
    * relaxation (Boyd 3.4.3): ``Xh = alpha X + (1 - alpha) Z``,
      ``XCh = alpha X C + (1 - alpha)(E + D)``.
    * Z = SVT_{1/rho}(Xh + U); E = column shrink of R = XCh - D + V, column (p, l) by
      ``lam / (rho w_pl)``.
    * U += Xh - Z, V += XCh - D - E.

    Implementation notes (all for speed, none changes the iteration):

    * X is never formed: off the graph ``A = Xh + U = Z + (1 - alpha) U``; only the graph
      blocks of X are computed, on stacked (P, K, K) arrays.
    * E and V are never formed: after the shrink ``E = R * a``, ``V = R * (1 - a)``
      column-wise (a = shrink factors), so ``E - V`` and ``(1 - alpha) E + V`` are column
      rescalings of R.
    * Preallocated buffers and in-place updates: fresh 6-12 MB temporaries cost page faults.

    Stopping (Boyd 3.3.1, on the equilibrated constraints), tested every ``check_every``
    iterations: ``r = ||(X - Z, W^{1/2}(XC - D - E))||``,
    ``s = rho ||dZ + P_G^*(dE W C^T)||`` against ``sqrt(#) atol + tol * scale`` with the
    usual primal scale and the dual scale ``rho max(||U||, ||V W C^T||)``.

    Residual balancing (Boyd 3.4.1): every ``adapt_every`` iterations, if
    ``q = r / (s * x_scale)`` is beyond ``balance`` (or below its inverse), rho is
    multiplied by ``sqrt(q)`` (clipped to [0.1, 10]) and the scaled duals divided by the
    same factor.  ``x_scale = mean|d| / mean|c|`` makes the rule invariant under D -> c D.
    Measured on planted networks: clean inliers prefer a small rho (the default start is
    near-optimal, ~40-45 iterations), noisy inliers a rho ~10x larger; this rule reaches
    it in ~100-150 iterations where a fixed start would need ~1000.
    """
    rng = np.random.default_rng(seed)
    pb = _AdmmProblem(
        corr, lam, eps=eps, tol=tol, atol=atol, kappa=kappa, alpha=alpha,
        adapt_every=adapt_every, balance=balance, check_every=check_every, svd=svd,
        precision=precision,
    )
    st = _AdmmIterate(pb, _admm_init(warm_start, corr, pb.n, rho, lam, kappa, pb.blk),
                      rank_hint, rng)
    hist = {k: [] for k in ("objective", "primal_residual", "dual_residual", "rho", "rank")}
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        check = it % pb.check_every == 0 or it == max_iter
        obj = st.step(first=it == 1, check=check)
        hist["objective"].append(obj)
        hist["primal_residual"].append(st.r_norm if check else math.nan)
        hist["dual_residual"].append(st.s_norm if check else math.nan)
        hist["rho"].append(st.rho)
        hist["rank"].append(st.svt.s.size)
        if not check:
            continue
        if it % (10 * pb.check_every) == 0:
            log.log(
                level,
                "admm it %4d: obj %.8g  r %.2e/%.2e  s %.2e/%.2e  rho %.3g  rank %d (k=%d)",
                it, obj, st.r_norm, st.eps_pri, st.s_norm, st.eps_dual, st.rho,
                st.svt.s.size, st.svt.k,
            )
        if st.converged():
            converged = True
            break
        if pb.adapt_every and it % pb.adapt_every == 0:
            st.rebalance(it)
    if not converged:
        log.warning(
            "admm stopped at max_iter=%d before convergence (r %.2e, s %.2e)",
            max_iter, st.r_norm, st.s_norm,
        )
    return _admm_result(pb, st, it, converged, hist)


class _AdmmProblem:
    """The constant data of one ADMM run: validated options, weights, per-pair factors."""

    def __init__(
        self, corr: PairCorrespondences, lam: float, *, eps: float, tol: float,
        atol: float | None, kappa: float, alpha: float, adapt_every: int, balance: float,
        check_every: int, svd: str, precision: str,
    ):
        N, K, P = corr.n_shapes, corr.K, corr.n_pairs
        self.corr, self.lam, self.eps, self.tol = corr, lam, eps, tol
        self.alpha, self.balance = alpha, balance
        self.K, self.P, self.n = K, P, N * K
        n = self.n
        self.C, self.D = C, D = corr.C, corr.D
        m = C.shape[2]
        self.blk = _Blocks(corr)
        self.valid = valid = _valid_index(corr)
        self.nv = n if valid is None else valid.size
        self.atol = atol = 1e-3 * tol if atol is None else float(atol)
        if svd not in ("auto", "dense"):
            raise InputError(f"unknown svd option {svd!r}: use 'auto' or 'dense'")
        if not 0 < alpha < 2:
            raise InputError(f"alpha must be in (0, 2), got {alpha}")
        if not kappa > 0:
            raise InputError(f"kappa must be positive, got {kappa}")
        self.dense_svd = svd == "dense" or self.nv <= 64
        self.check_every = check_every = max(1, int(check_every))
        if adapt_every:
            # Balancing needs fresh residuals.
            adapt_every = max(check_every, check_every * round(adapt_every / check_every))
        self.adapt_every = adapt_every
        if precision not in ("double", "single"):
            raise InputError(f"unknown precision {precision!r}: use 'double' or 'single'")
        # The per-pair arrays (P, K, m) and (P, K, K) dominate the memory traffic; in
        # "single" they are float32 (Z, U and the SVT stay float64; the objective is
        # evaluated in float64 on the original data).
        self.dt = dt = np.float32 if precision == "single" else np.float64
        w = _column_weights(C, kappa)  # (P, m); 0 on empty (padding) columns
        self.sw = sw = np.sqrt(w)
        CT64 = np.ascontiguousarray(C.transpose(0, 2, 1))
        # (I + C W C^T)^{-1} per pair, (P, K, K): the only matrix the X-update needs.
        self.Minv = np.linalg.inv(np.eye(K) + (C * w[:, None, :]) @ CT64).astype(
            dt, copy=False
        )
        self.DWCt = ((D * w[:, None, :]) @ CT64).astype(dt, copy=False)
        self.norm_D = math.sqrt(_sqnorm(D * sw[:, None, :]))
        # Trailing underscore: in the working precision dt.
        self.C_, self.D_, self.CT, self.w_, self.sw_ = (
            x.astype(dt, copy=False) for x in (C, D, CT64, w, sw)
        )
        self.x_scale = _x_scale(corr)
        # Shrink thresholds per column, lam / (rho w); inf where w = 0 (E stays 0 there).
        with np.errstate(divide="ignore"):
            self.inv_w = np.where(w > 0, 1.0 / np.maximum(w, 1e-300), np.inf)
        self.diag = np.arange(n) if valid is None else valid
        self.sqrt_pri = math.sqrt(n * n + P * K * m)


class _AdmmIterate:
    """The iterate (Z, U, R, a, b, rho, SVT basis) and its work buffers; one step per call.

    ``E = R * a`` and ``V = R * b`` column-wise (see :class:`AdmmState`).  After a step
    with ``check=True``, ``r_norm``, ``s_norm``, ``eps_pri`` and ``eps_dual`` hold the
    residual test of that step.
    """

    def __init__(
        self, pb: _AdmmProblem, st: AdmmState, rank_hint: int | None,
        rng: np.random.Generator,
    ):
        self.pb, self.rng = pb, rng
        dt = pb.dt
        self.rho = st.rho
        self.Z, self.U = st.Z, st.U  # fresh copies: updated in place below
        self.R, self.a, self.b = (x.astype(dt, copy=False) for x in (st.R, st.a, st.b))
        self.basis = st.basis
        if self.basis is None:
            k0 = min(pb.nv, (rank_hint or pb.K) + _oversample(rank_hint or pb.K))
            self.basis = rng.standard_normal((pb.nv, k0))
            self.first_passes = 2
        else:
            self.first_passes = 1
        # Work buffers, reused every iteration.
        self.Z_spare = np.empty((pb.n, pb.n)) if pb.valid is None else None
        self.R_spare = np.empty_like(self.R)
        self.XC = np.empty_like(self.R)
        self.tmp = np.empty_like(self.R)
        self.tmpK = np.empty((pb.P, pb.K, pb.K), dtype=dt)
        self.svt: _SvtOut | None = None
        self.r_norm = self.s_norm = self.eps_pri = self.eps_dual = math.nan

    def step(self, *, first: bool, check: bool) -> float:
        """One over-relaxed ADMM iteration; returns ``||Z||_* - eps tr Z + lam ||E||_{2,1}``."""
        pb = self.pb
        Xp, Zp, Up = self._x_update()
        if check:
            # Only the residual test needs the whole X.
            X = self.Z - self.U
            pb.blk.scatter(X, Xp)
            sq_XC = _sqnorm(self.XC * pb.sw_[:, None, :])
        A = self._relaxed_point(Xp, Zp, Up)
        Z_new = self._z_update(A, passes=self.first_passes if first else 1)
        R_new, kept, a_new, b_new = self._e_update()
        # Scaled dual updates: U += Xh - Z = A - Z; V = R_new - E_new = R_new * b_new.
        self.U = np.subtract(A, Z_new, out=A)
        obj = float(self.svt.s.sum()) + pb.lam * float(kept.sum())
        if pb.eps:
            obj -= pb.eps * float(Z_new[pb.diag, pb.diag].sum())
        if check:
            self._residuals(X, sq_XC, Z_new, R_new, a_new, b_new, kept)
        # Rotate buffers.
        if pb.valid is None:
            self.Z_spare = self.Z
        self.Z = Z_new
        self.R_spare, self.R = self.R, R_new
        self.a, self.b = a_new, b_new
        return obj

    def _x_update(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Graph blocks X_p of the X-update (into ``XC``: X_p C_p); also Z_p and U_p."""
        pb = self.pb
        Zp = pb.blk.gather(self.Z)
        Up = pb.blk.gather(self.U)
        # (E - V) W = R * (a - b) w column-wise.
        np.multiply(self.R, ((self.a - self.b) * pb.w_)[:, None, :], out=self.tmp)
        np.matmul(self.tmp, pb.CT, out=self.tmpK)
        self.tmpK += Zp
        self.tmpK -= Up
        self.tmpK += pb.DWCt
        Xp = self.tmpK @ pb.Minv
        np.matmul(Xp, pb.C_, out=self.XC)
        return Xp, Zp, Up

    def _relaxed_point(self, Xp: np.ndarray, Zp: np.ndarray, Up: np.ndarray) -> np.ndarray:
        """``A = alpha X + (1 - alpha) Z + U``, built in U's buffer."""
        pb = self.pb
        U = self.U
        U *= 1.0 - pb.alpha
        U += self.Z
        pb.blk.scatter(U, pb.alpha * Xp + (1.0 - pb.alpha) * Zp + Up)
        return U

    def _z_update(self, A: np.ndarray, *, passes: int) -> np.ndarray:
        """Prox of ``||.||_* - eps tr(.)``: SVT at 1/rho of ``A + (eps/rho) I``."""
        pb = self.pb
        valid, diag = pb.valid, pb.diag
        if pb.eps:
            A[diag, diag] += pb.eps / self.rho
        self.svt = _svt(
            A if valid is None else A[np.ix_(valid, valid)],
            1.0 / self.rho,
            self.basis,
            rng=self.rng,
            passes=passes,
            dense=pb.dense_svd,
            out=self.Z_spare,
        )
        self.basis = self.svt.basis
        if pb.eps:
            A[diag, diag] -= pb.eps / self.rho
        if valid is None:
            return self.svt.Z
        Z_new = np.zeros((pb.n, pb.n))
        Z_new[np.ix_(valid, valid)] = self.svt.Z
        return Z_new

    def _e_update(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Column shrink of ``R_new = alpha (XC - D) + (1 - alpha) E + V``.

        Returns R_new, the kept column norms and the new coefficients a, b of E and V.
        Leaves ``alpha (XC - D)`` in ``XC``.
        """
        pb = self.pb
        XC = self.XC
        XC -= pb.D_
        np.multiply(self.R, ((1.0 - pb.alpha) * self.a + self.b)[:, None, :], out=self.R_spare)
        XC *= pb.alpha
        self.R_spare += XC
        R_new = self.R_spare
        nrm = col_norms(R_new)
        kept = np.maximum(nrm - (pb.lam / self.rho) * pb.inv_w, 0.0)
        a_new = (kept / np.maximum(nrm, 1e-300)).astype(pb.dt, copy=False)
        return R_new, kept, a_new, 1.0 - a_new

    def _residuals(
        self, X: np.ndarray, sq_XC: float, Z_new: np.ndarray, R_new: np.ndarray,
        a_new: np.ndarray, b_new: np.ndarray, kept: np.ndarray,
    ) -> None:
        """Primal/dual residuals of the step and their tolerances (Boyd 3.3.1).

        Called after the dual update and before the buffers rotate: ``self.Z``, ``R``,
        ``a`` are the previous iterate, ``self.U`` the new one.
        """
        pb = self.pb
        tmp = self.tmp
        # XC now holds alpha (XC - D).
        np.multiply(R_new, a_new[:, None, :], out=tmp)  # E_new
        rE = (self.XC / pb.alpha - tmp) * pb.sw_[:, None, :]
        self.r_norm = math.sqrt(_sqnorm(X - Z_new) + _sqnorm(rE))
        tmp -= self.R * self.a[:, None, :]  # dE
        tmp *= pb.w_[:, None, :]
        self.s_norm = self.rho * math.sqrt(_adjoint_sqnorm(Z_new - self.Z, tmp @ pb.CT, pb.blk))
        scale_pri = max(
            math.sqrt(_sqnorm(X) + sq_XC),
            math.sqrt(_sqnorm(Z_new) + _sqnorm(kept * pb.sw)),  # ||W^1/2 E|| from norms
            pb.norm_D,
        )
        # X has no objective of its own, so A^T y = rho (U + P_G^*(V W C^T)) -> 0 at the
        # optimum and Boyd's ||A^T y|| would make the relative test unreachable: scale by
        # the two terms that cancel instead (as OSQP does for its dual residual).
        np.multiply(R_new, (b_new * pb.w_)[:, None, :], out=tmp)  # V_new W
        scale_dual = self.rho * max(math.sqrt(_sqnorm(self.U)), math.sqrt(_sqnorm(tmp @ pb.CT)))
        self.eps_pri = pb.sqrt_pri * pb.atol + pb.tol * scale_pri
        self.eps_dual = pb.n * pb.atol + pb.tol * scale_dual

    def converged(self) -> bool:
        """Boyd's stopping test on the residuals of the last checked step."""
        return self.r_norm <= self.eps_pri and self.s_norm <= self.eps_dual

    def rebalance(self, it: int) -> None:
        """Residual balancing of rho (Boyd 3.4.1), keeping the unscaled duals fixed."""
        pb = self.pb
        # Boyd's rule on r / s (measured: the OSQP-style ratio of relative residuals reacts
        # too late on noisy data, 3-8x more iterations there).  r scales with X and s does
        # not: divide by the scale of X for invariance under D -> c D.
        ratio = self.r_norm / max(self.s_norm * pb.x_scale, 1e-300)
        log.debug("admm it %d: residual ratio %.3g (rho %.3g)", it, ratio, self.rho)
        if ratio > pb.balance or ratio < 1.0 / pb.balance:
            factor = float(np.clip(math.sqrt(ratio), 0.1, 10.0))
            self.rho *= factor
            # Scaled duals u = y / rho: keep y fixed.
            self.U /= factor
            self.b = (self.b / factor).astype(pb.dt, copy=False)


def _admm_result(
    pb: _AdmmProblem, st: _AdmmIterate, it: int, converged: bool, hist: dict
) -> RecoveryResult:
    """The result (objective of (7) at Z, in float64) and the restart state."""
    Z = st.Z
    # Z is exactly U_r diag(s) V_r^T with orthonormal factors: its nuclear norm is sum(s).
    obj = float(st.svt.s.sum()) + pb.lam * _data_term(pb.blk.gather(Z), pb.C, pb.D)
    obj -= pb.eps * float(Z[pb.diag, pb.diag].sum())
    state = AdmmState(
        Z=Z, U=st.U, R=st.R.astype(np.float64), a=st.a.astype(np.float64),
        b=st.b.astype(np.float64), rho=st.rho, basis=st.basis,
    )
    return RecoveryResult(
        X=Z,
        objective=obj,
        iterations=it,
        converged=converged,
        primal_residual=st.r_norm,
        dual_residual=st.s_norm,
        history={k: np.asarray(v) for k, v in hist.items()},
        time=0.0,
        method="admm",
        lam=pb.lam,
        basis_sizes=pb.corr.basis_sizes.copy(),
        rank=int(st.svt.s.size),
        state=state,
    )


def _column_weights(C: np.ndarray, kappa: float) -> np.ndarray:
    """Equilibration weights ``kappa / ||c_pl||^2`` of the data constraints, shape (P, m).

    Row (k, l) of the constraint ``X_p C_p - E_p = D_p`` has norm ``||c_pl||`` in the
    unknowns X; the rows of ``X - Z = 0`` have norm 1.  Columns that are zero (padding)
    get weight 0: they carry no constraint.
    """
    cn2 = np.einsum("pkm,pkm->pm", C, C)
    big = cn2.max(initial=0.0)
    w = np.zeros_like(cn2)
    used = cn2 > 1e-24 * max(big, 1e-300)
    w[used] = kappa / cn2[used]
    return w


def _adjoint_sqnorm(W: np.ndarray, H: np.ndarray, blk: _Blocks) -> float:
    """``||W + P_G^*(H)||_F^2`` where P_G^* adds the stacked blocks H (P, K, K) into W."""
    Wp = blk.gather(W)
    # Cancellation can make the difference slightly negative when W lives on the graph.
    return max(0.0, _sqnorm(W) - _sqnorm(Wp) + _sqnorm(Wp + H))


def _admm_init(
    warm_start,
    corr: PairCorrespondences,
    n: int,
    rho: float | None,
    lam: float,
    kappa: float,
    blk: _Blocks,
) -> AdmmState:
    """Initial state (copied: the solver updates it in place) from a warm start or zero."""
    P, K, m = corr.C.shape
    shape_E = (P, K, m)
    if isinstance(warm_start, RecoveryResult):
        warm_start = warm_start.X if warm_start.state is None else warm_start.state
    if isinstance(warm_start, AdmmState):
        st = warm_start
        if st.Z.shape != (n, n) or st.R.shape != shape_E:
            raise InputError(
                f"warm start state has Z {st.Z.shape} and R {st.R.shape}, expected "
                f"{(n, n)} and {shape_E}"
            )
        r0 = st.rho if rho is None else float(rho)
        f = st.rho / r0
        return AdmmState(
            Z=st.Z.copy(), U=st.U * f, R=st.R.copy(), a=st.a.copy(), b=st.b * f, rho=r0,
            basis=None if st.basis is None else st.basis.copy(),
        )
    r0 = _default_rho(corr, lam, kappa) if rho is None else float(rho)
    ones, zeros = np.ones((P, m)), np.zeros((P, m))
    if warm_start is not None:
        X0 = np.asarray(warm_start, dtype=float)
        if X0.shape != (n, n):
            raise InputError(f"warm start X has shape {X0.shape}, expected {(n, n)}")
        # E = X C - D exactly (R = E, a = 1), zero duals.
        R = blk.gather(X0) @ corr.C - corr.D
        return AdmmState(Z=X0.copy(), U=np.zeros((n, n)), R=R, a=ones, b=zeros, rho=r0)
    return AdmmState(
        Z=np.zeros((n, n)), U=np.zeros((n, n)), R=np.zeros(shape_E), a=ones, b=zeros, rho=r0
    )


def _x_scale(corr: PairCorrespondences) -> float:
    """Typical size of the entries' effect of X: mean |d| / mean |c| over used columns."""
    cn = col_norms(corr.C)
    dn = col_norms(corr.D)
    used = cn > 0
    if not used.any():
        return 1.0
    return max(float(dn[used].mean()), 1e-300) / float(cn[used].mean())


def _default_rho(corr: PairCorrespondences, lam: float, kappa: float) -> float:
    """Initial penalty ``rho = 2 lam |c|^2 / (kappa |d|)`` (|.|: mean column norms of C, D).

    With the column weights ``w = kappa / |c|^2`` the E-threshold ``lam / (rho w)`` is then
    half a typical correspondence ``|d|`` (an outlier residual is of that size, an inlier
    residual much smaller), and the SVT threshold ``1/rho`` is a fraction of the latent
    singular values (~ the number of shapes sharing a latent function) for the paper's
    ``lam = 1/sqrt(degree)``.  On planted networks (N = 15..30) the iteration count is
    within 20 % of the best fixed rho over a factor-16 sweep; residual balancing corrects
    the rest.
    """
    cn = col_norms(corr.C)
    dn = col_norms(corr.D)
    used = cn > 0
    if not used.any():
        return 2.0 * lam / kappa
    c2 = float(np.mean(cn[used] ** 2))
    return 2.0 * lam * c2 / (kappa * max(float(dn[used].mean()), 1e-300))
