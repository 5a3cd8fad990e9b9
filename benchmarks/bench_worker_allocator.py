"""Benchmark: one level-1 group task under the allocator settings a Dask worker gets.

Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``, which pins glibc's mmap
threshold at 128 KiB (see :mod:`fmapflow.workflow.allocator`).  This runs the same level-1
group (``solve_shape_group`` on one group of generated chairs) in fresh processes, one after
the other, in three settings: a plain process; the nanny's variable with the task unwrapped
(no tuning: the workers before the fix); the nanny's variable with the task as shipped
(``@worker_task``: mallopt at the start, malloc_trim at the end).  Reports task seconds and
the level-1 breakdown per setting, and the ratios to the plain process.

    .venv/bin/python benchmarks/bench_worker_allocator.py --count 28 --repeats 2
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

RESULTS = Path(__file__).parent / "results"
KEYS = ("seconds", "basis_seconds", "match_seconds", "recovery_seconds", "extraction_seconds")
SETTINGS = {
    "plain process": ({}, "unwrapped"),
    "nanny variable, untuned": ({"MALLOC_TRIM_THRESHOLD_": "65536"}, "unwrapped"),
    "nanny variable, @worker_task": ({"MALLOC_TRIM_THRESHOLD_": "65536"}, "wrapped"),
}


def child(store: str, which: str) -> None:
    """Solve group 0 of ``store`` again in a copy (called in a fresh process)."""
    from fmapflow.workflow import tasks
    from fmapflow.workflow.store import RunStore

    src = Path(store)
    work = src.with_name(src.name + f".{os.getpid()}")
    shutil.copytree(src, work)
    try:
        shutil.rmtree(work / "levels" / "1" / "0")
        st = RunStore(work)
        members = [int(m) for m in st.meta["hierarchy"]["levels"][0][0]]
        fn = tasks.solve_shape_group
        fn = fn.__wrapped__ if which == "unwrapped" else fn
        out = fn(str(work), 0, members, st.meta["resolved"])
        print(json.dumps({k: out[k] for k in KEYS}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=28, help="chairs in the group")
    ap.add_argument("--repeats", type=int, default=2, help="runs per setting (interleaved)")
    ap.add_argument("--work", default="/tmp/fmapflow-bench-alloc")
    ap.add_argument("--out", default=str(RESULTS / "worker_allocator.json"))
    ap.add_argument("--child", nargs=2, metavar=("STORE", "WHICH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    from fmapflow.config import Config
    from fmapflow.synth.collection import write_collection
    from fmapflow.workflow import connect, run_collection

    work = Path(args.work)
    coll = work / f"chairs-{args.count}"
    write_collection(coll, family="chairs", count=args.count, seed=0)
    store = work / "group.zarr"
    shutil.rmtree(store, ignore_errors=True)
    cfg = Config(levels=1, group_size=args.count + 1, pair_knn=10)
    with connect(workers=1, dashboard=None) as client:
        run_collection(coll / "shapes", store, config=cfg, client=client)
    rows: dict[str, list[dict]] = {name: [] for name in SETTINGS}
    for _ in range(args.repeats):
        for name, (env, which) in SETTINGS.items():
            clean = {k: v for k, v in os.environ.items() if k != "MALLOC_TRIM_THRESHOLD_"}
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(store), which],
                env={**clean, **env, "FMAPFLOW_MALLOC_TUNING": "1"},
                capture_output=True, text=True, check=True)
            rows[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"{name:32s} {rows[name][-1]['seconds']:6.2f} s", flush=True)
    best = {name: {k: min(r[k] for r in rs) for k in KEYS} for name, rs in rows.items()}
    base = best["plain process"]["seconds"]
    for name, b in best.items():
        print(f"{name:32s} best {b['seconds']:6.2f} s ({b['seconds'] / base:.2f}x the plain "
              "process): " + ", ".join(f"{k[:-8]} {b[k]:.2f}" for k in KEYS[1:]))
    doc = {
        "benchmark": "worker_allocator", "command": " ".join(sys.argv),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "group_size": args.count, "runs": rows, "best": best,
        "ratio_to_plain": {n: b["seconds"] / base for n, b in best.items()},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
