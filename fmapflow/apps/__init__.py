"""fmapflow.apps."""

from .differences import (
    Interpolation,
    Retrieval,
    area_inner_products,
    classify,
    conformal_inner_product,
    curvature_inner_product,
    difference_descriptors,
    difference_vectors,
    interpolate,
    latent_inner_products,
    network_difference,
    reverse_shape_difference,
    roi_retrieval,
    shape_difference,
)

__all__ = [
    "Interpolation",
    "Retrieval",
    "area_inner_products",
    "classify",
    "conformal_inner_product",
    "curvature_inner_product",
    "difference_descriptors",
    "difference_vectors",
    "interpolate",
    "latent_inner_products",
    "network_difference",
    "reverse_shape_difference",
    "roi_retrieval",
    "shape_difference",
]

from .coseg import (  # noqa: E402
    CosegResult,
    alpha_expansion,
    cosegment,
    face_adjacency,
    merge_latent_functions,
    merging_score,
)

__all__ += [
    "CosegResult",
    "alpha_expansion",
    "cosegment",
    "face_adjacency",
    "merge_latent_functions",
    "merging_score",
]
