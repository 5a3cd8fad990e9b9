"""Example workflow: the three-level run on 8401 generated chairs (paper: 32 h 42 min on
12 cores).

Generates the collection once (resumable), then runs the hierarchy (groups of 30, three
levels) on an embedded LocalCluster or an existing cluster.  Rerun the same command to
resume after a crash; ``fmapflow status --store WORK/run.zarr`` shows the progress.

    .venv/bin/python workflows/chairs_8401.py --work /data/fmapflow --workers 2
    .venv/bin/python workflows/chairs_8401.py --work /shared/fmapflow --scheduler-file s.json

``--refine-size 60`` turns the consistent refinement on: off by default on these polygon
soups, where it lowers the maps and takes 42 % of a level-1 group task
(benchmarks/README.md, "Multi-level workflow").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fmapflow.config import Config
from fmapflow.log import configure, get_logger
from fmapflow.synth.collection import write_collection
from fmapflow.workflow import run_collection

log = get_logger("workflows.chairs_8401")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="out/chairs-8401", help="collection and store folder")
    ap.add_argument("--count", type=int, default=8401)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--scheduler-file", default=None)
    ap.add_argument("--refine-size", type=int, default=None,
                    help="consistent refinement up to this many eigenfunctions per shape "
                    "(default: the run's own rule, which leaves it off on soups)")
    args = ap.parse_args()
    configure(0)
    work = Path(args.work)
    coll = write_collection(work / "collection", family="chairs", count=args.count, seed=0)
    log.info("collection: %s", coll)
    summary = run_collection(
        work / "collection" / "shapes", work / "run.zarr",
        config=Config(group_size=30, levels=3, pair_knn=10, refine_size=args.refine_size),
        workers=args.workers,
        scheduler=args.scheduler, scheduler_file=args.scheduler_file,
    )
    log.info("summary: %s", json.dumps(
        {k: summary[k] for k in ("n_shapes", "levels", "latent_dim", "seconds")}))


if __name__ == "__main__":
    main()
