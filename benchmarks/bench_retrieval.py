"""Benchmark: ROI retrieval by shape differences (paper 5.2, Figure 10) at 8401 shapes.

Builds a random latent network of ``--shapes`` shapes (L x K latent maps with exact
pseudo-inverses; only N, L and K matter for the cost) and times, per query,

* ``roi_retrieval`` (eq. (20) vectorized over all shapes: two passes over ``Y^+``), for the
  area measure (H = I) and for per-shape inner products (N K x K matrices, the
  mean-curvature option of the paper);
* the baseline from the same run: forming each network difference operator ``D_qj``
  explicitly (:func:`fmapflow.apps.differences.network_difference`) and applying it, on a
  subset of shapes, extrapolated to all (and checked to give the same scores);
* optionally the whole ``fmapflow explore retrieve`` path on a finished store
  (``--store``: opening the network from Zarr, the region function, the ranking).

Writes ``results/retrieval.json``.  Example::

    .venv/bin/python benchmarks/bench_retrieval.py --shapes 8401 --latent 48
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.apps.differences import network_difference, roi_retrieval  # noqa: E402
from fmapflow.network.mapnet import MapNetwork  # noqa: E402

RESULTS = Path(__file__).parent / "results"


def random_network(n: int, L: int, K: int, seed: int = 0) -> MapNetwork:
    """Latent maps with a random rank-min(L, K) structure and their exact pseudo-inverses."""
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((n, L, K)) / np.sqrt(L)
    Yp = np.linalg.pinv(Y)
    return MapNetwork(Y=Y, Y_pinv=Yp, basis_sizes=np.full(n, K),
                      shape_ids=[f"s{i:05d}" for i in range(n)])


def _median_time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", type=int, default=8401)
    ap.add_argument("--latent", type=int, default=48, help="latent dimension L")
    ap.add_argument("--basis", type=int, default=30, help="basis size K")
    ap.add_argument("--queries", type=int, default=5)
    ap.add_argument("--baseline-shapes", type=int, default=300,
                    help="shapes the explicit-operator baseline is timed on (extrapolated)")
    ap.add_argument("--store", default=None,
                    help="a finished run's store: also time `explore.retrieve` end to end")
    ap.add_argument("--out", default=str(RESULTS / "retrieval.json"))
    args = ap.parse_args()

    t0 = time.perf_counter()
    net = random_network(args.shapes, args.latent, args.basis)
    build = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    K = args.basis
    H = np.eye(K)[None] + 0.1 * rng.standard_normal((args.shapes, K, K))
    H = H @ np.swapaxes(H, 1, 2)  # symmetric positive definite per-shape measures
    queries = rng.choice(args.shapes, args.queries, replace=False)
    g = rng.standard_normal(K)

    area, weighted = [], []
    for q in queries:
        t, _ = _median_time(lambda q=q: roi_retrieval(net, None, int(q), g, top=10), 3)
        area.append(t)
        t, _ = _median_time(lambda q=q: roi_retrieval(net, H, int(q), g, top=10), 3)
        weighted.append(t)

    # baseline: explicit D_qj per shape, on a subset; same scores required
    q = int(queries[0])
    sub = [j for j in range(min(args.baseline_shapes + 1, args.shapes)) if j != q]
    t1 = time.perf_counter()
    explicit = np.array([np.linalg.norm(network_difference(net, None, q, j) @ g - g)
                         for j in sub])
    per_shape = (time.perf_counter() - t1) / len(sub)
    fast = roi_retrieval(net, None, q, g, exclude_query=False)
    fast_scores = np.empty(args.shapes)
    fast_scores[fast.order] = fast.scores
    agree = float(np.max(np.abs(fast_scores[sub] - explicit)
                         / np.maximum(np.abs(explicit), 1e-12)))

    result = {
        "benchmark": "retrieval",
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "note": "2-core shared box; one BLAS thread"},
        "shapes": args.shapes, "latent_dim": args.latent, "basis_size": K,
        "network_build_seconds": build,
        "query_seconds_area": {"median": statistics.median(area), "max": max(area)},
        "query_seconds_per_shape_H": {"median": statistics.median(weighted),
                                      "max": max(weighted)},
        "baseline_explicit_operators": {
            "seconds_per_shape": per_shape,
            "extrapolated_query_seconds": per_shape * (args.shapes - 1),
            "timed_on_shapes": len(sub),
        },
        "speedup_vs_explicit": per_shape * (args.shapes - 1) / statistics.median(area),
        "max_relative_score_difference": agree,
    }
    if args.store:
        from fmapflow.apps.explore import retrieve
        from fmapflow.workflow.access import open_network

        t2 = time.perf_counter()
        real = open_network(args.store, verify=False)
        opened = time.perf_counter() - t2
        qid = real.shape_ids[0]
        t3 = time.perf_counter()
        res = retrieve(args.store, qid, None, top=10)
        result["store"] = {"path": str(args.store), "shapes": real.n_shapes,
                           "latent_dim": real.latent_dim, "open_seconds": opened,
                           "retrieve_seconds": time.perf_counter() - t3,
                           "retrieve_stages": res["seconds"]}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
