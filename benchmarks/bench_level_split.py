"""Benchmark: a multi-level run's maps by where the hierarchy joins the two shapes.

``score_generated`` splits pairs into "same group" (one level-1 group) and "across groups"
(everything else).  In a run of three or more levels "across groups" mixes pairs whose
maps pass through one upper-level solve (the two level-1 groups share a level-2 group)
with pairs that pass through the top.  This script scores random pairs of each level
separately (:func:`fmapflow.demos.score.hierarchy_pairs`: category "level L" = the shapes
share a level-L group and none below), against the generator's ground truth, beside
``fmapflow match`` and the pairwise map (1) on the same pairs and vertices.

Usage::

    taskset -c 1 .venv/bin/python benchmarks/bench_level_split.py \\
        --store RUN.zarr --collection COLLECTION_DIR --pairs 40

Writes ``benchmarks/results/level_split.json`` (``--out``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow import open_store  # noqa: E402
from fmapflow.demos.score import hierarchy_pairs, score_generated  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True, help="a finished run of the collection")
    ap.add_argument("--collection", required=True,
                    help="the generated collection (fmapflow generate), with its truth/")
    ap.add_argument("--pairs", type=int, default=40, help="random pairs per level")
    ap.add_argument("--vertices", type=int, default=200, help="random vertices per pair")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" /
                                         "level_split.json"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    run = open_store(args.store)
    pairs = hierarchy_pairs(run, args.pairs, np.random.default_rng(args.seed))
    acc = score_generated(args.store, Path(args.collection) / "truth", pairs=pairs,
                          n_vertices=args.vertices, seed=args.seed)
    conv = run.point_conversion()
    print(f"{args.store} (conversion {conv}): within 0.10 / 0.05")
    for cat, res in acc.items():
        line = "  ".join(f"{name} {r['within_0.10']:.3f}/{r['within_0.05']:.3f}"
                         for name, r in res.items())
        gain = res["network"]["within_0.10"] - res["match"]["within_0.10"]
        print(f"  {cat} ({len(pairs[cat])} pairs)  {line}  (network - match {gain:+.3f})")
    out = {"benchmark": "level_split", "store": str(args.store),
           "collection": str(args.collection), "pairs_per_level": args.pairs,
           "vertices": args.vertices, "seed": args.seed, "conversion": conv,
           "levels": len(run.meta["hierarchy"]["levels"]),
           "pairs": {k: [list(p) for p in v] for k, v in pairs.items()},
           "accuracy": acc, "seconds": time.perf_counter() - t0}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
