"""Component-wise fit of a point map between two polygon soups.

A man-made shape from an online repository is usually a *soup*: a union of closed parts
(boards, legs, rails, slats) that touch without being welded, so each connected component
is a part or a piece of one.  Once a smooth point map (:func:`fmapflow.maps.deform.deform_prior`
and the guided pick) sends most of a source component into one target component, the best
guess for where each of its points goes is the same relative position in that
component: the point at 30 % of a leg's height maps to 30 % of the other leg's height,
however much longer, thicker or shifted the other leg is.  A smooth field cannot say so
where two chairs differ by a part's proportions (a thinner rail, a taller back slat):
its kernel bends neighbouring parts together.

:func:`fit_components` therefore replaces the map of every source component that lands
mostly (``share``) in one target component by the per-axis affine map between their
axis-aligned boxes in the common (aligned) frame, and takes the nearest vertex of that
component.  The other components keep the map they had: a component split across
several target components (five slats facing a solid panel and two posts) has no single
counterpart.  A *bar* (a rail, a stretcher: a box much longer along one axis) only votes
for target components that extend along its axis, so that the leg a rail touches does
not take it over.  And a component that lands in a target part of another shape, which
already has its own counterpart (an apron bent onto the seat board), moves to the
nearest target component shaped like it.

It is the last step of ``fmapflow transfer --conversion parts`` (the default of rigid and
upright runs) when both shapes are soups (:mod:`fmapflow.workflow.conversion`); a pair in
which either shape is one part is left as the deformed map made it.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

__all__ = ["fit_components"]


def _members(labels: np.ndarray, n: int) -> list[np.ndarray]:
    """Indices of each of the ``n`` labels (one sort, not one scan per label)."""
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    return [order[bounds[k] : bounds[k + 1]] for k in range(n)]


def _boxes(x: np.ndarray, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper box corners (n, 3) of the labelled points (inf / -inf for a label
    without points)."""
    lo, hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
    np.minimum.at(lo, labels, x)
    np.maximum.at(hi, labels, x)
    return lo, hi


