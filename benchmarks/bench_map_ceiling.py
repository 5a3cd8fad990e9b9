"""Benchmark: how good can a K-dimensional functional map be on generated chairs?

For random pairs of a generated collection (``fmapflow generate``, chairs by default) the
generator's *true* dense correspondence is fitted by least squares in the shapes' reduced
bases (the kNN graph-Laplacian bases a run computes for these polygon soups, K = 30, 60,
100), and the fitted map is converted back to a point map by spectral nearest neighbours
(``fmapflow transfer --conversion embedding``) and by the guided conversion, which picks of
the 20 nearest the vertex nearest to the rigid matcher's image (``--conversion guided``,
the default of unrefined rigid runs).  That is the best any network of K x K functional
maps can give with each conversion: its ceiling.  Beside it, on the same
pairs and vertices, the rigid matcher's own dense map (``fmapflow match``) and the K = 30
least-squares fit of the matcher's 60 sample correspondences (what the network is fed).

Errors are Euclidean / sqrt(target area) at random source vertices with a true image;
figures are the fractions within 0.05 and 0.10, the measure of ``fmapflow demo``.

Usage::

    taskset -c 1 .venv/bin/python benchmarks/bench_map_ceiling.py --count 40 --pairs 30

Writes ``benchmarks/results/map_ceiling.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.config import Config  # noqa: E402
from fmapflow.geometry import compute_basis, load_shape, sample_vertices  # noqa: E402
from fmapflow.maps.correspondence import least_squares_map  # noqa: E402
from fmapflow.maps.functional import point_correspondences  # noqa: E402
from fmapflow.maps.initial import dense_maps, match_samples, prepare_matching  # noqa: E402
from fmapflow.maps.pointmap import fmap_to_pointmap, guided_pointmap  # noqa: E402
from fmapflow.synth.chairs import true_correspondence  # noqa: E402
from fmapflow.synth.collection import load_truth, write_collection  # noqa: E402

SIZES = (30, 60, 100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="chairs")
    ap.add_argument("--count", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--vertices", type=int, default=300)
    ap.add_argument("--out", default="benchmarks/results/map_ceiling.json")
    args = ap.parse_args(argv)
    cfg = Config()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_collection(root, family=args.family, count=args.count, seed=args.seed)
        man = json.loads((root / "manifest.json").read_text())["shapes"]
        ids = sorted(man)
        cache: dict[str, dict] = {}

        def shape(sid: str) -> dict:
            if sid not in cache:
                s = load_shape(root / man[sid]["shape"], shape_id=sid)
                b = compute_basis(s, k=max(SIZES), seed=cfg.seed, knn=cfg.knn,
                                  max_points=cfg.basis_points)
                smp = sample_vertices(s, cfg.samples)
                cache[sid] = {"shape": s, "evecs": np.asarray(b.evecs[: s.n_vertices]),
                              "basis30": b, "samples": smp,
                              "md": prepare_matching(s, smp, matcher="rigid", seed=cfg.seed),
                              "truth": load_truth(root / man[sid]["truth"])}
            return cache[sid]

        hits: dict[str, list[np.ndarray]] = {f"ceiling K={k}": [] for k in SIZES}
        hits.update({f"ceiling K={k}, guided": [] for k in SIZES})
        hits.update({"match (dense)": [], "LSQ of 60 matched samples, K=30": []})
        for _ in range(args.pairs):
            a, b = rng.choice(len(ids), 2, replace=False)
            S, T = shape(ids[a]), shape(ids[b])
            sv = S["shape"].source_vertex_ids
            tv = T["shape"].source_vertex_ids
            file_s = np.arange(S["shape"].n_vertices) if sv is None else sv
            row_of_t = {int(v): r for r, v in enumerate(
                np.arange(T["shape"].n_vertices) if tv is None else tv)}
            true = true_correspondence(S["truth"], T["truth"])
            img = np.array([row_of_t.get(int(true[v]), -1) for v in file_s])
            have = np.flatnonzero(img >= 0)
            rows = rng.choice(have, min(args.vertices, have.size), replace=False)
            P = T["shape"].vertices
            scale = np.sqrt(T["shape"].area)

            def err(pred, rows=rows, img=img, P=P, scale=scale):
                return np.linalg.norm(P[pred] - P[img[rows]], axis=1) / scale

            md = [S["md"], T["md"]]
            dense = dense_maps(md, np.array([[0, 1]]), vertices=[rows])[0]
            prior = np.where((dense >= 0)[:, None], P[np.maximum(dense, 0)], np.nan)
            for k in SIZES:
                Es, Et = S["evecs"][:, :k], T["evecs"][:, :k]
                X = np.linalg.lstsq(Es[have], Et[img[have]], rcond=None)[0].T
                hits[f"ceiling K={k}"].append(err(fmap_to_pointmap(X, Es[rows], Et,
                                                                   method="nn")))
                hits[f"ceiling K={k}, guided"].append(err(guided_pointmap(
                    Es[rows] @ X.T, Et, prior, P)))
            hits["match (dense)"].append(err(np.maximum(dense, 0)))
            m = match_samples(md, np.array([[0, 1]]))[0]
            k0 = cfg.basis_size
            b30 = [replace(x["basis30"], evecs=x["basis30"].evecs[:, :k0],
                           evals=x["basis30"].evals[:k0]) for x in (S, T)]
            C, D = point_correspondences(b30[0], b30[1], S["samples"], np.asarray(m),
                                         missing="drop")
            X = least_squares_map(C, D)
            hits["LSQ of 60 matched samples, K=30"].append(err(fmap_to_pointmap(
                X, S["evecs"][rows, :30], T["evecs"][:, :30], method="nn")))
    out = {"benchmark": "map_ceiling", "family": args.family, "count": args.count,
           "pairs": args.pairs, "vertices": args.vertices, "methods": {}}
    for name, es in hits.items():
        e = np.concatenate(es)
        out["methods"][name] = {"within_0.05": float(np.mean(e <= 0.05)),
                                "within_0.10": float(np.mean(e <= 0.10))}
        print(f"{name:34s} within 0.05 {np.mean(e <= 0.05):.3f}   within 0.10 "
              f"{np.mean(e <= 0.10):.3f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
