"""Benchmark: does ROI retrieval by shape differences (paper 5.2, Figure 10) rank shapes by
how much the region's area changes?  Against ground-truth part labels.

For a finished store of a labelled collection (generated chairs: ``DIR/labels/<id>.seg``
and ``labels.json``; COSEG chairs: ``--coseg``), every query shape q and every part P
present on it: the region of interest is q's faces labelled P, and ``fmapflow explore
retrieve`` (:func:`fmapflow.apps.explore.retrieve`, area measure) ranks the other shapes by
``||D_qj g - g||``.  With the area measure, ``D_qj`` is the map's area distortion, so on
the part's indicator the score grows with how much the part's share of the surface
changes between q and j.  The ground truth of that is read from the labels:

    d_j = | a_j(P) / a_q(P) - 1 |,   a_s(P) = area of part P on s / area of s

(1 when j has no part P).  The figure is Spearman's rank correlation between the scores
and d_j over the other shapes, averaged over queries and parts.  Baselines from the same
run: ranking by the D2 distance to q (global shape similarity, the same for every part),
and random scores (0 on average).

Example (a store made by ``fmapflow run`` on a ``fmapflow generate`` folder)::

    .venv/bin/python benchmarks/bench_explore_quality.py --store S.zarr --labels DIR/labels
    .venv/bin/python benchmarks/bench_explore_quality.py --store C.zarr --coseg

Writes ``results/explore_quality.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from fmapflow import open_store
from fmapflow.apps.explore import retrieve
from fmapflow.evaluation.datasets import coseg_chairs, data_root

REPO = Path(__file__).resolve().parents[1]


def face_areas(mesh) -> np.ndarray:
    V, F = np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces)
    return np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]),
                          axis=1) / 2


def part_shares(labels: np.ndarray, areas: np.ndarray) -> dict[int, float]:
    total = float(areas.sum())
    return {int(p): float(areas[labels == p].sum()) / total for p in np.unique(labels)
            if p >= 0}


def read_labels(st, args) -> tuple[dict[str, np.ndarray], dict[int, str]]:
    """Per-face labels of every shape of the store (file face order), and label names."""
    if args.coseg:
        col = coseg_chairs(data_root(args.data))
        labels = {s: np.asarray(lab) for s, lab in zip(col.ids, col.labels, strict=True)}
        return {s: labels[s] for s in st.ids}, {}
    folder = Path(args.labels)
    names = {}
    table = folder.parent / "labels.json"
    if table.is_file():
        names = {int(k): v for k, v in json.loads(table.read_text())["labels"].items()}
    return {s: np.loadtxt(folder / f"{s}.seg", dtype=np.int64).ravel() for s in st.ids}, names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True, type=Path, help="a finished run")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--labels", help="folder of <id>.seg per-face labels (generated)")
    src.add_argument("--coseg", action="store_true", help="the COSEG chairs' ground truth")
    ap.add_argument("--data", default=None, help="shared data folder (COSEG)")
    ap.add_argument("--queries", type=int, default=12, help="query shapes (spread evenly)")
    ap.add_argument("--min-share", type=float, default=0.03,
                    help="parts under this share of the query's area are skipped")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tag", default=None, help="key of this store in the JSON")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" /
                    "explore_quality.json")
    args = ap.parse_args(argv)

    # a part with the same share everywhere has no ranking to compare: NaN, left out
    warnings.filterwarnings("ignore", message="An input array is constant")
    warnings.filterwarnings("ignore", message="Mean of empty slice")
    t0 = time.perf_counter()
    st = open_store(args.store)
    ids = list(st.network.shape_ids)
    labels, names = read_labels(st, args)
    shares = {}
    for s in ids:
        lab = labels[s]
        areas = face_areas(st.mesh_file(s))
        if len(lab) != len(areas):
            print(f"{s}: {len(lab)} labels for {len(areas)} faces", file=sys.stderr)
            return 2
        shares[s] = part_shares(lab, areas)
    d2 = np.asarray(st.descriptors)
    index = {s: k for k, s in enumerate(st.ids)}
    rng = np.random.default_rng(args.seed)
    queries = [ids[int(k)] for k in np.linspace(0, len(ids) - 1, min(args.queries, len(ids)))
               .round()]
    rows = []
    for q in queries:
        others = [s for s in ids if s != q]
        for p, share in sorted(shares[q].items()):
            if share < args.min_share:
                continue
            faces = np.flatnonzero(labels[q] == p)
            res = retrieve(st, q, {"faces": faces.tolist()}, top=None)
            score = {r["id"]: r["score"] for r in res["results"]}
            truth = np.array([abs(shares[s].get(p, 0.0) / share - 1.0) for s in others])
            ours = np.array([score[s] for s in others])
            dist = np.array([np.linalg.norm(d2[index[s]] - d2[index[q]]) for s in others])
            rows.append({
                "query": q, "part": names.get(p, str(p)), "share": round(share, 4),
                "network": float(spearmanr(ours, truth)[0]),
                "d2": float(spearmanr(dist, truth)[0]),
                "random": float(spearmanr(rng.random(len(others)), truth)[0]),
            })
    methods = ("network", "d2", "random")
    summary = {m: float(np.nanmean([r[m] for r in rows])) for m in methods}
    by_part = {}
    for r in rows:
        by_part.setdefault(r["part"], []).append(r)
    parts = {k: {m: round(float(np.nanmean([r[m] for r in v])), 3) for m in methods}
             | {"regions": len(v)} for k, v in sorted(by_part.items())}
    entry = {"store": str(args.store), "shapes": len(ids), "config": {
        k: st.config.get(k) for k in ("matcher", "basis_size", "refine_size", "levels")},
        "regions": len(rows), "spearman": summary, "by_part": parts, "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1)}
    print(f"{args.store}: {len(rows)} regions on {len(queries)} queries; Spearman with the "
          f"true change of the part's area share: network {summary['network']:.3f}, "
          f"D2 {summary['d2']:.3f}, random {summary['random']:.3f}")
    for k, v in parts.items():
        print(f"  {k:10s} network {v['network']:.3f}  D2 {v['d2']:.3f}  ({v['regions']} regions)")
    out = json.loads(args.out.read_text()) if args.out.is_file() else {
        "benchmark": "explore_quality", "runs": {}}
    out["command"] = "benchmarks/bench_explore_quality.py " + " ".join(
        argv if argv is not None else sys.argv[1:])
    out["runs"][args.tag or args.store.name] = entry
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
