"""Example workflow: co-segment the COSEG chairs (network with the upright matcher, then 5.1).

Reads ``../shared/data/coseg_chairs/shapes/*.off`` in place, builds the map network with
``matcher="upright"`` (support surfaces aligned, heights warped: the collection holds
stools and bar chairs) into ``OUT/network.zarr``, co-segments it into ``OUT/coseg/`` (one
``.seg`` per shape, ``coseg.json``, ``coseg.png``) and logs the accuracy against the ground
truth ``gt/*.seg``: as distributed, and with every shape's labels ranked by height (five
of the files number back and legs the other way round).  Resumable: a finished network is
reused, an interrupted one resumed.

    .venv/bin/python workflows/coseg_chairs.py --out out/coseg_chairs --workers 2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from fmapflow.apps.coseg_io import write_cosegmentation
from fmapflow.config import Config
from fmapflow.evaluation.datasets import coseg_chairs, data_root
from fmapflow.evaluation.metrics import coseg_accuracy
from fmapflow.log import configure, get_logger
from fmapflow.workflow import connect, run_collection

log = get_logger("workflows.coseg_chairs")


def _by_height(labels: np.ndarray, centroids_y: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """Labels renumbered by the rank of their area-weighted mean height (0 = lowest)."""
    out = np.full_like(labels, -1)
    present = [k for k in np.unique(labels) if k >= 0]
    h = [np.average(centroids_y[labels == k], weights=areas[labels == k]) for k in present]
    for rank, k in enumerate(np.asarray(present)[np.argsort(h)]):
        out[labels == k] = rank
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="data folder (default ../shared/data)")
    ap.add_argument("--out", default="out/coseg_chairs", help="folder of the store and results")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler-file", default=None)
    args = ap.parse_args()
    configure(0)
    coll = coseg_chairs(args.data or data_root())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = out / "network.zarr"
    with connect(workers=args.workers, scheduler_file=args.scheduler_file) as client:
        run_collection(coll.root / "shapes", store, config=Config(matcher="upright"),
                       client=client)
    doc = write_cosegmentation(store, out=out / "coseg")
    pred, truth, truth_h, areas = [], [], [], []
    for sid, path, gt in zip(coll.ids, coll.mesh_paths, coll.labels, strict=True):
        mesh = trimesh.load(path, process=False)
        lab = np.loadtxt(out / "coseg" / f"{sid}.seg", dtype=np.int64).reshape(-1)
        keep = lab >= 0  # faces removed by cleaning have no label
        cy = mesh.triangles_center[:, 1]
        pred.append(lab[keep])
        truth.append(gt[keep])
        truth_h.append(_by_height(gt, cy, mesh.area_faces)[keep])
        areas.append(mesh.area_faces[keep])
    log.info("%d parts found over %d shapes; accuracy %.3f as distributed, %.3f with the "
             "ground-truth labels ranked by height", doc["n_parts"], len(coll.ids),
             coseg_accuracy(pred, truth, areas), coseg_accuracy(pred, truth_h, areas))


if __name__ == "__main__":
    main()
