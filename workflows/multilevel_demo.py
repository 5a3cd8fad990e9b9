"""Example workflow: the main job (generated chairs -> multi-level network -> scores).

Resumable: rerun the same command after a crash or Ctrl-C and only missing work is done.

    .venv/bin/python workflows/multilevel_demo.py --out out/demo --count 120 --workers 2
"""

from __future__ import annotations

import argparse
import json

from fmapflow.demos import run_main_demo
from fmapflow.log import configure, get_logger


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    ap.add_argument("--count", type=int, default=120, help="generated chairs (default 120)")
    ap.add_argument("--workers", type=int, default=None, help="LocalCluster workers")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    configure(0)
    summary = run_main_demo(args.out, count=args.count, workers=args.workers, seed=args.seed)
    get_logger("workflows.demo").info("accuracy: %s", json.dumps(summary["accuracy"]))


if __name__ == "__main__":
    main()
