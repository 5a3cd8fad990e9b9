"""deform_prior (fmapflow.maps.deform): a smooth displacement field fitted by symmetric ICP
within the network's shortlists.  Planted deformations with known correspondences."""

from __future__ import annotations

import numpy as np
import pytest

from fmapflow.maps.deform import deform_prior
from fmapflow.maps.pointmap import guided_pointmap


def _cloud(n=1500, seed=0):
    # points on the faces of a box 1.0 x 0.6 x 0.4 (a "part" at unit-area scale)
    rng = np.random.default_rng(seed)
    P = rng.random((n, 3)) * [1.0, 0.6, 0.4]
    face = rng.integers(0, 3, n)
    P[np.arange(n), face] = np.where(rng.random(n) < 0.5, 0.0, [1.0, 0.6, 0.4][0])
    P[face == 1, 1] = np.where(rng.random((face == 1).sum()) < 0.5, 0.0, 0.6)
    P[face == 2, 2] = np.where(rng.random((face == 2).sum()) < 0.5, 0.0, 0.4)
    return P


def test_a_stretch_is_recovered_and_improves_the_guided_map():
    P = _cloud()
    T = P * [1.35, 1.0, 1.0]  # the target is longer: the true image of point k is T[k]
    # the embedding knows the correspondence roughly (noisy, as a K = 30 map): point k's
    # shortlist holds T's points near k, not always k itself
    rng = np.random.default_rng(1)
    emb = P + 0.03 * rng.standard_normal(P.shape)
    y = P.copy()  # a similarity alignment that missed the stretch
    z = deform_prior(y, T, emb, P, P, emb, seed=0)
    before = np.linalg.norm(y - T, axis=1).mean()
    after = np.linalg.norm(z - T, axis=1).mean()
    # measured: 0.084 against 0.171 (the ridge keeps the field smooth, so it goes half way)
    assert after < 0.6 * before
    err_y = np.linalg.norm(T[guided_pointmap(emb, P, y, T)] - T, axis=1)
    err_z = np.linalg.norm(T[guided_pointmap(emb, P, z, T)] - T, axis=1)
    # measured: within 0.05, .443 against .395; mean error .062 against .073
    assert np.mean(err_z < 0.05) > np.mean(err_y < 0.05) + 0.025
    assert err_z.mean() < 0.9 * err_y.mean()
    # a softer field goes further (measured 0.061)
    z_soft = deform_prior(y, T, emb, P, P, emb, smoothness=1e-3, seed=0)
    assert np.linalg.norm(z_soft - T, axis=1).mean() < after


def test_a_stiff_field_leaves_the_prior_and_a_translation_is_exact():
    P = _cloud(800)
    T = P + [0.05, -0.03, 0.02]
    z = deform_prior(P, T, P, P, P, P, smoothness=1e6, seed=0)
    assert np.abs(z - P).max() < 1e-3
    # exact shortlists (one candidate, the true point) and no trimming: the field is the
    # translation, up to the ridge
    z = deform_prior(P, T, P, P, P, P, candidates=1, trim=0.0, smoothness=1e-6,
                     iterations=3, seed=0)
    assert np.abs(z - T).max() < 2e-3


def test_rows_without_a_prior_stay_nan_and_inputs_are_checked():
    P = _cloud(300)
    y = P.copy()
    y[::10] = np.nan
    z = deform_prior(y, P, P, P, P, P, iterations=2)
    assert np.isnan(z[::10]).all() and np.isfinite(np.delete(z, np.s_[::10], 0)).all()
    with pytest.raises(ValueError, match="prior"):
        deform_prior(P[:, :2], P, P, P, P, P)
    with pytest.raises(ValueError, match="emb_src"):
        deform_prior(P, P, P[:10], P, P, P)
    with pytest.raises(ValueError, match="rev_tgt"):
        deform_prior(P, P, P, P, P[:10], P)
    with pytest.raises(ValueError, match="width"):
        deform_prior(P, P, P, P, P, P, width=0.0)
    np.testing.assert_array_equal(deform_prior(P, P, P, P, P, P, iterations=0), P)
