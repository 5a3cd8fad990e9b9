"""The main job on an embedded default: a generated chair collection, a ``LocalCluster``,
a local Zarr store, the multi-level network, scored against the generator's truth.

``fmapflow demo`` (and ``make demo``) runs it.  Rerunning resumes: the collection and the
finished parts of the store are kept.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ..config import Config
from ..evaluation.plots import plot_kim_curves
from ..log import get_logger
from ..synth.collection import write_collection
from ..workflow.run import run_collection
from .score import CURVE_THRESHOLDS, score_generated

__all__ = ["run_main_demo"]

log = get_logger("fmapflow.demos.main")


def run_main_demo(
    out: str | Path,
    *,
    count: int = 120,
    workers: int | None = None,
    seed: int = 0,
    group_size: int = Config.group_size,
    eval_pairs: int = 60,
) -> dict[str, Any]:
    """Generate ``count`` chairs, compute their consistent map network, score it.

    Parameters
    ----------
    out : path
        Output folder: ``collection/`` (meshes, labels, truth), ``run.zarr`` (the store),
        ``summary.json``, ``accuracy.png``.
    count : int
        Shapes (default 120: two levels of four groups of ~30).
    workers : int, optional
        LocalCluster workers (default: one per core).
    eval_pairs : int
        Random pairs scored per category (same group / across groups).

    Returns
    -------
    dict
        The summary written to ``out/summary.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    coll = write_collection(out / "collection", family="chairs", count=count, seed=seed)
    log.info("collection: %s", coll)
    t1 = time.perf_counter()
    cfg = Config(group_size=group_size, seed=seed)
    run = run_collection(out / "collection" / "shapes", out / "run.zarr", config=cfg,
                         workers=workers)
    t2 = time.perf_counter()
    acc = score_generated(out / "run.zarr", out / "collection" / "truth", n_pairs=eval_pairs,
                          seed=seed)
    t3 = time.perf_counter()
    curves = {
        f"{method}, {cat}": (CURVE_THRESHOLDS, v["curve"])
        for cat, methods in acc.items() for method, v in methods.items()
    }
    plot_kim_curves(
        curves, out / "accuracy.png", xlabel="Euclidean error / sqrt(area)",
        title=f"{run['n_shapes']} generated chairs, {run['levels']}-level network",
    )
    table = {cat: {m: {k: v[k] for k in ("within_0.05", "within_0.10", "median")}
                   for m, v in methods.items()} for cat, methods in acc.items()}
    summary = {
        "shapes": run["n_shapes"],
        "levels": run["levels"],
        "latent_dim": run["latent_dim"],
        "set_aside": run["set_aside"],
        "stages": run["stages"],
        "accuracy": table,
        "accuracy_note": "network: X_ij = Y_j^+ Y_i from the store, converted to points as "
        "`fmapflow transfer` does (in rigid runs with the matcher's alignment bent onto "
        "the target, then part onto part between polygon soups); network (embedding): "
        "the same maps by the nearest spectral coordinates alone; pairwise (1): "
        "the least-squares map of the pair's own automatic correspondences (the initial "
        "map); match: the matcher's own dense map (`fmapflow match`)",
        "seconds": {"generate": t1 - t0, "run": t2 - t1, "score": t3 - t2},
        "outputs": {"store": str(out / "run.zarr"), "plot": str(out / "accuracy.png"),
                    "collection": str(out / "collection")},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for cat, methods in table.items():
        log.info("%s: %s", cat, ", ".join(
            f"{m} {100 * v['within_0.10']:.1f}% within 0.10" for m, v in methods.items()))
    log.info("wrote %s and %s", out / "summary.json", out / "accuracy.png")
    return summary