def _extents(x: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Box extents (n, 3) of the labelled points (0 for a label without points)."""
    lo, hi = _boxes(x, labels, n)
    return np.where(np.isfinite(hi - lo), hi - lo, 0.0)


def _votes(ls: np.ndarray, lt: np.ndarray, image: np.ndarray, voter: np.ndarray,
           n_cs: int, n_ct: int) -> sp.csr_matrix:
    """(n_cs, n_ct) counts of the voting source points of each component whose ``image``
    lies in each target component (sparse: soups can have thousands of components)."""
    return sp.coo_matrix((np.ones(int(voter.sum())), (ls[voter], lt[image[voter]])),
                         shape=(n_cs, n_ct)).tocsr()


def _box_map(ys: np.ndarray, yt: np.ndarray, tree: cKDTree, clamp: float) -> np.ndarray:
    """Rows of ``yt`` (its ``tree``) nearest to the points ``ys`` carried by the per-axis
    affine map between the two boxes (stretch clamped at ``clamp``; a flat axis kept)."""
    lo_s, hi_s, lo_t, hi_t = ys.min(0), ys.max(0), yt.min(0), yt.max(0)
    ext_s, ext_t = hi_s - lo_s, hi_t - lo_t
    flat = ext_s <= 1e-9 * max(float(ext_t.max()), 1e-300)
    scale = np.where(flat, 1.0, ext_t / np.where(flat, 1.0, ext_s))
    scale = np.clip(scale, 1.0 / clamp, clamp)
    z = (ys - (lo_s + hi_s) / 2) * scale + (lo_t + hi_t) / 2
    return tree.query(z)[1]


def _shape_distance(e: np.ndarray, et: np.ndarray, eps: float) -> np.ndarray:
    """Dissimilarity of box extents ``e`` (..., 3) and ``et`` (..., 3): the sum over the
    axes of |log| of their ratio (``eps`` keeps flat boxes finite)."""
    return np.abs(np.log((e + eps) / (et + eps))).sum(axis=-1)


def _intruders(out, voter, box, ls, lt, lo_t, hi_t, diag: float, similar: float,
               reach: float) -> list[tuple[int, int]]:
    """``(source component, target component)`` of every *intruder* (see
    :func:`fit_components`, ``similar``) and the free counterpart it moves to; ``lo_t``,
    ``hi_t``: the target components' boxes, ``diag``: the target's box diagonal."""
    n_cs, n_ct = int(ls.max()) + 1, lo_t.shape[0]
    cur = _votes(ls, lt, out, voter, n_cs, n_ct)
    has = np.asarray(cur.sum(axis=1)).ravel() > 0
    major = np.asarray(cur.argmax(axis=1)).ravel()
    lo_s, hi_s = _boxes(box[voter], ls[voter], n_cs)
    lo_s[~has], hi_s[~has] = 0.0, 0.0  # no voters: an empty box, never an intruder
    es, et = hi_s - lo_s, hi_t - lo_t
    eps = 0.015 * diag
    dis = np.where(has, _shape_distance(es, et[major], eps), np.inf)
    # target components that have their own counterpart: a similar source component
    # whose points land mostly there
    owned = np.bincount(major[has & (dis <= similar)], minlength=n_ct) > 0
    moves = []
    cs, ct = (lo_s + hi_s) / 2, (lo_t + hi_t) / 2
    for c in np.flatnonzero(has & (dis > similar) & owned[major]):
        cand = np.flatnonzero(_shape_distance(es[c], et, eps) <= similar)
        if cand.size == 0:
            continue
        gap = np.linalg.norm(ct[cand] - cs[c], axis=1)
        k = int(gap.argmin())
        if gap[k] <= reach * diag:
            moves.append((int(c), int(cand[k])))
    return moves


def _bar_votes(votes, y, ls, et, bar: float, bar_share: float):
    """The votes of each bar (see :func:`fit_components`) kept only for target components
    along its axis, where those make ``bar_share`` of its votes; ``et``: the target
    components' box extents."""
    n_cs, n_ct = votes.shape
    es = _extents(y, ls, n_cs)
    ordered = np.sort(es, axis=1)
    is_bar = ordered[:, 2] >= bar * np.maximum(ordered[:, 1], 1e-300)
    v = votes.tocoo()
    c, d = v.row, v.col
    along = ~is_bar[c] | (et[d, es.argmax(axis=1)[c]] >= et[d].max(axis=1) / bar)
    kept = np.bincount(c, weights=np.where(along, v.data, 0.0), minlength=n_cs)
    use = kept >= bar_share * np.bincount(c, weights=v.data, minlength=n_cs)
    keep = along | ~use[c]
    return sp.csr_matrix((v.data[keep], (c[keep], d[keep])), shape=(n_cs, n_ct))


def fit_components(
    positions: np.ndarray,
    points_tgt: np.ndarray,
    image: np.ndarray,
    labels_src: np.ndarray,
    labels_tgt: np.ndarray,
    *,
    share: float = 0.7,
    clamp: float = 10.0,
    body_share: float = 0.5,
    bar: float | None = 2.0,
    bar_share: float = 0.3,
    box_positions: np.ndarray | None = None,
    similar: float | None = 1.2,
    reach: float = 0.35,
) -> tuple[np.ndarray, np.ndarray]:
    """Source components snapped onto the target component most of each maps to.

    Parameters
    ----------
    positions : ndarray, shape (n_src, 3)
        Every source point placed in the target's frame (an aligned, possibly deformed
        prior); NaN rows (no placement) neither vote nor move.
    points_tgt : ndarray, shape (n_tgt, 3)
        Target points, same frame.
    image : ndarray of int, shape (n_src,)
        The current map: a target row per source point, -1 for none.
    labels_src, labels_tgt : ndarray of int, shapes (n_src,) and (n_tgt,)
        Part (connected component) of every point, any non-negative integers
        (:attr:`fmapflow.geometry.mesh.Shape.part_labels`).
    share : float
        Fraction of a source component's points (of those with an image) that must land
        in one target component for it to be fitted there (0.65-0.8 measured alike on
        generated chairs; 0.9, and 0.5 in a prototype that allowed it, lost 0.3-0.7 points
        within 0.10).
    clamp : float
        Largest stretch (and ``1 / clamp`` the largest shrink) of a box axis; a flat
        component (extent 0 on an axis) is not stretched along it.  A larger stretch
        is clamped, not refused: a thin back rail facing a solid panel is spread over the
        panel as far as the clamp lets it.  Measured within 0.10 on generated chairs (120,
        seed 0, 60 pairs, same group / across): clamping at 2 .883 / .854, at 5 .895 /
        .873, at 10 .909 / .878, no clamp .913 / .878 (before this rule and
        ``body_share``: refusing stretches over 3 .882 / .854, clamping at 3 .886 / .862).
    body_share : float
        A target component into which two or more source components land that hold
        more than this fraction of the source's points is taken for a welded body, not a
        part, and nothing is fitted onto it.
    bar : float or None
        A *bar*: a source component whose box is at least ``bar`` times longer along one
        axis than along the next.  Its points vote only for target components that
        extend along that axis at least ``1 / bar`` of their own longest extent, so a rail
        (horizontal) is not fitted onto the leg (vertical) it touches, provided such
        votes make ``bar_share`` of its points.  The frame is the common aligned one, so
        this assumes aligned shapes, as the spatial matchers make them.  None: off.
        Measured within 0.10 (every vertex of 60 pairs per category, same group /
        across, ``benchmarks/bench_part_errors.py``): 240 chairs at 3 levels .9075 /
        .8653 -> .9123 / .8753, 120 chairs at 2 levels .9037 / .8787 -> .9030 / .8848
        (``bar`` 3: .9110 / .8725 and .9030 / .8822; ``bar_share`` .5: .9094 / .8736).
    bar_share : float
        See ``bar``.
    box_positions : ndarray, shape (n_src, 3), optional
        The source points in the target's frame by an affine (here: similarity) placement,
        for the box map only: the box of a fitted component is taken there and mapped
        onto the target component's box, while the votes still come from ``image`` (of
        the bent ``positions``).  A smooth bend distorts a part's own proportions; the
        alignment before it keeps them, as the part's relative positions that the
        generator's truth uses (instance-local coordinates).  Measured within 0.10 against
        the bent positions (every vertex of 60 pairs per category, same group / across;
        240 chairs seed 0 and 23 at 3 levels, 120 chairs seed 0 and 31 at 2 levels; seeds
        23 and 31 never tuned on): -0.0 / +0.2, +0.2 / +0.4, +0.1 / +0.4, +0.3 / +0.4
        points.  Rows must be finite where ``positions`` are.  None: ``positions``.
    similar : float or None
        Boxes whose extents differ by at most this much (the sum over the three axes of
        |log| of their ratio, flat axes padded by 1.5 % of the target's diagonal) have a
        *similar shape*.  After the fit, an *intruder* is a source component whose points
        land mostly in a target component of another shape, which has its own
        counterpart there (a source component of similar shape landing mostly in it): a
        seat apron bent onto the seat board, a stretcher onto the leg it touches.  It
        is refitted, box to box, onto the nearest target component of similar shape
        (box centres, within ``reach``), which is where its counterpart is when the two
        shapes place the same part a little differently.  A component that its target
        takes alone (slats onto a solid panel) is left as it is.  Measured within 0.10
        (``benchmarks/bench_conversion.py``, 100 pairs per category, same group /
        across): 120 chairs seed 0, 7 and 31 at 2 levels .906 / .894 -> .915 / .898,
        .897 / .880 -> .908 / .892, .897 / .875 -> .912 / .883; 240 chairs seed 11 and 23
        at 3 levels .916 / .883 -> .923 / .897, .903 / .887 -> .915 / .900.  Chosen on
        every vertex of 60 other pairs per category of four of these stores and of the
        8401 chairs (+0.3 to +1.9 points); 0.8 or 1.5 in place of 1.2 lost up to 0.9
        points in some of them.  None: off.
    reach : float
        Largest distance between the box centres of an intruder and its new counterpart,
        as a fraction of the target's box diagonal (.25 and .5 within 0.3 points of .35;
        without an owner check, moves farther than .25 lost points).

    Returns
    -------
    image : ndarray of int64, shape (n_src,)
        The map, refitted on the fitted components.
    fitted : ndarray of bool, shape (n_src,)
        The source points moved by a fit: the voting points (placed, with an image) of
        the fitted components; the others keep their image.
    """
    y = np.asarray(positions, dtype=float)
    pt = np.asarray(points_tgt, dtype=float)
    img = np.asarray(image, dtype=np.int64)
    ls, lt = np.asarray(labels_src, dtype=np.int64), np.asarray(labels_tgt, dtype=np.int64)
    n_s, n_t = y.shape[0], pt.shape[0]
    if y.shape != (n_s, 3) or pt.shape != (n_t, 3):
        raise ValueError(f"positions {y.shape} and points_tgt {pt.shape} must be (n, 3)")
    if img.shape != (n_s,) or ls.shape != (n_s,) or lt.shape != (n_t,):
        raise ValueError(f"image {img.shape}, labels_src {ls.shape} and labels_tgt "
                         f"{lt.shape} must have one entry per point ({n_s} / {n_t})")
    if not 0.5 < share <= 1.0 or clamp < 1.0 or not 0.0 < body_share <= 1.0:
        raise ValueError("share must be in (0.5, 1] (one target component at most), "
                         "clamp >= 1 and body_share in (0, 1]")
    if (bar is not None and bar <= 1.0) or not 0.0 <= bar_share <= 1.0:
        raise ValueError("bar must be > 1 (or None) and bar_share in [0, 1]")
    if (similar is not None and not similar > 0.0) or not reach >= 0.0:
        raise ValueError("similar must be > 0 (or None) and reach >= 0")
    box = y if box_positions is None else np.asarray(box_positions, dtype=float)
    if box.shape != y.shape:
        raise ValueError(f"box_positions {box.shape} must be shaped like positions {y.shape}")
    if (ls < 0).any() or (lt < 0).any() or ((img < -1) | (img >= n_t)).any():
        raise ValueError("labels must be >= 0 and image in [-1, n_tgt)")
    out, fitted = img.copy(), np.zeros(n_s, dtype=bool)
    voter = (img >= 0) & np.isfinite(y).all(axis=1)
    if not np.isfinite(box[voter]).all():
        raise ValueError("box_positions must be finite where positions are")
    if n_t == 0 or not voter.any():
        return out, fitted
    # labels are names: number them 0.. so that the tables below are as long as the parts
    _, ls = np.unique(ls, return_inverse=True)
    _, lt = np.unique(lt, return_inverse=True)
    ls, lt = ls.ravel(), lt.ravel()
    n_cs, n_ct = int(ls.max()) + 1, int(lt.max()) + 1
    votes = _votes(ls, lt, img, voter, n_cs, n_ct)
    lo_t, hi_t = _boxes(pt, lt, n_ct)
    if bar is not None:
        votes = _bar_votes(votes, y[voter], ls[voter], hi_t - lo_t, bar, bar_share)
    best = np.asarray(votes.argmax(axis=1)).ravel()
    top = np.asarray(votes.max(axis=1).todense()).ravel()
    total = np.asarray(votes.sum(axis=1)).ravel()
    chosen = np.flatnonzero((total > 0) & (top >= share * np.maximum(total, 1)))
    # several components that make up most of the source, all landing in one target
    # component: that is a welded body, not a part (one-to-one fits stay allowed)
    into = np.bincount(best[chosen], minlength=n_ct)
    mass = np.bincount(best[chosen], weights=total[chosen], minlength=n_ct)
    body = (into >= 2) & (mass > body_share * voter.sum())
    chosen = chosen[~body[best[chosen]]]
    src_members, tgt_members = _members(ls, n_cs), _members(lt, n_ct)
    trees: dict[int, cKDTree] = {}

    def fit(c: int, d: int) -> None:
        ic = src_members[c][voter[src_members[c]]]
        jd = tgt_members[d]
        if d not in trees:
            trees[d] = cKDTree(pt[jd])
        out[ic] = jd[_box_map(box[ic], pt[jd], trees[d], clamp)]
        fitted[ic] = True

    for c in chosen:
        fit(int(c), int(best[c]))
    if similar is not None:
        diag = float(np.linalg.norm(pt.max(axis=0) - pt.min(axis=0)))
        for c, d in _intruders(out, voter, box, ls, lt, lo_t, hi_t, diag, similar, reach):
            fit(c, d)
    return out, fitted
