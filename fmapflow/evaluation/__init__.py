"""fmapflow.evaluation: the paper's evaluation protocols (section 4.1, Table 1) and loaders.

* :mod:`.metrics` -- Kim et al. 2011 curves, eq. (13) segment alignment error,
  co-segmentation accuracy, Rand index.
* :mod:`.geodesic` -- geodesic distances from a few sources (Dijkstra, heat method).
* :mod:`.datasets` -- the shared benchmark data (SHREC'07/BIM, COSEG chairs, camel).
* :mod:`.plots` -- headless PNG plots.
"""

from .datasets import (
    CamelGallop,
    CosegCollection,
    Shrec07Class,
    Shrec07Shape,
    camel_gallop,
    coseg_chairs,
    data_root,
    off_counts,
    read_seg,
    shrec07_class,
)
from .geodesic import geodesic_distances, heat_geodesics, mesh_graph_geodesics
from .metrics import (
    KIM_THRESHOLDS,
    correspondence_errors,
    coseg_accuracy,
    kim_curve,
    rand_index,
    rand_index_error,
    segment_alignment_error,
    symmetric_correspondence_errors,
)
from .plots import plot_kim_curves

__all__ = [
    "KIM_THRESHOLDS",
    "CamelGallop",
    "CosegCollection",
    "Shrec07Class",
    "Shrec07Shape",
    "camel_gallop",
    "correspondence_errors",
    "coseg_accuracy",
    "coseg_chairs",
    "data_root",
    "geodesic_distances",
    "heat_geodesics",
    "kim_curve",
    "mesh_graph_geodesics",
    "off_counts",
    "plot_kim_curves",
    "rand_index",
    "rand_index_error",
    "read_seg",
    "segment_alignment_error",
    "shrec07_class",
    "symmetric_correspondence_errors",
]
