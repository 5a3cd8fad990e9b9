"""Point-map conversions of a stored network (fmapflow.workflow.conversion): which one a run
gets, the embeddings they compare, the alignment prior.  The conversions themselves are
checked against hand-made ones on a real run in test_store_api.py."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fmapflow.errors import InputError
from fmapflow.geometry.mesh import Shape
from fmapflow.workflow.conversion import (
    alignment_prior,
    network_embeddings,
    resolve_conversion,
)


@pytest.mark.parametrize(("matcher", "refine", "expect"), [
    ("rigid", 0, "parts"),
    ("upright", 0, "parts"),
    ("rigid", 60, "parts"),
    ("spectral", 0, "embedding"),    # an intrinsic matcher's map is no spatial prior
    ("spectral", 60, "embedding"),
    ("some-plugin", 0, "embedding"),  # unknown here: no prior assumed
    ("rigid", None, "parts"),
])
def test_auto_follows_the_matcher_and_the_refinement(matcher, refine, expect):
    cfg = {"matcher": matcher, "basis_size": 30, "refine_size": refine}
    assert resolve_conversion(cfg) == expect
    for explicit in ("embedding", "guided", "deformed", "parts"):
        assert resolve_conversion(cfg, explicit) == explicit
    with pytest.raises(InputError, match="unknown point-map conversion 'nearest'"):
        resolve_conversion(cfg, "nearest")


def test_auto_leaves_runs_on_user_correspondences_to_the_embedding():
    # the user's correspondences replaced the matcher's: its alignment is no prior
    cfg = {"matcher": "rigid", "basis_size": 30, "refine_size": 0,
           "correspondences": "pairs.csv"}
    assert resolve_conversion(cfg) == "embedding"
    assert resolve_conversion(cfg, "guided") == "guided"
    assert resolve_conversion({"matcher": "rigid", "basis_size": 30}) == "parts"


def test_embeddings_are_the_networks_coordinates():
    rng = np.random.default_rng(0)
    Ps, Pt = rng.standard_normal((7, 12)), rng.standard_normal((9, 12))
    X = rng.standard_normal((10, 8))  # K_tgt = 10, K_src = 8: extra columns ignored
    es, et = network_embeddings(Ps, Pt, X=X)
    np.testing.assert_allclose(es, Ps[:, :8] @ X.T)
    np.testing.assert_array_equal(et, Pt[:, :10])
    As, At = rng.standard_normal((8, 5)), rng.standard_normal((10, 5))
    es, et = network_embeddings(Ps, Pt, Y_pinv_src=As, Y_pinv_tgt=At)
    np.testing.assert_allclose(es, Ps[:, :8] @ As)
    np.testing.assert_allclose(et, Pt[:, :10] @ At)
    with pytest.raises(ValueError, match="give X"):
        network_embeddings(Ps, Pt, Y_pinv_src=As)


def test_alignment_prior_places_images_and_marks_none():
    # a cleaned mesh whose rows are the even vertices of its file: file id 6 is row 3
    m = trimesh.creation.box()
    shape = Shape(id="box", vertices=np.asarray(m.vertices), faces=np.asarray(m.faces),
                  face_areas=np.asarray(m.area_faces), source_vertex_ids=2 * np.arange(8))
    prior, points = alignment_prior(shape, np.array([6, -1, 0]))
    np.testing.assert_array_equal(points, m.vertices)
    np.testing.assert_array_equal(prior[0], m.vertices[3])
    np.testing.assert_array_equal(prior[2], m.vertices[0])
    assert np.isnan(prior[1]).all()
