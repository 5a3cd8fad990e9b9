"""fmapflow: consistent functional map networks for large heterogeneous shape collections.

Implements Huang, Wang, Guibas 2014, *Functional Map Networks for Analyzing and Exploring
Large Shape Collections* (ACM TOG 33(4)).  Layers, each importing only from those above it:

``fmapflow.geometry``  meshes, bases (paper 2.1), samples, D2
``fmapflow.maps``      functional correspondences, pairwise initial maps, point maps
``fmapflow.network``   recovery (7), latent bases (8)-(9), (12), grouping, :class:`MapNetwork`
``fmapflow.workflow``  the Zarr run store (schema, :func:`open_store`), the Dask driver
``fmapflow.apps``      co-segmentation (14)-(17), shape differences (18)-(20)
``fmapflow.demos``     the embedded demos and their scoring
``fmapflow.synth`` / ``fmapflow.evaluation``  generated collections, metrics, loaders
"""

from importlib.metadata import PackageNotFoundError, version

from .config import Config
from .errors import FmapflowError, InputError, ShapeError, SolverError
from .geometry import Basis, Collection, Shape, compute_basis, load_collection, load_shape
from .network import (
    MapNetwork,
    PairCorrespondences,
    extract_latent,
    load_correspondences,
    recover_maps,
    solve_network,
)
from .workflow import (
    StoredNetwork,
    open_network,
    open_store,
    run_collection,
    run_status,
    transfer_vertices,
)

try:
    __version__ = version("fmapflow")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "Basis",
    "Collection",
    "Config",
    "FmapflowError",
    "InputError",
    "MapNetwork",
    "PairCorrespondences",
    "Shape",
    "ShapeError",
    "SolverError",
    "StoredNetwork",
    "__version__",
    "compute_basis",
    "extract_latent",
    "load_collection",
    "load_correspondences",
    "load_shape",
    "open_network",
    "open_store",
    "recover_maps",
    "run_collection",
    "run_status",
    "solve_network",
    "transfer_vertices",
]
