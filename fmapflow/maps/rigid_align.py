"""The rigid alignment search: results, :func:`align_pairs` and its one-pair forms.

The stages (identity starts, rotated starts, selection of distinct results, polish) are
described in :mod:`fmapflow.maps.rigid`; their building blocks are in
:mod:`fmapflow.maps.rigid_icp`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .rigid_data import RigidShape, _Stack
from .rigid_icp import (
    START_LABELS,
    _icp,
    _initial_rotations,
    _near,
    _pick_distinct,
    _start_transforms,
)

__all__ = ["Alignment", "PairAlignments", "align_pairs", "align_pair", "align_pair_candidates"]

# subtracted from the scores of preferred (identity) results: larger than any residual
_PREFERENCE_OFFSET = 1e6


@dataclass(frozen=True)
class Alignment:
    """A similarity transform ``x -> scale * rotation @ x + translation`` (input units).

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Proper rotation (``det == +1``).
    translation : ndarray, shape (3,)
    scale : float
    residual : float
        Symmetric trimmed RMS nearest-point distance after alignment, in units of the
        target's RMS radius (lower is better; ~0.02 for a resampled copy of the same shape,
        ~0.05-0.1 for two different chairs).
    init : str
        Initial rotation it came from: ``"identity"``, ``"axes:<c>"`` (the c-th of
        ``axis_rotations(tilted=True)`` between the principal frames; c < 24 without
        tilt) or ``"given:<c>"``.
    start : str
        Initial translation / scale (:data:`START_LABELS`).
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    residual: float
    init: str = "identity"
    start: str = "centroid/rms"

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform source points ``(..., 3)`` into the target's frame."""
        p = np.asarray(points, dtype=float)
        return self.scale * p @ self.rotation.T + self.translation

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m


@dataclass(frozen=True)
class PairAlignments:
    """Up to ``k`` alignments for each of P pairs, best first (input units).

    Attributes
    ----------
    pairs : ndarray of int64, shape (P, 2)
        Rows ``(i, j)``: shape i aligned onto shape j.
    rotation : ndarray, shape (P, k, 3, 3)
    translation : ndarray, shape (P, k, 3)
    scale : ndarray, shape (P, k)
    residual : ndarray, shape (P, k)
        ``inf`` where a pair has fewer than k distinct alignments.
    init : ndarray of int64, shape (P, k)
        Index into ``init_labels`` of the initial rotation (-1 where invalid).
    init_labels : tuple of str
        See :attr:`Alignment.init`.
    start : ndarray of int64, shape (P, k)
        Index into ``start_labels`` of the initial translation / scale (-1 where invalid).
    start_labels : tuple of str
        :data:`START_LABELS`.
    """

    pairs: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    residual: np.ndarray
    init: np.ndarray
    init_labels: tuple[str, ...]
    start: np.ndarray
    start_labels: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """``(P, k)`` bool: the alignment exists."""
        return np.isfinite(self.residual)

    def alignment(self, p: int, c: int = 0) -> Alignment:
        """Alignment ``c`` (0 = best) of pair ``p``."""
        if not self.valid[p, c]:
            raise IndexError(f"pair {p} has no alignment {c}")
        return Alignment(
            rotation=self.rotation[p, c], translation=self.translation[p, c],
            scale=float(self.scale[p, c]), residual=float(self.residual[p, c]),
            init=self.init_labels[self.init[p, c]],
            start=self.start_labels[self.start[p, c]],
        )


@dataclass(frozen=True)
class _Options:
    k: int
    accept_residual: float
    starts: str
    n_start_refine: int
    coarse_iterations: int
    coarse_points: int
    icp_iterations: int
    icp_points: int
    polish_iterations: int
    polish_lookup: str
    screen: int
    n_refine: int
    trim: float
    allow_scale: bool
    identity_margin: float
    min_angle_deg: float
    lookup: str


