"""fit_components (fmapflow.maps.components): each source component of a soup snapped,
by the affine map between boxes, onto the target component most of it maps to.  Planted
soups of boxes whose parts change proportions, with the true correspondence known."""

from __future__ import annotations

import numpy as np
import pytest

from fmapflow.maps.components import fit_components

# a seat board, a leg and a back post: (lower corner, size) of each box
_PARTS = [((0.0, 0.4, 0.0), (0.5, 0.05, 0.5)),
          ((0.0, 0.0, 0.0), (0.05, 0.4, 0.05)),
          ((0.0, 0.45, 0.0), (0.05, 0.45, 0.05))]


def _box(lo, size, m=9):
    # a grid on the six faces of a box: the same m x m layout on every box, so that the
    # box-relative position k on one box is point k on any other
    u = np.linspace(0, 1, m)
    a, b = (g.ravel() for g in np.meshgrid(u, u))
    zero, one = np.zeros_like(a), np.ones_like(a)
    faces = [np.c_[zero, a, b], np.c_[one, a, b], np.c_[a, zero, b], np.c_[a, one, b],
             np.c_[a, b, zero], np.c_[a, b, one]]
    return np.asarray(lo) + np.vstack(faces) * np.asarray(size)


def _soup(stretch):
    pts, lab = [], []
    for k, ((lo, size), s) in enumerate(zip(_PARTS, stretch, strict=True)):
        p = _box(lo, np.asarray(size) * s)
        pts.append(p)
        lab.append(np.full(len(p), k))
    return np.vstack(pts), np.concatenate(lab)


def _noisy_map(P, T, seed=0, wrong=0.1):
    # a smooth map: one stretch and shift for the whole shape (which fits no part), its
    # images the nearest target points, and a few points sent into the wrong part
    rng = np.random.default_rng(seed)
    y = P * [1.1, 1.05, 0.95] + [0.01, -0.02, 0.03]
    img = np.linalg.norm(T[None] - y[:, None], axis=-1).argmin(axis=1)
    bad = rng.random(len(P)) < wrong
    img[bad] = rng.integers(0, len(T), bad.sum())
    return y, img


def test_parts_of_other_proportions_map_box_to_box():
    P, ls = _soup([(1, 1, 1)] * 3)
    # the target's seat is wider, its leg longer and thicker, its back post taller
    T, lt = _soup([(1.3, 1.0, 1.1), (1.6, 1.25, 1.6), (1.0, 1.4, 1.0)])
    y, img = _noisy_map(P, T)
    out, fitted = fit_components(y, T, img, ls, lt)
    assert fitted.all()
    # every point lands on its planted counterpart (same index: same grid position; the
    # box edges repeat points, so positions are compared)
    assert np.mean(np.linalg.norm(T[img] - T, axis=1) < 1e-9) < 0.5  # far from it before
    np.testing.assert_allclose(T[out], T, atol=1e-9)


