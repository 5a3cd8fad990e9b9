"""Building blocks of the rigid alignment search: starts, batched ICP, similarity fit.

All of it works on B problems at once in normalized frames (``y_n = s R x_n + t``), with the
nearest-point look-ups of :class:`fmapflow.maps.rigid_data._Stack`; the ICP and the
residual are described in :mod:`fmapflow.maps.rigid`.  :func:`fmapflow.maps.rigid.align_pairs`
(in :mod:`fmapflow.maps.rigid_align`) chains them.
"""

from __future__ import annotations

import itertools

import numpy as np

from .rigid_data import _Stack

__all__ = ["START_LABELS", "axis_rotations"]


def axis_rotations(*, tilted: bool = False) -> np.ndarray:
    """The 24 proper rotations that map coordinate axes to coordinate axes (and tilts).

    Parameters
    ----------
    tilted : bool
        Also return each of them preceded by a 45 degree turn about each coordinate axis
        (``T_k @ M``), 96 rotations in all: the principal axes of two different shapes
        can disagree by up to 45 degrees when two variances are close (a chair whose
        height and depth are similar), and ICP does not recover from that.

    Returns
    -------
    ndarray, shape (24, 3, 3) or (96, 3, 3)
        Signed permutation matrices with determinant +1, the identity first; then the
        tilted ones, by tilt axis x, y, z.
    """
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    base = np.array(mats)
    if not tilted:
        return base
    c = s = np.sqrt(0.5)
    tilts = [
        np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    ]
    return np.concatenate([base] + [tilt @ base for tilt in tilts])


_AXIS_ROTATIONS = axis_rotations()
_DENSE_ROTATIONS = axis_rotations(tilted=True)
_CANDIDATE_SETS = ("auto", "all", "dense", "identity", "axes")
# two results are "the same alignment" within these (normalized frames), see _near
_SAME_LOG_SCALE = float(np.log(1.15))
_SAME_SHIFT = 0.15
_START_BOX_POINTS = 256  # source points that estimate its extent for the box starts


