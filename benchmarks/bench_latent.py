"""Benchmark latent basis extraction (paper section 3.1, eq. 8-9) on planted networks.

X* = 0.95 * (exact planted map matrix) + Gaussian noise, i.e. what a nuclear-norm recovery
of (7) returns on a clean collection.  Timed single-threaded: the BLAS thread variables are
set before numpy is imported.  Run pinned to one core, e.g.::

    taskset -c 1 .venv/bin/python benchmarks/bench_latent.py

Paper reference point: 64 s for N = 30 shapes, K = 30 (single-level extraction).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.network.latent import extract_latent, initial_latent  # noqa: E402
from fmapflow.synth.planted import planted_network  # noqa: E402


def planted_X(N: int, K: int, L: int, presence: float, spread: float, seed: int):
    net = planted_network(
        N, basis_size=K, latent_dim=L, presence=presence, row_scale_spread=spread,
        seed=seed, n_corr=2,
    )
    X = np.linalg.pinv(net.Y).reshape(N * K, L) @ np.swapaxes(net.Y, 0, 1).reshape(L, N * K)
    return net, X


def map_error(res, X: np.ndarray, N: int, K: int) -> tuple[float, float]:
    """Mean and max over pairs of ||Y_j^+ Y_i - X_ij|| / ||X_ij|| (absolute for zero maps)."""
    M = res.Y_pinv.reshape(N * K, -1) @ np.swapaxes(res.Y, 0, 1).reshape(res.latent_dim, -1)
    E = np.sqrt((((M - X) ** 2).reshape(N, K, N, K)).sum((1, 3)))
    T = np.sqrt(((X**2).reshape(N, K, N, K)).sum((1, 3)))
    rel = np.where(T > 1e-9, E / np.maximum(T, 1e-9), E)
    return float(rel.mean()), float(rel.max())


def same_support(S: np.ndarray, T: np.ndarray) -> bool:
    return sorted(map(tuple, S.T.astype(int))) == sorted(map(tuple, T.T.astype(int)))


def run_case(N, K, L, *, presence, spread, shrink, noise, repeats, init, seed):
    net, X = planted_X(N, K, L, presence, spread, seed)
    Xs = shrink * X + noise * np.random.default_rng(seed + 1).standard_normal(X.shape)
    ks = np.full(N, K)
    times, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = extract_latent(Xs, ks, init=init)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    initial_latent(Xs, ks)
    t_svd = time.perf_counter() - t0
    tracemalloc.start()
    extract_latent(Xs, ks, init=init)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    err_mean, err_max = map_error(res, X, N, K)
    # The input's own error, for scale: the extraction should not be worse than X*.
    E_in = np.sqrt((((Xs - X) ** 2).reshape(N, K, N, K)).sum((1, 3)))
    T = np.sqrt(((X**2).reshape(N, K, N, K)).sum((1, 3)))
    err_in = float(np.mean(np.where(T > 1e-9, E_in / np.maximum(T, 1e-9), E_in)))
    return {
        "N": N, "K": K, "L_planted": L, "presence": presence, "row_scale_spread": spread,
        "shrink": shrink, "noise": noise, "init": init,
        "time_best_s": min(times), "time_median_s": statistics.median(times),
        "times_s": times, "time_initial_svd_s": t_svd,
        "latent_dim_found": res.latent_dim, "iterations": res.iterations,
        "converged": res.converged, "objective_final": float(res.objective[-1]),
        "map_rel_error_mean": err_mean, "map_rel_error_max": err_max,
        "input_rel_error_mean": err_in,
        "support_correct": same_support(res.support, net.support),
        "ranks_correct": bool(np.array_equal(res.ranks, net.support.sum(1))),
        "peak_traced_memory_mb": peak / 1e6,
        "X_matrix_mb": Xs.nbytes / 1e6,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 60, 100], help="N values")
    ap.add_argument("--basis-size", type=int, default=30, help="K")
    ap.add_argument("--latent-dim", type=int, default=36, help="planted L")
    ap.add_argument("--presence", type=float, default=0.8)
    ap.add_argument("--spread", type=float, default=0.3, help="row_scale_spread")
    ap.add_argument("--shrink", type=float, default=0.95)
    ap.add_argument("--noise", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--init", choices=["jd", "svd"], default="jd")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--output", type=Path, default=Path("benchmarks/results/latent.json"))
    args = ap.parse_args(argv)

    cases = []
    for N in args.sizes:
        row = run_case(
            N, args.basis_size, args.latent_dim, presence=args.presence, spread=args.spread,
            shrink=args.shrink, noise=args.noise, repeats=args.repeats, init=args.init,
            seed=args.seed,
        )
        cases.append(row)
        print(
            f"N={N:4d}  L={row['latent_dim_found']:3d}  best {row['time_best_s']:.3f}s  "
            f"median {row['time_median_s']:.3f}s  it={row['iterations']:2d}  "
            f"err={row['map_rel_error_mean']:.2e} (input {row['input_rel_error_mean']:.2e})  "
            f"support={row['support_correct']}  peak={row['peak_traced_memory_mb']:.0f}MB"
        )
    out = {
        "benchmark": "latent basis extraction (eq. 8-9), planted X* = shrink*X + noise",
        "paper_reference": "64 s for N=30, K=30",
        "threads": 1,
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.processor() or platform.machine(),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "cases": cases,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