def test_a_component_split_between_two_targets_keeps_its_map():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.2, 1, 1)] * 3)
    y, img = _noisy_map(P, T, wrong=0.0)
    legs = np.flatnonzero(ls == 1)
    half = legs[: len(legs) // 2]
    img[half] = np.flatnonzero(lt == 2)[: half.size]  # half the leg maps onto the post
    out, fitted = fit_components(y, T, img, ls, lt)
    assert not fitted[legs].any() and fitted[ls != 1].all()
    np.testing.assert_array_equal(out[legs], img[legs])
    # a stricter share leaves a component that is 80 % in one target alone, a looser one
    # fits it
    img2 = img.copy()
    img2[legs] = np.flatnonzero(lt == 1)[np.arange(legs.size) % (lt == 1).sum()]
    img2[legs[: legs.size // 5]] = np.flatnonzero(lt == 2)[0]
    assert not fit_components(y, T, img2, ls, lt, share=0.9)[1][legs].any()
    assert fit_components(y, T, img2, ls, lt, share=0.7)[1][legs].all()


def _rail_soup(scale):
    # a seat, a leg (a vertical bar) and a rail (a horizontal bar) against the leg
    parts = [((0.0, 0.4, 0.0), (0.5, 0.05, 0.5)), ((0.0, 0.0, 0.0), (0.05, 0.4, 0.05)),
             ((0.05, 0.15, 0.0), (0.4, 0.04, 0.04))]
    pts = [_box(lo, np.asarray(size) * sc) for (lo, size), sc in zip(parts, scale,
                                                                       strict=True)]
    return np.vstack(pts), np.concatenate([np.full(len(p), k) for k, p in enumerate(pts)])


@pytest.mark.parametrize("on_rail", [0.35, 0.2])
def test_a_bar_votes_for_parts_along_it(on_rail):
    P, ls = _rail_soup([(1, 1, 1)] * 3)
    T, lt = _rail_soup([(1.2, 1, 1), (1, 1.3, 1), (0.8, 1.5, 1.2)])
    y, img = _noisy_map(P, T, wrong=0.0)
    rail, leg_t, rail_t = (np.flatnonzero(ls == 2), np.flatnonzero(lt == 1),
                           np.flatnonzero(lt == 2))
    # most of the rail's images fell onto the leg it touches, the rest onto the rail
    k = int(on_rail * rail.size)
    img[rail] = leg_t[np.arange(rail.size) % leg_t.size]
    img[rail[:k]] = rail_t[np.arange(k) % rail_t.size]
    # the bar rule alone (the intruder rule, tested below, also moves a rail off a leg)
    out, fitted = fit_components(y, T, img, ls, lt, similar=None)
    off, off_fitted = fit_components(y, T, img, ls, lt, bar=None, similar=None)
    both, _ = fit_components(y, T, img, ls, lt)
    np.testing.assert_allclose(T[both[rail]], T[rail], atol=1e-9)
    # without the rule the rail is split (65 %: not fitted) or goes with the leg
    assert (lt[off[rail]] == 2).mean() <= on_rail
    if on_rail >= 0.3:  # the leg (vertical) is not along the rail: its votes do not count
        assert fitted[rail].all()
        np.testing.assert_allclose(T[out[rail]], T[rail], atol=1e-9)
        # the seat (a plate) and the leg are not bars across: fitted as without the rule
        for m in (ls == 0, ls == 1):
            np.testing.assert_array_equal(out[m], off[m])
            np.testing.assert_allclose(T[out[m]], T[m], atol=1e-9)
    else:  # too few votes along the bar: all of them count, as without the rule
        np.testing.assert_array_equal(out, off)
        np.testing.assert_array_equal(fitted, off_fitted)


def test_unplaced_points_neither_vote_nor_move_and_labels_are_names():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.2, 1.1, 1)] * 3)
    y, img = _noisy_map(P, T)
    y[::7] = np.nan
    img[1::7] = -1
    out, fitted = fit_components(y, T, img, ls, lt)
    assert not fitted[::7].any() and not fitted[1::7].any()
    np.testing.assert_array_equal(out[::7], img[::7])
    assert (out[1::7] == -1).all()
    # renumbering the components (gaps, another order) changes nothing
    rs, rt = np.array([7, 3, 11])[ls], np.array([5, 0, 2])[lt]
    out2, fitted2 = fit_components(y, T, img, rs, rt)
    np.testing.assert_array_equal(out2, out)
    np.testing.assert_array_equal(fitted2, fitted)


def test_a_stretch_is_clamped():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1, 1, 1), (1, 4.0, 1), (1, 1, 1)])  # a leg four times as long
    y, img = _noisy_map(P, T, wrong=0.0)
    legs = ls == 1
    out, fitted = fit_components(y, T, img, ls, lt, clamp=3.0)
    assert fitted.all()
    np.testing.assert_allclose(T[out[~legs]], T[~legs], atol=1e-9)
    # the leg is stretched three times about its box centre, not four: its ends fall
    # short of the target's
    height = T[out[legs], 1]
    span = T[lt == 1, 1]
    assert height.max() < span.max() - 0.05 and height.min() > span.min() + 0.05
    out5 = fit_components(y, T, img, ls, lt, clamp=5.0)[0]
    np.testing.assert_allclose(T[out5], T, atol=1e-9)


def test_nothing_is_fitted_onto_a_welded_body():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.2, 1, 1)] * 3)
    y, img = _noisy_map(P, T, wrong=0.0)
    # the target's three boxes are one component (welded), with a small loose piece
    welded = np.zeros_like(lt)
    welded[:5] = 1
    out, fitted = fit_components(y, T, img, ls, welded)
    assert not fitted.any()
    np.testing.assert_array_equal(out, img)
    # a source that is one body lands in several target parts: nothing fitted either
    assert not fit_components(y, T, img, np.zeros_like(ls), lt)[1].any()


