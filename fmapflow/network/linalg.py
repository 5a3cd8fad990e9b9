"""Small linear-algebra kernels shared by the solvers of (7), (8) and (12).

All work on stacked arrays: ``col_norms`` on the per-pair matrices of the data terms,
``pcg`` on one matrix-shaped system or on a stack of independent ones, ``polar_factor`` on
the latent bases of a refined network.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["col_norms", "pcg", "polar_factor"]


def col_norms(R: np.ndarray) -> np.ndarray:
    """Column 2-norms of stacked matrices.

    Parameters
    ----------
    R : ndarray, shape (P, K, m)

    Returns
    -------
    ndarray, shape (P, m)
        ``out[p, c] = ||R[p, :, c]||``, in the dtype of R.
    """
    return np.sqrt(np.einsum("pkm,pkm->pm", R, R))


def polar_factor(A: np.ndarray) -> np.ndarray:
    """The orthogonal polar factor of every matrix of a stack: ``U V^T`` for ``A = U S V^T``.

    The nearest matrix with orthonormal columns (rows, for a wide matrix) in the Frobenius
    norm (Higham 1986).  Its pseudo-inverse is its transpose.

    Parameters
    ----------
    A : ndarray, shape (N, m, n)

    Returns
    -------
    ndarray, shape (N, m, n)
    """
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=np.float64), full_matrices=False)
    return U @ Vt


def pcg(
    op: Callable[[np.ndarray], np.ndarray],
    b: np.ndarray,
    *,
    prec: Callable[[np.ndarray], np.ndarray] | np.ndarray | None = None,
    x0: np.ndarray | None = None,
    rtol: float = 1e-10,
    max_iter: int | None = None,
    batched: bool = False,
    stall: int | None = None,
    refresh_every: int | None = None,
) -> tuple[np.ndarray, int]:
    """Preconditioned conjugate gradients for ``op(x) = b``, op symmetric positive definite.

    Parameters
    ----------
    op : callable
        ``x -> A x`` on arrays shaped like ``b`` (matrix-free).
    b : ndarray
        Right-hand side, of any shape (inner products are Frobenius).  With ``batched``, a
        stack ``(n, ...)`` of n independent systems that ``op`` maps slice by slice.
    prec : callable or ndarray, optional
        Preconditioner ``r -> M^{-1} r``; an array is a diagonal one, applied as
        ``prec * r``.  Default: none.
    x0 : ndarray, optional
        Starting point (default 0, which saves one application of ``op``).
    rtol : float
        Stop when ``||r|| <= rtol ||b||`` (for every system, with ``batched``).
    max_iter : int, optional
        Iteration cap, default ``4 * b.size``.
    batched : bool
        Solve the n systems of the stack together, with per-system inner products, step
        lengths and stopping tests; a converged system, or one meeting a non-positive
        curvature ``p^T A p``, takes a zero step (its search direction restarts), and the
        iteration ends when all have converged.  Otherwise a non-positive curvature or
        ``r^T M^{-1} r`` ends the iteration.
    stall : int, optional
        Single system only: stop when the residual norm has not reached a new minimum for
        ``stall`` iterations, and return the iterate of least residual instead of the last.
    refresh_every : int, optional
        Recompute the residual as ``b - op(x)`` every so many iterations, to curb the
        drift of the recurrence.

    Returns
    -------
    x : ndarray, shaped like b
    iterations : int
        Iterations performed (operator applications of the recurrence).
    """
    if batched and stall is not None:
        raise ValueError("pcg: stall applies to a single system, not batched=True")
    if prec is None:
        apply_prec = _identity
    elif callable(prec):
        apply_prec = prec
    else:
        def apply_prec(r: np.ndarray) -> np.ndarray:
            return prec * r

    if batched:
        dot, per_system = _batched_dot(b.ndim)
    else:
        dot = _dot
        bn = float(np.linalg.norm(b))
        if bn == 0.0:
            return np.zeros_like(b), 0
    if max_iter is None:
        max_iter = 4 * b.size

    if x0 is None:
        x = np.zeros_like(b)
        r = b.copy()
    else:
        x = x0
        r = b - op(x)
    if batched:
        # Per-system test on squared norms (no square roots needed).
        target = rtol**2 * dot(r, r)
    else:
        rn = float(np.linalg.norm(r))
        best_x, best_rn, since = x, rn, 0
    z = apply_prec(r)
    p = z
    rz = dot(r, z)
    k = 0
    while k < max_iter:
        if batched:
            active = dot(r, r) > target
            if not active.any():
                break
        elif not (rn > rtol * bn and (stall is None or since < stall) and rz > 0):
            break
        k += 1
        q = op(p)
        pq = dot(p, q)
        if batched:
            ok = active & (pq > 0)
            alpha = per_system(np.where(ok, rz / np.where(ok, pq, 1.0), 0.0))
        elif not pq > 0:
            break
        else:
            alpha = rz / pq
        # Not in place: the best iterate (and x0) must not change under us.
        x = x + alpha * p
        r = r - alpha * q
        if refresh_every and k % refresh_every == 0:
            r = b - op(x)
        if not batched:
            rn = float(np.linalg.norm(r))
            if rn < best_rn:
                best_x, best_rn, since = x, rn, 0
            else:
                since += 1
        z = apply_prec(r)
        rz_new = dot(r, z)
        if batched:
            beta = per_system(np.where(ok, rz_new / np.where(rz > 0, rz, 1.0), 0.0))
        else:
            beta = rz_new / rz
        p = z + beta * p
        rz = rz_new
    if stall is not None:
        return best_x, k
    return x, k


def _identity(r: np.ndarray) -> np.ndarray:
    return r


def _dot(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.vdot(u, v))


def _batched_dot(ndim: int):
    """Per-system inner product of (n, ...) stacks, and the broadcast of (n,) over them."""
    subs = "n" + "ijklmopqrs"[: ndim - 1]
    expr = f"{subs},{subs}->n"

    def dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum(expr, u, v)

    def per_system(c: np.ndarray) -> np.ndarray:
        return c[(slice(None),) + (None,) * (ndim - 1)]

    return dot, per_system
