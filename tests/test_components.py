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


def _noisy_map(P, T, lt, seed=0, wrong=0.1):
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
    y, img = _noisy_map(P, T, lt)
    out, fitted = fit_components(y, T, img, ls, lt)
    assert fitted.all()
    # every point lands on its planted counterpart (same index: same grid position; the
    # box edges repeat points, so positions are compared)
    assert np.mean(np.linalg.norm(T[img] - T, axis=1) < 1e-9) < 0.5  # far from it before
    np.testing.assert_allclose(T[out], T, atol=1e-9)


def test_a_component_split_between_two_targets_keeps_its_map():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.2, 1, 1)] * 3)
    y, img = _noisy_map(P, T, lt, wrong=0.0)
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


def test_unplaced_points_neither_vote_nor_move_and_labels_are_names():
    P, ls = _soup([(1, 1, 1)] * 3)
    T, lt = _soup([(1.2, 1.1, 1)] * 3)
    y, img = _noisy_map(P, T, lt)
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
    y, img = _noisy_map(P, T, lt, wrong=0.0)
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
    y, img = _noisy_map(P, T, lt, wrong=0.0)
    # the target's three boxes are one component (welded), with a small loose piece
    welded = np.zeros_like(lt)
    welded[:5] = 1
    out, fitted = fit_components(y, T, img, ls, welded)
    assert not fitted.any()
    np.testing.assert_array_equal(out, img)
    # a source that is one body lands in several target parts: nothing fitted either
    assert not fit_components(y, T, img, np.zeros_like(ls), lt)[1].any()


def test_inputs_are_checked():
    P, ls = _soup([(1, 1, 1)] * 3)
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
