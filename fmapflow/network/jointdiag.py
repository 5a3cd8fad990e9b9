"""Orthogonal joint approximate diagonalization by Jacobi rotations.

Used by the latent extraction (:mod:`fmapflow.network.latent`) to find the common rotation
of the latent space that makes every shape's latent block row-orthogonal (Cardoso &
Souloumiac 1996).
"""

from __future__ import annotations

import numpy as np

__all__ = ["joint_diagonalize"]


# Above this L the rounds update the touched rows and columns (O(N L^2) per round, O(N L^3)
# per sweep) instead of one dense product (O(N L^3) per round, O(N L^4) per sweep):
# benchmarks/bench_jointdiag.py measures both.
DENSE_MAX_L = 64

# Above DENSE_MAX_L a sweep that lowers the objective by less than this fraction ends the
# iteration (joint_diagonalize's rtol).
PLATEAU_RTOL = 1e-4


def joint_diagonalize(
    A: np.ndarray, *, tol: float = 1e-6, rtol: float | None = None, max_sweeps: int = 100,
    warm_start: bool = True, update: str = "auto",
) -> tuple[np.ndarray, int]:
    """Orthogonal joint approximate diagonalization of symmetric matrices (Jacobi rotations).

    Minimizes ``sum_i ||off(O^T A_i O)||_F^2`` over orthogonal O by sweeps of Givens
    rotations (Cardoso & Souloumiac 1996): for a pair (p, q) the rotation angle ``theta``
    with ``(cos 2theta, sin 2theta)`` the principal eigenvector of ``sum_i h_i h_i^T``,
    ``h_i = (A_i[p,p] - A_i[q,q], 2 A_i[p,q])``, is the exact minimizer over that plane.
    Disjoint pairs are rotated together (round-robin ordering), one batched product each.

    Parameters
    ----------
    A : ndarray, shape (N, L, L)
        Symmetric matrices.
    tol : float
        A sweep whose rotations all have ``|sin theta| < tol`` ends the iteration.  On a
        30-chair group's X* (L = 34) the off-diagonal objective at 1e-6 (30 sweeps) equals
        that at 1e-12 (62 sweeps) to 1e-14 relative: the Gauss-Newton steps that follow
        need no tighter start.
    rtol : float, optional
        A sweep that lowers the off-diagonal objective by less than this fraction also
        ends it.  Default: :data:`PLATEAU_RTOL` above ``L =`` :data:`DENSE_MAX_L`, where a
        sweep costs seconds, and 0 below (the ``tol`` rule alone, as before: a sweep
        costs milliseconds there and level-1 outputs stay as they were).  Matrices far
        from jointly diagonalizable (an upper level's padded latent spaces, L ~ 200)
        reach a plateau where every sweep still rotates by more than ``tol`` but gains
        almost nothing.  On such a level-2 input (N = 30, L = 184, 1.5-3
        s a sweep) 1e-4 stops after 39 sweeps, the objective within 0.1 % of its value
        after 60; the ``tol`` rule alone ran the 100 sweeps of ``max_sweeps``.
    max_sweeps : int
    warm_start : bool
        Start from the eigenvectors of a fixed random combination ``sum_i w_i A_i``, which
        are already the answer for exactly jointly diagonalizable input with distinct
        eigenvalue profiles; the sweeps then only polish.
    update : {"auto", "dense", "pairs"}
        How a round applies its rotations: one dense ``R^T A R`` product (fast at small L
        through BLAS), or the 2 x 2 updates of the touched rows and columns (the cost of a
        sweep grows as L^3 instead of L^4); "auto" takes "dense" up to
        :data:`DENSE_MAX_L`.  Both give the same rotations.

    Returns
    -------
    O : ndarray, shape (L, L)
        Orthogonal; ``O^T A_i O`` is approximately diagonal.
    sweeps : int
    """
    A = np.array(A, dtype=float)
    N, L, _ = A.shape
    if update not in ("auto", "dense", "pairs"):
        raise ValueError(f"update must be 'auto', 'dense' or 'pairs', got {update!r}")
    dense = update == "dense" or (update == "auto" and L <= DENSE_MAX_L)
    if rtol is None:
        rtol = PLATEAU_RTOL if L > DENSE_MAX_L else 0.0
    O = np.eye(L)
    if warm_start and L > 1:
        w = np.random.default_rng(12345).standard_normal(N)
        _, O = np.linalg.eigh(np.tensordot(w, A, axes=1))
        A = np.swapaxes(O, 0, 1)[None] @ A @ O[None]
    rounds = _round_robin(L)
    sweeps = 0
    before = _off(A) if rtol > 0 else 0.0
    for sweeps in range(1, max_sweeps + 1):  # noqa: B007 - returned
        biggest = 0.0
        for p, q in rounds:
            if p.size == 0:
                continue
            h1 = A[:, p, p] - A[:, q, q]  # (N, npairs)
            h2 = 2.0 * A[:, p, q]
            g11 = np.sum(h1 * h1, 0)
            g22 = np.sum(h2 * h2, 0)
            g12 = np.sum(h1 * h2, 0)
            theta = 0.25 * np.arctan2(2.0 * g12, g11 - g22)
            c, s = np.cos(theta), np.sin(theta)
            biggest = max(biggest, float(np.abs(s).max()))
            if dense:
                # one dense product per round: at L ~ 30 BLAS beats updating only the
                # touched rows and columns by fancy indexing (about twice as fast)
                Rm = np.eye(L)
                Rm[p, p] = c
                Rm[q, q] = c
                Rm[p, q] = -s
                Rm[q, p] = s
                A = Rm.T[None] @ A @ Rm[None]
                O = O @ Rm
                continue
            # R^T A R with R[p,p] = R[q,q] = c, R[q,p] = s, R[p,q] = -s.  A is symmetric,
            # so R^T A R = R^T (R^T A)^T: two row updates (rows are contiguous; gathering
            # columns is several times slower)
            for _side in range(2):
                Ap, Aq = A[:, p, :], A[:, q, :]
                A[:, p, :] = c[None, :, None] * Ap + s[None, :, None] * Aq
                A[:, q, :] = c[None, :, None] * Aq - s[None, :, None] * Ap
                A = np.ascontiguousarray(np.swapaxes(A, 1, 2))
            Op, Oq = O[:, p], O[:, q]
            O[:, p] = c[None, :] * Op + s[None, :] * Oq
            O[:, q] = c[None, :] * Oq - s[None, :] * Op
        if biggest < tol:
            break
        if rtol > 0:
            after = _off(A)
            if before - after < rtol * before:
                break
            before = after
    return O, sweeps


def _off(A: np.ndarray) -> float:
    """The objective: squared Frobenius norm of the off-diagonal parts."""
    d = np.einsum("nii->ni", A)
    return float(np.sum(A * A) - np.sum(d * d))


def _round_robin(L: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rounds of disjoint index pairs covering every pair once (circle method)."""
    n = L + (L % 2)
    idx = list(range(n))
    rounds = []
    for _ in range(n - 1):
        p = np.array(idx[: n // 2])
        q = np.array(idx[n // 2 :][::-1])
        ok = (p < L) & (q < L)
        rounds.append((p[ok], q[ok]))
        idx = [idx[0], idx[-1], *idx[1:-1]]
    return rounds
