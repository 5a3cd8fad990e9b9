"""Example workflow: one consistent network per SHREC'07 class, each in its own store.

Reads ``../shared/data/shrec07/<class>/<id>/mesh.off`` in place (shape ids are the folder
names), runs the single-level pipeline with the automatic matcher (the probe picks it per
class: spectral for human and armadillo, rigid for fourleg and airplane; single-level runs
of either are refined), and logs a status line per class.  Resumable per class: finished
classes are skipped.

    .venv/bin/python workflows/shrec07_classes.py --out out/shrec07 --workers 2
    .venv/bin/python workflows/shrec07_classes.py --classes human fourleg --scheduler-file s.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fmapflow.config import Config
from fmapflow.evaluation.datasets import data_root
from fmapflow.log import configure, get_logger
from fmapflow.workflow import connect, run_collection, run_status

log = get_logger("workflows.shrec07")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="shrec07 folder (default ../shared/data/shrec07)")
    ap.add_argument("--classes", nargs="*", default=None, help="default: every class found")
    ap.add_argument("--out", default="out/shrec07", help="folder of the stores")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler-file", default=None)
    args = ap.parse_args()
    configure(0)
    root = Path(args.data) if args.data else data_root() / "shrec07"
    classes = args.classes or sorted(p.name for p in root.iterdir() if p.is_dir())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with connect(workers=args.workers, scheduler_file=args.scheduler_file) as client:
        for name in classes:
            store = out / f"{name}.zarr"
            run_collection(root / name, store, config=Config(levels=1), client=client)
            st = run_status(store)
            log.info("%s: %d shapes, finished=%s, set aside: %s", name, st["shapes"],
                     st["finished"], [f["id"] for f in st["set_aside"]])


if __name__ == "__main__":
    main()
