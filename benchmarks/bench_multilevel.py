"""Benchmark: the multi-level workflow on generated chairs (issue: the 8401-chair run).

Generates ``--count`` chairs (outside the repository; generation is set-up and timed
apart), runs ``fmapflow run`` on an embedded LocalCluster with ``--workers`` workers into a
fresh store, and reports

* total wall time and per stage (when each stage's last task finished, and the task time
  summed over its tasks),
* peak resident memory of every worker process (``getrusage`` in the worker) and of the
  driver,
* store size on disk,
* map accuracy against the generator's ground truth on random pairs within and across
  level-1 groups, next to the pairwise initial maps of the same pairs (the baseline from
  the same run),

and writes them as JSON.  ``--set NAME=VALUE ...`` changes the run's ``Config`` fields;
``--against NAME=VALUE ...`` runs the same collection a second time, after the first and
with the same workers, with those fields changed (e.g. ``refine_size=60``: the issue's
cost of the consistent refinement), scores both on the same pairs and reports the ratios
second / first (wall, task seconds per stage, level-1 group tasks and their breakdown).
It needs a named ``--matcher``: ``auto``'s probe weighs the refinement, so two runs that
differ in it can get different matchers (rigid and upright on 40 chairs).
``--speedup`` runs the same collection with 1 and with
``--workers`` workers (two fresh stores) and reports the ratio, next to the machine's own
ceiling measured in the same invocation: the throughput of ``--workers`` processes running
the same CPU-bound kernel (kNN bases of a few chairs) at once against one process alone.
On a box whose CPUs are hyperthreads of fewer cores that ceiling is well below the CPU
count, and no scheduler can beat it.

Examples::

    .venv/bin/python benchmarks/bench_multilevel.py --count 8401 --workers 2
    .venv/bin/python benchmarks/bench_multilevel.py --count 1000 --workers 2 --speedup
    .venv/bin/python benchmarks/bench_multilevel.py --count 8401 --workers 2 --levels 3 \
        --matcher rigid --against refine_size=60 \
        --out benchmarks/results/multilevel_8401_refine.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict  # noqa: E402
from pathlib import Path  # noqa: E402

from bench_config_ab import LEVEL1, level1_breakdown, parse_assignments  # noqa: E402

from fmapflow.config import Config  # noqa: E402
from fmapflow.demos import score_generated  # noqa: E402
from fmapflow.log import configure  # noqa: E402
from fmapflow.maps.registry import matcher_names  # noqa: E402
from fmapflow.synth.collection import write_collection  # noqa: E402
from fmapflow.workflow.run import connect, run_collection  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _du_mib(path: Path) -> float:
    out = subprocess.run(["du", "-sk", str(path)], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[0]) / 1024.0


def _basis_kernel(paths: list[str]) -> float:
    from fmapflow.geometry import compute_basis, load_shape

    shapes = [load_shape(p) for p in paths]
    t0 = time.perf_counter()
    for sh in shapes:
        compute_basis(sh, k=30)
    return time.perf_counter() - t0


def scaling_ceiling(shapes_dir: Path, workers: int, n: int = 8) -> dict:
    """Throughput of ``workers`` concurrent processes on one fixed kernel, relative to
    one process: the best speed-up this machine allows a CPU-bound workload."""
    import multiprocessing as mp

    paths = [str(p) for p in sorted(shapes_dir.iterdir())[:n]]
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        pool.map(_basis_kernel, [paths[:1]] * workers)  # warm-up: imports
        single = pool.apply(_basis_kernel, (paths,))
        t0 = time.perf_counter()
        each = pool.map(_basis_kernel, [paths] * workers)
        wall = time.perf_counter() - t0
    return {"kernel": f"compute_basis on {len(paths)} chairs", "single_seconds": single,
            "concurrent_seconds": each, "concurrent_wall": wall,
            "ceiling": workers * single / wall}


def one_run(shapes: Path, store: Path, workers: int, cfg: Config, memory_limit: str,
            resume: bool = False) -> dict:
    if store.exists() and not resume:
        shutil.rmtree(store)
    t0 = time.perf_counter()
    with connect(workers=workers, memory_limit=memory_limit, dashboard=None) as client:
        summary = run_collection(shapes, store, config=cfg, client=client)
        rss = client.run(_peak_rss_mib)
    wall = time.perf_counter() - t0
    level1 = level1_breakdown(store)
    return {
        "workers": workers,
        "config": asdict(cfg),
        "level1": level1,
        "wall_seconds": wall,
        "run_seconds": summary["seconds"],
        "stage_finished_at": summary["stage_finished_at"],
        "stage_task_seconds": summary["stage_task_seconds"],
        "stages": summary["stages"],
        "levels": summary["levels"],
        "latent_dim": summary["latent_dim"],
        "n_shapes": summary["n_shapes"],
        "set_aside": len(summary["set_aside"]),
        "worker_peak_rss_mib": sorted(rss.values()),
        "store_mib": _du_mib(store),
        # every computed task: [stage, worker, finished at, task s] (plot_run_progress.py
        # --gantt draws it)
        "timeline": summary.get("timeline", []),
    }


def _ratios(a: dict, b: dict) -> dict:
    """Second run / first run: wall, task seconds of every stage, level-1 breakdown."""
    out = {"wall": b["wall_seconds"] / a["wall_seconds"]}
    for stage, t in a["stage_task_seconds"].items():
        if t > 0 and stage in b["stage_task_seconds"]:
            out[f"task seconds {stage}"] = b["stage_task_seconds"][stage] / t
    for k in LEVEL1:
        if a["level1"].get(k):
            out[f"level1 {k}"] = b["level1"][k] / a["level1"][k]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=8401)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--group-size", type=int, default=30)
    ap.add_argument("--levels", type=int, default=None)
    ap.add_argument("--pair-knn", type=int, default=10,
                    help="level-1 pair graph (default 10; 0 = all ordered pairs)")
    ap.add_argument("--latent-knn", type=int, default=10)
    ap.add_argument("--matcher", default="auto", choices=["auto", *matcher_names()],
                    help="initial correspondences (default auto: rigid on the generated soups)")
    ap.add_argument("--memory-limit", default="2GiB", help="per worker (default 2GiB)")
    ap.add_argument("--work", default="/tmp/fmapflow-bench", help="collections and stores")
    ap.add_argument("--speedup", action="store_true", help="also run with 1 worker")
    ap.add_argument("--eval-pairs", type=int, default=100)
    ap.add_argument("--resume", action="store_true",
                    help="keep an existing store and resume it (figures then cover this "
                    "invocation only; 'stages' says what was skipped)")
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                    help="Config fields of the run (e.g. refine_size=60)")
    ap.add_argument("--against", nargs="*", default=None, metavar="NAME=VALUE",
                    help="run the collection again after the first run, with these Config "
                    "fields changed, and report the ratios (second / first)")
    ap.add_argument("--out", default=None, help="JSON (default results/multilevel_<N>.json)")
    args = ap.parse_args()
    if args.against is not None and args.speedup:
        ap.error("--against and --speedup are separate experiments: give one")
    if args.against is not None and args.matcher == "auto":
        ap.error("--against needs a named --matcher: the auto probe weighs the run's "
                 "settings (the refinement), so the two runs could match differently")
    configure(0)
    work = Path(args.work)
    coll = work / f"chairs-{args.count}"
    t0 = time.perf_counter()
    write_collection(coll, family="chairs", count=args.count, seed=0)
    gen = time.perf_counter() - t0
    print(f"collection of {args.count} chairs ready in {gen:.1f} s", flush=True)
    settings = {"group_size": args.group_size, "levels": args.levels,
                "pair_knn": args.pair_knn, "latent_knn": args.latent_knn,
                "matcher": args.matcher, **parse_assignments(args.set)}
    cfg = Config(**settings)
    tag = "" if args.matcher == "auto" else f"-{args.matcher}"
    runs = []
    ceiling = None
    if args.speedup:
        ceiling = scaling_ceiling(coll / "shapes", args.workers)
        print(f"machine ceiling for {args.workers} processes: {ceiling['ceiling']:.2f}x",
              flush=True)
    counts = [1, args.workers] if args.speedup else [args.workers]
    for w in counts:
        store = work / f"run-{args.count}{tag}-w{w}.zarr"
        r = one_run(coll / "shapes", store, w, cfg, args.memory_limit, resume=args.resume)
        print(json.dumps({k: v for k, v in r.items() if k != "timeline"}, indent=1),
              flush=True)
        runs.append(r)
    best = work / f"run-{args.count}{tag}-w{args.workers}.zarr"
    second = None
    if args.against is not None:
        cfg_b = Config(**{**settings, **parse_assignments(args.against)})
        second = work / f"run-{args.count}{tag}-w{args.workers}-b.zarr"
        r = one_run(coll / "shapes", second, args.workers, cfg_b, args.memory_limit,
                    resume=args.resume)
        print(json.dumps({k: v for k, v in r.items() if k != "timeline"}, indent=1),
              flush=True)
        runs.append(r)
    t1 = time.perf_counter()
    acc = score_generated(best, coll / "truth", n_pairs=args.eval_pairs, seed=1)
    acc_b = (score_generated(second, coll / "truth", n_pairs=args.eval_pairs, seed=1)
             if second is not None else None)
    for a in (acc, acc_b or {}):
        for cat in a.values():
            for v in cat.values():
                v.pop("curve", None)
    result = {
        "benchmark": "multilevel",
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "note": "2-core shared box; OPENBLAS/OMP threads = 1"},
        "count": args.count,
        "config": {"group_size": args.group_size, "levels": args.levels,
                   "pair_knn": args.pair_knn, "latent_knn": args.latent_knn,
                   "matcher": args.matcher,
                   "memory_limit": args.memory_limit},
        "generate_seconds": gen,
        "runs": runs,
        "settings": settings,
        "accuracy": acc,
        "score_seconds": time.perf_counter() - t1,
        "driver_peak_rss_mib": _peak_rss_mib(),
    }
    if second is not None:
        a, b = runs
        result["against"] = parse_assignments(args.against)
        result["accuracy_against"] = acc_b
        result["ratios"] = _ratios(a, b)
        print("second / first: " + ", ".join(f"{k} {v:.2f}" for k, v in
                                             result["ratios"].items()))
    if args.speedup:
        result["speedup"] = runs[0]["wall_seconds"] / runs[1]["wall_seconds"]
        result["machine_ceiling"] = ceiling
        again = scaling_ceiling(coll / "shapes", args.workers)  # after: the box may drift
        result["machine_ceiling_after"] = again
        print(f"speed-up 1 -> {args.workers} workers: {result['speedup']:.2f}x "
              f"(machine ceiling {ceiling['ceiling']:.2f}x before, "
              f"{again['ceiling']:.2f}x after)")
    name = f"multilevel_{args.count}{tag.replace('-', '_')}.json"
    out = Path(args.out) if args.out else RESULTS / name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result["accuracy"], indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
