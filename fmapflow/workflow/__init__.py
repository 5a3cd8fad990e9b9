"""Running collections: the Zarr run store, the Dask driver, resume, reading results.

The only layer that knows about Dask and Zarr; the numeric work is done by
:mod:`fmapflow.network` functions called inside the tasks.  The store's layout is
:mod:`~fmapflow.workflow.schema`; its read API :func:`open_store`
(:class:`~fmapflow.workflow.stored.StoredNetwork`).
"""

from .access import open_network, run_status, transfer_vertices
from .run import connect, run_collection
from .store import RunStore
from .stored import StoredBasis, StoredNetwork, open_store

__all__ = [
    "RunStore",
    "StoredBasis",
    "StoredNetwork",
    "connect",
    "open_network",
    "open_store",
    "run_collection",
    "run_status",
    "transfer_vertices",
]
