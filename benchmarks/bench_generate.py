"""Throughput of the synthetic-collection generator (in memory and written to disk).

Usage::

    python benchmarks/bench_generate.py --count 1000 --out benchmarks/results/generate.json

Prints ms per shape and shapes per second and writes them as JSON.  The disk run writes
into a temporary folder that is removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from fmapflow.synth.chairs import generate_shape
from fmapflow.synth.collection import write_collection


def _folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def run(*, count: int, family: str, seed: int) -> dict:
    """Time ``count`` shapes in memory and on disk; return the figures."""
    t0 = time.perf_counter()
    shapes = [generate_shape(family, i, seed=seed) for i in range(count)]
    mem_s = time.perf_counter() - t0
    n_vertices = np.array([s.n_vertices for s in shapes])
    n_faces = np.array([s.n_faces for s in shapes])
    del shapes

    with tempfile.TemporaryDirectory(prefix="fmapflow-bench-") as tmp:
        t0 = time.perf_counter()
        # a fresh seed so the primitive caches are as cold as for a new collection
        summary = write_collection(tmp, family=family, count=count, seed=seed + 1)
        disk_s = time.perf_counter() - t0
        size = _folder_bytes(Path(tmp))
        t0 = time.perf_counter()
        rerun = write_collection(tmp, family=family, count=count, seed=seed + 1)
        skip_s = time.perf_counter() - t0
    assert summary.written == count and rerun.skipped == count

    return {
        "family": family,
        "count": count,
        "seed": seed,
        "in_memory": {
            "seconds": round(mem_s, 3),
            "ms_per_shape": round(1000 * mem_s / count, 3),
            "shapes_per_s": round(count / mem_s, 1),
        },
        "to_disk": {
            "seconds": round(disk_s, 3),
            "ms_per_shape": round(1000 * disk_s / count, 3),
            "shapes_per_s": round(count / disk_s, 1),
            "bytes_per_shape": int(size / count),
        },
        "rerun_skipping": {
            "seconds": round(skip_s, 3),
            "ms_per_shape": round(1000 * skip_s / count, 3),
        },
        "vertices": {
            "min": int(n_vertices.min()),
            "median": int(np.median(n_vertices)),
            "max": int(n_vertices.max()),
        },
        "faces_median": int(np.median(n_faces)),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1000, help="shapes per run (default 1000)")
    ap.add_argument("--family", default="chairs", help="family (default chairs)")
    ap.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    ap.add_argument("--out", default="benchmarks/results/generate.json",
                    help="JSON file to write (default benchmarks/results/generate.json)")
    args = ap.parse_args(argv)
    res = run(count=args.count, family=args.family, seed=args.seed)
    mem, disk = res["in_memory"], res["to_disk"]
    print(f"{args.family}: {args.count} shapes, vertices median {res['vertices']['median']} "
          f"(min {res['vertices']['min']}, max {res['vertices']['max']})")
    print(f"in memory : {mem['ms_per_shape']:.2f} ms/shape ({mem['shapes_per_s']:.0f} shapes/s)")
    print(f"to disk   : {disk['ms_per_shape']:.2f} ms/shape ({disk['shapes_per_s']:.0f} shapes/s,"
          f" {disk['bytes_per_shape'] / 1e3:.0f} kB/shape)")
    print(f"rerun skip: {res['rerun_skipping']['ms_per_shape']:.2f} ms/shape")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