def test_parts_may_share_a_target_and_a_big_part_is_fitted_alone():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.2, 1, 1)] * 3)
    y, img = _noisy_map(P, T, wrong=0.0)
    # the leg and the post (two thirds of the points: a body) both land in the target's
    # leg: nothing is fitted onto it, the seat still is
    both = (ls == 1) | (ls == 2)
    legs_t = np.flatnonzero(lt == 1)
    img_b = img.copy()
    img_b[both] = legs_t[np.arange(both.sum()) % legs_t.size]
    out, fitted = fit_components(y, T, img_b, ls, lt)
    assert not fitted[both].any() and fitted[ls == 0].all()
    # with a looser body rule both are fitted onto the leg, each over its whole box
    out, fitted = fit_components(y, T, img_b, ls, lt, body_share=0.9)
    assert fitted.all() and set(lt[out[both]]) == {lt[legs_t[0]]}
    for k in (1, 2):
        span = np.ptp(T[out[ls == k]], axis=0)
        np.testing.assert_allclose(span, np.ptp(T[legs_t], axis=0), atol=1e-9)
    # one part holding most of the source, one to one, is a part, not a body
    big = np.r_[np.flatnonzero(ls == 0), np.flatnonzero(ls == 0)[: 10]]
    # (the seat's points doubled: a seat of twice the points on the same box)
    ls2 = np.r_[ls, np.zeros(big.size, int)]
    y2, img2 = np.vstack([y, y[big]]), np.r_[img, img[big]]
    assert np.mean(ls2 == 0) > 0.5
    assert fit_components(y2, T, img2, ls2, lt)[1][ls2 == 0].all()


@pytest.mark.filterwarnings("error")
def test_a_flat_part_and_a_shrink():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1, 1, 1), (0.2, 1.0, 0.2), (1, 1, 1)])  # a leg five times thinner
    y, img = _noisy_map(P, T, wrong=0.0)
    out = fit_components(y, T, img, ls, lt, clamp=10.0)[0]
    np.testing.assert_allclose(T[out], T, atol=1e-9)
    # a shrink beyond the clamp stops at 1 / clamp: the leg's inner grid points land on
    # the target leg's outside
    out = fit_components(y, T, img, ls, lt, clamp=2.0)[0]
    legs = ls == 1
    np.testing.assert_allclose(T[out[~legs]], T[~legs], atol=1e-9)
    assert np.mean(np.linalg.norm(T[out[legs]] - T[legs], axis=1) < 1e-9) < 0.5
    # a flat source part (all its points in one plane) is not stretched across the plane
    yf = y.copy()
    yf[ls == 0, 1] = yf[ls == 0, 1].mean()
    out, fitted = fit_components(yf, T, img, ls, lt)
    assert fitted.all() and (lt[out[ls == 0]] == 0).all()
    # nothing to vote: nothing moves
    none = np.full(len(P), -1)
    np.testing.assert_array_equal(fit_components(y, T, none, ls, lt)[0], none)
    empty = fit_components(y, T[:0], none, ls, lt[:0])
    assert (empty[0] == -1).all() and not empty[1].any()


def test_inputs_are_checked():
    P, ls = _soup([(1, 1, 1)] * 3)
    y, img = _noisy_map(P, P)
    for bad in ({"bar": 1.0}, {"bar_share": 1.5}):
        with pytest.raises(ValueError, match="bar"):
            fit_components(y, P, img, ls, ls, **bad)
    img = np.zeros(len(P), dtype=int)
    with pytest.raises(ValueError, match="one entry per point"):
        fit_components(P, P, img[:-1], ls, ls)
    with pytest.raises(ValueError, match="share"):
        fit_components(P, P, img, ls, ls, share=0.4)
    with pytest.raises(ValueError, match="body_share"):
        fit_components(P, P, img, ls, ls, body_share=0.0)
    with pytest.raises(ValueError, match="image in"):
        fit_components(P, P, img + len(P), ls, ls)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        fit_components(P[:, :2], P, img, ls, ls)


def test_box_map_in_the_unbent_frame():
    # the votes come from bent positions (a bend that squashes the top half of every part
    # towards its middle, as a smooth field can); the box map, run on those, puts points
    # off their counterparts, and run on the unbent (similarity) placement, exactly on them
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.3, 1.0, 1.1), (1.6, 1.25, 1.6), (1.0, 1.4, 1.0)])
    placed, img = _noisy_map(P, T)
    bent = placed.copy()
    for k in range(3):
        m = ls == k
        mid = np.median(placed[m, 1])
        top = m & (placed[:, 1] > mid)
        bent[top, 1] = mid + 0.5 * (placed[top, 1] - mid) ** 1.5 / max(
            (placed[top, 1] - mid).max(), 1e-12) ** 0.5
    on_bent, _ = fit_components(bent, T, img, ls, lt)
    on_placed, fitted = fit_components(bent, T, img, ls, lt, box_positions=placed)
    assert fitted.all()
    np.testing.assert_allclose(T[on_placed], T, atol=1e-9)
    assert np.mean(np.linalg.norm(T[on_bent] - T, axis=1) < 1e-9) < 0.8
    # None is the positions themselves
    same, _ = fit_components(bent, T, img, ls, lt, box_positions=bent)
    np.testing.assert_array_equal(same, on_bent)
    with pytest.raises(ValueError, match="box_positions"):
        fit_components(bent, T, img, ls, lt, box_positions=placed[:-1])
    with pytest.raises(ValueError, match="finite"):
        fit_components(bent, T, img, ls, lt, box_positions=np.full_like(placed, np.nan))


