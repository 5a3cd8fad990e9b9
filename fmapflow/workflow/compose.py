"""Composition through the hierarchy (paper eq. 10) and the unified network's batches."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..config import refined_orthogonal, stored_network_size, stored_refined
from ..network.linalg import polar_factor
from .allocator import worker_task
from .level1 import worker_name
from .schema import NETWORK, level_path, network_path
from .store import RunStore, open_task

__all__ = ["PINV_RCOND", "compose_batch", "composed_maps"]

# Relative singular-value cut of the composed pseudo-inverses (extract_latent's rank_tol).
PINV_RCOND = 1e-2


def _node_maps(store: RunStore, level: int, group: int):
    d = store.read(level_path(level, group), "members", "Y", "Y_pinv")
    return d["members"], d["Y"], d["Y_pinv"]


def composed_maps(
    store: RunStore, level: int, group: int, shapes: list[int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Latent maps of the shapes under a group into its latent space, by (10).

    Parameters
    ----------
    store : RunStore
    level, group : int
        A finished group node.
    shapes : list of int, optional
        Shape indices to return (default: all shapes under the group).

    Returns
    -------
    ids : ndarray of int64, shape (n,)
        Shape indices (those set aside at level 1 are absent).
    Y : ndarray, shape (n, L, K)
        ``Y_i = Ybar_G ... Y_{i,g}``: shape functions -> latent functions of the group.
    Y_pinv : ndarray, shape (n, K, L)
    """
    members, Y, Yp = _node_maps(store, level, group)
    if level == 1:
        ids = members
        if shapes is not None:
            pos = {int(s): p for p, s in enumerate(ids)}
            sel = [pos[s] for s in shapes if s in pos]
            return ids[sel], Y[sel], Yp[sel]
        return ids, Y, Yp
    out_ids, out_Y, out_Yp = [], [], []
    for p, sub in enumerate(members):
        sid, sY, sYp = composed_maps(store, level - 1, int(sub), shapes)
        if len(sid) == 0:
            continue
        La = sY.shape[1]
        out_ids.append(sid)
        out_Y.append(np.einsum("ab,nbk->nak", Y[p][:, :La], sY))
        out_Yp.append(np.einsum("nkb,ba->nka", sYp, Yp[p][:La, :]))
    if not out_ids:
        L, K = Y.shape[1], stored_network_size(store.run_config)
        return np.empty(0, np.int64), np.empty((0, L, K)), np.empty((0, K, L))
    return np.concatenate(out_ids), np.concatenate(out_Y), np.concatenate(out_Yp)


@worker_task
def compose_batch(store_path: str, batch: int, shapes: list[int], *deps: Any) -> dict[str, Any]:
    """Compose ``Y_i`` in the unified latent space for a batch of shapes (10).
    Writes ``network/<batch>``."""
    node = network_path(batch)
    store, skipped = open_task(store_path, node)
    if skipped is not None:
        return skipped
    t0 = time.perf_counter()
    top = len(store.meta["hierarchy"]["levels"])
    ids, Y, _ = composed_maps(store, top, 0, shapes)
    # Y_i^+ is the pseudo-inverse of the composed Y_i (as in (6)); the product of the
    # per-level pseudo-inverses is one only approximately, and the exact one makes the
    # composed network cycle-consistent.
    # A refined network's composed Y_i are square and invertible, and the exact
    # pseudo-inverse must keep all of them; the cut is for the rank-deficient Y of (8).  A
    # matcher for near-isometric shapes gets orthogonal Y_i across levels, as the
    # refinement leaves its groups (fmapflow.network.refine, step 4): Y_i^+ = Y_i^T.
    refined = stored_refined(store.run_config)
    if refined and refined_orthogonal(store.run_config) and len(Y):
        used = np.any(Y != 0, axis=1)[:, None, :]  # (n, 1, K): zero padding stays zero
        Y = polar_factor(Y) * used
        Yp = np.swapaxes(Y, 1, 2).copy()
    else:
        rcond = 1e-9 if refined else PINV_RCOND
        Yp = np.stack([np.linalg.pinv(y, rcond=rcond) for y in Y]) if len(Y) else _
    order = np.argsort(ids, kind="stable")
    summary = {"batch": batch, "n": int(len(ids)), "latent_dim": int(Y.shape[1]),
               "seconds": time.perf_counter() - t0, "worker": worker_name()}
    store.write_node(
        node, NETWORK, {"members": ids[order], "Y": Y[order], "Y_pinv": Yp[order]},
        {"summary": summary},
    )
    return {"status": "computed", "node": node, "redone": store.redo_reason, **summary}
