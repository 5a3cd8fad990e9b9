"""Benchmark: `fmapflow run` with its defaults on the SHREC'07 dev classes mixed in one folder.

What a user gets who points the workflow at a mixed folder of organic meshes: the 4 dev
classes of ``../shared/data/shrec07`` (20 shapes each, 80 meshes) go into one input folder
(symbolic links, ids ``<class>_<n>``), ``fmapflow run`` builds the hierarchy (``--levels``,
``--group-size``) on a LocalCluster, and the run is scored:

* **grouping purity**: per level-1 group, the class counts; purity = the fraction of
  shapes in their group's majority class (1.0: every group one class);
* **latent dimensions** of the level-1 groups (the spectral-gap rule on manifold meshes),
  and the task times of the stages;
* **accuracy** (Kim et al. 2011 protocol: feature points, geodesic error / sqrt(area)) of
  ``fmapflow transfer`` (the network) against ``fmapflow match`` (the run's matcher alone,
  the pairwise baseline from the same run), on random same-class pairs, split into pairs
  within one level-1 group and pairs across groups.

Run (2 workers; a finished store in ``--work`` is reused)::

    .venv/bin/python benchmarks/bench_shrec07_run.py --work /tmp/shrec-run
    .venv/bin/python benchmarks/bench_shrec07_run.py --run-args "--refine-size 0"
    .venv/bin/python benchmarks/bench_shrec07_run.py --classes airplane --levels 1 \
        --conversions auto embedding guided

Writes ``benchmarks/results/shrec07_run.json``.  The data are read in place, never copied.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from fmapflow import open_store
from fmapflow.evaluation.datasets import data_root, shrec07_class
from fmapflow.evaluation.geodesic import geodesic_distances
from fmapflow.evaluation.metrics import correspondence_errors

CLASSES = ("human", "fourleg", "armadillo", "airplane")


def link_inputs(root: Path, folder: Path, classes) -> dict[str, tuple]:
    """Symbolic links ``<class>_<id>.off`` -> the data; returns id -> (class, shape)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for cls in classes:
        for s in shrec07_class(cls, root).shapes:
            sid = f"{cls}_{s.id}"
            link = folder / f"{sid}{Path(s.mesh_path).suffix}"
            if not link.exists():
                link.symlink_to(Path(s.mesh_path).resolve())
            out[sid] = (cls, s)
    return out


