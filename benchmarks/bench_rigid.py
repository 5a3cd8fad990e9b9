"""Benchmark rigid (similarity) initial correspondences on generated shapes.

For every scenario, N shapes are generated in memory (:func:`fmapflow.synth.chairs.generate_shape`)
and all ordered pairs are aligned with :func:`fmapflow.maps.rigid.align_pairs`; the 60
samples of each source are mapped with :func:`fmapflow.maps.rigid.pair_correspondences` and
scored against the ground truth :func:`fmapflow.synth.chairs.true_correspondence` (samples
whose part is absent on the target are left out of the accuracy figures):

* ``part_accuracy``: fraction of samples mapped onto a vertex of the right part;
* ``within_0.05`` / ``within_0.10``: fraction whose image is within 0.05 / 0.10 of the true
  image (Euclidean distance / sqrt(target area); geodesics are meaningless on soups);
* ``gross_failures``: fraction of pairs with part accuracy below 0.5 (a wrong alignment);
* ``lr_flips``: among samples on the right part with |x| > 5 cm, fraction landing on the
  other side (canonical x sign) than the true image;
* ``second_candidate``: best-of-2 part accuracy when the second alignment is also kept;
* ``max_distance``: the "no counterpart" option, for no threshold (None) and a few
  thresholds: fraction of the samples without counterpart marked -1 (``recall_absent``),
  of those with one wrongly marked (``false_absent``), the part accuracy of the kept ones
  that have a counterpart, and ``precision_kept``: of all correspondences handed on (not
  -1), the fraction onto the right part (a sample without counterpart is always wrong).

Scenarios: ``canonical`` (the generator's pose: scale 0.8-1.25, yaw <= 3 degrees),
``rotated`` (each shape additionally turned by a uniformly random rotation) and ``mixed``
(chairs, stools and tables together, canonical).  Times are CPU times of this process (a
shared machine inflates wall times; both are recorded).  Run pinned to one core::

    taskset -c 1 .venv/bin/python benchmarks/bench_rigid.py
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import ast  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from fmapflow.geometry import shape_from_arrays  # noqa: E402
from fmapflow.maps.rigid import align_pairs, pair_correspondences, rigid_shape  # noqa: E402
from fmapflow.synth.chairs import generate_shape, true_correspondence  # noqa: E402

log = logging.getLogger("bench_rigid")

SCENARIOS = {
    "canonical": ("chairs", False),
    "rotated": ("chairs", True),
    "mixed": ("mixed", False),
}


class Clock:
    """CPU and wall time of a block."""

    def __enter__(self):
        self.cpu0, self.wall0 = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.cpu = time.process_time() - self.cpu0
        self.wall = time.perf_counter() - self.wall0


def pair_scores(gsrc, gdst, sample_ids, ids, truth, dst_area):
    """Per-pair figures (samples with a true image only)."""
    ok = truth >= 0
    if not ok.any():
        return None
    src_part = gsrc.vertex_part[sample_ids[ok]]
    pred = ids[ok]
    hit = pred >= 0
    right = np.zeros(ok.sum(), dtype=bool)
    right[hit] = gdst.vertex_part[pred[hit]] == src_part[hit]
    d = np.full(ok.sum(), np.inf)
    d[hit] = np.linalg.norm(gdst.vertices[pred[hit]] - gdst.vertices[truth[ok][hit]], axis=1)
    d /= np.sqrt(dst_area)
    canon = gdst.canonical_vertices()
    x_true = canon[truth[ok], 0]
    lateral = right & (np.abs(x_true) > 0.05)
    flips = np.sign(canon[pred[lateral], 0]) != np.sign(x_true[lateral])
    return {
        "part": float(right.mean()),
        "d05": float(np.mean(d < 0.05)),
        "d10": float(np.mean(d < 0.10)),
        "lateral": int(lateral.sum()),
        "flips": int(flips.sum()),
    }


def run_scenario(name, *, n_shapes, seed, thresholds, options):
    family, rotate = SCENARIOS[name]
    gens = [generate_shape(family, i, seed=seed) for i in range(n_shapes)]
    rng = np.random.default_rng(seed + 101)
    rots = [
        Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        if rotate else np.eye(3)
        for _ in gens
    ]
    shapes = [
        shape_from_arrays(g.vertices @ R.T, g.faces, shape_id=g.id)
        for g, R in zip(gens, rots, strict=True)
    ]
    with Clock() as pre:
        rigid = [rigid_shape(s) for s in shapes]
    pairs = np.array([(i, j) for i in range(n_shapes) for j in range(n_shapes) if i != j])
    with Clock() as t_align:
        al = align_pairs(rigid, pairs, k=2, **options)
    with Clock() as t_corr:
        corr = pair_correspondences(rigid, pairs, al)
    corr2 = pair_correspondences(rigid, pairs, al, candidate=1)
    thr_corr = {
        t: pair_correspondences(rigid, pairs, al, max_distance=t) for t in thresholds
    }
    rows, best2 = [], []
    # per threshold: absent, absent marked, present, present marked, kept right part
    absent = {t: [0, 0, 0, 0, 0] for t in [None, *thresholds]}
    thr_corr[None] = corr
    for p, (i, j) in enumerate(pairs):
        sid = rigid[i].sample_ids
        truth = true_correspondence(gens[i], gens[j], vertices=sid)
        sc = pair_scores(gens[i], gens[j], sid, corr[p], truth, rigid[j].area)
        if sc is None:
            continue
        rows.append(sc)
        if al.valid[p, 1]:
            sc2 = pair_scores(gens[i], gens[j], sid, corr2[p], truth, rigid[j].area)
            best2.append(max(sc["part"], sc2["part"]))
        else:
            best2.append(sc["part"])
        for t in absent:
            ids = thr_corr[t][p]
            a = absent[t]
            a[0] += int((truth < 0).sum())
            a[1] += int(((truth < 0) & (ids < 0)).sum())
            a[2] += int((truth >= 0).sum())
            a[3] += int(((truth >= 0) & (ids < 0)).sum())
            kept = (truth >= 0) & (ids >= 0)
            a[4] += int(np.sum(
                gens[j].vertex_part[ids[kept]] == gens[i].vertex_part[sid[kept]]
            ))
    part = np.array([r["part"] for r in rows])
    n_pairs = len(pairs)
    labels = np.array(al.init_labels)[al.init[:, 0]]
    return {
        "scenario": name,
        "family": family,
        "rotated": rotate,
        "n_shapes": n_shapes,
        "n_pairs": n_pairs,
        "seed": seed,
        "styles": {s: int(c) for s, c in zip(*np.unique([g.style for g in gens],
                                                         return_counts=True), strict=True)},
        "part_accuracy": float(part.mean()),
        "part_accuracy_median": float(np.median(part)),
        "within_0.05": float(np.mean([r["d05"] for r in rows])),
        "within_0.10": float(np.mean([r["d10"] for r in rows])),
        "gross_failures": float(np.mean(part < 0.5)),
        "lr_flips": float(sum(r["flips"] for r in rows) / max(sum(r["lateral"] for r in rows), 1)),
        "second_candidate_best_of_2_part_accuracy": float(np.mean(best2)),
        "second_candidate_available": float(al.valid[:, 1].mean()),
        "identity_chosen": float(np.mean(labels == "identity")),
        "residual_quantiles_5_50_95": np.quantile(al.residual[:, 0], [0.05, 0.5, 0.95]).tolist(),
        "scale_ratio_median": float(np.median(al.scale[:, 0])),
        "precompute_ms_per_shape_cpu": 1e3 * pre.cpu / n_shapes,
        "precompute_ms_per_shape_wall": 1e3 * pre.wall / n_shapes,
        "align_ms_per_pair_cpu": 1e3 * t_align.cpu / n_pairs,
        "align_ms_per_pair_wall": 1e3 * t_align.wall / n_pairs,
        "correspondence_ms_per_pair_cpu": 1e3 * t_corr.cpu / n_pairs,
        "ms_per_pair_cpu": 1e3 * (t_align.cpu + t_corr.cpu) / n_pairs,
        "ms_per_pair_wall": 1e3 * (t_align.wall + t_corr.wall) / n_pairs,
        "max_distance": [
            {
                "threshold_rms_radii": t,
                "recall_absent": a[1] / max(a[0], 1),
                "false_absent": a[3] / max(a[2], 1),
                "part_accuracy_kept": a[4] / max(a[2] - a[3], 1),
                # of all correspondences handed on (ids >= 0), the right-part ones
                "precision_kept": a[4] / max(a[0] - a[1] + a[2] - a[3], 1),
                "kept_fraction": (a[0] - a[1] + a[2] - a[3]) / max(a[0] + a[2], 1),
                "absent_fraction_of_samples": a[0] / max(a[0] + a[2], 1),
            }
            for t, a in absent.items()
        ],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-shapes", type=int, default=40, help="shapes per scenario")
    ap.add_argument("--scenarios", nargs="+", choices=sorted(SCENARIOS),
                    default=["canonical", "rotated", "mixed"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--candidates", default="auto")
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.1, 0.15, 0.2, 0.3],
                    help="max_distance values to evaluate (target RMS radii)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra align_pairs option, e.g. --set trim=0.4 (Python literal)")
    ap.add_argument("--output", type=Path, default=Path("benchmarks/results/rigid.json"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    options = {"candidates": args.candidates, "batch_size": args.batch_size}
    for item in args.set:
        key, _, value = item.partition("=")
        try:
            options[key.strip()] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            options[key.strip()] = value
    results = []
    for name in args.scenarios:
        row = run_scenario(name, n_shapes=args.n_shapes, seed=args.seed,
                           thresholds=args.thresholds, options=options)
        results.append(row)
        log.info(
            "%-9s N=%d pairs=%d  part %.3f  <0.05 %.3f  <0.10 %.3f  gross %.3f  flips %.3f  "
            "best-of-2 %.3f  | %.2f ms/pair (cpu; wall %.2f), precompute %.1f ms/shape",
            name, row["n_shapes"], row["n_pairs"], row["part_accuracy"], row["within_0.05"],
            row["within_0.10"], row["gross_failures"], row["lr_flips"],
            row["second_candidate_best_of_2_part_accuracy"], row["ms_per_pair_cpu"],
            row["ms_per_pair_wall"], row["precompute_ms_per_shape_cpu"],
        )
        for m in row["max_distance"]:
            log.info("    max_distance %s: recall_absent %.3f  false_absent %.3f  "
                     "precision_kept %.3f  kept %.3f (absent %.3f of samples)",
                     m["threshold_rms_radii"], m["recall_absent"], m["false_absent"],
                     m["precision_kept"], m["kept_fraction"], m["absent_fraction_of_samples"])
    out = {
        "benchmark": "rigid similarity alignment + nearest-neighbour correspondences",
        "options": options,
        "threads": 1,
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average": list(os.getloadavg()),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "machine": platform.machine(),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "results": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2) + "\n")
    log.info("wrote %s", args.output)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
