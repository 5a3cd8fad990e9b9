"""Benchmark: the single-level algorithm at the paper's size, recovery (7) + extraction (8).

Planted partial-similarity network (N = 30, K = 30, 60 correspondences per ordered pair, all
870 ordered pairs, 20 % outliers, presence 0.8, L = 36), one core.  Times the default solver
(``admm``) and the paper's ``sdp`` ADMM in the same run, then latent extraction, and the map
error of the final network against the planted truth; then admm + extraction against N.

    taskset -c 0 .venv/bin/python benchmarks/bench_single_level.py [--quick] [--skip-sdp]

Paper (section 4.3): 196 s recovery + 64 s extraction at N = 30, K = 30 on one 3.2 GHz core.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.network.data import default_lambda  # noqa: E402
from fmapflow.network.latent import extract_latent  # noqa: E402
from fmapflow.network.recovery import recover_maps  # noqa: E402
from fmapflow.synth.planted import planted_network  # noqa: E402


def _map_error(Y, Yp, pn) -> float:
    N = pn.corr.n_shapes
    num = den = 0.0
    for i in range(N):
        for j in range(N):
            if i != j:
                T = pn.map(i, j)
                num += np.linalg.norm(Yp[j] @ Y[i] - T) ** 2
                den += np.linalg.norm(T) ** 2
    return float(np.sqrt(num / den))


def run_case(n: int, *, method: str, sdp_max_iter: int, seed: int) -> dict:
    pn = planted_network(
        n, basis_size=30, latent_dim=36, presence=0.8, n_corr=60, outlier_fraction=0.2,
        seed=seed,
    )
    lam = default_lambda(pn.corr)
    t0, c0 = time.perf_counter(), time.process_time()
    opts = {"max_iter": sdp_max_iter} if method == "sdp" else {}
    rec = recover_maps(pn.corr, lam=lam, method=method, **opts)
    t1, c1 = time.perf_counter(), time.process_time()
    lat = extract_latent(rec.X, pn.corr.basis_sizes)
    t2, c2 = time.perf_counter(), time.process_time()
    return {
        "N": n, "method": method, "pairs": pn.corr.n_pairs, "lam": lam,
        "recovery_seconds": t1 - t0, "recovery_cpu_seconds": c1 - c0,
        "recovery_iterations": rec.iterations, "recovery_converged": rec.converged,
        "extraction_seconds": t2 - t1, "extraction_cpu_seconds": c2 - c1,
        "extraction_iterations": lat.iterations,
        "latent_dim_found": lat.latent_dim, "latent_dim_planted": 36,
        "map_rel_error": _map_error(lat.Y, lat.Y_pinv, pn),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/single_level.json")
    ap.add_argument("--quick", action="store_true", help="N = 10, 30 only; no sdp")
    ap.add_argument("--skip-sdp", action="store_true")
    ap.add_argument("--sdp-max-iter", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = [run_case(30, method="admm", sdp_max_iter=0, seed=args.seed)]
    if not (args.quick or args.skip_sdp):
        rows.append(run_case(30, method="sdp", sdp_max_iter=args.sdp_max_iter, seed=args.seed))
    for n in (10, 60, 100) if not args.quick else (10,):
        rows.append(run_case(n, method="admm", sdp_max_iter=0, seed=args.seed))
    print(f"{'N':>4} {'method':>6} {'rec s':>8} {'cpu':>7} {'it':>5} {'ext s':>7} {'L':>4} "
          f"{'map err':>9}")
    for r in rows:
        print(f"{r['N']:>4} {r['method']:>6} {r['recovery_seconds']:8.2f} "
              f"{r['recovery_cpu_seconds']:7.2f} {r['recovery_iterations']:5d} "
              f"{r['extraction_seconds']:7.2f} {r['latent_dim_found']:4d} "
              f"{r['map_rel_error']:9.2e}")
    print("paper (N=30): recovery 196 s, extraction 64 s")
    out = {
        "benchmark": "single-level (7)+(8), planted, 20% outliers, K=30, m=60",
        "paper_seconds": {"recovery": 196.0, "extraction": 64.0},
        "python": platform.python_version(), "numpy": np.__version__,
        "affinity": sorted(os.sched_getaffinity(0)),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "cases": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
