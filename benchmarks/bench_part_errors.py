"""Benchmark: where the parts conversion's errors are, part by part, on generated chairs.

For random shape pairs of a finished run on a generated collection (within a level-1
group and across groups, the pairs of ``bench_conversion.py`` for the same seed), every
source vertex with a true image is scored against the generator's ground truth
(:func:`fmapflow.synth.chairs.true_correspondence`; error / sqrt(target area)).  Per
generator part label (seat, back, leg, ...) it prints:

* ``share``: the part's fraction of the scored points;
* ``deformed`` / ``parts``: fraction within the tolerance of the deformed map and of the
  parts conversion (:func:`fmapflow.workflow.conversion.parts_map`);
* ``fitted``: fraction the component fit moved;
* ``right part``: fraction whose parts image lies in the connected component of the true
  image (the component choice was right);
* ``oracle``: the parts conversion with every source component that has over half of its
  true images in one target component fitted onto *that* component, with the same box
  map in the same frame, no intruder rule (:func:`fmapflow.maps.components.fit_components`
  fed the true images): how much a better component choice could gain, against how much
  the box map itself loses.

Usage::

    taskset -c 1 .venv/bin/python benchmarks/bench_part_errors.py \\
        --store S.zarr --collection COLLECTION_DIR --pairs 40

Writes ``benchmarks/results/part_errors.json`` (``--out``).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow import open_store  # noqa: E402
from fmapflow.demos.score import sample_pairs  # noqa: E402
from fmapflow.maps.components import fit_components  # noqa: E402
from fmapflow.synth.catalog import PART_LABELS  # noqa: E402
from fmapflow.synth.chairs import true_correspondence  # noqa: E402
from fmapflow.synth.collection import load_truth  # noqa: E402
from fmapflow.workflow.conversion import parts_map  # noqa: E402


def pair_rows(st, truth_dir: Path, source: str, target: str) -> dict[str, np.ndarray]:
    """Per scored source vertex: part label, errors of the three maps, fitted, right part."""
    S, T = load_truth(truth_dir / f"{source}.npz"), load_truth(truth_dir / f"{target}.npz")
    true = true_correspondence(S, T)[st.vertex_ids(source)]
    keep = true >= 0
    src, tgt = st.checked_mesh(source), st.checked_mesh(target)
    pm = parts_map(st, source, target)
    tr = np.zeros(true.size, dtype=np.int64)
    tr[keep] = tgt.map_vertex_ids(true[keep])
    # oracle: the true images choose the target components; the box map is the conversion's
    oracle, moved = fit_components(pm.positions, pm.points, np.where(keep, tr, -1),
                                   src.part_labels, tgt.part_labels, share=0.5 + 1e-9,
                                   body_share=1.0, similar=None, box_positions=pm.placed)
    oracle = np.where(moved, oracle, pm.image)

    def err(image):
        return np.linalg.norm(pm.points[np.maximum(image, 0)] - pm.points[tr], axis=1) / pm.unit

    labels = tgt.part_labels
    return {"part": S["part"][st.vertex_ids(source)][keep],
            "deformed": err(pm.deformed)[keep], "parts": err(pm.image)[keep],
            "oracle": err(oracle)[keep], "fitted": pm.fitted[keep],
            "right": (labels[np.maximum(pm.image, 0)] == labels[tr])[keep]}


def summarize(rows: list[dict], tol: float) -> dict:
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    n = cat["part"].size

    def block(m):
        within = {k: float(np.mean(cat[k][m] <= tol)) for k in ("deformed", "parts", "oracle")}
        return {"share": float(m.sum() / n), **within,
                "fitted": float(cat["fitted"][m].mean()),
                "right part": float(cat["right"][m].mean()),
                "loss": float(np.sum(m & (cat["parts"] > tol)) / n)}

    out = {"all": block(np.ones(n, dtype=bool)), "points": int(n), "pairs": len(rows),
           "per pair (parts)": sorted(float(np.mean(r["parts"] <= tol)) for r in rows)}
    out["parts"] = {PART_LABELS.get(int(p), str(p)): block(cat["part"] == p)
                    for p in np.unique(cat["part"])}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", type=Path, required=True, help="a finished run of the collection")
    ap.add_argument("--collection", type=Path, required=True,
                    help="the generated collection (fmapflow generate), with its truth/ folder")
    ap.add_argument("--pairs", type=int, default=40, help="random pairs per category")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tolerance", type=float, default=0.10)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/part_errors.json"))
    args = ap.parse_args(argv)
    st = open_store(args.store)
    t0 = time.perf_counter()
    report = {"store": str(args.store), "tolerance": args.tolerance, "categories": {}}
    for cat, pairs in sample_pairs(st, args.pairs, np.random.default_rng(args.seed)).items():
        rows = [pair_rows(st, args.collection / "truth", s, t) for s, t in pairs]
        rows = [r for r in rows if r["part"].size]
        if not rows:
            continue
        res = report["categories"][cat] = summarize(rows, args.tolerance)
        a = res["all"]
        print(f"{cat}: {res['pairs']} pairs, {res['points']} points; within {args.tolerance}: "
              f"deformed {a['deformed']:.3f}, parts {a['parts']:.3f}, oracle {a['oracle']:.3f}; "
              f"fitted {a['fitted']:.2f}, right part {a['right part']:.2f}")
        print(f"  {'part':9s} {'share':>6s} {'deformed':>9s} {'parts':>6s} {'oracle':>7s} "
              f"{'fitted':>7s} {'right part':>10s} {'loss':>6s}")
        for name, b in res["parts"].items():
            print(f"  {name:9s} {b['share']:6.3f} {b['deformed']:9.3f} {b['parts']:6.3f} "
                  f"{b['oracle']:7.3f} {b['fitted']:7.2f} {b['right part']:10.2f} "
                  f"{b['loss']:6.3f}")
    report["seconds"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out} ({report['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
