"""Benchmark: two configurations of the multi-level run on the same generated chairs, side
by side.

Both runs start together, each on its own one-worker ``LocalCluster`` in its own process, so
they share the machine the same way for the whole run (on a 2-core box: one core each): the
baseline comes from the same moment as the candidate.  Reported per run: task seconds per
stage, the level-1 breakdown summed over the groups (bases, pairwise matching, (7), (8)), and
map accuracy against the generator's truth on the same random pairs within and across
level-1 groups (next to the pairwise initial maps); then the ratios candidate / baseline.

Configurations are ``Config`` fields as ``name=value`` (``none`` for None)::

    .venv/bin/python benchmarks/bench_config_ab.py --count 240 \\
        --a basis_points=none --b basis_points=2000 --out benchmarks/results/basis_budget.json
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
import time  # noqa: E402
from dataclasses import fields  # noqa: E402
from pathlib import Path  # noqa: E402

from fmapflow.config import Config  # noqa: E402
from fmapflow.log import configure  # noqa: E402

RESULTS = Path(__file__).parent / "results"
LEVEL1 = ("basis_seconds", "match_seconds", "recovery_seconds", "extraction_seconds",
          "seconds")


def parse_assignments(items: list[str]) -> dict:
    """``["basis_points=2000", "levels=2"]`` -> Config keyword arguments (typed)."""
    types = {f.name: f.type for f in fields(Config)}
    out: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in types:
            raise SystemExit(f"bad setting {item!r}: use NAME=VALUE with a Config field "
                             f"({', '.join(sorted(types))})")
        if value.lower() == "none":
            out[name] = None
            continue
        kind = str(types[name])
        try:
            out[name] = (int(value) if "int" in kind else float(value) if "float" in kind
                         else value)
        except ValueError:
            raise SystemExit(f"bad value in {item!r} for a {kind} field") from None
    return out


def level1_breakdown(store) -> dict:
    """The level-1 group summaries of a finished store summed: bases, matching, (7), (8),
    the whole tasks, the refinement, and the number of groups."""
    from fmapflow.workflow.store import RunStore

    st = RunStore(store)
    marks = [st.finished(f"levels/1/{g}")["summary"]
             for g in range(len(st.meta["hierarchy"]["levels"][0]))]
    out = {k: sum(m.get(k, 0.0) for m in marks) for k in LEVEL1}
    out["refine_seconds"] = sum(m.get("refine", {}).get("seconds", 0.0) for m in marks)
    out["groups"] = len(marks)
    return out


def child(args: argparse.Namespace) -> None:
    """One run (called in a subprocess): run, sum the level-1 breakdown, score."""
    from fmapflow.demos import score_generated
    from fmapflow.workflow.run import connect, run_collection
    settings = json.loads(args.child)
    cfg = Config(**settings)
    store = Path(args.store)
    shutil.rmtree(store, ignore_errors=True)
    t0 = time.perf_counter()
    with connect(workers=1, dashboard=None) as client:
        summary = run_collection(Path(args.collection) / "shapes", store, config=cfg,
                                 client=client)
    wall = time.perf_counter() - t0
    level1 = level1_breakdown(store)
    acc = score_generated(store, Path(args.collection) / "truth", n_pairs=args.eval_pairs,
                          seed=1)
    Path(args.result).write_text(json.dumps({
        "settings": settings, "wall_seconds": wall,
        "stage_task_seconds": summary["stage_task_seconds"], "level1": level1,
        "latent_dim": summary["latent_dim"], "accuracy": acc}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=240)
    ap.add_argument("--a", nargs="*", default=[], help="baseline settings NAME=VALUE")
    ap.add_argument("--b", nargs="*", default=[], help="candidate settings NAME=VALUE")
    ap.add_argument("--common", nargs="*", default=["levels=2", "pair_knn=10"],
                    help="settings of both (default levels=2 pair_knn=10)")
    ap.add_argument("--eval-pairs", type=int, default=100)
    ap.add_argument("--work", default="/tmp/fmapflow-ab")
    ap.add_argument("--out", default=None, help="JSON (default results/config_ab.json)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--store", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--collection", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--result", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    configure(0)
    if args.child is not None:
        child(args)
        return
    from fmapflow.synth.collection import write_collection

    work = Path(args.work)
    coll = work / f"chairs-{args.count}"
    write_collection(coll, family="chairs", count=args.count, seed=0)
    common = parse_assignments(args.common)
    runs = {"a": {**common, **parse_assignments(args.a)},
            "b": {**common, **parse_assignments(args.b)}}
    procs = {}
    for name, settings in runs.items():
        Config(**settings)  # fail early on a bad combination
        procs[name] = subprocess.Popen([
            sys.executable, __file__, "--child", json.dumps(settings),
            "--store", str(work / f"run-{name}.zarr"), "--collection", str(coll),
            "--result", str(work / f"result-{name}.json"),
            "--eval-pairs", str(args.eval_pairs)])
    for name, p in procs.items():
        if p.wait() != 0:
            raise SystemExit(f"run {name} failed (exit {p.returncode})")
    res = {name: json.loads((work / f"result-{name}.json").read_text()) for name in runs}
    a, b = res["a"], res["b"]
    ratios = {
        "wall": b["wall_seconds"] / a["wall_seconds"],
        **{f"level1 {k}": b["level1"][k] / a["level1"][k] for k in LEVEL1 if a["level1"][k]},
        **{f"stage {k}": b["stage_task_seconds"][k] / v
           for k, v in a["stage_task_seconds"].items() if v and k in b["stage_task_seconds"]},
    }
    acc = {cat: {net: {r: round(res[r]["accuracy"][cat][net]["within_0.10"], 4)
                       for r in ("a", "b")}
                 for net in res["a"]["accuracy"][cat]}
           for cat in res["a"]["accuracy"]}
    doc = {"benchmark": "config_ab", "command": " ".join(sys.argv), "count": args.count,
           "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
           "runs": res, "ratios_b_over_a": {k: round(v, 3) for k, v in ratios.items()},
           "accuracy_within_0.10": acc}
    out = Path(args.out) if args.out else RESULTS / "config_ab.json"
    out.write_text(json.dumps(doc, indent=1))
    print(json.dumps({"ratios_b_over_a": doc["ratios_b_over_a"],
                      "accuracy_within_0.10": acc}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