def _apron_soup(apron_y, extra=()):
    # a seat board, two legs and an apron (a rail under the seat) at height apron_y, and
    # optionally more boxes
    parts = [((0.0, 0.4, 0.0), (0.5, 0.05, 0.5)), ((0.0, 0.0, 0.0), (0.05, 0.4, 0.05)),
             ((0.45, 0.0, 0.0), (0.05, 0.4, 0.05)), ((0.05, apron_y, 0.0), (0.4, 0.04, 0.04)),
             *extra]
    pts = [_box(lo, size) for lo, size in parts]
    return np.vstack(pts), np.concatenate([np.full(len(p), k) for k, p in enumerate(pts)])


def _onto(img, src_rows, tgt_rows):
    img[src_rows] = tgt_rows[np.arange(src_rows.size) % tgt_rows.size]


def _apron_in_the_seat():
    # the target's apron sits lower; the smooth map sent the source's apron up into the
    # seat board, which has its own counterpart (the source's seat)
    P, ls = _apron_soup(0.36)
    T, lt = _apron_soup(0.22)
    y, img = _noisy_map(P, T, wrong=0.0)
    apron = np.flatnonzero(ls == 3)
    _onto(img, apron, np.flatnonzero(lt == 0))
    return T, y, img, ls, lt, apron


def test_an_intruder_moves_to_the_nearest_part_of_its_shape():
    T, y, img, ls, lt, apron = _apron_in_the_seat()
    off, _ = fit_components(y, T, img, ls, lt, similar=None)
    out, fitted = fit_components(y, T, img, ls, lt)
    assert (lt[off[apron]] == 0).all()  # without the rule: fitted onto the seat
    assert fitted[apron].all()
    np.testing.assert_allclose(T[out[apron]], T[apron], atol=1e-9)
    # the others are as before
    rest = ls != 3
    np.testing.assert_array_equal(out[rest], off[rest])
    # out of reach: the apron stays where the fit put it
    far, _ = fit_components(y, T, img, ls, lt, reach=0.05)
    np.testing.assert_array_equal(far, off)


def test_a_part_its_target_takes_alone_stays():
    # the source has two slats where the target has a solid panel: the slats land in the
    # panel, which has no counterpart of its own, and the target's only other bar (the
    # apron) is not where they are going
    slats = [((0.0, 0.6, 0.0), (0.5, 0.04, 0.04)), ((0.0, 0.75, 0.0), (0.5, 0.04, 0.04))]
    P, ls = _apron_soup(0.36, slats)
    T, lt = _apron_soup(0.36, [((0.0, 0.55, 0.0), (0.5, 0.3, 0.04))])
    y, img = _noisy_map(P, T, wrong=0.0)
    for k in (4, 5):
        _onto(img, np.flatnonzero(ls == k), np.flatnonzero(lt == 4))
    out, _ = fit_components(y, T, img, ls, lt)
    off, _ = fit_components(y, T, img, ls, lt, similar=None)
    np.testing.assert_array_equal(out, off)
    assert (lt[out[ls >= 4]] == 4).all()
    with pytest.raises(ValueError, match="similar"):
        fit_components(y, T, img, ls, lt, similar=0.0)
    with pytest.raises(ValueError, match="reach"):
        fit_components(y, T, img, ls, lt, reach=-1.0)


@pytest.mark.filterwarnings("error")
def test_the_intruder_rule_skips_components_without_voters():
    # the apron has no placed point at all: nothing to move, and no warning from its
    # empty box; the same map with its points placed moves it
    T, y, img, ls, lt, apron = _apron_in_the_seat()
    y_none = y.copy()
    y_none[apron] = np.nan
    out, fitted = fit_components(y_none, T, img, ls, lt)
    assert not fitted[apron].any()
    np.testing.assert_array_equal(out[apron], img[apron])
    moved, _ = fit_components(y, T, img, ls, lt)
    assert (lt[moved[apron]] == 3).all()
