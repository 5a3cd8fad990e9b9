"""Reading a finished (or partial) run: the map network, point transfer, status.

All read-only: safe to use while nothing writes the store, and on a copy of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..maps.pointmap import fmap_to_pointmap
from ..network.mapnet import MapNetwork
from .store import RunStore, init_path, level_path, network_path
from .tasks import init_tasks, stored_basis

__all__ = ["open_network", "run_status", "transfer_vertices"]


def _network_batches(st: RunStore) -> list[int]:
    n = len(st.meta.get("shapes", {}).get("ids", []))
    from .run import COMPOSE_BATCH

    return list(range((n + COMPOSE_BATCH - 1) // COMPOSE_BATCH))


def open_network(store: str | Path | RunStore, *, verify: bool = True) -> MapNetwork:
    """The unified map network of a finished run, ``X_ij = Y_j^+ Y_i`` for every pair.

    Raises
    ------
    InputError
        If the run has not finished (``fmapflow status`` tells what is missing).
    """
    st = store if isinstance(store, RunStore) else RunStore(store)
    ids = st.meta.get("shapes", {}).get("ids")
    if ids is None or "hierarchy" not in st.meta:
        raise InputError(f"{st.path}: the run has not got past the scan; rerun it")
    members, Ys, Yps = [], [], []
    for b in _network_batches(st):
        node = network_path(b)
        if st.finished(node, verify=verify) is None:
            raise InputError(f"{st.path}: {node} is not finished; rerun the same command")
        d = st.read(node, "members", "Y", "Y_pinv")
        members.append(d["members"])
        Ys.append(d["Y"])
        Yps.append(d["Y_pinv"])
    m = np.concatenate(members)
    K = int(st.meta["config"]["basis_size"])
    return MapNetwork(
        Y=np.concatenate(Ys), Y_pinv=np.concatenate(Yps), basis_sizes=np.full(len(m), K),
        shape_ids=[ids[int(i)] for i in m],
        meta={"store": str(st.path), "levels": len(st.meta["hierarchy"]["levels"])},
    )


def _locate(st: RunStore, shape_id: str) -> tuple[int, int, int]:
    """(shape index, level-1 group, position in it) of a shape id."""
    ids = st.meta["shapes"]["ids"]
    try:
        s = ids.index(str(shape_id))
    except ValueError:
        failed = {f["id"]: f["reason"] for f in st.meta["shapes"]["failures"]}
        if str(shape_id) in failed:
            raise InputError(
                f"shape {shape_id!r} was set aside: {failed[str(shape_id)]}") from None
        hint = ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "")
        raise InputError(
            f"{st.path}: no shape {shape_id!r} in this run (its {len(ids)} ids: {hint})"
        ) from None
    for g, mem in enumerate(st.meta["hierarchy"]["levels"][0]):
        if s in mem:
            node = level_path(1, g)
            kept = st.read(node, "members")["members"]
            hit = np.flatnonzero(kept == s)
            if hit.size == 0:
                m = st.marker(node) or {}
                why = [f["reason"] for f in m.get("summary", {}).get("failed", [])
                       if f["id"] == str(shape_id)]
                raise InputError(f"shape {shape_id!r} was set aside: {why[0] if why else '?'}")
            return s, g, int(hit[0])
    raise InputError(f"{st.path}: shape {shape_id!r} is in no group")  # pragma: no cover


def transfer_vertices(
    store: str | Path | RunStore, source: str, target: str, vertices
) -> np.ndarray:
    """Image on ``target`` of source vertices through the network's functional map.

    The map is ``X_st = Y_t^+ Y_s`` (eq. 4); the image of vertex v is the target vertex
    whose spectral coordinates are nearest to ``X_st`` applied to v's
    (:func:`fmapflow.maps.pointmap.fmap_to_pointmap`, ``method="nn"``).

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
    st = store if isinstance(store, RunStore) else RunStore(store)
    net = open_network(st, verify=False)
    si, sg, sp = _locate(st, source)
    ti, tg, tp = _locate(st, target)
    v = np.asarray(vertices, dtype=np.int64).ravel()
    src_ids = _vertex_ids(st, sg, sp)
    lookup = {int(x): k for k, x in enumerate(src_ids)}
    bad = [int(x) for x in v if int(x) not in lookup]
    if bad:
        raise InputError(
            f"source {source!r}: vertex id(s) {bad[:5]} out of range or removed by cleaning "
            f"(the file has ids 0..{int(src_ids.max())})"
        )
    rows = np.array([lookup[int(x)] for x in v], dtype=np.int64)
    bs, bt = stored_basis(st, sg, sp), stored_basis(st, tg, tp)
    X = net.map(str(source), str(target))
    img = fmap_to_pointmap(X, bs.evecs[rows], bt.evecs, method="nn")
    return _vertex_ids(st, tg, tp)[img]


def _vertex_ids(st: RunStore, group: int, position: int) -> np.ndarray:
    node = level_path(1, group)
    off = st.read(node, "offsets")["offsets"]
    return st.root[f"{node}/vertex_ids"][int(off[position]): int(off[position + 1])]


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
    count("compose", [network_path(b) for b in _network_batches(st)])
    out["levels"] = len(h["levels"])
    out["groups"] = [len(g) for g in h["levels"]]
    out["stages"] = stages
    out["set_aside"] = set_aside
    last = meta.get("last_run", {})
    out["errors"] = last.get("errors", [])
    out["finished"] = all(v["done"] == v["total"] for v in stages.values())
    return out
