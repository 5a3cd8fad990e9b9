"""Running collections: the Zarr run store, the Dask driver, resume, reading results.

The only layer that knows about Dask and Zarr; the numeric work is done by
:mod:`fmapflow.network` functions called inside the tasks.
"""

from .access import open_network, run_status, transfer_vertices
from .demo import run_main_demo
from .evaluate import score_generated
from .run import connect, run_collection
from .store import RunStore

__all__ = [
    "RunStore",
    "connect",
    "open_network",
    "run_collection",
    "run_main_demo",
    "run_status",
    "score_generated",
    "transfer_vertices",
]
