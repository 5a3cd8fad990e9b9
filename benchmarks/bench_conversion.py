"""Benchmark: point maps of the network by the embedding alone, guided, deformed, by parts.

Generated chairs (``fmapflow generate``; several seeds, two and three levels) are run with
the defaults (rigid matcher, or the one a case names; unrefined above one level) and
scored against the generator's ground truth (``fmapflow.demos.score.score_generated``:
random pairs within a level-1 group and across groups, Euclidean error / sqrt(target
area)).  Columns, all on the same pairs and vertices:

* ``network``: ``fmapflow transfer`` with its default conversion, parts here: the
  deformed map below, then each part of the source soup mapped box to box onto the target
  part it mostly lands in (:func:`fmapflow.maps.components.fit_components`);
* ``network (deformed)``: of the 20 target vertices nearest in the network's spectral
  embedding, the one nearest to the matcher's alignment of the vertex, bent onto the
  target within the network's shortlists (:func:`fmapflow.maps.deform.deform_prior`);
* ``network (guided)``: the same with the alignment as it is
  (:func:`fmapflow.maps.pointmap.guided_pointmap`);
* ``network (embedding)``: the nearest in the embedding alone (the first conversion);
* ``match``: the rigid matcher alone (``fmapflow match``), the network's input;
* ``pairwise (1)``: the least-squares map of the pair's own 60 matched samples.

It also times each conversion: one pair's dense map (every source vertex, warm caches),
and the transfers of 20 vertices of every ordered pair of 12 shapes on a freshly opened
store (as ``fmapflow view`` does).

Usage (one store per collection in ``--work``, reused when finished)::

    taskset -c 1 .venv/bin/python benchmarks/bench_conversion.py --work /tmp/fmf-conv \\
        --case 120:2:0 --case 120:2:7 --case 240:3:11
    taskset -c 1 .venv/bin/python benchmarks/bench_conversion.py --work /tmp/fmf-conv \\
        --case 60:2:5:upright --out benchmarks/results/conversion_upright.json

Writes ``benchmarks/results/conversion.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow import open_store  # noqa: E402
from fmapflow.demos.score import score_generated  # noqa: E402

METHODS = ("network", "network (embedding)", "match", "pairwise (1)", "network (guided)",
           "network (deformed)")
CONVERSIONS = ("embedding", "guided", "deformed", "parts")


def build(work: Path, count: int, levels: int, seed: int, group_size: int,
          matcher: str | None = None) -> Path:
    """Generate the collection and run it (skipped when the store is finished)."""
    exe = Path(sys.executable).with_name("fmapflow")
    coll = work / f"chairs_{count}_s{seed}"
    store = work / f"chairs_{count}_s{seed}_l{levels}{'_' + matcher if matcher else ''}.zarr"
    if not (coll / "manifest.json").is_file():
        subprocess.run([str(exe), "-q", "generate", "--count", str(count), "--seed", str(seed),
                        "--out", str(coll)], check=True)
    done = subprocess.run([str(exe), "-q", "status", "--store", str(store)],
                          capture_output=True).returncode == 0
    if not done:
        subprocess.run([str(exe), "-q", "run", "--input", str(coll / "shapes"), "--store",
                        str(store), "--levels", str(levels), "--group-size", str(group_size),
                        "--workers", "1", *(["--matcher", matcher] if matcher else [])],
                       check=True)
    return store


def pair_seconds(store: Path, repeats: int = 3) -> dict[str, float]:
    """Median wall time of one pair's dense map (all source vertices) per conversion."""
    st = open_store(store)
    a, b = st.ids[0], st.ids[-1]
    st.pointwise_map(a, b)  # warm the caches (bases, matcher data)
    out = {}
    for conv in CONVERSIONS:
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            st.pointwise_map(a, b, conversion=conv)
            t.append(time.perf_counter() - t0)
        out[conv] = float(np.median(t))
    return out


def sparse_seconds(store: Path, shapes: int = 12, vertices: int = 20) -> dict[str, float]:
    """Wall time of ``vertices`` transfers for every ordered pair of ``shapes`` shapes,
    per conversion, each on a freshly opened store."""
    out = {}
    for conv in CONVERSIONS:
        st = open_store(store)
        ids = st.ids[:shapes]
        t0 = time.perf_counter()
        for a in ids:
            v = st.vertex_ids(a)[:vertices]
            for b in ids:
                if a != b:
                    st.transfer(a, b, v, conversion=conv)
        out[conv] = time.perf_counter() - t0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/fmapflow-conversion"))
    ap.add_argument("--case", action="append", default=None,
                    metavar="COUNT:LEVELS:SEED[:MATCHER]",
                    help="a generated collection, its depth and optionally the matcher "
                    "(repeatable; default 120:2:0, 120:2:7 and 240:3:11, auto -> rigid)")
    ap.add_argument("--group-size", type=int, default=30)
    ap.add_argument("--pairs", type=int, default=100, help="random pairs per category")
    ap.add_argument("--vertices", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/conversion.json"))
    args = ap.parse_args(argv)
    cases = args.case or ["120:2:0", "120:2:7", "240:3:11"]
    args.work.mkdir(parents=True, exist_ok=True)
    results: dict = {"benchmark": "conversion", "pairs": args.pairs,
                     "vertices": args.vertices, "cases": {}}
    for case in cases:
        count, levels, seed, *matcher = case.split(":")
        count, levels, seed = int(count), int(levels), int(seed)
        gs = args.group_size if levels < 3 else min(args.group_size, 20)
        store = build(args.work, count, levels, seed, gs, matcher[0] if matcher else None)
        acc = score_generated(store, args.work / f"chairs_{count}_s{seed}" / "truth",
                              n_pairs=args.pairs, n_vertices=args.vertices, seed=0,
                              conversions=("guided", "deformed"))
        row: dict = {"count": count, "levels": levels, "seed": seed, "group_size": gs,
                     "conversion": open_store(store).point_conversion(), "accuracy": {}}
        print(f"{count} chairs, seed {seed}, {levels} levels (conversion "
              f"{row['conversion']}):")
        for cat, ms in acc.items():
            row["accuracy"][cat] = {m: {k: ms[m][k] for k in ("within_0.05", "within_0.10",
                                                                "median")}
                                    for m in METHODS if m in ms}
            net, emb, match = (ms[m]["within_0.10"] for m in METHODS[:3])
            row["accuracy"][cat]["network - match"] = net - match
            row["accuracy"][cat]["network - embedding"] = net - emb
            row["accuracy"][cat]["network - guided"] = (
                net - ms["network (guided)"]["within_0.10"])
            row["accuracy"][cat]["network - deformed"] = (
                net - ms["network (deformed)"]["within_0.10"])
            print(f"  {cat:14s} " + "  ".join(f"{m} {ms[m]['within_0.10']:.3f}/"
                                              f"{ms[m]['within_0.05']:.3f}"
                                              for m in METHODS if m in ms)
                  + f"   (within 0.10/0.05; network - match {net - match:+.3f})")
        row["pair_seconds"] = ps = pair_seconds(store)
        row["sparse_seconds"] = sp = sparse_seconds(store)
        print("  one dense pair map: " + ", ".join(f"{c} {ps[c]:.3f} s" for c in CONVERSIONS)
              + f" (guided x{ps['guided'] / ps['embedding']:.1f})")
        print("  20 vertices x 132 pairs, fresh store: "
              + ", ".join(f"{c} {sp[c]:.2f} s" for c in CONVERSIONS))
        results["cases"][case] = row
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
