"""Benchmark of the low-rank recovery (7): fast ADMM vs the paper's SDP-form ADMM.

Paper reference point (section 5, "Running time"): N = 30 shapes, K = 30 basis functions,
the recovery takes 196 s on one 3.2 GHz core.  Here, on one core, the same size: 60
correspondences per ordered pair on all 870 ordered pairs, 20 % outliers, planted
partial-similarity ground truth (presence 0.8, L = 36 latent functions: each shape keeps
~29 of its 30 basis directions, so X has rank 36 and every pair shares ~23).

Stages (one function each, results collected in one JSON document):

* ``paper_size``  -- admm (repeated; best and median) and sdp (one run, capped iterations)
  at the paper's size: wall time, iterations, time per iteration, objective, relative error
  of the recovered graph blocks against the planted maps.
* ``scaling``     -- admm wall time against N (default 10, 30, 60, 100).
* ``noisy``       -- admm at the paper's size with 1 % Gaussian noise on the inliers too
  (harder for ADMM; shows the nuclear-norm shrinkage).
* ``lambda``      -- admm over lam = default * {1/4 .. 4} at a smaller size.
* ``memory``      -- tracemalloc peak of one admm run at the paper's size.

Usage::

    taskset -c 0 python benchmarks/bench_recovery.py            # full run
    python benchmarks/bench_recovery.py --quick                 # small smoke run

Threads are pinned to one before numpy is imported (OMP/OPENBLAS/MKL_NUM_THREADS=1).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.network.data import PairCorrespondences, default_lambda  # noqa: E402
from fmapflow.network.recovery import graph_blocks, recover_maps  # noqa: E402
from fmapflow.synth.planted import planted_network  # noqa: E402

log = logging.getLogger("fmapflow.bench")

PAPER_SECONDS = 196.0


# ------------------------------------------------------------------------------------------
# Problems
# ------------------------------------------------------------------------------------------


def make_problem(
    n_shapes: int,
    *,
    K: int,
    m: int,
    latent: int,
    presence: float,
    outliers: float,
    noise: float = 0.0,
    seed: int = 0,
):
    """Planted network (complete graph) and its true graph blocks (P, K, K)."""
    net = planted_network(
        n_shapes, basis_size=K, latent_dim=latent, presence=presence, n_corr=m,
        outlier_fraction=outliers, seed=seed,
    )
    corr = net.corr
    if noise > 0:
        rng = np.random.default_rng(seed + 1)
        dn = np.linalg.norm(corr.D, axis=1, keepdims=True)
        D = corr.D + noise * dn * rng.standard_normal(corr.D.shape) / np.sqrt(corr.K)
        corr = PairCorrespondences(pairs=corr.pairs, C=corr.C, D=D,
                                   basis_sizes=corr.basis_sizes)
    truth = np.stack([net.map(i, j) for i, j in corr.pairs])
    return corr, truth


def map_error(X: np.ndarray, corr: PairCorrespondences, truth: np.ndarray) -> dict:
    """Relative Frobenius error of the graph blocks, and the best-scale shrinkage."""
    Xp = graph_blocks(X, corr)
    err = float(np.linalg.norm(Xp - truth) / np.linalg.norm(truth))
    denom = float(np.sum(Xp * Xp))
    scale = float(np.sum(Xp * truth) / denom) if denom > 0 else float("nan")
    return {"rel_error": err, "shrinkage": 1.0 - 1.0 / scale if denom > 0 else float("nan")}


def _summary(res, corr, truth) -> dict:
    out = {
        "seconds": res.time,
        "iterations": int(res.iterations),
        "seconds_per_iteration": res.time / max(res.iterations, 1),
        "converged": bool(res.converged),
        "objective": float(res.objective),
        "primal_residual": float(res.primal_residual),
        "dual_residual": float(res.dual_residual),
        "rank": None if res.rank is None else int(res.rank),
        "lam": float(res.lam),
    }
    out.update(map_error(res.X, corr, truth))
    return out


# ------------------------------------------------------------------------------------------
# Stages
# ------------------------------------------------------------------------------------------


def time_admm(
    corr, truth, *, lam: float, tol: float | None, repeats: int, precision: str
) -> dict:
    """admm ``repeats`` times; the summary of the fastest run plus best/median/all times."""
    runs = []
    for r in range(repeats):
        # CPU time too: on a shared core the wall time also counts other processes.
        c0 = time.process_time()
        res = recover_maps(corr, method="admm", lam=lam, tol=tol, precision=precision)
        runs.append(_summary(res, corr, truth))
        runs[-1]["cpu_seconds"] = time.process_time() - c0
        log.info("admm[%s] run %d: %.2f s, %d it, error %.2e", precision, r, res.time,
                 res.iterations, runs[-1]["rel_error"])
    times = [r["seconds"] for r in runs]
    out = dict(runs[int(np.argmin(times))])
    out.update(best_seconds=min(times), median_seconds=statistics.median(times),
               all_seconds=times, all_cpu_seconds=[r["cpu_seconds"] for r in runs],
               precision=precision)
    return out


def stage_paper_size(args) -> dict:
    corr, truth = make_problem(30, K=args.K, m=args.m, latent=args.latent,
                               presence=args.presence, outliers=args.outliers, seed=args.seed)
    # default_lambda is computed once, outside the timed solves (it is a property of the
    # input, and at this size it costs ~0.5 s of its own: a power iteration for
    # lambda_zero).
    t0 = time.perf_counter()
    lam = default_lambda(corr)
    t_lam = time.perf_counter() - t0
    out = {"N": 30, "K": args.K, "m": args.m, "pairs": int(corr.n_pairs),
           "paper_seconds": PAPER_SECONDS, "lam": lam, "default_lambda_seconds": t_lam}
    for key, precision in (("admm", "double"), ("admm_single", "single")):
        out[key] = time_admm(corr, truth, lam=lam, tol=args.tol, repeats=args.repeats,
                             precision=precision)
    admm = out["admm"]
    if not args.skip_sdp:
        c0 = time.process_time()
        res = recover_maps(corr, method="sdp", lam=lam, tol=args.tol,
                           max_iter=args.sdp_max_iter)
        sdp = _summary(res, corr, truth)
        sdp["cpu_seconds"] = time.process_time() - c0
        sdp["max_iter"] = args.sdp_max_iter
        sdp["objective_gap_vs_admm"] = (sdp["objective"] - admm["objective"]) / admm["objective"]
        sdp["mean_inner_iterations"] = float(np.mean(res.history["inner_iterations"]))
        out["sdp"] = sdp
        log.info("sdp: %.1f s, %d it (%.2f s/it), error %.2e", res.time, res.iterations,
                 sdp["seconds_per_iteration"], sdp["rel_error"])
    return out


def stage_scaling(args) -> list[dict]:
    rows = []
    for N in args.sizes:
        t0 = time.perf_counter()
        corr, truth = make_problem(N, K=args.K, m=args.m, latent=args.latent,
                                   presence=args.presence, outliers=args.outliers,
                                   seed=args.seed)
        t_gen = time.perf_counter() - t0
        lam = default_lambda(corr)
        c0 = time.process_time()
        res = recover_maps(corr, method="admm", lam=lam, tol=args.tol)
        cpu = time.process_time() - c0
        row = {"N": N, "dim": N * args.K, "pairs": int(corr.n_pairs),
               "generate_seconds": t_gen}
        row.update(_summary(res, corr, truth))
        row["cpu_seconds"] = cpu
        rows.append(row)
        log.info("N=%d: %.2f s, %d it, error %.2e", N, res.time, res.iterations,
                 row["rel_error"])
        del corr, truth, res
    return rows


def stage_noisy(args) -> dict:
    corr, truth = make_problem(30, K=args.K, m=args.m, latent=args.latent,
                               presence=args.presence, outliers=args.outliers,
                               noise=args.noise, seed=args.seed)
    res = recover_maps(corr, method="admm", lam=default_lambda(corr), tol=args.tol)
    out = {"noise": args.noise}
    out.update(_summary(res, corr, truth))
    s = np.linalg.svd(res.X, compute_uv=False)
    L = args.latent
    out["sigma_L_over_sigma_L+1"] = float(s[L - 1] / max(s[L], 1e-300))
    return out


def stage_lambda(args) -> list[dict]:
    N = args.lambda_n
    corr, truth = make_problem(N, K=args.K, m=args.m, latent=args.latent,
                               presence=args.presence, outliers=args.outliers, seed=args.seed)
    lam0 = default_lambda(corr)
    rows = []
    for f in (0.25, 0.5, 1.0, 2.0, 4.0):
        res = recover_maps(corr, method="admm", lam=f * lam0, tol=args.tol, max_iter=3000)
        row = {"N": N, "lam_factor": f}
        row.update(_summary(res, corr, truth))
        rows.append(row)
    return rows


def stage_memory(args) -> dict:
    corr, _ = make_problem(30, K=args.K, m=args.m, latent=args.latent,
                           presence=args.presence, outliers=args.outliers, seed=args.seed)
    input_mb = (corr.C.nbytes + corr.D.nbytes) / 2**20
    lam = default_lambda(corr)
    tracemalloc.start()
    recover_maps(corr, method="admm", lam=lam, tol=args.tol)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"admm_tracemalloc_peak_MB": peak / 2**20, "input_C_D_MB": input_mb}


# ------------------------------------------------------------------------------------------
# Driver
# ------------------------------------------------------------------------------------------


def print_table(res: dict) -> None:
    ps = res.get("paper_size")
    if ps:
        print(f"\nPaper size: N=30 K={ps['K']} m={ps['m']} pairs={ps['pairs']} "
              f"lam={ps['lam']:.4f} (paper: {ps['paper_seconds']:.0f} s; default_lambda "
              f"itself {ps['default_lambda_seconds']:.2f} s, not included)")
        print(f"{'method':8s} {'seconds':>9s} {'iters':>6s} {'s/iter':>8s} {'conv':>5s} "
              f"{'objective':>14s} {'map err':>9s} {'shrink':>9s}")
        for key in ("admm", "admm_single"):
            if key not in ps:
                continue
            a = ps[key]
            name = "admm" if key == "admm" else "admm f32"
            print(f"{name:8s} {a['best_seconds']:9.2f} {a['iterations']:6d} "
                  f"{a['seconds_per_iteration']:8.3f} {str(a['converged']):>5s} "
                  f"{a['objective']:14.6f} {a['rel_error']:9.2e} {a['shrinkage']:9.1e}"
                  f"   (best; median {a['median_seconds']:.2f} s of "
                  f"{len(a['all_seconds'])}; cpu {min(a['all_cpu_seconds']):.2f} s)")
        if "sdp" in ps:
            s = ps["sdp"]
            print(f"{'sdp':8s} {s['seconds']:9.2f} {s['iterations']:6d} "
                  f"{s['seconds_per_iteration']:8.3f} {str(s['converged']):>5s} "
                  f"{s['objective']:14.6f} {s['rel_error']:9.2e} {s['shrinkage']:9.1e}"
                  f"   (max_iter {s['max_iter']}; cpu {s['cpu_seconds']:.1f} s)")
    if res.get("scaling"):
        c = res["config"]
        print(f"\nadmm vs N (K={c['K']}, m={c['m']}, complete graph)")
        print(f"{'N':>5s} {'dim':>6s} {'pairs':>6s} {'seconds':>9s} {'cpu s':>8s} "
              f"{'iters':>6s} {'s/iter':>8s} {'map err':>9s} {'rank':>5s}")
        for r in res["scaling"]:
            print(f"{r['N']:5d} {r['dim']:6d} {r['pairs']:6d} {r['seconds']:9.2f} "
                  f"{r['cpu_seconds']:8.2f} {r['iterations']:6d} "
                  f"{r['seconds_per_iteration']:8.3f} {r['rel_error']:9.2e} {r['rank']:5d}")
    if res.get("noisy"):
        r = res["noisy"]
        print(f"\nnoisy inliers ({r['noise']:.0%}): {r['seconds']:.2f} s, {r['iterations']} it, "
              f"map err {r['rel_error']:.2e}, shrinkage {r['shrinkage']:.2e}, rank {r['rank']}, "
              f"sigma_L/sigma_L+1 {r['sigma_L_over_sigma_L+1']:.3g}")
    if res.get("lambda"):
        print("\nlambda sensitivity (admm)")
        for r in res["lambda"]:
            print(f"  lam x{r['lam_factor']:<5g} err {r['rel_error']:9.2e} rank {r['rank']:4d} "
                  f"it {r['iterations']:5d} conv {r['converged']}")
    if res.get("memory"):
        m = res["memory"]
        print(f"\nmemory: admm tracemalloc peak {m['admm_tracemalloc_peak_MB']:.0f} MB "
              f"(C and D inputs {m['input_C_D_MB']:.0f} MB); process max RSS "
              f"{res['max_rss_MB']:.0f} MB")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/recovery.json"))
    p.add_argument("--K", type=int, default=30)
    p.add_argument("--m", type=int, default=60, help="correspondences per ordered pair")
    p.add_argument("--latent", type=int, default=36)
    p.add_argument("--presence", type=float, default=0.8)
    p.add_argument("--outliers", type=float, default=0.2)
    p.add_argument("--noise", type=float, default=0.01, help="inlier noise of stage 'noisy'")
    p.add_argument("--tol", type=float, default=None,
                   help="stopping tolerance (default: each method's own, admm 1e-4, sdp 1e-5)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sdp-max-iter", type=int, default=60)
    p.add_argument("--sizes", type=int, nargs="*", default=[10, 30, 60, 100])
    p.add_argument("--lambda-n", type=int, default=20)
    p.add_argument("--stages", nargs="*",
                   default=["paper_size", "scaling", "noisy", "lambda", "memory"])
    p.add_argument("--skip-sdp", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true",
                   help="small smoke run (K=10, m=20, latent=12, N 10 and 20, sdp 5 it)")
    args = p.parse_args(argv)
    if args.quick:
        args.K, args.m, args.latent = 10, 20, 12
        args.sizes, args.sdp_max_iter, args.repeats, args.lambda_n = [10, 20], 5, 1, 10
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    stages = {"paper_size": stage_paper_size, "scaling": stage_scaling, "noisy": stage_noisy,
              "lambda": stage_lambda, "memory": stage_memory}
    result = {
        "benchmark": "recovery",
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "cpu_affinity": sorted(os.sched_getaffinity(0)),
            "threads": os.environ["OPENBLAS_NUM_THREADS"],
            "processor": platform.processor() or platform.machine(),
        },
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    for name in args.stages:
        t0 = time.perf_counter()
        result[name] = stages[name](args)
        log.info("stage %s: %.1f s", name, time.perf_counter() - t0)
    result["max_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print_table(result)
    print(f"\nwritten {args.out}")
    return result


if __name__ == "__main__":
    main()
