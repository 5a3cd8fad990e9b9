"""Benchmark: automatic initial pair maps on SHREC'07 (Kim et al. 2011 protocol).

For every class (human, fourleg, armadillo, airplane: 20 shapes each) and every ordered pair
of shapes (380 per class, or a seeded random subset with ``--pairs N``), the ground-truth
feature points of the source (``points.vts``) are mapped through the dense map to the target
(:func:`fmapflow.maps.spectral_match.map_vertices`), and the geodesic distance to the
target's ground-truth point, divided by sqrt(target area), is the error.  A left/right flip
counts as an error (the paper's protocol); the symmetry-aware error is reported alongside as
a diagnostic only.

Variants (ablations of :func:`fmapflow.maps.spectral_match.match_pair`):

* ``full``: descriptor fit with Laplacian and orientation terms, orthogonal refinement,
  ZoomOut with pointwise descriptors (the defaults);
* ``no_orientation``: the same without any orientation term;
* ``no_zoomout``: the fitted k_init map, no ZoomOut;
* ``plain_fit``: neither orientation nor orthogonal refinement nor ZoomOut (the classical
  descriptor + Laplacian-commutativity least squares);
* ``plain_zoomout``: full, but ZoomOut without descriptor features;
* ``multistart``: full from k_init = 16, 20, 24, the best orientation score kept;
* ``fast``: full with smaller sizes (k_init 16, 6 orthogonal iterations, ZoomOut to 40);
* ``oracle_best_of_2``: the map and its symmetric alternative (``n_candidates=2``), scoring
  whichever is better per pair *using the ground truth*: an upper bound of what sorting the
  two candidates out (e.g. by the network) could give, not a method.

Timing: per-shape precomputation (Laplacian basis with 100 eigenpairs + spectral data) and
per pair (``match_pair`` plus the look-up of the 60 farthest-point samples the network
uses), in CPU seconds of this process (robust on a shared machine) and wall seconds.  Run
pinned to one core, e.g.::

    taskset -c 1 .venv/bin/python benchmarks/bench_shrec07_init.py
    taskset -c 1 .venv/bin/python benchmarks/bench_shrec07_init.py --classes fourleg --pairs 160

The data are read in place (never copied); ``--cache-dir`` may store the computed bases
(derived data, outside the repository).
"""

from __future__ import annotations

import os

# One core: set before numpy/scipy load their BLAS.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.evaluation.datasets import data_root, shrec07_class  # noqa: E402
from fmapflow.evaluation.geodesic import geodesic_distances  # noqa: E402
from fmapflow.evaluation.metrics import (  # noqa: E402
    KIM_THRESHOLDS,
    correspondence_errors,
    kim_curve,
    symmetric_correspondence_errors,
)
from fmapflow.geometry import Basis, compute_basis, load_shape, sample_vertices  # noqa: E402
from fmapflow.maps import spectral_match as sm  # noqa: E402

CLASSES = ("human", "fourleg", "armadillo", "airplane")
K_BASIS = 100

VARIANTS = {
    "full": {},
    "no_orientation": {"orientation": False},
    "no_zoomout": {"refine": None},
    "plain_fit": {"orientation": False, "n_orthogonal": 0, "refine": None},
    "plain_zoomout": {"feature_weight": 0.0},
    "multistart": {"k_init": (16, 20, 24)},
    "fast": {"k_init": 16, "n_orthogonal": 6, "k_final": 40, "step": 12},
    "oracle_best_of_2": {"n_candidates": 2},
}
QUICK_VARIANTS = ("full", "no_orientation", "plain_fit")


