"""Benchmark: co-segmentation (paper section 5.1) on COSEG chairs, generated chairs, SHREC'07.

For every collection a map network is built with ``fmapflow run`` (``--workers 1``, into
``--work``; an existing finished store there is reused), then co-segmented twice on the
same inputs (:mod:`fmapflow.apps.coseg`):

* ``refined`` (the default of ``fmapflow coseg``): the groups of (14), then the consistent
  latent span split by spatial coherence (joint clustering of the heat-smoothed face
  indicators of all shapes in the latent space, silhouette-chosen number of clusters,
  instance merging), MRF (15)-(17) with area-weighted unaries and length-weighted (17);
* ``subspaces``: the paper's 5.1 as written (labels = the groups of (14), unary (16)), on
  the same weighted MRF.

Figures:

* ``coseg_chairs`` (``DATA/coseg_chairs``, 22 chairs, ground truth labels 1-3): the
  fraction of surface area labelled right after the best one-to-one label matching over
  the whole collection (the paper's Table 1 measure, :func:`coseg_accuracy`), per shape
  and mean; also with a matching per shape (forgives inconsistent labels).  The ground
  truth is checked for consistency first: the labels are ranked on every shape by the
  area-weighted mean height (+Y) of their faces; shapes whose ranking differs from the
  majority's are listed (``gt_convention``), and the accuracy is given both on the labels
  as distributed and with those shapes' labels mapped onto the majority convention by
  the ranking (``accuracy_gt_harmonized``).  Networks with ``--matcher upright`` (support
  surfaces aligned, heights warped), ``--matcher rigid`` (similarity alignment) and the
  automatic matcher (spectral: these are manifold meshes), see ``--matchers``.
* ``generated_chairs``: ``--gen-count`` chairs of ``fmapflow generate`` (seed ``--gen-seed``),
  accuracy against the generator's part labels (7 kinds of parts); networks with the
  matchers of ``--gen-matchers`` (rigid and upright).
* ``shrec07`` (``DATA/shrec07``, classes of ``--shrec-classes``): the Rand index of our
  labels against each human segmentation of the Princeton benchmark (Chen et al. 2009),
  area-weighted over face pairs, averaged over the segmentations and shapes; reported as
  ``rand_index`` and as the benchmark's error ``1 - RI``.

Time per stage: network (``fmapflow run``; only when built by this run), inputs (bases,
meshes, face coefficients, adjacency), co-segmentation per method.

Usage (pinned low priority, one worker)::

    nice -n 19 env OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_coseg.py
    nice -n 19 env OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_coseg.py \\
        --skip shrec07 --work /tmp/coseg-bench
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fmapflow.apps.coseg import cosegment  # noqa: E402
from fmapflow.apps.coseg_io import coseg_network, shape_coseg_inputs  # noqa: E402
from fmapflow.apps.explore import LATENT_CHOICES  # noqa: E402
from fmapflow.evaluation.datasets import read_seg  # noqa: E402
from fmapflow.evaluation.metrics import coseg_accuracy, coseg_label_matching  # noqa: E402
from fmapflow.maps.registry import matcher_names  # noqa: E402
from fmapflow.workflow.stored import open_store  # noqa: E402

METHODS = ["refined", "refined-exclusive", "subspaces"]  # set from --methods


# ---------------------------------------------------------------------------------------------
# networks and inputs
# ---------------------------------------------------------------------------------------------


def _finished(store: Path) -> bool:
    try:
        open_store(store).network  # noqa: B018 - raises when the run is unfinished
    except Exception:  # noqa: BLE001 - any failure means "build it"
        return False
    return True


RUN_ARGS: list[str] = []  # --run-args
LATENT = ["coarse"]  # --latent


def build_network(input_dir: Path, store: Path, *, extra: list[str], build: bool) -> dict:
    """``fmapflow run --workers 1`` unless a finished store is there; returns timing."""
    if _finished(store):
        return {"store": str(store), "built": False, "seconds": None}
    if not build:
        raise SystemExit(f"{store} is missing or unfinished (run without --no-build)")
    exe = Path(sys.executable).with_name("fmapflow")
    cmd = [str(exe), "-q", "run", "--input", str(input_dir), "--store", str(store),
           "--workers", "1", *extra, *RUN_ARGS]
    print("  $", " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return {"store": str(store), "built": True, "seconds": round(time.perf_counter() - t0, 1),
            "command": " ".join(cmd[1:])}


def load_inputs(store: Path) -> tuple:
    """(net, ids, inputs, seconds) of a finished store."""
    st = open_store(store)
    net = coseg_network(st, LATENT[0])  # as `fmapflow coseg --latent`
    ids = [str(s) for s in net.shape_ids]
    t0 = time.perf_counter()
    inputs = [shape_coseg_inputs(st, sid, size=net.K) for sid in ids]
    return net, ids, inputs, time.perf_counter() - t0


def segment(net, inputs, method: str, **options):
    """Co-segment with ``method``; (result, seconds).  ``"refined-exclusive"`` is the
    refined method with ``merge_exclusive=True``."""
    t0 = time.perf_counter()
    if method == "refined-exclusive":
        method, options = "refined", {**options, "merge_exclusive": True}
    res = cosegment(
        net, [d["coeffs"] for d in inputs], [d["edges"] for d in inputs],
        [d["weights"] for d in inputs], method=method, evals=[d["evals"] for d in inputs],
        face_areas=[d["areas"] for d in inputs], edge_lengths=[d["lengths"] for d in inputs],
        **options)
    return res, time.perf_counter() - t0


def _clean(values: np.ndarray, inp: dict) -> np.ndarray:
    """Per-file-face values -> per cleaned face (the faces the labels are on)."""
    src = inp["source_face_ids"]
    return np.asarray(values) if src is None else np.asarray(values)[np.asarray(src)]


def _method_summary(res, seconds: float) -> dict:
    return {"n_parts": res.n_parts, "parts": res.parts,
            "n_groups_14": len(res.groups),
            "silhouette": {str(k): round(v, 4) for k, v in
                           (res.info or {}).get("silhouette", {}).items()},
            "seconds": round(seconds, 2)}


# ---------------------------------------------------------------------------------------------
# scores
# ---------------------------------------------------------------------------------------------


def harmonize_by_height(truth: list[np.ndarray], inputs: list[dict], ids: list[str]):
    """Detect shapes whose ground-truth label convention differs from the majority.

    Labels are ranked on every shape by the area-weighted mean +Y of their faces; the most
    common ranking (over shapes holding every label) is the reference; a shape with all
    labels and another ranking is relabelled onto the reference by rank.  Returns the
    harmonized labels and {id: mapping} of the shapes changed."""
    labs = np.unique(np.concatenate(truth))
    ranks = {}
    for s, (t, inp) in enumerate(zip(truth, inputs, strict=True)):
        c = inp["vertices"][inp["faces"]].mean(axis=1)[:, 1]
        a = inp["areas"]
        if all((t == k).any() for k in labs):
            h = [float((a[t == k] * c[t == k]).sum() / a[t == k].sum()) for k in labs]
            ranks[s] = tuple(labs[np.argsort(h)].tolist())
    if not ranks:
        return truth, {}
    vals, counts = np.unique(np.array(list(ranks.values())), axis=0, return_counts=True)
    ref = tuple(vals[np.argmax(counts)].tolist())
    out, changed = list(truth), {}
    for s, r in ranks.items():
        if r != ref:
            m = {int(a): int(b) for a, b in zip(r, ref, strict=True)}
            out[s] = np.vectorize(m.get)(truth[s])
            changed[ids[s]] = {str(a): b for a, b in m.items()}
    return out, changed


def accuracy_report(labels, truth, areas, ids) -> dict:
    per = [coseg_accuracy([labels[s]], [truth[s]], [areas[s]]) for s in range(len(ids))]
    # per shape under the *global* matching: score each shape with the collection's matching
    match, *_ = coseg_label_matching(labels, truth, areas)
    glob = []
    for s in range(len(ids)):
        mapped = np.array([match.get(int(v), -10**9) for v in labels[s]])
        glob.append(float(areas[s][mapped == truth[s]].sum() / areas[s].sum()))
    return {
        "accuracy": round(coseg_accuracy(labels, truth, areas), 4),
        "accuracy_per_shape_matching": round(
            coseg_accuracy(labels, truth, areas, per_shape=True), 4),
        "per_shape": {sid: round(v, 4) for sid, v in zip(ids, glob, strict=True)},
        "per_shape_own_matching": {sid: round(v, 4) for sid, v in zip(ids, per, strict=True)},
        "label_matching": {str(k): v for k, v in match.items()},
    }


def rand_index(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    """Area-weighted Rand index of two face labellings (pairs drawn by area, with
    replacement): P(both put the pair together) + P(both put it apart)."""
    w = np.asarray(w, dtype=float) / np.sum(w)
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    M = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(M, (ai, bi), w)
    same_a = float((M.sum(axis=1) ** 2).sum())
    same_b = float((M.sum(axis=0) ** 2).sum())
    both = float((M**2).sum())
    return 1.0 - same_a - same_b + 2.0 * both


# ---------------------------------------------------------------------------------------------
# collections
# ---------------------------------------------------------------------------------------------


def bench_coseg_chairs(data: Path, work: Path, *, matchers, build, options) -> dict:
    root = data / "coseg_chairs"
    out = {"n_shapes": None, "networks": {}}
    for matcher in matchers:
        store = work / f"coseg_chairs_{matcher}.zarr"
        extra = [] if matcher == "auto" else ["--matcher", matcher]
        print(f"coseg_chairs, matcher {matcher}", flush=True)
        net_t = build_network(root / "shapes", store, extra=extra, build=build)
        net, ids, inputs, t_in = load_inputs(store)
        truth = [_clean(read_seg(root / "gt" / f"{sid}.seg"), inp)
                 for sid, inp in zip(ids, inputs, strict=True)]
        areas = [d["areas"] for d in inputs]
        harm, changed = harmonize_by_height(truth, inputs, ids)
        entry = {"network": net_t, "latent_dim": int(net.Y.shape[1]),
                 "seconds_inputs": round(t_in, 2), "gt_convention": {
                     "shapes_with_other_convention": changed,
                     "rule": "labels ranked by area-weighted mean +Y; majority ranking"}}
        for method in METHODS:
            res, sec = segment(net, inputs, method, **options)
            m = _method_summary(res, sec)
            m["as_distributed"] = accuracy_report(res.labels, truth, areas, ids)
            m["gt_harmonized"] = accuracy_report(res.labels, harm, areas, ids)
            entry[method] = m
            print(f"  {method:9s} parts {res.n_parts}: accuracy "
                  f"{m['as_distributed']['accuracy']:.3f} (gt harmonized "
                  f"{m['gt_harmonized']['accuracy']:.3f}; per-shape matching "
                  f"{m['as_distributed']['accuracy_per_shape_matching']:.3f})  {sec:.1f} s",
                  flush=True)
        out["n_shapes"] = len(ids)
        out["networks"][matcher] = entry
    return out


def bench_generated(work: Path, *, count, seed, matchers, build, options) -> dict:
    from fmapflow.synth.collection import write_collection

    coll = work / f"gen_chairs_{count}_s{seed}"
    t0 = time.perf_counter()
    write_collection(coll, family="chairs", count=count, seed=seed)
    t_gen = time.perf_counter() - t0
    out = {"n_shapes": count, "seed": seed, "seconds_generate": round(t_gen, 2),
           "networks": {}}
    for matcher in matchers:
        # the rigid store keeps its old name (auto resolves to rigid on these soups)
        suffix = "" if matcher in ("auto", "rigid") else f"_{matcher}"
        store = work / f"gen_chairs_{count}_s{seed}{suffix}.zarr"
        extra = [] if matcher == "auto" else ["--matcher", matcher]
        print(f"generated chairs ({count}, seed {seed}), matcher {matcher}", flush=True)
        net_t = build_network(coll / "shapes", store, extra=extra, build=build)
        net, ids, inputs, t_in = load_inputs(store)
        truth = [_clean(read_seg(coll / "labels" / f"{sid}.seg"), inp)
                 for sid, inp in zip(ids, inputs, strict=True)]
        areas = [d["areas"] for d in inputs]
        entry = {"n_shapes": len(ids), "network": net_t, "latent_dim": int(net.Y.shape[1]),
                 "seconds_inputs": round(t_in, 2),
                 "true_labels": sorted(int(v) for v in np.unique(np.concatenate(truth)))}
        for method in METHODS:
            res, sec = segment(net, inputs, method, **options)
            m = _method_summary(res, sec)
            m.update(accuracy_report(res.labels, truth, areas, ids))
            entry[method] = m
            print(f"  {method:9s} parts {res.n_parts}: accuracy {m['accuracy']:.3f} "
                  f"(per-shape matching {m['accuracy_per_shape_matching']:.3f})  {sec:.1f} s",
                  flush=True)
        out["networks"][matcher] = entry
    return out


def bench_shrec(data: Path, work: Path, *, classes, build, options, forced_parts=()) -> dict:
    out = {}
    for cls in classes:
        root = data / "shrec07" / cls
        store = work / f"shrec_{cls}.zarr"
        print(f"shrec07 {cls}", flush=True)
        net_t = build_network(root, store, extra=[], build=build)
        net, ids, inputs, t_in = load_inputs(store)
        areas = [d["areas"] for d in inputs]
        human = []
        for sid, inp in zip(ids, inputs, strict=True):
            files = sorted((root / sid / "seg").glob("*.seg"))
            human.append([_clean(read_seg(f), inp) for f in files])
        entry = {"n_shapes": len(ids), "network": net_t, "latent_dim": int(net.Y.shape[1]),
                 "seconds_inputs": round(t_in, 2),
                 "human_segmentations": int(sum(len(h) for h in human))}
        runs = [(m, m, {}) for m in METHODS]
        runs += [(f"refined-parts-{k}", "refined", {"n_parts": k}) for k in forced_parts]
        for method, how, extra in runs:
            res, sec = segment(net, inputs, how, **options, **extra)
            per = {}
            for s, sid in enumerate(ids):
                ri = [rand_index(res.labels[s], h, areas[s]) for h in human[s]]
                per[sid] = round(float(np.mean(ri)), 4)
            ri_mean = float(np.mean(list(per.values())))
            m = _method_summary(res, sec)
            m.update({"rand_index": round(ri_mean, 4), "one_minus_rand_index":
                      round(1 - ri_mean, 4), "per_shape_rand_index": per,
                      "segments_per_shape": round(float(np.mean(
                          [len(np.unique(lab)) for lab in res.labels])), 2)})
            entry[method] = m
            print(f"  {method:9s} parts {res.n_parts}: Rand index {ri_mean:.3f} "
                  f"(1 - RI = {1 - ri_mean:.3f})  {sec:.1f} s", flush=True)
        # reference: every shape one segment
        one = float(np.mean([np.mean([rand_index(np.zeros(len(h0), int), h, areas[s])
                                      for h in human[s]])
                             for s, h0 in enumerate(h[0] for h in human)]))
        entry["one_segment_rand_index"] = round(one, 4)
        out[cls] = entry
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                   help="benchmark data folder (default ../shared/data beside the repo)")
    p.add_argument("--work", type=Path, default=Path("/tmp/fmapflow-coseg-bench"),
                   help="stores and generated collections (reused when finished)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "coseg.json")
    p.add_argument("--skip", nargs="*", default=[],
                   choices=["coseg_chairs", "generated", "shrec07"])
    p.add_argument("--matchers", nargs="+", default=["upright", "rigid", "auto"],
                   choices=["auto", *matcher_names()],
                   help="matchers of the coseg_chairs networks (default upright, rigid and "
                   "auto)")
    p.add_argument("--gen-matchers", nargs="+", default=["rigid", "upright"],
                   choices=["auto", *matcher_names()],
                   help="matchers of the generated chairs' networks (default rigid, upright)")
    p.add_argument("--run-args", default="",
                   help="extra options of every `fmapflow run`, e.g. '--refine-size 60'")
    p.add_argument("--gen-count", type=int, default=24)
    p.add_argument("--gen-seed", type=int, default=0)
    p.add_argument("--shrec-classes", nargs="+",
                   default=["human", "fourleg", "armadillo", "airplane"])
    p.add_argument("--shrec-parts", type=int, nargs="*", default=[5],
                   help="SHREC'07 also with the number of parts forced to these "
                   "(refined-parts-N; default 5)")
    p.add_argument("--no-build", action="store_true",
                   help="fail instead of running `fmapflow run` for a missing store")
    p.add_argument("--methods", nargs="+", default=["refined", "refined-exclusive",
                                                    "subspaces"],
                   choices=["refined", "refined-exclusive", "subspaces"],
                   help="co-segmentation methods to run (default all three; "
                   "refined-exclusive also merges parts that are variants of one part on "
                   "different shapes, fmapflow coseg --merge-exclusive)")
    p.add_argument("--merge-effect", type=float, default=0.4,
                   help="max_effect of merge_instances (Cohen's d of the signatures)")
    p.add_argument("--merge-area-ratio", type=float, default=0.35,
                   help="max_area_ratio of merge_instances (median |log area ratio|)")
    p.add_argument("--max-parts", type=int, default=8)
    p.add_argument("--merge-on", choices=["mrf", "nearest"], default="mrf",
                   help="statistics of instance merging: MRF segments or nearest prototypes")
    p.add_argument("--heat", type=float, default=8.0)
    p.add_argument("--latent", choices=list(LATENT_CHOICES), default="coarse",
                   help="a refined network's latent functions read (fmapflow coseg --latent)")
    p.add_argument("--min-silhouette", type=float, default=None,
                   help="the one-part floor of the refined method (default: cosegment's)")
    args = p.parse_args(argv)
    RUN_ARGS.extend(args.run_args.split())
    METHODS[:] = args.methods
    LATENT[:] = [args.latent]
    args.work.mkdir(parents=True, exist_ok=True)
    options = {"merge_effect": args.merge_effect,
               "merge_area_ratio": args.merge_area_ratio, "merge_on": args.merge_on,
               "max_parts": args.max_parts,
               "heat": args.heat}
    if args.min_silhouette is not None:
        options["min_silhouette"] = args.min_silhouette
    build = not args.no_build
    doc = {"benchmark": "coseg", "data": str(args.data), "work": str(args.work),
           "command": " ".join(sys.argv), "options": options, "latent": args.latent,
           "methods": {"refined": "(14) groups, then spatial splitting of the consistent "
                       "latent span, instance merging, MRF (15)-(17) (fmapflow coseg "
                       "default)", "refined-exclusive": "refined, then parts that are "
                       "variants of one part on different shapes merged (--merge-exclusive)",
                       "subspaces": "the paper's 5.1 as written"},
           "machine": {"python": platform.python_version(), "node": platform.node()}}
    t0 = time.perf_counter()
    if "coseg_chairs" not in args.skip:
        doc["coseg_chairs"] = bench_coseg_chairs(args.data, args.work, matchers=args.matchers,
                                                 build=build, options=options)
    if "generated" not in args.skip:
        doc["generated_chairs"] = bench_generated(args.work, count=args.gen_count,
                                                  seed=args.gen_seed,
                                                  matchers=args.gen_matchers, build=build,
                                                  options=options)
    if "shrec07" not in args.skip:
        doc["shrec07"] = bench_shrec(args.data, args.work, classes=args.shrec_classes,
                                     build=build, options=options,
                                     forced_parts=args.shrec_parts)
    doc["seconds_total"] = round(time.perf_counter() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
