"""Benchmark: the upright matcher against the rigid one, same pairs, same samples.

Initial sample correspondences of every ordered pair (:func:`fmapflow.maps.initial.match_samples`)
with ``matcher="rigid"`` (similarity alignment, the baseline) and ``matcher="upright"``
(:mod:`fmapflow.maps.upright`: support surfaces aligned, horizontal similarity x monotone
height warp), on:

* ``coseg_chairs`` (``DATA/coseg_chairs``, 22 chairs with stools and bar chairs): the
  fraction of samples whose image lies on the same ground-truth part.  The part labels are
  compared by their *height rank* on each shape (area-weighted mean height of the label's
  faces; legs < seat < back), which also unifies the shapes whose files number the parts
  the other way round (see ``bench_coseg.py``); a stool's seat ranks with the chairs' seats.
  Per shape: the mean over its pairs as source.
* ``generated`` (``--gen-count`` chairs of ``fmapflow generate``, seed ``--gen-seed``): the
  fraction of samples mapped onto the right part, and within 0.10 of the true image
  (Euclidean / sqrt(target area)), samples whose part is absent on the target left out.

Times: wall time of ``match_samples`` over all pairs after the per-shape set-up, per pair.
On the COSEG chairs the per-pair reference implementation of the upright model
(:func:`fmapflow.maps.upright.align_upright`, alignment only) is timed and scored too.
Usage (one core)::

    taskset -c 1 .venv/bin/python benchmarks/bench_upright.py
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fmapflow.evaluation.datasets import coseg_chairs  # noqa: E402
from fmapflow.geometry import load_shape, sample_vertices, shape_from_arrays  # noqa: E402
from fmapflow.maps.initial import match_samples, prepare_matching  # noqa: E402
from fmapflow.maps.upright import align_upright  # noqa: E402
from fmapflow.synth.chairs import generate_shape, true_correspondence  # noqa: E402

MATCHERS = ("rigid", "upright")


def _match(shapes, samples, matcher):
    data = [prepare_matching(s, m, matcher=matcher, seed=0)
            for s, m in zip(shapes, samples, strict=True)]
    n = len(shapes)
    pairs = np.array([(i, j) for i in range(n) for j in range(n) if i != j])
    t0 = time.perf_counter()
    M = match_samples(data, pairs)
    return pairs, M, time.perf_counter() - t0


def height_rank_labels(shape, face_labels) -> np.ndarray:
    """Per-vertex label as its height rank on the shape (0 = lowest part)."""
    V, F = np.asarray(shape.vertices), np.asarray(shape.faces)
    y, area = V[F].mean(axis=1)[:, 1], shape.face_areas
    labels = np.unique(face_labels)
    mean_h = [np.average(y[face_labels == lab], weights=area[face_labels == lab])
              for lab in labels]
    rank = np.empty(labels.max() + 1, dtype=np.int64)
    rank[labels[np.argsort(mean_h)]] = np.arange(len(labels))
    out = np.zeros(shape.n_vertices, dtype=np.int64)
    out[F.ravel()] = np.repeat(rank[face_labels], 3)
    return out


def bench_coseg(data: Path) -> dict:
    coll = coseg_chairs(data)
    shapes = [load_shape(p, shape_id=i) for i, p in zip(coll.ids, coll.mesh_paths, strict=True)]
    for s, lab in zip(shapes, coll.labels, strict=True):
        if s.n_faces != len(lab):
            raise SystemExit(f"{s.id}: cleaning changed the face count; cannot score labels")
    vlab = [height_rank_labels(s, lab) for s, lab in zip(shapes, coll.labels, strict=True)]
    samples = [sample_vertices(s, 60, seed=0) for s in shapes]
    out = {"n_shapes": len(shapes), "n_pairs": len(shapes) * (len(shapes) - 1)}
    for matcher in MATCHERS:
        pairs, M, sec = _match(shapes, samples, matcher)
        agree = np.full((len(shapes), len(shapes)), np.nan)
        for (i, j), m in zip(pairs, M, strict=True):
            ok = m >= 0
            agree[i, j] = np.mean(vlab[i][samples[i][ok]] == vlab[j][m[ok]])
        per = {coll.ids[i]: round(float(np.nanmean(agree[i])), 3) for i in range(len(shapes))}
        out[matcher] = {"label_agreement": round(float(np.nanmean(agree)), 4),
                        "per_shape_as_source": per, "seconds": round(sec, 2),
                        "ms_per_pair": round(1e3 * sec / len(pairs), 1)}
        print(f"coseg_chairs {matcher:8s} label agreement {np.nanmean(agree):.3f}  "
              f"{1e3 * sec / len(pairs):.1f} ms/pair", flush=True)
    # the per-pair reference implementation (k-d trees, lsq_linear) of the same model
    rig = [prepare_matching(s, m, matcher="upright", seed=0).payload
           for s, m in zip(shapes, samples, strict=True)]
    t0 = time.perf_counter()
    als = [align_upright(rig[i], rig[j])[0] for i, j in pairs]
    sec = time.perf_counter() - t0
    agree = [np.mean(vlab[i][samples[i]] == vlab[j][rig[j].vertex_tree.query(
        a.apply(rig[i].sample_points))[1]]) for (i, j), a in zip(pairs, als, strict=True)]
    out["upright_reference"] = {"label_agreement": round(float(np.mean(agree)), 4),
                                "seconds": round(sec, 2),
                                "ms_per_pair": round(1e3 * sec / len(pairs), 1),
                                "note": "align_upright per pair, alignment only"}
    print(f"coseg_chairs upright reference (align_upright) label agreement "
          f"{np.mean(agree):.3f}  {1e3 * sec / len(pairs):.1f} ms/pair", flush=True)
    return out


def bench_generated(count: int, seed: int) -> dict:
    gens = [generate_shape("chairs", i, seed=seed) for i in range(count)]
    shapes = [shape_from_arrays(g.vertices, g.faces, shape_id=g.id) for g in gens]
    samples = [sample_vertices(s, 60, seed=0) for s in shapes]
    out = {"n_shapes": count, "seed": seed, "n_pairs": count * (count - 1)}
    for matcher in MATCHERS:
        pairs, M, sec = _match(shapes, samples, matcher)
        right = within = total = 0
        for (i, j), m in zip(pairs, M, strict=True):
            truth = true_correspondence(gens[i], gens[j], vertices=samples[i])
            has = (truth >= 0) & (m >= 0)
            part = gens[i].vertex_part[samples[i][has]]
            right += int(np.sum(gens[j].vertex_part[m[has]] == part))
            err = np.linalg.norm(gens[j].vertices[m[has]] - gens[j].vertices[truth[has]], axis=1)
            within += int(np.sum(err / np.sqrt(shapes[j].area) <= 0.10))
            total += int(has.sum())
        out[matcher] = {"part_accuracy": round(right / total, 4),
                        "within_0.10": round(within / total, 4), "seconds": round(sec, 2),
                        "ms_per_pair": round(1e3 * sec / len(pairs), 1)}
        print(f"generated    {matcher:8s} part accuracy {right / total:.3f}, within 0.10 "
              f"{within / total:.3f}  {1e3 * sec / len(pairs):.1f} ms/pair", flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                   help="benchmark data folder (default ../shared/data beside the repo)")
    p.add_argument("--gen-count", type=int, default=24)
    p.add_argument("--gen-seed", type=int, default=0)
    p.add_argument("--skip", nargs="*", default=[], choices=["coseg_chairs", "generated"])
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "upright.json")
    args = p.parse_args(argv)
    doc = {"benchmark": "upright", "command": " ".join(sys.argv),
           "machine": {"python": platform.python_version(), "node": platform.node(),
                       "cpus": os.cpu_count()}}
    if "coseg_chairs" not in args.skip:
        doc["coseg_chairs"] = bench_coseg(args.data)
    if "generated" not in args.skip:
        doc["generated"] = bench_generated(args.gen_count, args.gen_seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