def align_pairs(
    shapes: Sequence[RigidShape],
    pairs: np.ndarray,
    *,
    k: int = 1,
    candidates: str | np.ndarray = "auto",
    accept_residual: float = 0.0,
    starts: str = "multi",
    n_start_refine: int = 2,
    coarse_iterations: int = 2,
    coarse_points: int = 32,
    icp_iterations: int = 8,
    icp_points: int = 256,
    polish_iterations: int = 2,
    polish_lookup: str = "descent",
    screen: int = 24,
    n_refine: int = 3,
    trim: float = 0.3,
    allow_scale: bool = True,
    identity_margin: float = 0.2,
    min_angle_deg: float = 20.0,
    lookup: str = "grid",
    batch_size: int = 64,
) -> PairAlignments:
    """Similarity alignments of many pairs of shapes (vectorized over pairs).

    Parameters
    ----------
    shapes : sequence of RigidShape
        All built with the same ``n_points``.
    pairs : array of int, shape (P, 2)
        Rows ``(i, j)``: align ``shapes[i]`` onto ``shapes[j]``.
    k : int
        Alignments per pair (distinct ones, best first; missing ones are invalid).
    candidates : {"auto", "dense", "all", "identity", "axes"} or ndarray, shape (c, 3, 3)
        Initial rotations.  ``"all"``: the identity and the 24 principal-axes alignments
        (:func:`axis_rotations` between the principal frames).  ``"dense"``: the identity
        and the 96 principal-axes alignments with tilts (``axis_rotations(tilted=True)``),
        which also catch pairs whose principal axes disagree (two close variances).
        ``"auto"``: the identity first; the pairs whose best identity residual exceeds
        ``accept_residual`` (by default all) get the ``"dense"`` search, where only
        rotations whose coarse fit beats the identity's are refined (for consistently
        oriented shapes rarely any: cheaper than ``"dense"``, which refines the
        ``n_refine`` best rotations of every pair).  Accepted pairs have identity
        alignments only.
        ``"identity"``: only the identity (consistently oriented collections).
        ``"axes"``: the 24 without the identity.  An array: these rotations (they act on
        centred shapes, so input and normalized frames agree).
    accept_residual : float
        See ``candidates="auto"``, in target RMS radii; 0 = always search.  With the
        default point counts two different upright chairs align with residuals of
        0.06-0.13 (median ~0.08), a wrong rotation gives 0.09-0.25 (median 0.17), a copy of
        the same shape ~0.05 (the floor set by the two independent surface samples).  The
        ranges overlap: only for collections known to be upright does e.g. 0.1 save the
        search (~2x faster); for arbitrarily rotated shapes it accepts wrong identities.
    starts : {"multi", "centroid"}
        Initial translation and scale of the identity rotation: ``"centroid"`` = centroid
        onto centroid, RMS radius onto RMS radius (also used for every other rotation);
        ``"multi"`` = the 14 starts of :data:`START_LABELS`, ranked by a coarse ICP, the
        best ``n_start_refine`` distinct ones refined.  Under partial similarity (a chair
        against a stool) the centroid start puts the chair's seat below the stool's;
        aligning the floors (``min-y``) or the input units lets ICP find the seat.
    n_start_refine : int
        Identity starts taken to the fine stage.
    coarse_iterations, coarse_points : int
        ICP iterations and points per direction of the coarse stages that rank the starts
        and the rotations (grid look-ups without descent).
    icp_iterations, icp_points : int
        The same for the fine stage, which continues from the coarse results of the best
        distinct starts / rotations.
    polish_iterations, polish_lookup : int, {"descent", "grid", "exact"}
        Final ICP iterations on the returned alignments only, with more precise nearest
        points (see ``lookup``; ``"exact"`` loops over the pairs).
    screen : int
        With more rotation candidates than this, only the ``screen`` ones with the lowest
        residual at the initial pose (no ICP) go on to the coarse stage (0: all).  24
        makes the rotated search ~25 % faster for ~0.5 % of part accuracy.
    n_refine : int
        Rotations (other than the identity) taken to the fine stage.
    trim : float
        Fraction of the worst pairs dropped per direction in every ICP iteration and in the
        residual, in ``[0, 1)``.  It should exceed the fraction of surface without a
        counterpart (a chair's back against a stool: ~0.3 in one direction).
    allow_scale : bool
        Estimate a uniform scale.  If False the transform is rigid in input units (for
        collections in a common unit, e.g. metres).
    identity_margin : float
        Identity results win when their residual is at most ``1 + identity_margin`` times
        the best one: among near-ties (a table turned by 180 degrees fits about as well)
        the repository's own orientation is the better guess.
    min_angle_deg : float
        Alignments whose rotations differ by less than this (and whose scales and
        translations differ by less than 15 % and 0.15 RMS radii) are the same.
    lookup : {"grid", "descent", "exact"}
        Nearest points in the fine stage: the voxel grid alone (error up to about one voxel,
        ~0.1 RMS radii), the grid plus one descent step over the point neighbours (nearly
        exact, ~3x slower), or the k-d tree (a per-problem loop, slow).
    batch_size : int
        Pairs per array program (memory ~ ``batch_size * 1`` MB with the defaults).

    Returns
    -------
    PairAlignments
    """
    _check_arguments(trim=trim, lookup=lookup, polish_lookup=polish_lookup, starts=starts)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if pairs.size and (pairs.min() < 0 or pairs.max() >= len(shapes)):
        raise IndexError(f"pair indices out of range for {len(shapes)} shapes")
    k = max(int(k), 1)
    opts = _Options(
        k=k, accept_residual=float(accept_residual), starts=starts,
        n_start_refine=max(int(n_start_refine), 1),
        coarse_iterations=int(coarse_iterations), coarse_points=int(coarse_points),
        icp_iterations=int(icp_iterations), icp_points=int(icp_points),
        polish_iterations=int(polish_iterations), polish_lookup=polish_lookup,
        screen=int(screen), n_refine=max(int(n_refine), k), trim=float(trim),
        allow_scale=bool(allow_scale),
        identity_margin=float(identity_margin), min_angle_deg=float(min_angle_deg),
        lookup=lookup,
    )
    _, labels = _initial_rotations(np.eye(3)[None], np.eye(3)[None], candidates)
    step = max(int(batch_size), 1)
    parts = []
    for start in range(0, len(pairs), step):
        chunk = pairs[start : start + step]
        used, inv = np.unique(chunk, return_inverse=True)
        st = _Stack([shapes[u] for u in used])
        parts.append(_BatchSearch(st, inv.reshape(-1, 2), candidates, opts).run())
    if not parts:
        z = np.zeros((0, k))
        zi = np.zeros((0, k), dtype=np.int64)
        return PairAlignments(pairs, np.zeros((0, k, 3, 3)), np.zeros((0, k, 3)), z, z, zi,
                              tuple(labels), zi, START_LABELS)
    R, s, t, r, init, start_ids = (np.concatenate(x) for x in zip(*parts, strict=True))
    scale, trans = _to_input_units(shapes, pairs, R, s, t)
    return PairAlignments(pairs, R, trans, scale, r, init, tuple(labels), start_ids,
                          START_LABELS)


