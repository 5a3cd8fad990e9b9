"""fmapflow.geometry: shapes, Laplacian bases, sampling and descriptors (paper sec. 2.1)."""

from .basis import (
    Basis,
    choose_method,
    compute_basis,
    evaluate_at_vertices,
    face_indicators,
    face_integrals,
    laplacian_eigenpairs,
    project,
    reconstruct,
    vertex_functions,
)
from .descriptors import D2_RANGE, d2_descriptor
from .laplacian import cotan_laplacian, knn_graph_laplacian, mean_curvature
from .mesh import (
    SUPPORTED_EXTENSIONS,
    Collection,
    Shape,
    find_shape_files,
    load_collection,
    load_shape,
    shape_from_arrays,
    shape_id_from_path,
    sort_shape_ids,
)
from .sampling import farthest_point_sample, sample_in_faces, sample_vertices, surface_sample

__all__ = [
    "SUPPORTED_EXTENSIONS",
    "D2_RANGE",
    "Basis",
    "Collection",
    "Shape",
    "choose_method",
    "compute_basis",
    "cotan_laplacian",
    "d2_descriptor",
    "evaluate_at_vertices",
    "face_indicators",
    "face_integrals",
    "farthest_point_sample",
    "find_shape_files",
    "knn_graph_laplacian",
    "mean_curvature",
    "laplacian_eigenpairs",
    "load_collection",
    "load_shape",
    "project",
    "reconstruct",
    "sample_in_faces",
    "sample_vertices",
    "shape_from_arrays",
    "shape_id_from_path",
    "sort_shape_ids",
    "surface_sample",
    "vertex_functions",
]
