"""Generated collections with ground truth: procedural man-made shapes, planted networks."""

from .chairs import (
    FAMILIES,
    LABEL,
    PART_LABELS,
    STYLES,
    GeneratedShape,
    generate_shape,
    sample_params,
    shape_from_params,
    shape_id,
    true_correspondence,
)
from .collection import (
    CollectionSummary,
    iter_shapes,
    load_truth,
    read_manifest,
    read_seg,
    write_collection,
)
from .planted import PlantedNetwork, planted_network, true_map

__all__ = [
    "FAMILIES",
    "LABEL",
    "PART_LABELS",
    "STYLES",
    "CollectionSummary",
    "GeneratedShape",
    "PlantedNetwork",
    "generate_shape",
    "iter_shapes",
    "load_truth",
    "planted_network",
    "read_manifest",
    "read_seg",
    "sample_params",
    "shape_from_params",
    "shape_id",
    "true_correspondence",
    "true_map",
    "write_collection",
]