def load_class(name: str, root, cache_dir: Path | None, n_samples: int) -> dict:
    """Shapes, spectral data, ground truth and geodesic rows of one class."""
    cls = shrec07_class(name, root)
    shapes = []
    for s in cls.shapes:
        mesh = load_shape(s.mesh_path, shape_id=s.id)
        if mesh.source_vertex_ids is not None:
            pts = mesh.map_vertex_ids(s.points)
            if (pts < 0).any():
                raise RuntimeError(f"{s.mesh_path}: a feature point was removed by cleaning")
        else:
            pts = s.points
        c0, w0 = time.process_time(), time.perf_counter()
        cached = cache_dir / f"{name}_{s.id}_k{K_BASIS}.npz" if cache_dir else None
        if cached is not None and cached.is_file():
            with np.load(cached) as z:
                basis = Basis.from_arrays(dict(z))
            basis_cpu = basis_wall = float("nan")
        else:
            basis = compute_basis(mesh, k=K_BASIS)
            basis_cpu, basis_wall = time.process_time() - c0, time.perf_counter() - w0
            if cached is not None:
                np.savez(cached, **basis.to_arrays())
        c1, w1 = time.process_time(), time.perf_counter()
        spec = sm.precompute_shape(mesh, basis)
        spec_cpu, spec_wall = time.process_time() - c1, time.perf_counter() - w1
        rows = geodesic_distances(mesh.vertices, mesh.faces, pts)
        shapes.append({
            "id": s.id, "n_vertices": mesh.n_vertices, "area": mesh.area, "points": pts,
            "rows": rows, "spec": spec, "samples": sample_vertices(mesh, n_samples),
            "basis_cpu": basis_cpu, "basis_wall": basis_wall,
            "spectral_cpu": spec_cpu, "spectral_wall": spec_wall,
            "symmetry_residual": spec.symmetry_residual,
        })
        del basis
        print(f"  {name}/{s.id}: {mesh.n_vertices} vertices, basis {basis_wall:.2f}s, "
              f"spectral {spec_wall:.2f}s", flush=True)
    return {"cls": cls, "shapes": shapes}


def run_variant(data: dict, pairs: list[tuple[int, int]], options: dict, *, oracle: bool):
    shapes, sym = data["shapes"], data["cls"].sym_pairs
    errs, serrs = [], []
    cpu = wall = 0.0
    for i, j in pairs:
        a, b = shapes[i], shapes[j]
        c0, w0 = time.process_time(), time.perf_counter()
        matches = sm.match_pair(a["spec"], b["spec"], **options)
        sm.sample_correspondences(a["spec"], b["spec"], a["samples"], matches=matches)
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        cand = []
        for m in matches if oracle else matches[:1]:
            pred = sm.map_vertices(m, a["spec"], b["spec"], a["points"])
            e = correspondence_errors(pred, b["points"], b["rows"], b["area"])
            se = symmetric_correspondence_errors(pred, b["points"], b["rows"], b["area"], sym)
            cand.append((float(np.mean(e <= 0.1)), e, se))
        _, e, se = max(cand, key=lambda c: c[0])
        errs.append(e)
        serrs.append(se)
    E, SE = np.concatenate(errs), np.concatenate(serrs)
    per_pair = np.array([np.mean(e <= 0.1) for e in errs])
    return {
        "within_0.05": float(np.mean(E <= 0.05)),
        "within_0.10": float(np.mean(E <= 0.10)),
        "within_0.25": float(np.mean(E <= 0.25)),
        "symmetric_within_0.10": float(np.mean(SE <= 0.10)),
        "pairs_with_75pct_within_0.10": float(np.mean(per_pair >= 0.75)),
        "ms_per_pair_cpu": 1e3 * cpu / len(pairs),
        "ms_per_pair_wall": 1e3 * wall / len(pairs),
        "curve": kim_curve(E).tolist(),
        "symmetric_curve": kim_curve(SE).tolist(),
    }


