"""Benchmark: level-1 grouping purity, D2 alone against D2 + rigid match scores.

Collections with known classes, all shapes in one folder as a user would give them:

* ``generated``: ``--count`` shapes of ``fmapflow generate --family mixed`` (chairs, stools,
  tables in 8 styles; seed ``--seed``); purity by family and by style;
* ``shrec07``: the SHREC'07 dev classes of ``../shared/data`` (human, fourleg, armadillo,
  airplane: 80 meshes) mixed; purity by class (skipped without the data).

For each collection and group size the shapes are grouped as a run does it
(:func:`fmapflow.network.hierarchy.plan_hierarchy`'s level 1, ``Config`` defaults): by
:func:`~fmapflow.network.grouping.region_growing` on the D2 descriptors (``grouping="d2"``,
the paper), and with the rigid scores of the grouping graph's pairs
(``grouping="rigid"``, :func:`fmapflow.workflow.scores.score_edges_task`, average linkage).
Purity: the fraction of shapes whose group's majority class is theirs.  Time: D2 per
shape (the scan's), scores per pair and per shape (one core, meshes loaded by the task).

Usage::

    taskset -c 1 .venv/bin/python benchmarks/bench_grouping.py

Writes ``benchmarks/results/grouping.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.config import Config  # noqa: E402
from fmapflow.evaluation.datasets import data_root, shrec07_class  # noqa: E402
from fmapflow.geometry import load_shape  # noqa: E402
from fmapflow.geometry.descriptors import d2_descriptor  # noqa: E402
from fmapflow.network.grouping import grouping_graph, region_growing  # noqa: E402
from fmapflow.synth.collection import write_collection  # noqa: E402
from fmapflow.workflow.scores import score_edges_task  # noqa: E402

SHREC_CLASSES = ("human", "fourleg", "armadillo", "airplane")


def purity(groups, labels) -> float:
    labels = np.asarray(labels)
    return sum(Counter(labels[g].tolist()).most_common(1)[0][1] for g in groups) / len(labels)


def measure(name, ids, paths, labelings: dict, group_sizes, cfg: Config) -> dict:
    t0 = time.perf_counter()
    d2 = np.stack([d2_descriptor(load_shape(p), n_pairs=cfg.d2_pairs, seed=cfg.seed)
                   for p in paths])
    t_d2 = time.perf_counter() - t0
    out = {"n_shapes": len(ids), "d2_ms_per_shape": 1e3 * t_d2 / len(ids), "group_sizes": {}}
    for g in group_sizes:
        edges = grouping_graph(d2, group_size=g, k=cfg.grouping_knn)
        t0 = time.perf_counter()
        res = score_edges_task(list(zip(ids, paths, strict=True)), edges, {"seed": cfg.seed})
        t_sc = time.perf_counter() - t0
        plain = region_growing(d2, group_size=g, k=cfg.grouping_knn, seed=cfg.seed)
        scored = region_growing(d2, group_size=g, k=cfg.grouping_knn, seed=cfg.seed,
                                edge_costs=res["costs"])
        row = {"pairs": len(edges), "groups": len(scored),
               "scores_ms_per_pair": 1e3 * t_sc / max(1, len(edges)),
               "scores_ms_per_shape": 1e3 * t_sc / len(ids), "purity": {}}
        for lab_name, lab in labelings.items():
            row["purity"][lab_name] = {"d2": purity(plain, lab), "rigid": purity(scored, lab)}
            print(f"{name:10s} g={g:3d} {lab_name:7s} purity  d2 {purity(plain, lab):.3f}  "
                  f"d2 + rigid scores {purity(scored, lab):.3f}   ({len(scored)} groups, "
                  f"{len(edges)} pairs, {row['scores_ms_per_pair']:.1f} ms/pair)", flush=True)
        out["group_sizes"][str(g)] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=120, help="generated mixed shapes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", default=None, help="../shared/data by default")
    ap.add_argument("--work", default=None, help="where the generated shapes go (temp)")
    ap.add_argument("--out", default="benchmarks/results/grouping.json")
    args = ap.parse_args(argv)
    cfg = Config()
    result = {"benchmark": "grouping", "machine": platform.processor() or platform.machine(),
              "config": {"d2_pairs": cfg.d2_pairs, "grouping_knn": cfg.grouping_knn},
              "collections": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.work or tmp) / f"mixed_{args.seed}_{args.count}"
        if not (root / "manifest.json").is_file():
            write_collection(root, family="mixed", count=args.count, seed=args.seed)
        man = json.loads((root / "manifest.json").read_text())["shapes"]
        ids = sorted(man)
        result["collections"]["generated"] = measure(
            "generated", ids, [str(root / man[i]["shape"]) for i in ids],
            {"family": [man[i]["family"] for i in ids], "style": [man[i]["style"] for i in ids]},
            (15, 30), cfg)
    root = data_root(args.data)
    if root is not None and (root / "shrec07").is_dir():
        ids, paths, labs = [], [], []
        for c in SHREC_CLASSES:
            for s in shrec07_class(c, root).shapes:
                ids.append(f"{c}_{s.id}")
                paths.append(str(s.mesh_path))
                labs.append(c)
        result["collections"]["shrec07"] = measure("shrec07", ids, paths, {"class": labs},
                                                   (10, 20), cfg)
    else:
        print("SHREC'07 data not found: skipped")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
