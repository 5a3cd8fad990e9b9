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
from .schema import init_path, level_path, network_path
from .store import RunStore
from .stored import StoredNetwork, network_batches, read_network
from .upper import init_tasks

__all__ = ["open_network", "run_status", "transfer_vertices"]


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
    store: str | Path | RunStore, source: str, target: str, vertices
) -> np.ndarray:
    """Image on ``target`` of source vertices through the network's functional map
    (:meth:`fmapflow.workflow.stored.StoredNetwork.transfer`).

    Parameters
    ----------
    store : path or RunStore
    source, target : str
        Shape ids.
    vertices : array_like of int
        Vertex ids of the source file (0-based, as in the file).

    Returns
    -------
    ndarray of int64
        Vertex ids of the target file, one per source vertex.
    """
    return StoredNetwork(store).transfer(source, target, vertices)


def run_status(store: str | Path, *, verify: bool = False) -> dict[str, Any]:
    """What a run has done, what is left, what failed and why.

    Parameters
    ----------
    store : path
    verify : bool
        Also check every finished node's digests (reads the whole store).
    """
    st = RunStore(store)
    meta = st.meta
    out: dict[str, Any] = {
        "store": str(st.path),
        "created": meta.get("created"),
        "config": meta.get("resolved", meta.get("config")),
        "versions": meta.get("versions"),
        "inputs": len(meta.get("inputs", {}).get("ids", [])),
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

    def count(name: str, nodes: list[str]) -> None:
        done = 0
        for node in nodes:
            m = st.finished(node, verify=verify)
            if m is not None:
                done += 1
                set_aside.extend(m.get("summary", {}).get("failed", []))
        stages[name] = {"done": done, "total": len(nodes)}

    count("level 1", [level_path(1, g) for g in range(len(h["levels"][0]))])
    for lvl in range(1, len(h["levels"])):
        nodes = []
        for G in range(len(h["levels"][lvl])):
            nodes += [init_path(lvl + 1, G, a) for a in init_tasks(h["edges"][lvl][G])]
        count(f"init {lvl + 1}", nodes)
        count(f"level {lvl + 1}", [level_path(lvl + 1, G) for G in range(len(h["levels"][lvl]))])
    count("compose", [network_path(b) for b in network_batches(st)])
    out["levels"] = len(h["levels"])
    out["groups"] = [len(g) for g in h["levels"]]
    out["stages"] = stages
    out["set_aside"] = set_aside
    last = meta.get("last_run", {})
    out["errors"] = last.get("errors", [])
    out["finished"] = all(v["done"] == v["total"] for v in stages.values())
    return out