def _trimmed(d: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``d (B, n)``: mask of the ``keep`` smallest entries and their RMS."""
    part = np.partition(d, keep - 1, axis=1)
    rms = np.sqrt(np.mean(part[:, :keep] ** 2, axis=1))
    return d <= part[:, keep - 1 : keep], rms


def _fit_similarity(
    a: np.ndarray,
    b: np.ndarray,
    w: np.ndarray,
    scale: np.ndarray | None,
    a_sq: np.ndarray,
    b_sq: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched weighted similarity fit ``b ~ s R a + t`` without reflection.

    Parameters
    ----------
    a, b : ndarray, shape (B, n, 3)
    w : ndarray, shape (B, n)
        Non-negative weights, at least one positive per row.
    scale : ndarray, shape (B,), or None
        Fixed scales, or None to estimate them (symmetric estimate, see the module
        docstring of :mod:`fmapflow.maps.rigid`).
    a_sq, b_sq : ndarray, shape (B, n)
        Squared norms of the points (looked up from precomputed ones: cheaper).

    Returns
    -------
    R : (B, 3, 3), s : (B,), t : (B, 3)
    """
    # weighted sums by matrix products: reductions over the middle axis of (B, n, 3) arrays
    # are several times slower in numpy
    wsum = w.sum(axis=1)
    ma = np.matmul(w[:, None, :], a)[:, 0] / wsum[:, None]
    mb = np.matmul(w[:, None, :], b)[:, 0] / wsum[:, None]
    wa = a * w[:, :, None]
    # sum_k w_k (b_k - mb)(a_k - ma)^T
    H = np.matmul(b.transpose(0, 2, 1), wa) - wsum[:, None, None] * mb[:, :, None] * ma[:, None]
    U, _, Vt = np.linalg.svd(H)
    d = np.where(np.linalg.det(np.matmul(U, Vt)) < 0, -1.0, 1.0)
    U[:, :, 2] *= d[:, None]  # U diag(1, 1, d) Vt: the nearest proper rotation
    R = np.matmul(U, Vt)
    if scale is None:
        va = np.einsum("bn,bn->b", w, a_sq) - wsum * np.einsum("bi,bi->b", ma, ma)
        vb = np.einsum("bn,bn->b", w, b_sq) - wsum * np.einsum("bi,bi->b", mb, mb)
        s = np.sqrt(np.maximum(vb, 0.0) / np.maximum(va, 1e-300))
    else:
        s = scale
    t = mb - s[:, None] * np.matmul(R, ma[:, :, None])[:, :, 0]
    return R, s, t


def _icp(
    st: _Stack,
    si: np.ndarray,
    di: np.ndarray,
    R: np.ndarray,
    s: np.ndarray,
    t: np.ndarray,
    *,
    iterations: int,
    n_points: int,
    trim: float,
    scale: np.ndarray | None,
    mode: str,
    tol: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched symmetric trimmed ICP of B problems in normalized frames.

    Parameters
    ----------
    st : _Stack
    si, di : ndarray of int, shape (B,)
        Stack index of the source / target of every problem.
    R, s, t : ndarray, shapes (B, 3, 3), (B,), (B, 3)
        Initial transforms ``y_n = s R x_n + t``.
    iterations, n_points : int
        Refits, and points per direction (prefixes of the surface samples).
    trim : float or (float, float)
        Fraction of worst pairs dropped, for both directions or (source -> target,
        target -> source).
    scale : ndarray, shape (B,), or None
        Fixed scales (then ``s`` must equal them), or None to estimate.
    mode : {"grid", "descent", "exact"}
        Nearest-point look-up, see :meth:`_Stack.nearest`.
    tol : float
        A problem stops once its transform moves less than this.

    Returns
    -------
    R, s, t, residual : shapes (B, 3, 3), (B,), (B, 3), (B,)
        ``residual`` is that of the returned transforms.
    """
    n = min(int(n_points), st.m)
    X, Y = st.points3[si, :n], st.points3[di, :n]
    nX, nY = st.sqnorm3[si, :n], st.sqnorm3[di, :n]
    tf_, tb_ = (trim, trim) if np.isscalar(trim) else trim
    keep_f = max(1, int(round((1.0 - tf_) * n)))
    keep_b = max(1, int(round((1.0 - tb_) * n)))
    R, s, t = R.copy(), s.copy(), t.copy()
    residual = np.empty(len(R))
    act = np.arange(len(R))  # problems still iterating
    for it in range(iterations + 1):
        if act.size < len(R):
            Xa, Ya, nXa, nYa = X[act], Y[act], nX[act], nY[act]
            sia, dia = si[act], di[act]
        else:
            Xa, Ya, nXa, nYa, sia, dia = X, Y, nX, nY, si, di
        Ra, sa, ta = R[act], s[act], t[act]
        Z = np.matmul(Xa, (sa[:, None, None] * Ra).transpose(0, 2, 1)) + ta[:, None, :]
        jq = st.nearest(dia, Z, mode)
        Q = st.points.take(jq, axis=0)
        df = Z - Q
        df = np.sqrt(np.einsum("bni,bni->bn", df, df))
        # target points pulled back into the source frame; distances scaled back by s
        W = np.matmul(Ya - ta[:, None, :], Ra / sa[:, None, None])
        jp = st.nearest(sia, W, mode)
        P = st.points.take(jp, axis=0)
        db = W - P
        db = sa[:, None] * np.sqrt(np.einsum("bni,bni->bn", db, db))
        wf, rf = _trimmed(df, keep_f)
        wb, rb = _trimmed(db, keep_b)
        residual[act] = 0.5 * (rf + rb)
        if it == iterations:
            break
        R1, s1, t1 = _fit_similarity(
            np.concatenate([Xa, P], axis=1),
            np.concatenate([Q, Ya], axis=1),
            np.concatenate([wf, wb], axis=1).astype(float),
            None if scale is None else scale[act],
            np.concatenate([nXa, st.sqnorm.take(jp)], axis=1),
            np.concatenate([st.sqnorm.take(jq), nYa], axis=1),
        )
        change = np.abs(R1 - Ra).max(axis=(1, 2)) + np.abs(s1 / sa - 1.0)
        change += np.abs(t1 - ta).max(axis=1)
        R[act], s[act], t[act] = R1, s1, t1
        # a problem that moved less than tol keeps the residual just measured: the change
        # of the residual is of the order of tol, and the final look-up pass is saved
        act = act[change >= tol]
        if act.size == 0:
            break
    return R, s, t, residual


def _initial_rotations(
    src_axes: np.ndarray, dst_axes: np.ndarray, candidates: str | np.ndarray
) -> tuple[np.ndarray, list[str]]:
    """Candidate rotations ``(P, c, 3, 3)`` (normalized frames) and their labels."""
    P = len(src_axes)
    if isinstance(candidates, str):
        if candidates not in _CANDIDATE_SETS:
            raise ValueError(f"candidates must be one of {sorted(_CANDIDATE_SETS)} or an "
                             f"array of rotations, got {candidates!r}")
        rots, labels = [], []
        if candidates != "axes":
            rots.append(np.broadcast_to(np.eye(3), (P, 1, 3, 3)))
            labels.append("identity")
        if candidates != "identity":
            M = _AXIS_ROTATIONS if candidates in ("axes", "all") else _DENSE_ROTATIONS
            # x -> A_d M A_s^T x: source principal axes onto (signed, permuted) target axes
            rots.append(np.einsum("pij,cjk,plk->pcil", dst_axes, M, src_axes))
            labels += [f"axes:{c}" for c in range(len(M))]
        return np.concatenate(rots, axis=1), labels
    R = np.asarray(candidates, dtype=float).reshape(-1, 3, 3)
    if R.shape[0] == 0 or not (
        np.allclose(np.linalg.det(R), 1.0, atol=1e-6)
        and np.allclose(np.einsum("cji,cjk->cik", R, R), np.eye(3), atol=1e-6)
    ):
        raise ValueError("candidate rotations must be a non-empty (c, 3, 3) array of rotations")
    return np.broadcast_to(R, (P, *R.shape)), [f"given:{c}" for c in range(len(R))]


def _trace_limit(min_angle_deg: float) -> float:
    # trace(R1^T R2) = 1 + 2 cos(angle): rotations closer than min_angle have a larger trace
    return 1.0 + 2.0 * float(np.cos(np.radians(min_angle_deg)))


def _near(R: np.ndarray, s: np.ndarray, t: np.ndarray, min_angle_deg: float) -> np.ndarray:
    """``(P, c, c)`` bool: the transforms (normalized frames) count as the same alignment.

    Same = rotations within ``min_angle_deg``, scales within 15 % and translations within
    0.15 target RMS radii.
    """
    same = np.einsum("pcij,pdij->pcd", R, R) > _trace_limit(min_angle_deg)
    same &= np.abs(np.log(s[:, :, None] / s[:, None, :])) < _SAME_LOG_SCALE
    dt = t[:, :, None, :] - t[:, None, :, :]
    same &= np.einsum("pcdi,pcdi->pcd", dt, dt) < _SAME_SHIFT**2
    return same


def _pick_distinct(score: np.ndarray, near: np.ndarray, count: int) -> np.ndarray:
    """Greedy per-row choice of the ``count`` best candidates that are pairwise not near.

    Parameters
    ----------
    score : ndarray, shape (P, c)
        Lower is better; ``inf`` entries are never picked.
    near : ndarray of bool, shape (P, c, c)
    count : int

    Returns
    -------
    ndarray of int64, shape (P, count)
        Candidate indices, -1 where fewer distinct candidates exist.
    """
    P = score.shape[0]
    avail = np.isfinite(score)
    out = np.full((P, count), -1, dtype=np.int64)
    rows = np.arange(P)
    for slot in range(count):
        masked = np.where(avail, score, np.inf)
        pick = masked.argmin(axis=1)
        ok = np.isfinite(masked[rows, pick])
        out[ok, slot] = pick[ok]
        avail &= ~(near[rows, pick] & ok[:, None])
        avail[rows[ok], pick[ok]] = False
    return out


#: Initial (translation, scale) starts of ``starts="multi"``, in this order.  Translation:
#: centroid onto centroid, or (centroids otherwise) the lowest / highest points along one
#: axis of the target frame onto each other (``min-y`` is the floor of a +Y-up repository).
#: Scale: RMS radius onto RMS radius (``rms``), or 1 in input units (``unit``, right for
#: a collection in a common unit, where the RMS normalization would shrink a chair to a
#: stool's size).
START_LABELS: tuple[str, ...] = tuple(
    f"{where}/{scale}"
    for scale in ("rms", "unit")
    for where in ("centroid", "min-x", "max-x", "min-y", "max-y", "min-z", "max-z")
)


def _start_transforms(
    st: _Stack, si: np.ndarray, di: np.ndarray, R: np.ndarray, starts: str,
    fixed: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial scales ``(B, n_s)`` and translations ``(B, n_s, 3)`` for rotations ``R``."""
    B = len(si)
    unit = st.radius[si] / st.radius[di]
    if starts == "centroid":
        s0 = (np.ones(B) if fixed is None else fixed)[:, None]
        return s0, np.zeros((B, 1, 3))
    scales = np.stack([np.ones(B), unit], axis=1) if fixed is None else np.stack(
        [fixed, fixed], axis=1)
    # extent of the rotated source from a subsample (the points are i.i.d.)
    Xr = np.matmul(st.points3[si, :_START_BOX_POINTS], R.transpose(0, 2, 1))
    lo_a, hi_a = Xr.min(axis=1), Xr.max(axis=1)
    lo_b, hi_b = st.pmin[di], st.pmax[di]
    S = np.repeat(scales, 7, axis=1)  # (B, 14)
    T = np.zeros((B, 2, 7, 3))
    for m in range(2):
        sc = scales[:, m, None]
        for ax in range(3):
            T[:, m, 1 + 2 * ax, ax] = lo_b[:, ax] - sc[:, 0] * lo_a[:, ax]
            T[:, m, 2 + 2 * ax, ax] = hi_b[:, ax] - sc[:, 0] * hi_a[:, ax]
    return S, T.reshape(B, 14, 3)