def _check_arguments(*, trim: float, lookup: str, polish_lookup: str, starts: str) -> None:
    """Raise ValueError for option values :func:`align_pairs` does not know."""
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    for name, value in (("lookup", lookup), ("polish_lookup", polish_lookup)):
        if value not in ("descent", "grid", "exact"):
            raise ValueError(f"{name} must be 'descent', 'grid' or 'exact', got {value!r}")
    if starts not in ("multi", "centroid"):
        raise ValueError(f"starts must be 'multi' or 'centroid', got {starts!r}")


def _to_input_units(
    shapes: Sequence[RigidShape], pairs: np.ndarray, R: np.ndarray, s: np.ndarray,
    t: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Scales ``(P, k)`` and translations ``(P, k, 3)`` of normalized-frame results."""
    # y = r_d (s R (x - c_s) / r_s + t) + c_d
    rs = np.array([sh.radius for sh in shapes])
    cs = np.stack([sh.center for sh in shapes])
    ratio = (rs[pairs[:, 1]] / rs[pairs[:, 0]])[:, None]
    scale = s * ratio
    trans = (rs[pairs[:, 1]][:, None, None] * t + cs[pairs[:, 1]][:, None, :]
             - scale[:, :, None] * np.einsum("pkij,pj->pki", R, cs[pairs[:, 0]]))
    return scale, trans


class _BatchSearch:
    """One batch of :func:`align_pairs` (stack indices); results in normalized frames.

    Every pair has ``n_slots`` result slots: the first ``n_id`` for the identity rotation
    (one per refined translation / scale start), the others for the other rotations;
    unused slots keep an infinite residual.  :meth:`run` fills them stage by stage and
    returns the preferred distinct ``k``.
    """

    def __init__(self, st: _Stack, pairs: np.ndarray, candidates, o: _Options):
        self.st, self.o = st, o
        si, di = self.si, self.di = pairs[:, 0], pairs[:, 1]
        P = self.P = len(pairs)
        self.fixed = None if o.allow_scale else st.radius[si] / st.radius[di]
        axes = np.stack([sh.axes for sh in st.shapes])
        self.R0, labels = _initial_rotations(axes[si], axes[di], candidates)
        self.c = self.R0.shape[1]
        self.has_id = labels[0] == "identity"
        self.auto = isinstance(candidates, str) and candidates == "auto"
        self.n_id = o.n_start_refine if self.has_id else 0
        n_rot = o.n_refine if self.c > 1 or not self.has_id else 0  # other rotations' slots
        n_slots = self.n_slots = self.n_id + n_rot
        self.Rf = np.broadcast_to(np.eye(3), (P, n_slots, 3, 3)).copy()
        self.sf, self.tf = np.ones((P, n_slots)), np.zeros((P, n_slots, 3))
        self.rf = np.full((P, n_slots), np.inf)
        self.cf = np.full((P, n_slots), -1, dtype=np.int64)  # rotation candidate
        self.zf = np.full((P, n_slots), -1, dtype=np.int64)  # translation / scale start

    def run(self):
        """``R, s, t, residual, init, start`` of the preferred ``k`` results per pair."""
        id_coarse = np.full(self.P, np.inf)
        if self.has_id:
            id_coarse = self.search_identity(id_coarse)
        if self.n_slots > self.n_id:
            self.search_rotations(id_coarse)
        return self.select()

    def icp(self, p, R, s, t, iterations, n_points, mode):
        """ICP of the problems of pairs ``p`` (flat) from the transforms ``(R, s, t)``."""
        sc = None if self.fixed is None else self.fixed[p]
        return _icp(self.st, self.si[p], self.di[p], np.ascontiguousarray(R),
                    s if sc is None else sc.copy(), t, iterations=iterations,
                    n_points=n_points, trim=self.o.trim, scale=sc, mode=mode)

    def coarse_then_pick(self, p_rows, R, s, t, n_cand, count, bar=None, identity=None):
        """Coarse ICP of ``n_cand`` candidates per pair, then the best ``count`` distinct.

        The ``identity`` candidate (handled separately) is never picked but, with a
        ``bar``, its coarse residual lowers the bar.  Returns the picks' pair rows, slots
        and candidate columns, their transforms, and all coarse residuals ``(n_p, n_cand)``.
        """
        o = self.o
        n_p = len(p_rows)
        pp = np.repeat(p_rows, n_cand)
        if o.coarse_iterations > 0:
            R, s, t, rc = self.icp(pp, R, s, t, o.coarse_iterations, o.coarse_points, "grid")
        else:
            rc = np.zeros(len(pp))
        rc = rc.reshape(n_p, n_cand)
        score = rc.copy()
        if identity is not None:
            if bar is not None:
                bar = np.minimum(bar, rc[:, identity])
            score[:, identity] = np.inf
        if bar is not None:
            score[score >= bar[:, None]] = np.inf
        near = _near(R.reshape(n_p, n_cand, 3, 3), s.reshape(n_p, n_cand),
                     t.reshape(n_p, n_cand, 3), o.min_angle_deg)
        pick = _pick_distinct(score, near, count)
        rows, cols = np.nonzero(pick >= 0)
        flat = rows * n_cand + pick[rows, cols]
        return rows, cols, pick[rows, cols], R[flat], s[flat], t[flat], rc

    def store(self, p, slot, R, s, t, r, cand, start):
        self.Rf[p, slot], self.sf[p, slot], self.tf[p, slot], self.rf[p, slot] = R, s, t, r
        self.cf[p, slot], self.zf[p, slot] = cand, start

    def search_identity(self, id_coarse: np.ndarray) -> np.ndarray:
        """Stage 1: the identity from one or several translation / scale starts.

        Returns the best coarse residual of the identity per pair (``id_coarse`` when
        there is a single start, hence no coarse stage).
        """
        o, P = self.o, self.P
        eye = np.broadcast_to(np.eye(3), (P, 3, 3))
        S0, T0 = _start_transforms(self.st, self.si, self.di, eye, o.starts, self.fixed)
        n_s = S0.shape[1]
        if n_s > 1:
            rows, cols, chosen, R1, s1, t1, rc = self.coarse_then_pick(
                np.arange(P), np.repeat(eye, n_s, axis=0), S0.ravel(), T0.reshape(-1, 3),
                n_s, self.n_id,
            )
            id_coarse = rc.min(axis=1)
        else:
            rows = np.arange(P)
            cols = chosen = np.zeros(P, dtype=np.int64)
            R1, s1, t1 = eye, S0[:, 0], T0[:, 0]
        R1, s1, t1, r1 = self.icp(rows, R1, s1, t1, o.icp_iterations, o.icp_points, o.lookup)
        self.store(rows, cols, R1, s1, t1, r1, 0, chosen)
        return id_coarse

    def screen(self, todo: np.ndarray, Rc: np.ndarray):
        """The ``screen`` best rotations per pair by residual at the initial pose (no ICP).

        The identity is always kept: its coarse residual sets the bar.  Returns the
        candidate columns ``(n_t, screen)`` and their rotations.
        """
        o, c = self.o, self.c
        n_t = todo.size
        pp = np.repeat(todo, c)
        s0 = np.ones(n_t * c) if self.fixed is None else self.fixed[pp]
        r0 = self.icp(pp, Rc.reshape(-1, 3, 3), s0, np.zeros((n_t * c, 3)), 0,
                      o.coarse_points, "grid")[3].reshape(n_t, c)
        if self.has_id:
            r0[:, 0] = -np.inf
        cand = np.argpartition(r0, o.screen - 1, axis=1)[:, : o.screen]
        cand = np.take_along_axis(cand, np.argsort(
            np.take_along_axis(r0, cand, axis=1), axis=1), axis=1)
        return cand, np.take_along_axis(Rc, cand[:, :, None, None], axis=1)

    def search_rotations(self, id_coarse: np.ndarray) -> None:
        """Stage 2: the other rotations (centroid start), for the pairs that need them."""
        o, c = self.o, self.c
        todo = np.arange(self.P)
        if self.auto:
            todo = np.flatnonzero(self.rf[:, : self.n_id].min(axis=1) > o.accept_residual)
        if not todo.size:
            return
        n_t = todo.size
        Rc = self.R0[todo]
        cand = np.broadcast_to(np.arange(c), (n_t, c))
        n_c = c
        if 0 < o.screen < c:
            cand, Rc = self.screen(todo, Rc)
            n_c = o.screen
        pp = np.repeat(todo, n_c)
        s0 = np.ones(n_t * n_c) if self.fixed is None else self.fixed[pp]
        rows, cols, chosen, R1, s1, t1, _ = self.coarse_then_pick(
            todo, Rc.reshape(-1, 3, 3), s0, np.zeros((n_t * n_c, 3)), n_c, o.n_refine,
            # economical search: only rotations whose coarse fit beats the identity's
            bar=id_coarse[todo] if self.auto else None, identity=0 if self.has_id else None,
        )
        chosen = cand[rows, chosen]
        if rows.size:
            R1, s1, t1, r1 = self.icp(todo[rows], R1, s1, t1, o.icp_iterations, o.icp_points,
                                      o.lookup)
            self.store(todo[rows], self.n_id + cols, R1, s1, t1, r1, chosen, 0)

    def select(self):
        """Stage 3: the preferred distinct results, identity first among near-ties; polish."""
        o, rf, cf = self.o, self.rf, self.cf
        score = rf.copy()
        if self.has_id:
            best = rf.min(axis=1, keepdims=True)
            pref = (cf == 0) & (rf <= (1.0 + o.identity_margin) * best)
            score[pref] -= _PREFERENCE_OFFSET  # keeps their order by residual
        order = _pick_distinct(score, _near(self.Rf, self.sf, self.tf, o.min_angle_deg), o.k)
        ok = order >= 0
        o_ = np.where(ok, order, 0)
        rows = np.arange(self.P)[:, None]
        R, s, t = self.Rf[rows, o_], self.sf[rows, o_], self.tf[rows, o_]
        r = np.where(ok, rf[rows, o_], np.inf)
        init = np.where(ok, cf[rows, o_], -1)
        start = np.where(ok, self.zf[rows, o_], -1)
        if o.polish_iterations > 0:
            pr, kr = np.nonzero(ok)
            Re, se, te, re = self.icp(pr, R[pr, kr], s[pr, kr], t[pr, kr], o.polish_iterations,
                                      o.icp_points, o.polish_lookup)
            R[pr, kr], s[pr, kr], t[pr, kr], r[pr, kr] = Re, se, te, re
        return R, s, t, r, init, start


def align_pair_candidates(
    src: RigidShape, dst: RigidShape, *, k: int = 2, **options
) -> list[Alignment]:
    """Up to ``k`` distinct similarity alignments of ``src`` onto ``dst``, best first.

    Parameters
    ----------
    src, dst : RigidShape
    k : int
    **options
        Keyword options of :func:`align_pairs`.

    Returns
    -------
    list of Alignment
        At least one.
    """
    res = align_pairs([src, dst], np.array([[0, 1]]), k=k, **options)
    return [res.alignment(0, c) for c in range(k) if res.valid[0, c]]


def align_pair(src: RigidShape, dst: RigidShape, **options) -> Alignment:
    """The best similarity alignment of ``src`` onto ``dst``.

    Parameters
    ----------
    src, dst : RigidShape
    **options
        Keyword options of :func:`align_pairs` (``k`` is ignored).

    Returns
    -------
    Alignment
    """
    options.pop("k", None)
    return align_pair_candidates(src, dst, k=1, **options)[0]
