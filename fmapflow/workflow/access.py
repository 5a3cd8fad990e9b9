"""Shortcuts over a run store: the map network, point transfer, status.

The read API is :class:`fmapflow.workflow.stored.StoredNetwork` (:func:`open_store`);
:func:`open_network` and :func:`transfer_vertices` are one-call shortcuts over it.
All read-only: safe to use while nothing writes the store, and on a copy of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..network.mapnet import MapNetwork
from .lock import lock_holder
from .schema import init_path, level_path, network_path
from .store import RunStore
from .stored import StoredNetwork, network_batches, read_network
from .upper import init_tasks

__all__ = ["open_network", "run_status", "task_nodes", "transfer_vertices"]


def open_network(store: str | Path | RunStore, *, verify: bool = True) -> MapNetwork:
    """The unified map network of a finished run, ``X_ij = Y_j^+ Y_i`` for every pair.

    Raises
    ------
    InputError
        If the run has not finished (``fmapflow status`` tells what is missing).
    """
    return read_network(store if isinstance(store, RunStore) else RunStore(store),
                        verify=verify)


def transfer_vertices(
    store: str | Path | RunStore, source: str, target: str, vertices, *,
    conversion: str = "auto",
) -> np.ndarray:
    """``open_store(store).transfer(source, target, vertices, conversion=...)``: target file
    vertex ids of source file vertices through the network (:meth:`StoredNetwork.transfer`)."""
    return StoredNetwork(store).transfer(source, target, vertices, conversion=conversion)


def task_nodes(st: RunStore) -> dict[str, list[str]]:
    """The task nodes of a planned run by stage, in the order they run (every node kind
    with a completion marker: level-1 groups, inter-latent maps, upper-level groups,
    composition batches); empty before the plan."""
    h = st.meta.get("hierarchy")
    if h is None:
        return {}
    out = {"level 1": [level_path(1, g) for g in range(len(h["levels"][0]))]}
    for lvl in range(1, len(h["levels"])):
        out[f"init {lvl + 1}"] = [init_path(lvl + 1, G, a)
                                  for G in range(len(h["levels"][lvl]))
                                  for a in init_tasks(h["edges"][lvl][G])]
        out[f"level {lvl + 1}"] = [level_path(lvl + 1, G) for G in range(len(h["levels"][lvl]))]
    out["compose"] = [network_path(b) for b in network_batches(st)]
    return out


def run_status(store: str | Path, *, verify: bool = False,
               storage_options: dict | None = None) -> dict[str, Any]:
    """What a run has done, what is left, what failed and why.

    Parameters
    ----------
    store : path
        A local path or an fsspec URL.
    verify : bool
        Also check every finished node's digests and that the driver's ``shapes`` arrays
        decode (reads the whole store).  Without it, the cheap check of
        :meth:`~fmapflow.workflow.store.RunStore.check` (file sizes, no array data).
    storage_options : dict, optional
        fsspec options for a URL (:mod:`fmapflow.locations`).

    Returns
    -------
    dict
        ``stages`` (done/total per stage), ``set_aside``, ``errors`` (of the last run),
        ``damaged`` (``[{"node", "stage", "reason"}]``: nodes with a completion marker
        that fail the check; the next run redoes them), ``checked`` ("files" or
        "digests"), ``running`` (the lock file of a run writing the store, or None),
        ``finished``.
    """
    st = RunStore(store, storage_options=storage_options)
    meta = st.meta
    out: dict[str, Any] = {
        "store": str(st.path),
        "created": meta.get("created"),
        "config": meta.get("resolved", meta.get("config")),
        "versions": meta.get("versions"),
        "matcher_probe": meta.get("matcher_probe"),
        "inputs": len(meta.get("inputs", {}).get("ids", [])),
        "running": lock_holder(st.location),
        "checked": "digests" if verify else "files",
        "damaged": [],
    }
    shapes = meta.get("shapes")
    if shapes is None:
        out["stages"] = {"scan": "not done"}
        out["finished"] = False
        return out
    out["shapes"] = len(shapes["ids"])
    set_aside = list(shapes["failures"])
    stages: dict[str, dict[str, int]] = {"scan": {"done": 1, "total": 1}}
    h = meta.get("hierarchy")
    if h is None:
        out["stages"] = stages
        out["set_aside"] = set_aside
        out["finished"] = False
        return out

    for name, nodes in task_nodes(st).items():
        done = 0
        for node in nodes:
            m, problem = st.check(node, verify=verify)
            if m is not None:
                done += 1
                set_aside.extend(m.get("summary", {}).get("failed", []))
            elif problem is not None:
                out["damaged"].append({"node": node, "stage": name, "reason": problem})
        stages[name] = {"done": done, "total": len(nodes)}
    out["levels"] = len(h["levels"])
    out["groups"] = [len(g) for g in h["levels"]]
    out["stages"] = stages
    out["set_aside"] = set_aside
    last = meta.get("last_run", {})
    out["errors"] = last.get("errors", [])
    out["finished"] = all(v["done"] == v["total"] for v in stages.values())
    return out
