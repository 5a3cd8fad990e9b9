"""Functional correspondences, pairwise initial maps (rigid, upright, spectral), fmap <-> point map
conversion."""

from .components import fit_components
from .correspondence import (
    PointCorrespondences,
    functional_correspondences,
    least_squares_map,
    normalize_correspondences,
    read_point_correspondences,
    write_point_correspondences,
)
from .deform import deform_prior
from .functional import part_correspondences, point_correspondences
from .initial import (
    dense_maps,
    functional_pair_correspondences,
    match_samples,
    prepare_matching,
)
from .matcher import MatchData, Matcher, Requirements
from .pointmap import fmap_to_pointmap, guided_pointmap, pointmap_to_fmap
from .probe import AUTO, ProbePolicy, choose_matcher, probe_matchers
from .registry import (
    MATCHERS,
    MatcherPolicy,
    TopologyPolicy,
    get_matcher,
    matcher_names,
    register_matcher,
)
from .rigid import align_pair, align_pairs, rigid_correspondences, rigid_shape
from .upright import align_upright, align_upright_pairs

__all__ = [
    "PointCorrespondences",
    "align_pair",
    "align_pairs",
    "align_upright",
    "align_upright_pairs",
    "deform_prior",
    "fit_components",
    "fmap_to_pointmap",
    "guided_pointmap",
    "functional_correspondences",
    "least_squares_map",
    "normalize_correspondences",
    "part_correspondences",
    "point_correspondences",
    "pointmap_to_fmap",
    "read_point_correspondences",
    "rigid_correspondences",
    "rigid_shape",
    "write_point_correspondences",
    "AUTO",
    "MATCHERS",
    "MatchData",
    "Matcher",
    "MatcherPolicy",
    "ProbePolicy",
    "Requirements",
    "TopologyPolicy",
    "get_matcher",
    "matcher_names",
    "register_matcher",
    "choose_matcher",
    "dense_maps",
    "functional_pair_correspondences",
    "match_samples",
    "prepare_matching",
    "probe_matchers",
]
