"""glibc malloc settings for worker processes.

Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536``
(``distributed.nanny.pre-spawn-environ``) so that freed memory goes back to the OS.
Setting any malloc threshold also switches off glibc's *dynamic* mmap threshold, which
otherwise rises to the size of the large temporaries a process keeps freeing.  It then stays
at 128 KiB: every NumPy temporary above that size (a 900 x 900 block of (7) is 6.5 MB) is a
fresh ``mmap`` whose pages fault in and are zeroed, and is unmapped again when freed, which
makes a level-1 task markedly slower in a worker than in a plain process
(benchmarks/README.md, "Worker allocator").

:func:`tune_allocator` restores a high mmap threshold (32 MiB, glibc's own upper bound for
the dynamic one) and trims only above 128 MiB of free heap, once per process;
:func:`release_free_memory` hands the free heap back to the OS when a task ends, so that
memory does not pile up between tasks.  :func:`worker_task` wraps every task of
:mod:`fmapflow.workflow.tasks` in both, so the settings hold on any cluster (embedded
``LocalCluster``, ``dask worker`` under SLURM or Kubernetes) without a change to the workers'
environment.  Set ``FMAPFLOW_MALLOC_TUNING=0`` to keep the allocator as the worker started
it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from ..log import get_logger

__all__ = ["tune_allocator", "release_free_memory", "worker_task", "MMAP_THRESHOLD",
           "TRIM_THRESHOLD"]

log = get_logger("fmapflow.workflow.allocator")

MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 128 * 1024 * 1024
# mallopt parameter numbers of glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_state: dict[str, Any] = {}
F = TypeVar("F", bound=Callable[..., Any])


def _libc():
    if "libc" not in _state:
        try:
            _state["libc"] = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        except OSError:
            _state["libc"] = None
    return _state["libc"]


def tune_allocator() -> bool:
    """Raise glibc's mmap and trim thresholds in this process (once).

    Returns
    -------
    bool
        True if the settings are in effect (now or from an earlier call); False where they
        do not apply (not Linux/glibc, or ``FMAPFLOW_MALLOC_TUNING=0``).
    """
    if "done" in _state:
        return _state["done"]
    ok = False
    if os.environ.get("FMAPFLOW_MALLOC_TUNING", "1") != "0" and sys.platform.startswith("linux"):
        mallopt = getattr(_libc(), "mallopt", None)  # musl and others: none
        if mallopt is not None:
            mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            mallopt.restype = ctypes.c_int
            ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
                mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
            if not ok:
                log.warning("mallopt refused the allocator settings; tasks may run slower")
    _state["done"] = ok
    return ok


def release_free_memory() -> bool:
    """Give the free heap memory of this process back to the OS (``malloc_trim(0)``).

    With the higher trim threshold of :func:`tune_allocator`, up to 128 MiB of freed
    memory per arena would otherwise stay mapped between tasks, which Dask reports as
    unmanaged memory and counts against the worker's memory limit.  Called at the end of
    every task (a few milliseconds against tasks of seconds).

    Returns
    -------
    bool
        False where it does not apply (see :func:`tune_allocator`).
    """
    if not _state.get("done"):
        return False
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim(0)
    return True


def worker_task(fn: F) -> F:
    """Decorate a task: :func:`tune_allocator` before it, :func:`release_free_memory`
    after it (also when it raises)."""

    @functools.wraps(fn)
    def task(*args: Any, **kwargs: Any) -> Any:
        tune_allocator()
        try:
            return fn(*args, **kwargs)
        finally:
            release_free_memory()

    return task  # type: ignore[return-value]
