"""Benchmark of the inter-latent initial map, problem (12) (paper section 3.2).

Planted problems at the paper's size: K = 30 basis functions, m = 60 correspondences per
shape pair, L_k = L_l = 30 latent dimensions, P = 10, 30, 60 sampled pairs (the paper uses
60), D from (11) with 1 % Gaussian noise and 20 % outlier columns.  Times one core.

* irls at P = 10, 30, 60 (``--repeat`` runs; best and median), warm-started too;
* cvxpy with Clarabel and with SCS at P = 10 (one run each; the baseline), objective gap
  relative to irls.

Usage::

    taskset -c 0 python benchmarks/bench_interlatent.py          # full run (~3 min)
    python benchmarks/bench_interlatent.py --quick               # no cvxpy, P = 10 only

Writes ``benchmarks/results/interlatent.json``.  Threads are pinned to one before numpy is
imported.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from fmapflow.network.interlatent import interlatent_map, interlatent_problem  # noqa: E402


def planted(*, P, K=30, L=30, m=60, outliers=0.2, noise=0.01, seed=0):
    """Planted (12): orthonormal-row Y's, planted Xbar, D from (11) + noise + outliers."""
    rng = np.random.default_rng(seed)

    def orth_rows():
        Q, _ = np.linalg.qr(rng.standard_normal((K, K)))
        return Q[:, :L].T

    Xbar = rng.standard_normal((L, L)) / np.sqrt(L)
    Yp = np.stack([orth_rows().T for _ in range(P)])
    Ys = np.stack([orth_rows() for _ in range(P)])
    C = rng.standard_normal((P, K, m))
    D = Yp @ Xbar @ Ys @ C + noise * rng.standard_normal((P, K, m))
    bad = rng.random((P, m)) < outliers
    D = np.where(bad[:, None, :], rng.standard_normal(D.shape) * np.sqrt(L), D)
    return (*interlatent_problem(Yp, Ys, C, D), Xbar)


def run_irls(A, B, D, Xbar, repeat):
    runs = [interlatent_map(A, B, D) for _ in range(repeat)]
    r = runs[0]
    # Warm start from the solution of another sample of pairs of the same group pair.
    A2, B2, D2, _ = planted(P=A.shape[0], seed=99)
    other = interlatent_map(A2, B2, D2)
    warm = [interlatent_map(A, B, D, x0=other.X) for _ in range(repeat)]
    return r, {
        "seconds_best": min(x.seconds for x in runs),
        "seconds_median": statistics.median(x.seconds for x in runs),
        "iterations": r.iterations,
        "converged": r.converged,
        "objective": r.objective,
        "gap": r.gap,
        "max_abs_error_vs_planted": float(np.abs(r.X - Xbar).max()),
        "warm_seconds_best": min(x.seconds for x in warm),
        "warm_iterations": warm[0].iterations,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="P = 10 only, no cvxpy")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-clarabel", action="store_true", help="skip the slow Clarabel run")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "interlatent.json"))
    args = ap.parse_args(argv)

    sizes = [10] if args.quick else [10, 30, 60]
    doc = {
        "problem": "planted (12): K=30, L=30, m=60, 20% outliers, 1% noise",
        "machine": {"python": platform.python_version(), "processor": platform.processor()},
        "irls": {},
        "cvxpy": {},
    }
    print(f"{'method':<16}{'P':>4}{'seconds':>10}{'iters':>7}{'objective':>18}{'rel gap':>11}")
    base = {}
    for P in sizes:
        A, B, D, Xbar = planted(P=P)
        r, row = run_irls(A, B, D, Xbar, args.repeat)
        base[P] = (A, B, D, r)
        doc["irls"][str(P)] = row
        print(
            f"{'irls':<16}{P:>4}{row['seconds_best']:>10.3f}{row['iterations']:>7}"
            f"{row['objective']:>18.10g}{row['gap']:>11.2e}"
            f"   (warm: {row['warm_seconds_best']:.3f} s, {row['warm_iterations']} it)"
        )
    if not args.quick:
        A, B, D, r = base[10]
        for solver in ("SCS", "CLARABEL"):
            if solver == "CLARABEL" and args.no_clarabel:
                continue
            for tol in ((1e-6, 1e-9) if solver == "SCS" else (1e-9,)):
                c = interlatent_map(A, B, D, method="cvxpy", solver=solver, tol=tol)
                rel = (c.objective - r.objective) / r.objective
                key = f"{solver.lower()}_tol{tol:g}"
                doc["cvxpy"][key] = {
                    "P": 10,
                    "seconds": c.seconds,
                    "iterations": c.iterations,
                    "objective": c.objective,
                    "objective_rel_diff_vs_irls": rel,
                    "max_abs_X_diff_vs_irls": float(np.abs(c.X - r.X).max()),
                    "speedup_irls": c.seconds / doc["irls"]["10"]["seconds_best"],
                }
                print(
                    f"{'cvxpy/' + key:<16}{10:>4}{c.seconds:>10.2f}{c.iterations:>7}"
                    f"{c.objective:>18.10g}   obj - irls: {rel:+.2e}"
                )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
