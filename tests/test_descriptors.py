"""D2 shape distributions."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from fmapflow.geometry import d2_descriptor, shape_from_arrays


def _moved(shape, scale):
    rot = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    v = scale * shape.vertices @ rot.T + np.array([5.0, -2.0, 7.0])
    return shape_from_arrays(v, shape.faces, shape_id="moved")


def test_d2_basic(icosphere3):
    h = d2_descriptor(icosphere3, bins=32)
    assert h.shape == (32,) and np.all(h >= 0)
    np.testing.assert_allclose(h.sum(), 1.0)
    np.testing.assert_array_equal(h, d2_descriptor(icosphere3, bins=32))
    # Sphere: the density of the chord length d on a unit sphere is d/2 on [0, 2], mean 4/3;
    # in units of the mean, d/mean lies in [0, 1.5] and the histogram grows linearly.
    edges = np.linspace(0, 3.0, 33)
    expect = np.diff(np.clip(edges * 4 / 3, 0, 2) ** 2 / 4)
    assert np.abs(h - expect).sum() < 0.05


def test_d2_invariant_to_rigid_motion_and_scale(icosphere3, torus, long_box):
    for shape in (torus, long_box):
        ref = d2_descriptor(shape)
        for scale in (1.0, 0.01, 40.0):
            moved = d2_descriptor(_moved(shape, scale))
            # Same seed: same faces and barycentric coordinates, so only round-off differs.
            assert np.abs(moved - ref).sum() < 1e-3
        # A different seed shows the sampling noise level.
        noise = np.abs(d2_descriptor(_moved(shape, 3.0), seed=9) - ref).sum()
        assert noise < 0.05
    different = np.abs(d2_descriptor(icosphere3) - d2_descriptor(long_box)).sum()
    assert different > 0.5
