"""Initial maps for upright man-made shapes: support surfaces aligned, heights warped.

A similarity transform cannot map a stool onto a chair, nor a bar chair onto a dining
chair: the proportions of their parts differ (a bar chair's legs are two thirds of its
height, a dining chair's less than half), so the best similarity puts the stool's seat on
the chair's back (on COSEG the rigid matcher puts far fewer of the stools' and bar chairs'
samples on the right part than this one; benchmarks/README.md, "Upright matcher").  For a
collection that is *upright* (a known up axis, as in repositories of furniture) a richer
transform fixes this:

* horizontally, a similarity in the plane orthogonal to ``up`` (rotation about ``up``,
  uniform scale, translation);
* vertically, a monotone piecewise-linear warp of the height (``n_knots`` pieces, every
  slope at least ``min_slope``; a smoothness term ties neighbouring slopes), which can
  shorten the legs and lengthen the back.

Fitting is an ICP on the shapes' surface samples (:class:`fmapflow.maps.rigid.RigidShape`,
normalized frames) with *normals*: nearest points are matched both ways, pairs whose
unsigned normals differ by more than ``arccos(min_cos)`` are rejected (the usual
normal-compatibility test of ICP variants, Rusinkiewicz & Levoy 2001), the worst ``trim``
of each direction is dropped, then the horizontal similarity (closed form) and the warp (a
small bounded least-squares problem, :func:`scipy.optimize.lsq_linear`) are refitted.  The
residual adds a normal term, ``sqrt(d^2 + (normal_weight * sin(angle))^2)``, so that a
seat resting on a back (perpendicular normals) scores worse than a seat on a seat.

ICP is local; the starts are what find the right parts.  A *support surface* is a height
where much of the surface faces up (seat, table top, shelf): :func:`support_heights`
finds the ``n_support`` largest ones per shape, and every (source, target) pair of them
is a start (the warp sends the floor to the floor and one support height onto the
other), as is the plain start (floor to floor, top to top).  The start pairing the two
largest supports is preferred unless another start's residual is smaller by more than
``margin``: on COSEG the preferred start's maps are right more often than the lowest
residual's (for the stools and bar chairs).
Every start runs a coarse ICP on few points; the preferred and the best ones go on to
the fine ICP.

Two implementations: :func:`align_upright` (one pair, k-d trees and
:func:`scipy.optimize.lsq_linear`: the reference) and :func:`align_upright_pairs` (many
pairs as one array program with the rigid matcher's voxel-grid look-ups and a closed-form
warp solver; what :func:`fmapflow.maps.initial.match_samples` uses), several times faster
for the same accuracy (benchmarks/README.md, "Upright matcher").  The height warp
(model, fit and batched solver) is in :mod:`fmapflow.maps.upright_warp`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .rigid_data import RigidShape, _Stack
from .upright_warp import (
    HeightWarp,
    _fit_warp,
    _height_range,
    _solve_warps,
    _start_warp,
    _warp_eval,
    _warp_inverse,
)

__all__ = [
    "HeightWarp",
    "UprightAlignment",
    "support_heights",
    "fit_upright",
    "align_upright",
    "align_upright_pairs",
]


@dataclass(frozen=True)
class UprightAlignment:
    """Horizontal similarity x vertical warp between two normalized frames.

    ``x -> y``: ``y[h] = scale * rotation @ x[h] + translation`` on the two horizontal
    axes ``h`` and ``y[up] = warp(x[up])``.

    Attributes
    ----------
    up : int
        Index of the up axis (0, 1 or 2).
    rotation : ndarray, shape (2, 2)
        Proper rotation about ``up`` (acting on the horizontal axes in increasing order).
    scale : float
    translation : ndarray, shape (2,)
    warp : HeightWarp
    residual : float
        Symmetric trimmed RMS of the normal-weighted nearest-point distances, target RMS
        radii (lower is better).
    start : str
        The start it came from: ``"support:a/b"`` (source support ``a`` onto target
        support ``b``, 0 = largest) or ``"ends"``; with ``"@<degrees>"`` for a turned start.
    """

    up: int
    rotation: np.ndarray
    scale: float
    translation: np.ndarray
    warp: HeightWarp
    residual: float
    start: str

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Source points ``(n, 3)`` (source normalized frame) -> target normalized frame."""
        x = np.asarray(points, dtype=float)
        h = _horizontal(self.up)
        y = np.empty_like(x)
        y[:, h] = self.scale * x[:, h] @ self.rotation.T + self.translation
        y[:, self.up] = self.warp(x[:, self.up])
        return y

    def apply_normals(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Unit normals at ``points`` carried by the map (inverse transpose of its Jacobian)."""
        h = _horizontal(self.up)
        m = np.empty_like(np.asarray(normals, dtype=float))
        m[:, h] = normals[:, h] @ self.rotation.T / self.scale
        m[:, self.up] = normals[:, self.up] / self.warp.slope_at(points[:, self.up])
        return m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)


def _horizontal(up: int) -> list[int]:
    return [a for a in range(3) if a != up]


def support_heights(
    points: np.ndarray, normals: np.ndarray, *, up: int = 1, count: int = 2,
    bins: int = 32, min_cos: float = 0.8,
) -> np.ndarray:
    """Heights of the largest up-facing surface concentrations, largest first.

    Parameters
    ----------
    points, normals : ndarray, shape (n, 3)
        Area-weighted surface samples and their unit (unsigned) normals.
    up : int
    count : int
        At most this many heights; peaks closer than two bins to a larger one are skipped.
    bins : int
        Histogram bins over the height range.
    min_cos : float
        A sample faces up (or down) when ``|normal[up]| >= min_cos``.

    Returns
    -------
    ndarray, shape (<= count,)
    """
    y = np.asarray(points, dtype=float)[:, up]
    facing = np.abs(np.asarray(normals, dtype=float)[:, up]) >= min_cos
    lo, hi = float(y.min()), float(y.max())
    if not hi > lo or not facing.any():
        return np.empty(0)
    hist, edges = np.histogram(y[facing], bins=bins, range=(lo, hi))
    hist = np.convolve(hist.astype(float), [1.0, 2.0, 1.0], mode="same")
    out = []
    for _ in range(int(count)):
        k = int(np.argmax(hist))
        if hist[k] <= 0:
            break
        out.append(0.5 * (edges[k] + edges[k + 1]))
        hist[max(0, k - 2) : k + 3] = 0.0
    return np.asarray(out)


def _fit_horizontal(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """2-D similarity ``b ~ s R a + t`` (proper rotation, symmetric scale estimate)."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    A, B = a - ma, b - mb
    U, _, Vt = np.linalg.svd(B.T @ A)
    if np.linalg.det(U @ Vt) < 0:
        U[:, 1] *= -1.0
    R = U @ Vt
    s = float(np.sqrt(np.sum(B * B) / max(np.sum(A * A), 1e-300)))
    return R, s, mb - s * R @ ma


def fit_upright(
    src_points: np.ndarray, src_normals: np.ndarray, dst_points: np.ndarray,
    dst_normals: np.ndarray, start: UprightAlignment, *, iterations: int = 20,
    trim: float = 0.3, normal_weight: float = 0.2, min_cos: float = 0.5,
    min_slope: float = 0.05, smoothness: float = 0.1, tol: float = 1e-4,
    rtol: float = 1e-3,
) -> UprightAlignment:
    """ICP of an :class:`UprightAlignment` from ``start`` (see the module docstring).

    Parameters
    ----------
    src_points, src_normals : ndarray, shape (n, 3)
        Source surface samples (normalized frame) and unit normals (sign ignored).
    dst_points, dst_normals : ndarray, shape (n', 3)
        The same for the target.
    start : UprightAlignment
        Initial transform; its warp's knots are kept.
    iterations : int
    trim : float
        Fraction of the worst pairs dropped per direction, in ``[0, 1)``.
    normal_weight : float
        Weight of the normal term of the distances (target RMS radii).
    min_cos : float
        Pairs with ``|n_src . n_dst| < min_cos`` are not fitted.
    min_slope, smoothness : float
        Lower bound of the warp's slopes; weight tying neighbouring slopes.
    tol : float
        Stop once the transform moves less than this ...
    rtol : float
        ... or the residual changes by less than this fraction of itself.

    Returns
    -------
    UprightAlignment
    """
    up, h = start.up, _horizontal(start.up)
    X, NX = np.asarray(src_points, float), np.asarray(src_normals, float)
    Y, NY = np.asarray(dst_points, float), np.asarray(dst_normals, float)
    tree_y = cKDTree(Y)
    keep_f = max(1, int(round((1.0 - trim) * len(X))))
    keep_b = max(1, int(round((1.0 - trim) * len(Y))))
    cur = start
    residual = previous = np.inf
    for it in range(iterations + 1):
        Z = cur.apply(X)
        NZ = cur.apply_normals(X, NX)
        df, jf = tree_y.query(Z)
        cf = np.abs(np.einsum("ni,ni->n", NZ, NY[jf]))
        db, jb = cKDTree(Z).query(Y)
        cb = np.abs(np.einsum("ni,ni->n", NY, NZ[jb]))
        ff = np.sqrt(df**2 + normal_weight**2 * (1.0 - np.minimum(cf, 1.0) ** 2))
        fb = np.sqrt(db**2 + normal_weight**2 * (1.0 - np.minimum(cb, 1.0) ** 2))
        tf, tb = np.partition(ff, keep_f - 1)[keep_f - 1], np.partition(fb, keep_b - 1)[keep_b - 1]
        residual = 0.5 * (np.sqrt(np.mean(np.sort(ff)[:keep_f] ** 2))
                          + np.sqrt(np.mean(np.sort(fb)[:keep_b] ** 2)))
        cur = UprightAlignment(up, cur.rotation, cur.scale, cur.translation, cur.warp,
                               float(residual), cur.start)
        if it == iterations or abs(previous - residual) < rtol * residual:
            break
        previous = residual
        wf, wb = (ff <= tf) & (cf >= min_cos), (fb <= tb) & (cb >= min_cos)
        a = np.concatenate([X[wf], X[jb[wb]]])
        b = np.concatenate([Y[jf[wf]], Y[wb]])
        if len(a) < 3 * len(cur.warp.knots):
            break  # too few compatible pairs to fit: keep the current transform
        R, s, t = _fit_horizontal(a[:, h], b[:, h])
        warp = _fit_warp(a[:, up], b[:, up], cur.warp.knots, min_slope=min_slope,
                         smoothness=smoothness)
        change = (np.abs(R - cur.rotation).max() + abs(s / cur.scale - 1.0)
                  + np.abs(t - cur.translation).max()
                  + np.abs(warp.values - cur.warp.values).max())
        cur = UprightAlignment(up, R, s, t, warp, float(residual), cur.start)
        if change < tol:
            break
    return cur


def _rotation2(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def align_upright(
    src: RigidShape, dst: RigidShape, *, up: int = 1, k: int = 1, n_knots: int = 8,
    n_support: int = 2, n_points: int = 512, iterations: int = 20, coarse_points: int = 256,
    coarse_iterations: int = 8, turns: int = 1, margin: float = 0.2, **options,
) -> list[UprightAlignment]:
    """Upright alignments of ``src`` onto ``dst`` (normalized frames), preferred first.

    Every start runs a short *coarse* ICP on ``coarse_points`` samples; the preferred start
    and the best coarse ones (``max(k, 2)`` in all) continue with the *fine* ICP on
    ``n_points`` samples.

    Parameters
    ----------
    src, dst : RigidShape
        With surface normals (:func:`fmapflow.maps.rigid.rigid_shape` computes them).
    up : int
        The collection's up axis (1 = +Y, the convention of most repositories).
    k : int
        Alignments returned (from different starts).
    n_knots : int
        Pieces of the height warp.
    n_support : int
        Support heights per shape that make starts (:func:`support_heights`).
    n_points, iterations : int
        Surface samples per shape (prefixes of the i.i.d. samples) and ICP iterations of
        the fine stage.
    coarse_points, coarse_iterations : int
        The same for the coarse stage (0 iterations: no coarse stage, every start fine).
    turns : int
        Horizontal start rotations: ``turns`` equal turns about ``up`` (1 = the shapes face
        one way, as repositories usually do; 4 = quarter turns).
    margin : float
        The preferred start (largest supports paired, unturned) wins unless another's
        residual is below ``1 / (1 + margin)`` of its own.
    **options
        Options of :func:`fit_upright`.

    Returns
    -------
    list of UprightAlignment
        ``k`` of them (fewer if there are fewer starts), best first; the ones beyond the
        fine stage's have coarse fits only.

    Raises
    ------
    ValueError
        If a shape has no normals (stored by an older version: recompute it).
    """
    if src.normals is None or dst.normals is None:
        raise ValueError(f"shape {src.id if src.normals is None else dst.id}: rigid data "
                         "without surface normals (made by an older fmapflow); recompute "
                         "it with rigid_shape")
    if up not in (0, 1, 2):
        raise ValueError(f"up must be 0, 1 or 2, got {up}")
    n = min(int(n_points), len(src.points), len(dst.points))
    X, NX = src.points[:n], src.normals[:n]
    Y, NY = dst.points[:n], dst.normals[:n]
    inits = _reference_starts(X, NX, Y, NY, up=up, n_knots=int(n_knots), n_support=n_support,
                              turns=turns)
    n_fine = len(inits)
    if coarse_iterations > 0 and len(inits) > max(int(k), 2):
        nc = min(int(coarse_points), n)
        inits = [fit_upright(X[:nc], NX[:nc], Y[:nc], NY[:nc], a,
                             iterations=int(coarse_iterations), **options) for a in inits]
        n_fine = max(int(k), 2)
    order = _ranked(range(len(inits)), [a.residual for a in inits], 0, margin)
    fine = [fit_upright(X, NX, Y, NY, inits[q], iterations=int(iterations), **options)
            for q in order[:n_fine]]
    pref = order.index(0) if 0 in order[:n_fine] else None
    results = ([fine[q] for q in _ranked(range(len(fine)), [a.residual for a in fine], pref,
                                         margin)]
               + [inits[q] for q in order[n_fine:]])
    return results[: max(int(k), 1)]


def _ranked(idx, residual, pref, margin: float) -> list:
    """``idx`` by ``residual[q]``; the preferred ``pref`` first unless clearly beaten.

    ``pref`` may be None (no preference) or absent from ``idx``.
    """
    order = sorted(idx, key=lambda q: residual[q])
    if pref in order and residual[pref] <= (1.0 + margin) * residual[order[0]]:
        order = [pref] + [q for q in order if q != pref]
    return order


def _reference_starts(X, NX, Y, NY, *, up: int, n_knots: int, n_support: int,
                      turns: int) -> list[UprightAlignment]:
    """Starts of :func:`align_upright`, the preferred one first (residual ``inf``)."""
    h = _horizontal(up)
    lo, hi = _height_range(X, up)
    lo_t, hi_t = _height_range(Y, up)
    sup_s = support_heights(X, NX, up=up, count=n_support)
    sup_t = support_heights(Y, NY, up=up, count=n_support)
    starts = [(f"support:{a}/{b}", ys, yt) for a, ys in enumerate(sup_s)
              for b, yt in enumerate(sup_t)]
    starts.append(("ends", None, None))
    ext_s = np.ptp(X[:, h], axis=0).mean()
    s0 = float(np.ptp(Y[:, h], axis=0).mean() / max(ext_s, 1e-12))
    cs, ct = X[:, h].mean(axis=0), Y[:, h].mean(axis=0)
    inits = []
    for turn in range(max(int(turns), 1)):
        deg = 360.0 * turn / max(int(turns), 1)
        R0 = _rotation2(deg)
        for label, ys, yt in starts:
            warp = _start_warp(lo, hi, ys, yt, lo_t, hi_t, n_knots)
            inits.append(UprightAlignment(up, R0, s0, ct - s0 * R0 @ cs, warp, np.inf,
                                          label + (f"@{deg:g}" if turn else "")))
    return inits


# --------------------------------------------------------------------------------------
# Batched fast path: many pairs, every start of a batch in one array program
# --------------------------------------------------------------------------------------


def _rot(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched ``x @ R^T``: R (B, 2, 2), x (B, n, 2)."""
    return np.matmul(x, R.transpose(0, 2, 1))


def _fit_horizontal_batch(a, b, w):
    """Batched weighted :func:`_fit_horizontal`: a, b (B, m, 2), w (B, m)."""
    sw = w.sum(axis=1)
    ma = np.einsum("bm,bmi->bi", w, a) / sw[:, None]
    mb = np.einsum("bm,bmi->bi", w, b) / sw[:, None]
    A, Bc = a - ma[:, None], b - mb[:, None]
    U, _, Vt = np.linalg.svd(np.matmul((Bc * w[:, :, None]).transpose(0, 2, 1), A))
    U[:, :, 1] *= np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)[:, None]
    R = U @ Vt
    va = np.einsum("bm,bm->b", w, np.einsum("bmi,bmi->bm", A, A))
    vb = np.einsum("bm,bm->b", w, np.einsum("bmi,bmi->bm", Bc, Bc))
    s = np.sqrt(vb / np.maximum(va, 1e-300))
    return R, s, mb - s[:, None] * np.einsum("bij,bj->bi", R, ma)


def _transform(R, s, t, lo, step, values, slopes, x, nx, up, h):
    """Points and unit normals (B, n, 3) through batched upright transforms."""
    z, nz = np.empty_like(x), np.empty_like(nx)
    z[:, :, h] = s[:, None, None] * _rot(R, x[:, :, h]) + t[:, None]
    z[:, :, up], sl = _warp_eval(x[:, :, up], lo, step, values, slopes)
    nz[:, :, h] = _rot(R, nx[:, :, h]) / s[:, None, None]
    nz[:, :, up] = nx[:, :, up] / sl
    nz /= np.maximum(np.linalg.norm(nz, axis=2, keepdims=True), 1e-300)
    return z, nz


def _icp_batch(st: _Stack, si, di, R, s, t, lo, step, values, *, up, n_points, iterations,
               mode, trim, normal_weight, min_cos, min_slope, smoothness, rtol=1e-3):
    """Batched :func:`fit_upright` of B problems with the rigid matcher's look-ups.

    Nearest points come from the voxel grids of :class:`fmapflow.maps.rigid_data._Stack`
    (``mode``: ``"grid"`` or ``"descent"``); the target points are pulled back through
    the inverse transform to find their nearest source points, whose distances are then
    measured forward in the target frame.

    Returns
    -------
    R, s, t, values, residual : shapes (B, 2, 2), (B,), (B, 2), (B, k + 1), (B,)
    """
    h = _horizontal(up)
    n = min(int(n_points), st.m)
    X, Y = st.points3[si, :n], st.points3[di, :n]
    NX, NY = st.normals3[si, :n], st.normals3[di, :n]
    k = values.shape[1] - 1
    keep = max(1, int(round((1.0 - trim) * n)))
    R, s, t, values = R.copy(), s.copy(), t.copy(), values.copy()
    residual = np.full(len(si), np.inf)
    previous = np.full(len(si), np.inf)
    act = np.arange(len(si))  # problems still iterating
    for it in range(iterations + 1):
        Ya, NYa = Y[act], NY[act]
        Ra, sa, ta, va, loa, stepa = R[act], s[act], t[act], values[act], lo[act], step[act]
        slopes = np.diff(va, axis=1) / stepa[:, None]
        Z, NZ = _transform(Ra, sa, ta, loa, stepa, va, slopes, X[act], NX[act], up, h)
        jq = st.nearest(di[act], Z, mode)
        Q = st.points.take(jq, axis=0)
        df = np.linalg.norm(Z - Q, axis=2)
        cf = np.abs(np.einsum("bni,bni->bn", NZ, st.normals.take(jq, axis=0)))
        W = np.empty_like(Ya)
        W[:, :, h] = _rot(Ra.transpose(0, 2, 1), Ya[:, :, h] - ta[:, None]) / sa[:, None, None]
        W[:, :, up] = _warp_inverse(Ya[:, :, up], loa, stepa, va, slopes)
        jp = st.nearest(si[act], W, mode)
        P = st.points.take(jp, axis=0)
        TP, NTP = _transform(Ra, sa, ta, loa, stepa, va, slopes, P,
                             st.normals.take(jp, axis=0), up, h)
        db = np.linalg.norm(TP - Ya, axis=2)
        cb = np.abs(np.einsum("bni,bni->bn", NTP, NYa))
        ff = np.sqrt(df**2 + normal_weight**2 * (1.0 - np.minimum(cf, 1.0) ** 2))
        fb = np.sqrt(db**2 + normal_weight**2 * (1.0 - np.minimum(cb, 1.0) ** 2))
        pf = np.partition(ff, keep - 1, axis=1)
        pb = np.partition(fb, keep - 1, axis=1)
        res = 0.5 * (np.sqrt(np.mean(pf[:, :keep] ** 2, axis=1))
                     + np.sqrt(np.mean(pb[:, :keep] ** 2, axis=1)))
        residual[act] = res
        if it == iterations:
            break
        done = np.abs(previous[act] - res) < rtol * res
        previous[act] = res
        w = np.concatenate([(ff <= pf[:, keep - 1 : keep]) & (cf >= min_cos),
                            (fb <= pb[:, keep - 1 : keep]) & (cb >= min_cos)], axis=1)
        w = w.astype(float)
        few = w.sum(axis=1) < 3 * (k + 1)  # too few compatible pairs: keep the transform
        w[few] = 1.0  # a well-posed placeholder fit, discarded
        a = np.concatenate([X[act], P], axis=1)
        b = np.concatenate([Q, Ya], axis=1)
        R1, s1, t1 = _fit_horizontal_batch(a[:, :, h], b[:, :, h], w)
        v1, _ = _solve_warps(a[:, :, up], b[:, :, up], w, loa, stepa, k, min_slope=min_slope,
                             smoothness=smoothness)
        upd = act[~few]
        R[upd], s[upd], t[upd], values[upd] = R1[~few], s1[~few], t1[~few], v1[~few]
        act = act[~(done | few)]
        if act.size == 0:
            break
    return R, s, t, values, residual


def _pair_starts(st: _Stack, a: int, b: int, n: int, up: int, n_knots: int, n_support: int):
    """Starts of one pair (stack indices): labels and (R, s, t, lo, step, values) each."""
    h = _horizontal(up)
    X, NX = st.points3[a, :n], st.normals3[a, :n]
    Y, NY = st.points3[b, :n], st.normals3[b, :n]
    lo, hi = _height_range(X, up)
    lo_t, hi_t = _height_range(Y, up)
    scale = float(np.ptp(Y[:, h], axis=0).mean() / max(np.ptp(X[:, h], axis=0).mean(), 1e-12))
    shift = Y[:, h].mean(axis=0) - scale * X[:, h].mean(axis=0)
    starts = [(f"support:{p}/{q}", ys, yt)
              for p, ys in enumerate(support_heights(X, NX, up=up, count=n_support))
              for q, yt in enumerate(support_heights(Y, NY, up=up, count=n_support))]
    starts.append(("ends", None, None))
    out = []
    for label, ys, yt in starts:
        warp = _start_warp(lo, hi, ys, yt, lo_t, hi_t, n_knots)
        out.append((label, scale, shift, lo, (hi - lo) / n_knots, warp.values))
    return out


def align_upright_pairs(
    shapes: Sequence[RigidShape], pairs: np.ndarray, *, up: int = 1, k: int = 1,
    n_knots: int = 8, n_support: int = 2, n_points: int = 512, iterations: int = 20,
    coarse_points: int = 128, coarse_iterations: int = 8, margin: float = 0.2,
    mode: str = "grid", batch_size: int = 64, trim: float = 0.3, normal_weight: float = 0.2,
    min_cos: float = 0.5, min_slope: float = 0.05, smoothness: float = 0.1,
) -> list[list[UprightAlignment]]:
    """Upright alignments of many pairs (the fast path of :func:`align_upright`).

    The same model, starts, stages and preference as :func:`align_upright`, run for all
    starts of ``batch_size`` pairs at once with the voxel-grid nearest points of the rigid
    matcher (error up to about a voxel) instead of k-d trees, and the warp's bounded
    least squares solved in closed form where the bound is inactive.  The coarse stage
    uses 128 points (the reference 256): as accurate on COSEG, in a quarter less time.
    Several times faster than :func:`align_upright` for the same accuracy
    (benchmarks/README.md, "Upright matcher").

    Parameters
    ----------
    shapes : sequence of RigidShape
        With normals, all built with the same ``n_points``.
    pairs : array of int, shape (P, 2)
        Rows ``(i, j)``: align ``shapes[i]`` onto ``shapes[j]``.
    mode : {"grid", "descent"}
        Nearest-point look-ups of the fine stage (the coarse one uses the grid).
    batch_size : int
        Pairs per array program.
    up, k, n_knots, n_support, n_points, iterations, coarse_points, coarse_iterations, margin
        See :func:`align_upright`.
    trim, normal_weight, min_cos, min_slope, smoothness
        See :func:`fit_upright`.

    Returns
    -------
    list of list of UprightAlignment
        Per pair, ``k`` alignments (fewer if there are fewer starts), preferred first.

    Raises
    ------
    ValueError
        Bad options, or a shape without normals.
    """
    if up not in (0, 1, 2):
        raise ValueError(f"up must be 0, 1 or 2, got {up}")
    if mode not in ("grid", "descent"):
        raise ValueError(f"mode must be 'grid' or 'descent', got {mode!r}")
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    missing = [sh.id for sh in shapes if sh.normals is None]
    if missing:
        raise ValueError(f"shape {missing[0]}: rigid data without surface normals (made by an "
                         "older fmapflow); recompute it with rigid_shape")
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    k = max(int(k), 1)
    opts = dict(up=up, trim=trim, normal_weight=normal_weight, min_cos=min_cos,
                min_slope=min_slope, smoothness=smoothness)
    out: list[list[UprightAlignment]] = []
    step = max(int(batch_size), 1)
    for first in range(0, len(pairs), step):
        used, inv = np.unique(pairs[first : first + step], return_inverse=True)
        st = _Stack([shapes[u] for u in used])
        out += _align_upright_batch(
            st, inv.reshape(-1, 2), k=k, n_knots=int(n_knots), n_support=int(n_support),
            n_points=min(int(n_points), st.m), iterations=iterations,
            coarse_points=coarse_points, coarse_iterations=coarse_iterations, margin=margin,
            mode=mode, opts=opts)
    return out


def _batch_starts(st: _Stack, pairs: np.ndarray, n: int, up: int, n_knots: int,
                  n_support: int):
    """The starts of all pairs (stack indices) of a batch, pair after pair.

    Returns
    -------
    rows, si, di : ndarray of int, shape (B,)
        Pair, source and target of every start.
    labels : list of str
    scale, shift, lo, step, values : ndarray
        Shapes (B,), (B, 2), (B,), (B,), (B, n_knots + 1): see :func:`_pair_starts`.
    """
    rows, si, di, labels, par = [], [], [], [], []
    for p, (a, b) in enumerate(pairs):
        for start in _pair_starts(st, int(a), int(b), n, up, n_knots, n_support):
            rows.append(p)
            si.append(a)
            di.append(b)
            labels.append(start[0])
            par.append(start[1:])
    rows, si, di = np.array(rows), np.array(si), np.array(di)
    scale, shift, lo, step, values = (np.array(x, dtype=float) for x in zip(*par, strict=True))
    return rows, si, di, labels, scale, shift, lo, step, values


def _align_upright_batch(st: _Stack, pairs: np.ndarray, *, k: int, n_knots: int,
                         n_support: int, n_points: int, iterations: int, coarse_points: int,
                         coarse_iterations: int, margin: float, mode: str,
                         opts: dict) -> list[list[UprightAlignment]]:
    """:func:`align_upright_pairs` of one batch (stack indices), ``n_points <= st.m``."""
    n_fine = max(k, 2)
    up = opts["up"]
    rows, si, di, labels, scale, shift, lo, step, values = _batch_starts(
        st, pairs, n_points, up, n_knots, n_support)
    R = np.broadcast_to(np.eye(2), (len(rows), 2, 2)).copy()
    # coarse stage: every start
    R, scale, shift, values, res = _icp_batch(
        st, si, di, R, scale, shift, lo, step, values, n_points=coarse_points,
        iterations=coarse_iterations, mode="grid", **opts)
    first_of = {p: int(np.flatnonzero(rows == p)[0]) for p in range(len(pairs))}
    orders = {p: _ranked(list(np.flatnonzero(rows == p)), res, first_of[p], margin)
              for p in range(len(pairs))}
    fine = np.array([q for p in range(len(pairs)) for q in orders[p][:n_fine]])
    # fine stage: the preferred and best coarse starts of every pair
    Rf, sf, tf, vf, rf = _icp_batch(
        st, si[fine], di[fine], R[fine], scale[fine], shift[fine], lo[fine], step[fine],
        values[fine], n_points=n_points, iterations=iterations, mode=mode, **opts)
    R[fine], scale[fine], shift[fine], values[fine], res[fine] = Rf, sf, tf, vf, rf
    out = []
    for p in range(len(pairs)):
        top = _ranked(orders[p][:n_fine], res, first_of[p], margin) + orders[p][n_fine:]
        out.append([
            UprightAlignment(up, R[q], float(scale[q]), shift[q],
                             HeightWarp(lo[q] + step[q] * np.arange(n_knots + 1), values[q]),
                             float(res[q]), labels[q])
            for q in top[:k]])
    return out
