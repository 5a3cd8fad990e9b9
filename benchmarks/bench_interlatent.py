"""Benchmark of the inter-latent initial map, problem (12) (paper section 3.2).

Planted problems at the paper's size: K = 30 basis functions, m = 60 correspondences per
shape pair, L_k = L_l = 30 latent dimensions, P = 10, 30, 60 sampled pairs (the paper uses
60), D from (11) with 1 % Gaussian noise and 20 % outlier columns.  Times one core.

* irls at P = 10, 30, 60 (``--repeat`` runs; best and median), warm-started too;
* cvxpy with Clarabel and with SCS at P = 10 (one run each; the baseline), objective gap
  relative to irls;
* the multi-level run's structure (``structured``): 8 source x 8 target shapes, P = 60
  sampled pairs, A_p = Y_j^+ of the target (8 distinct A's), K = 30, L_k = L_l = 40
  (Y_j is L x K, not orthonormal), m = 60, 20 % outliers, 1 % noise (and noise-free);
  the old path (ungrouped A's, dense (L_l L_k)^2 normal matrix and Cholesky:
  ``linear_solver="cholesky"``, ``target=arange(P)``) against the new default (grouped
  A's, matrix-free PCG) in the same run, with the time ratio.

Usage::

    taskset -c 0 python benchmarks/bench_interlatent.py          # full run (~3 min)
    python benchmarks/bench_interlatent.py --quick               # no cvxpy, P = 10 only
    taskset -c 0 python benchmarks/bench_interlatent.py --structured-only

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


def structured(*, L=40, K=30, m=60, S=8, T=8, P=60, outliers=0.2, noise=0.01, seed=0):
    """(12) as in the multi-level run: returns stacked (A, B, D), Xbar, target."""
    rng = np.random.default_rng(seed)

    def latent():
        Q, _ = np.linalg.qr(rng.standard_normal((L, K)))
        return Q * rng.uniform(0.5, 2.0, K)

    Xbar = rng.standard_normal((L, L)) / np.sqrt(L)
    Yp = np.stack([np.linalg.pinv(latent()) for _ in range(T)])
    Ys = np.stack([latent() for _ in range(S)])
    pairs = np.array([(a, b) for a in range(S) for b in range(T)])
    pairs = pairs[np.sort(rng.choice(len(pairs), P, replace=False))]
    src, tgt = pairs[:, 0], pairs[:, 1]
    B = Ys[src] @ rng.standard_normal((P, K, m))
    A = Yp[tgt]
    D = A @ Xbar @ B + noise * rng.standard_normal((P, K, m))
    bad = rng.random((P, m)) < outliers
    D = np.where(bad[:, None, :], rng.standard_normal(D.shape) * np.sqrt(K), D)
    return A, B, D, Xbar, tgt


def run_structured(repeat, dense_repeat):
    """Old dense path vs the new default on the run-structured problem."""
    out = {}
    for noise in (0.01, 0.0):
        A, B, D, Xbar, _ = structured(noise=noise)
        P = A.shape[0]
        old = [
            interlatent_map(A, B, D, target=np.arange(P), linear_solver="cholesky")
            for _ in range(dense_repeat)
        ]
        new = [interlatent_map(A, B, D) for _ in range(repeat)]
        o, n = old[0], new[0]
        row = {
            "old_dense": {
                "seconds_best": min(x.seconds for x in old),
                "iterations": o.iterations, "converged": o.converged,
                "objective": o.objective, "gap": o.gap, "groups": o.groups,
            },
            "new_default": {
                "seconds_best": min(x.seconds for x in new),
                "seconds_median": statistics.median(x.seconds for x in new),
                "iterations": n.iterations, "cg_iterations": n.cg_iterations,
                "converged": n.converged, "objective": n.objective, "gap": n.gap,
                "groups": n.groups,
            },
            "objective_rel_diff_new_vs_old": (n.objective - o.objective) / o.objective,
            "max_abs_X_diff_new_vs_old": float(np.abs(n.X - o.X).max()),
            "max_abs_error_vs_planted_new": float(np.abs(n.X - Xbar).max()),
        }
        row["speedup_old_over_new"] = (
            row["old_dense"]["seconds_best"] / row["new_default"]["seconds_best"]
        )
        out[f"noise{noise:g}"] = row
    return out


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
    ap.add_argument("--structured-only", action="store_true",
                    help="only the run-structured old-vs-new comparison")
    args = ap.parse_args(argv)

    sizes = [] if args.structured_only else [10] if args.quick else [10, 30, 60]
    doc = {
        "problem": "planted (12): K=30, L=30, m=60, 20% outliers, 1% noise",
        "machine": {"python": platform.python_version(), "processor": platform.processor()},
        "irls": {},
        "cvxpy": {},
        "structured_problem": (
            "8 sources x 8 targets, P=60 pairs, 8 distinct A_p = Y_j^+, K=30, L_k=L_l=40, "
            "m=60, 20% outliers; old = target=arange(P), linear_solver='cholesky'; new = "
            "defaults (grouped A, PCG); both with the default tol"
        ),
        "structured": {},
    }
    doc["structured"] = st = run_structured(args.repeat, max(1, min(args.repeat, 3)))
    print(f"{'structured':<16}{'old s':>9}{'it':>4}{'new s':>9}{'it':>4}{'CG':>5}"
          f"{'ratio':>8}{'obj new-old':>13}")
    for key, row in st.items():
        o, n = row["old_dense"], row["new_default"]
        print(
            f"{key:<16}{o['seconds_best']:>9.3f}{o['iterations']:>4}"
            f"{n['seconds_best']:>9.3f}{n['iterations']:>4}{n['cg_iterations']:>5}"
            f"{row['speedup_old_over_new']:>8.1f}{row['objective_rel_diff_new_vs_old']:>+13.1e}"
        )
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
    if not (args.quick or args.structured_only):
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