def run(folder: Path, store: Path, args) -> float | None:
    if (store / "network").exists() and open_store(store).network is not None:
        return None
    exe = Path(sys.executable).with_name("fmapflow")
    cmd = [str(exe), "-q", "run", "--input", str(folder), "--store", str(store),
           "--workers", str(args.workers), "--group-size", str(args.group_size),
           "--levels", str(args.levels), *args.run_args.split()]
    print("$", " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    return time.perf_counter() - t0


def score(store: Path, shapes: dict, n_pairs: int, seed: int,
          conversions=("auto",)) -> dict:
    st = open_store(store)
    groups = st.level1_groups
    g_of = {sid: g for g, mem in enumerate(groups) for sid in mem}
    counts = [Counter(shapes[s][0] for s in mem) for mem in groups]
    purity = sum(max(c.values()) for c in counts) / sum(sum(c.values()) for c in counts)
    rng = np.random.default_rng(seed)
    by_class: dict[str, list[str]] = {}
    for sid in st.ids:
        by_class.setdefault(shapes[sid][0], []).append(sid)
    cache: dict[str, tuple] = {}

    def target_data(sid):
        if sid not in cache:
            mesh = st.mesh(sid)
            pts = shapes[sid][1].points
            pts_c = mesh.map_vertex_ids(pts) if mesh.source_vertex_ids is not None else pts
            cache[sid] = (mesh, pts_c, geodesic_distances(mesh.vertices, mesh.faces, pts_c))
        return cache[sid]

    # "network" is `fmapflow transfer` with its default conversion; others by name
    methods = {("network" if c == "auto" else f"network ({c})"):
               (lambda a, b, v, c=c: st.transfer(a, b, v, conversion=c)) for c in conversions}
    methods["match"] = st.match
    errs = {(cat, m): [] for cat in ("same group", "across groups") for m in methods}
    t0 = time.perf_counter()
    for _cls, ids in sorted(by_class.items()):
        for _ in range(n_pairs):
            a, b = rng.choice(ids, 2, replace=False)
            cat = "same group" if g_of[a] == g_of[b] else "across groups"
            mesh_b, pts_b, rows_b = target_data(b)
            src = np.asarray(shapes[a][1].points)
            for meth, fn in methods.items():
                pred = np.asarray(fn(a, b, src))
                ok = pred >= 0
                pred_c = np.where(ok, mesh_b.map_vertex_ids(np.maximum(pred, 0))
                                  if mesh_b.source_vertex_ids is not None else pred, 0)
                e = correspondence_errors(pred_c, pts_b, rows_b, mesh_b.area)
                errs[(cat, meth)].append(np.where(ok, e, np.inf))
    out = {"purity": purity, "groups": [dict(c) for c in counts],
           "conversion": st.point_conversion(),
           "score_seconds": time.perf_counter() - t0, "accuracy": {}}
    for (cat, meth), es in errs.items():
        if es:
            E = np.concatenate(es)
            out["accuracy"].setdefault(cat, {})[meth] = {
                "within_0.05": float(np.mean(E <= 0.05)),
                "within_0.10": float(np.mean(E <= 0.10)),
                "pairs": len(es)}
    summaries = [st.store.marker(f"levels/1/{g}")["summary"] for g in range(len(groups))]
    out["latent_dims"] = [s["latent_dim"] for s in summaries]
    out["solved_latent_dims"] = [s.get("solved_latent_dim") for s in summaries]
    out["group_seconds"] = [round(s["seconds"], 1) for s in summaries]
    out["refine_seconds"] = [round(s.get("refine", {}).get("seconds", 0.0), 1)
                             for s in summaries]
    out["config"] = st.config
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--work", type=Path, default=Path("/tmp/fmapflow-shrec-run"))
    ap.add_argument("--classes", nargs="+", default=list(CLASSES), choices=CLASSES)
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--group-size", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=60, help="random pairs per class")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--run-args", default="", help="extra options of `fmapflow run`")
    ap.add_argument("--tag", default="default", help="name of this run in the JSON")
    ap.add_argument("--conversions", nargs="+", default=["auto"],
                    choices=("auto", "embedding", "guided", "deformed", "parts"),
                    help="point-map conversions of `fmapflow transfer` to score")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/shrec07_run.json"))
    args = ap.parse_args(argv)
    root = data_root(args.data)
    if root is None or not (root / "shrec07").is_dir():
        print("SHREC'07 data not found (set $FMAPFLOW_DATA or --data)", file=sys.stderr)
        return 2
    shapes = link_inputs(root, args.work / "inputs", args.classes)
    store = args.work / f"{args.tag}.zarr"
    seconds = run(args.work / "inputs", store, args)
    res = score(store, shapes, args.pairs, args.seed, args.conversions)
    res.update({"run_seconds": seconds, "run_args": args.run_args,
                "command": " ".join(["benchmarks/bench_shrec07_run.py", *(argv or sys.argv[1:])])})
    results = json.loads(args.out.read_text()) if args.out.is_file() else {}
    results[args.tag] = res
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"purity {res['purity']:.3f}  groups {res['groups']}")
    print(f"latent dims {res['latent_dims']} (solved {res['solved_latent_dims']})")
    for cat, ms in res["accuracy"].items():
        print(f"{cat:14s} " + "  ".join(f"{m} <=0.05 {v['within_0.05']:.3f} <=0.10 "
                                        f"{v['within_0.10']:.3f} ({v['pairs']} pairs)"
                                        for m, v in ms.items()))
    print(f"run {seconds} s, group seconds {res['group_seconds']}, refine "
          f"{res['refine_seconds']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
