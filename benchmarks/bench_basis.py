"""Benchmark: Laplacian basis time per shape against vertex count (K = 30, one core).

Cotangent path on tori (and subdivided icospheres), kNN path on polygon soups of five
interlocking tori.  Reports wall time and CPU time (the CPU time is the robust figure on a
shared machine), best of ``--repeat`` runs, prints a table and writes JSON.

    python benchmarks/bench_basis.py [--quick] [--out benchmarks/results/basis.json]
"""

from __future__ import annotations

import os

# One core: set before numpy/scipy load their BLAS.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import trimesh  # noqa: E402

from fmapflow.geometry import Shape, choose_method, compute_basis, shape_from_arrays  # noqa: E402

SIZES = (1000, 2000, 5000, 10000, 20000)
QUICK_SIZES = (1000, 5000)
TARGET_S = 0.3  # cotan path at 5k vertices


def torus_shape(n_vertices: int) -> Shape:
    """A torus (R=1, r=0.4) with about n_vertices vertices and near-square quads."""
    minor = max(8, int(round(np.sqrt(n_vertices / 2.5))))
    major = max(8, int(round(n_vertices / minor)))
    m = trimesh.creation.torus(1.0, 0.4, major_sections=major, minor_sections=minor)
    return shape_from_arrays(m.vertices, m.faces, shape_id=f"torus{len(m.vertices)}")


def icosphere_shape(subdivisions: int) -> Shape:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return shape_from_arrays(m.vertices, m.faces, shape_id=f"ico{subdivisions}")


def soup_shape(n_vertices: int) -> Shape:
    """Five interlocking tori, concatenated without welding: a multi-component soup."""
    parts = []
    for i in range(5):
        minor = max(6, int(round(np.sqrt(n_vertices / 5 / 2.5))))
        major = max(6, int(round(n_vertices / 5 / minor)))
        t = trimesh.creation.torus(1.0, 0.15, major_sections=major, minor_sections=minor)
        if i % 2:
            t.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        t.apply_translation((1.1 * i, 0.0, 0.0))
        parts.append(t)
    m = trimesh.util.concatenate(parts)
    return shape_from_arrays(m.vertices, m.faces, shape_id=f"soup{len(m.vertices)}")


def time_basis(shape: Shape, *, k: int, repeat: int) -> dict:
    walls, cpus = [], []
    basis = None
    for _ in range(repeat):
        # A fresh Shape each time, so cached topology checks are part of the cost.
        s = shape_from_arrays(shape.vertices, shape.faces, shape_id=shape.id)
        w0, c0 = time.perf_counter(), time.process_time()
        basis = compute_basis(s, k=k)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    assert basis is not None
    gram = basis.evecs.T @ (basis.mass[:, None] * basis.evecs)
    return {
        "shape": shape.id,
        "kind": basis.kind,
        "auto_method": choose_method(shape),
        "n_vertices": shape.n_vertices,
        "n_points": basis.n_points,
        "K": basis.K,
        "wall_s": min(walls),
        "cpu_s": min(cpus),
        "orthonormality_error": float(np.abs(gram - np.eye(basis.K)).max()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/basis.json"))
    ap.add_argument("--quick", action="store_true", help="two sizes, one run each")
    ap.add_argument("--repeat", type=int, default=None, help="runs per shape (best is kept)")
    ap.add_argument("-k", type=int, default=30, help="basis size K")
    args = ap.parse_args(argv)
    sizes = QUICK_SIZES if args.quick else SIZES
    repeat = args.repeat or (1 if args.quick else 3)

    cases = [torus_shape(n) for n in sizes]
    if not args.quick:
        cases += [icosphere_shape(4), icosphere_shape(5)]
    cases += [soup_shape(n) for n in sizes]
    # Warm-up (imports, first-call overheads) outside the measurements.
    compute_basis(torus_shape(500), k=args.k)

    rows = []
    print(f"{'shape':<12}{'kind':<7}{'verts':>7}{'points':>8}{'K':>4}{'wall s':>9}{'cpu s':>8}")
    for shape in cases:
        r = time_basis(shape, k=args.k, repeat=repeat)
        rows.append(r)
        print(
            f"{r['shape']:<12}{r['kind']:<7}{r['n_vertices']:>7}{r['n_points']:>8}{r['K']:>4}"
            f"{r['wall_s']:>9.3f}{r['cpu_s']:>8.3f}"
        )
    five = [r for r in rows if r["kind"] == "cotan" and 4000 <= r["n_vertices"] <= 6000]
    if five:
        verdict = "met" if five[0]["cpu_s"] < TARGET_S else "MISSED"
        print(f"target: cotan at ~5k vertices under {TARGET_S} s (cpu): {verdict}")

    result = {
        "benchmark": "basis",
        "K": args.k,
        "repeat": repeat,
        "threads": 1,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