def choose_pairs(n_shapes: int, n_pairs: int | None, seed: int) -> list[tuple[int, int]]:
    allp = [(i, j) for i in range(n_shapes) for j in range(n_shapes) if i != j]
    if n_pairs is None or n_pairs >= len(allp):
        return allp
    idx = np.sort(np.random.default_rng(seed).choice(len(allp), n_pairs, replace=False))
    return [allp[k] for k in idx]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--classes", nargs="+", default=list(CLASSES), choices=CLASSES)
    ap.add_argument("--pairs", type=int, default=None,
                    help="random subset of ordered pairs per class (default: all 380)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pair subset")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--quick", action="store_true",
                    help=f"60 pairs per class, variants {', '.join(QUICK_VARIANTS)}")
    ap.add_argument("--samples", type=int, default=60, help="network samples per shape")
    ap.add_argument("--data", default=None, help="shared data folder (default: auto)")
    ap.add_argument("--cache-dir", default=None, help="store/reuse bases here (not the repo)")
    ap.add_argument("--out", default="benchmarks/results/shrec07_init.json")
    ap.add_argument("--plot-dir", default="benchmarks/results")
    args = ap.parse_args(argv)
    if args.quick:
        args.pairs = args.pairs or 60
        args.variants = [v for v in args.variants if v in QUICK_VARIANTS]
    root = data_root(args.data)
    if root is None or not (root / "shrec07").is_dir():
        print("SHREC'07 data not found (set $FMAPFLOW_DATA or --data)", file=sys.stderr)
        return 2
    cache = Path(args.cache_dir) if args.cache_dir else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)

    results = {
        "benchmark": "shrec07_init",
        "protocol": "Kim et al. 2011: feature points mapped through the dense map, geodesic "
                    "error / sqrt(target area); symmetric flips count as errors",
        "basis_eigenpairs": K_BASIS,
        "defaults": {
            "precompute_shape": {"k_desc": 100, "k_max": 60, "k_fit": 30, "n_descriptors": 100,
                                 "n_ops": 20, "n_feat": 20, "n_sub": 400},
            "match_pair": {"k_init": 20, "k_final": 50, "step": 10, "w_lap": 100,
                           "w_orient": 100, "w_orient_refine": 300, "n_orthogonal": 10,
                           "feature_weight": 2.0},
        },
        "variants": {v: VARIANTS[v] for v in args.variants},
        "thresholds": KIM_THRESHOLDS.tolist(),
        "machine": {"python": platform.python_version(), "processor": platform.processor(),
                    "cpu_affinity": sorted(os.sched_getaffinity(0))},
        "classes": {},
    }
    for name in args.classes:
        print(f"{name}: loading and precomputing", flush=True)
        data = load_class(name, root, cache, args.samples)
        shapes = data["shapes"]
        pairs = choose_pairs(len(shapes), args.pairs, args.seed)
        bc = np.array([s["basis_cpu"] for s in shapes], dtype=float)
        spc = np.array([s["spectral_cpu"] for s in shapes])
        entry = {
            "n_shapes": len(shapes),
            "n_pairs": len(pairs),
            "n_points": int(data["cls"].n_points),
            "n_vertices": [s["n_vertices"] for s in shapes],
            "precompute_s_per_shape_cpu": {
                "basis_mean": float(np.nanmean(bc)) if np.isfinite(bc).any() else None,
                "spectral_mean": float(spc.mean()),
                "spectral_max": float(spc.max()),
            },
            "symmetry_residuals": [round(float(s["symmetry_residual"]), 3) for s in shapes],
            "variants": {},
        }
        curves = {}
        for v in args.variants:
            r = run_variant(data, pairs, dict(VARIANTS[v]), oracle=v.startswith("oracle"))
            entry["variants"][v] = r
            curves[v] = (KIM_THRESHOLDS, np.array(r["curve"]))
            print(f"  {v:18s} <=0.05 {r['within_0.05']:.3f}  <=0.10 {r['within_0.10']:.3f}  "
                  f"<=0.25 {r['within_0.25']:.3f}  (sym <=0.10 {r['symmetric_within_0.10']:.3f})"
                  f"  {r['ms_per_pair_cpu']:.1f} ms/pair cpu", flush=True)
        results["classes"][name] = entry
        if args.plot_dir:
            from fmapflow.evaluation.plots import plot_kim_curves

            plot_kim_curves(
                curves, Path(args.plot_dir) / f"shrec07_init_{name}.png",
                title=f"SHREC'07 {name}: automatic initial maps ({len(pairs)} pairs)",
            )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
