"""The monotone height warp of the upright matcher (:mod:`fmapflow.maps.upright`).

:class:`HeightWarp` (one warp), its start and its bounded least-squares fit
(:func:`_fit_warp`, the reference), and the batched forms on uniform knots used by the
fast path: evaluation, inverse and a closed-form solver (:func:`_solve_warps`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear, nnls

__all__ = ["HeightWarp"]


@dataclass(frozen=True)
class HeightWarp:
    """A monotone piecewise-linear map of heights, extended linearly beyond its knots.

    Attributes
    ----------
    knots : ndarray, shape (k + 1,)
        Increasing source heights.
    values : ndarray, shape (k + 1,)
        Their target heights (non-decreasing).
    """

    knots: np.ndarray
    values: np.ndarray

    @property
    def slopes(self) -> np.ndarray:
        """``(k,)`` slopes of the pieces."""
        return np.diff(self.values) / np.diff(self.knots)

    def __call__(self, y: np.ndarray) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        s = self.slopes
        out = np.interp(y, self.knots, self.values)
        lo, hi = y < self.knots[0], y > self.knots[-1]
        out[lo] = self.values[0] + s[0] * (y[lo] - self.knots[0])
        out[hi] = self.values[-1] + s[-1] * (y[hi] - self.knots[-1])
        return out

    def slope_at(self, y: np.ndarray) -> np.ndarray:
        """Slope of the piece holding every height ``y``."""
        k = np.searchsorted(self.knots, np.asarray(y, dtype=float), side="right") - 1
        return self.slopes[np.clip(k, 0, len(self.knots) - 2)]



#: Least height span of a warp's knots (normalized frame: RMS radius 1): a flat shape
#: (a rug, a panel lying down) gets well-defined knots instead of a division by zero.
_MIN_SPAN = 1e-3


def _height_range(points: np.ndarray, up: int) -> tuple[float, float]:
    lo, hi = float(points[:, up].min()), float(points[:, up].max())
    return lo, max(hi, lo + _MIN_SPAN)


def _start_warp(lo, hi, ys, yt, lo_t, hi_t, n_knots, min_slope=0.05) -> HeightWarp:
    knots = np.linspace(lo, hi, n_knots + 1)
    if ys is None:  # ends: floor onto floor, top onto top
        slope = (hi_t - lo_t) / (hi - lo)
    else:  # floor onto floor, support onto support
        slope = (yt - lo_t) / max(ys - lo, 1e-9 * (hi - lo))
    # a flat target, or a support at floor level: no fold, no zero slope
    return HeightWarp(knots, lo_t + (knots - lo) * max(slope, min_slope))



def _fit_warp(ya, yb, knots, *, min_slope, smoothness) -> HeightWarp:
    """Least-squares monotone warp ``yb ~ w(ya)`` (bounded slopes, smooth)."""
    d = np.diff(knots)
    k = len(d)
    # w(y) = c + sum_q slope_q * clip(y - knot_q, 0, d_q): slopes are the unknowns
    Z = np.clip(ya[:, None] - knots[None, :-1], 0.0, d[None, :])
    Z[:, 0] += np.minimum(ya - knots[0], 0.0)  # linear below the first knot
    Z[:, -1] += np.maximum(ya - knots[-1], 0.0)  # and above the last
    A = np.hstack([np.ones((len(ya), 1)), Z])
    # smoothness rows: neighbouring slopes alike, scaled with the data size
    w = smoothness * np.sqrt(len(ya)) * float(np.mean(d))
    S = np.zeros((k - 1, k + 1))
    idx = np.arange(k - 1)
    S[idx, 1 + idx], S[idx, 2 + idx] = w, -w
    res = lsq_linear(np.vstack([A, S]), np.concatenate([yb, np.zeros(k - 1)]),
                     bounds=(np.r_[-np.inf, np.full(k, min_slope)], np.inf), method="bvls")
    c, slopes = res.x[0], res.x[1:]
    return HeightWarp(knots, c + np.concatenate([[0.0], np.cumsum(slopes * d)]))



def _warp_eval(y, lo, step, values, slopes):
    """Batched warps on uniform knots: heights (B, n) -> (warped (B, n), slopes (B, n))."""
    k = slopes.shape[1]
    q = np.clip(((y - lo[:, None]) / step[:, None]).astype(np.intp), 0, k - 1)
    q = np.where(y < lo[:, None], 0, q)  # truncation toward zero below the first knot
    v0 = np.take_along_axis(values, q, axis=1)
    sl = np.take_along_axis(slopes, q, axis=1)
    return v0 + sl * (y - (lo[:, None] + q * step[:, None])), sl


def _warp_inverse(z, lo, step, values, slopes):
    """Inverse of the batched warps (every slope positive): (B, n) -> (B, n)."""
    k = slopes.shape[1]
    q = np.sum(z[:, :, None] >= values[:, None, 1:k], axis=2)
    v0 = np.take_along_axis(values, q, axis=1)
    sl = np.take_along_axis(slopes, q, axis=1)
    return lo[:, None] + q * step[:, None] + (z - v0) / sl


def _solve_warps(ya, yb, w, lo, step, k, *, min_slope, smoothness):
    """Batched :func:`_fit_warp` with weights, on uniform knots.

    Per problem: ``min sum_m w_m (c + Z_m s - yb_m)^2 + lam ||D s||^2`` over the offset ``c``
    and the slopes ``s >= min_slope``; the offset is eliminated (Schur complement of the
    normal equations), the unconstrained solution is kept where it satisfies the bound,
    the others are solved as an NNLS problem on the Cholesky factor.

    Parameters
    ----------
    ya, yb, w : ndarray, shape (B, m)
        Source and target heights of the pairs, and their weights.
    lo, step : ndarray, shape (B,)
        First knot and knot spacing.
    k : int
        Pieces.

    Returns
    -------
    values : ndarray, shape (B, k + 1)
    slopes : ndarray, shape (B, k)
    """
    B = ya.shape[0]
    starts = lo[:, None] + step[:, None] * np.arange(k)[None, :]
    Z = np.clip(ya[:, :, None] - starts[:, None, :], 0.0, step[:, None, None])
    Z[:, :, 0] += np.minimum(ya - lo[:, None], 0.0)  # linear below the first knot
    Z[:, :, -1] += np.maximum(ya - (lo + k * step)[:, None], 0.0)  # and above the last
    Zw = Z * w[:, :, None]
    sw = w.sum(axis=1)
    zw = Zw.sum(axis=1)
    G = np.matmul(Zw.transpose(0, 2, 1), Z)
    hz = np.matmul(Zw.transpose(0, 2, 1), yb[:, :, None])[:, :, 0]
    hy = np.einsum("bm,bm->b", w, yb)
    # the smoothness weight of _fit_warp: (smoothness * sqrt(m) * spacing)^2 per row
    D = np.eye(k - 1, k) - np.eye(k - 1, k, 1)
    G = G + ((smoothness * step) ** 2 * sw)[:, None, None] * (D.T @ D)[None]
    M = G - zw[:, :, None] * zw[:, None, :] / sw[:, None, None]
    r = hz - zw * (hy / sw)[:, None]
    M += 1e-12 * np.trace(M, axis1=1, axis2=2)[:, None, None] * np.eye(k)
    s = np.linalg.solve(M, r[:, :, None])[:, :, 0]
    for b in np.flatnonzero((s < min_slope).any(axis=1)):
        # s = min_slope + u, u >= 0:  min 1/2 u'Mu - (r - M min_slope)'u  =  NNLS on L'
        L = np.linalg.cholesky(M[b])
        u, _ = nnls(L.T, np.linalg.solve(L, r[b] - M[b] @ np.full(k, min_slope)))
        s[b] = min_slope + u
    c = (hy - np.einsum("bq,bq->b", zw, s)) / sw
    values = c[:, None] + np.concatenate(
        [np.zeros((B, 1)), np.cumsum(s * step[:, None], axis=1)], axis=1)
    return values, s

