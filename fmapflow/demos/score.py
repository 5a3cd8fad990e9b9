"""Scoring a finished run against a generated collection's ground truth.

Used by the demo, the tests and the benchmarks: random shape pairs (within a level-1 group
and across groups), random vertices, the image through the network's map against the
generator's true correspondence, Euclidean error over sqrt(target area).  The baselines
from the same run are the pairwise least-squares map (1) of the pair's own automatic
correspondences (the initial map), the matcher's own dense map (``fmapflow match``) and,
when the network's point maps use the matcher's alignment (guided, deformed or parts,
:meth:`~fmapflow.workflow.stored.StoredNetwork.transfer`), the network's maps by their
embedding alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..evaluation.metrics import kim_curve
from ..maps.correspondence import least_squares_map
from ..maps.functional import point_correspondences
from ..maps.initial import dense_maps, match_samples, prepare_matching
from ..maps.pointmap import fmap_to_pointmap
from ..synth.chairs import true_correspondence
from ..synth.collection import load_truth
from ..workflow.stored import open_store

__all__ = ["CURVE_THRESHOLDS", "hierarchy_pairs", "sample_pairs", "score_generated"]

CURVE_THRESHOLDS = np.linspace(0.0, 0.25, 26)


def sample_pairs(run, n_pairs: int, rng: np.random.Generator) -> dict[str, list]:
    """Random ordered shape pairs of a run, ``n_pairs`` within a level-1 group and as many
    across groups (fewer if the run has too few): ``{"same group": [(source, target),
    ...], "across groups": [...]}``.  ``run``: a
    :class:`~fmapflow.workflow.stored.StoredNetwork`.

    Pairs are drawn at random and sorted into their category until both are full; where
    too few of them fall within a group (large collections), the rest of the same-group
    pairs are drawn among the pairs within groups directly, each equally likely.  Pairs
    may repeat."""
    ids = run.network.shape_ids
    g_of = {sid: g for g, mem in enumerate(run.level1_groups) for sid in mem}
    cats: dict[str, list[tuple[str, str]]] = {"same group": [], "across groups": []}
    tries = 0
    while min(len(v) for v in cats.values()) < n_pairs and tries < 100 * n_pairs:
        tries += 1
        a, b = rng.choice(len(ids), 2, replace=False)
        ca = "same group" if g_of[ids[a]] == g_of[ids[b]] else "across groups"
        if len(cats[ca]) < n_pairs:
            cats[ca].append((ids[a], ids[b]))
    short = n_pairs - len(cats["same group"])
    if short > 0:
        # a large collection: random pairs rarely share a group (30 of 8401 shapes: 1 in
        # 280), so draw the rest of them among the pairs within groups, each equally likely
        members: dict[int, list[str]] = {}
        for sid in ids:
            members.setdefault(g_of[sid], []).append(sid)
        cats["same group"] += _draw_joined(ids, lambda s: members[g_of[s]], lambda s: [s],
                                           short, rng, replace=True)
    return cats


def _draw_joined(ids: list[str], group, below, n: int, rng: np.random.Generator, *,
                 replace: bool) -> list[tuple[str, str]]:
    """``n`` ordered pairs (a, b) with b in ``group(a)`` but not in ``below(a)``, every such
    pair equally likely: a source weighted by its number of partners, then one of them
    (without ``replace``: distinct pairs, at most all of them, in draw order)."""
    count = np.array([len(group(s)) - len(below(s)) for s in ids])
    total = int(count.sum())
    if total == 0:
        return []
    offsets = np.concatenate([[0], np.cumsum(count)])
    draws = (rng.integers(0, total, n) if replace
             else np.sort(rng.choice(total, min(n, total), replace=False)))
    out = []
    for c in draws:
        a = int(np.searchsorted(offsets, c, side="right") - 1)
        excluded = set(below(ids[a]))
        partners = [b for b in group(ids[a]) if b not in excluded]
        out.append((ids[a], partners[int(c - offsets[a])]))
    return out


def group_paths(run) -> dict[str, tuple[int, ...]]:
    """Every shape's groups from level 1 up: ``{id: (level-1 group, level-2 group, ...)}``.
    ``run``: a :class:`~fmapflow.workflow.stored.StoredNetwork`."""
    levels = run.meta["hierarchy"]["levels"]
    ids = run.ids
    parent = [{sub: k for k, subs in enumerate(up) for sub in subs} for up in levels[1:]]
    out = {}
    for g, mem in enumerate(levels[0]):
        path = [g]
        for p in parent:
            path.append(p[path[-1]])
        for s in mem:
            out[ids[s]] = tuple(path)
    return out


def hierarchy_pairs(run, n_pairs: int, rng: np.random.Generator) -> dict[str, list]:
    """Random ordered shape pairs by where the hierarchy first joins them.

    Category ``"level L"`` holds pairs whose shapes share a level-L group but no group
    below it: their map passes through the solves of levels 1..L only (composition (10)).
    Each category gets ``n_pairs`` pairs drawn uniformly among its pairs (fewer if it has
    fewer); a run of one level has only ``"level 1"``.

    Parameters
    ----------
    run : StoredNetwork
    n_pairs : int
    rng : numpy.random.Generator

    Returns
    -------
    dict
        ``{"level 1": [(source, target), ...], "level 2": [...], ...}``, only the
        categories that have pairs, lowest level first.
    """
    paths = group_paths(run)
    kept = set(run.network.shape_ids)
    ids = [s for s in run.ids if s in kept and s in paths]
    depth = len(paths[ids[0]]) if ids else 0
    # members of every group, level by level (group numbers are per level)
    members = [{} for _ in range(depth)]
    for s in ids:
        for L, g in enumerate(paths[s]):
            members[L].setdefault(g, []).append(s)

    def group(s: str, L: int) -> list[str]:  # L = 0: the shape itself
        return [s] if L == 0 else members[L - 1][paths[s][L - 1]]

    by_level: dict[int, list[tuple[str, str]]] = {}
    for L in range(1, depth + 1):
        pairs = _draw_joined(ids, lambda s, L=L: group(s, L), lambda s, L=L: group(s, L - 1),
                             n_pairs, rng, replace=False)
        if pairs:
            by_level[L] = pairs
    return {f"level {L}": p for L, p in sorted(by_level.items())}


def score_generated(
    store: str | Path,
    truth_dir: str | Path,
    *,
    n_pairs: int = 100,
    n_vertices: int = 200,
    seed: int = 0,
    baseline: bool = True,
    conversions: tuple[str, ...] = (),
    pairs: dict[str, list] | None = None,
) -> dict[str, Any]:
    """Accuracy of a run's maps against ``truth_dir/<id>.npz`` (``fmapflow generate``).

    Parameters
    ----------
    store : path
        A finished run.
    truth_dir : path
        The ``truth`` folder of the generated collection.
    n_pairs : int
        Random ordered pairs per category ("same group", "across groups").
    n_vertices : int
        Random source vertices per pair (those without a true image are skipped).
    baseline : bool
        Also score the pairwise map (1) of each pair's automatic correspondences.
    conversions : tuple of str
        Also score the network's maps by these point-map conversions, as
        ``"network (<name>)"`` (:meth:`~fmapflow.workflow.stored.StoredNetwork.transfer`).
    pairs : dict, optional
        The pairs to score, ``{category: [(source, target), ...]}`` (e.g.
        :func:`hierarchy_pairs`), instead of :func:`sample_pairs`' ``n_pairs`` per
        category; the random vertices still come from ``seed``.

    Returns
    -------
    dict
        Per category and method: ``within_0.05``, ``within_0.10``, ``median``, ``pairs``,
        ``points`` and ``curve`` (fraction within each of :data:`CURVE_THRESHOLDS`).
    """
    run = open_store(store)
    cfg = run.config
    rng = np.random.default_rng(seed)
    cats = sample_pairs(run, n_pairs, rng) if pairs is None else pairs
    truth_dir = Path(truth_dir)
    cache: dict[str, Any] = {}

    def shape_info(sid: str):
        if sid not in cache:
            cache[sid] = {
                "basis": run.basis(sid).truncated(int(cfg["basis_size"])),
                "vids": run.vertex_ids(sid), "mesh": run.mesh(sid),
                "truth": load_truth(truth_dir / f"{sid}.npz"), "samples": run.samples(sid),
            }
        return cache[sid]

    out: dict[str, Any] = {}
    for cat, pairs in cats.items():
        errs: dict[str, list[np.ndarray]] = {"network": []}
        guided = run.point_conversion() != "embedding"  # "network (embedding)" differs
        extra = [c for c in conversions if not (baseline and guided and c == "embedding")]
        for c in extra:
            errs[f"network ({c})"] = []
        if baseline:
            if guided:
                errs["network (embedding)"] = []
            errs["pairwise (1)"] = []
            errs["match"] = []
        for si, ti in pairs:
            S, T = shape_info(si), shape_info(ti)
            true = true_correspondence(S["truth"], T["truth"])
            rows = rng.choice(len(S["vids"]), min(n_vertices, len(S["vids"])), replace=False)
            tv = true[S["vids"][rows]]
            keep = tv >= 0
            rows, tv = rows[keep], tv[keep]
            if rows.size == 0:
                continue
            tgt = T["mesh"]
            maps = {"network": run.transfer_rows(si, ti, rows)}
            for c in extra:
                maps[f"network ({c})"] = run.transfer_rows(si, ti, rows, conversion=c)
            if baseline and guided:
                maps["network (embedding)"] = run.transfer_rows(si, ti, rows,
                                                                conversion="embedding")
            if baseline:
                md = [prepare_matching(x["mesh"], x["samples"], matcher=cfg["matcher"],
                                       seed=cfg["seed"]) for x in (S, T)]
                img = match_samples(md, np.array([[0, 1]]))[0]
                C, D = point_correspondences(S["basis"], T["basis"], S["samples"],
                                             np.asarray(img), missing="drop")
                maps["pairwise (1)"] = least_squares_map(C, D)
                # the matcher's own dense map (fmapflow match): what the network starts from
                maps["match"] = dense_maps(md, np.array([[0, 1]]), vertices=[rows])[0]
            for name, X in maps.items():
                if name == "match" or name.startswith("network"):
                    pred = X
                    if (pred < 0).any():  # no map: count as maximally wrong
                        pred = np.where(pred < 0, 0, pred)
                else:
                    pred = fmap_to_pointmap(X, S["basis"].evecs[rows], T["basis"].evecs,
                                            method="nn")
                pv = T["vids"][pred]
                e = np.linalg.norm(tgt.vertices[tgt.map_vertex_ids(pv)]
                                   - tgt.vertices[tgt.map_vertex_ids(tv)], axis=1)
                errs[name].append(e / np.sqrt(tgt.area))
        out[cat] = {}
        for name, e in errs.items():
            if not e:
                continue
            e = np.concatenate(e)
            out[cat][name] = {
                "curve": [float(x) for x in kim_curve(e, CURVE_THRESHOLDS)],
                "within_0.05": float(np.mean(e <= 0.05)),
                "within_0.10": float(np.mean(e <= 0.10)),
                "median": float(np.median(e)),
                "pairs": len(pairs),
                "points": int(e.size),
            }
    return out
