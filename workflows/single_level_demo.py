"""Example workflow: the single-level pipeline on a generated collection, from Python.

Rerunning is cheap: the collection is only generated once (existing shapes are skipped).

    .venv/bin/python workflows/single_level_demo.py --out out/demo --count 20
"""

from __future__ import annotations

import argparse
import json
import logging

from fmapflow.pipeline import run_demo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/demo", help="output folder")
    ap.add_argument("--count", type=int, default=20, help="number of generated chairs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--outliers", type=float, default=0.2, help="outlier fraction")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    summary = run_demo(args.out, count=args.count, seed=args.seed,
                       outlier_fraction=args.outliers)
    logging.getLogger("workflow").info("accuracy: %s", json.dumps(summary["accuracy"]))


if __name__ == "__main__":
    main()
