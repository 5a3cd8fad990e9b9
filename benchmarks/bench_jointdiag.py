"""Benchmark: joint diagonalization (the un-mixing of (9)) at growing latent dimension L.

``fmapflow.network.jointdiag.joint_diagonalize`` applies each round of disjoint Jacobi
rotations either as one dense product (``update="dense"``, O(N L^3) per round, O(N L^4)
per sweep) or as 2 x 2 updates of the touched rows (``update="pairs"``, O(N L^3) per
sweep).  On N nearly jointly diagonalizable symmetric matrices (a common rotation of
random diagonals plus 1e-3 symmetric noise), without the warm start, this prints seconds
per sweep of both (the dense one only up to ``--dense-max``), their ratio, and checks that
both give the same rotation.

    taskset -c 0 .venv/bin/python benchmarks/bench_jointdiag.py

Writes ``benchmarks/results/jointdiag.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from fmapflow.network.jointdiag import joint_diagonalize  # noqa: E402


def problem(L: int, N: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.normal(size=(L, L)))[0]
    out = []
    for _ in range(N):
        E = 1e-3 * rng.normal(size=(L, L))
        out.append(Q @ np.diag(rng.random(L)) @ Q.T + E + E.T)
    return np.stack(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[40, 115, 300])
    ap.add_argument("--n", type=int, default=6, help="matrices (shapes)")
    ap.add_argument("--sweeps", type=int, default=5, help="sweeps timed per run")
    ap.add_argument("--dense-max", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/jointdiag.json"))
    args = ap.parse_args(argv)
    rows = []
    for L in args.sizes:
        A = problem(L, args.n)
        res = {}
        for upd in ("pairs", "dense") if L <= args.dense_max else ("pairs",):
            t0 = time.perf_counter()
            O, sweeps = joint_diagonalize(A, update=upd, warm_start=False, tol=0.0,
                                          max_sweeps=args.sweeps)
            res[upd] = (O, (time.perf_counter() - t0) / sweeps)
        row = {"L": L, "N": args.n, "pairs_s_per_sweep": res["pairs"][1]}
        if "dense" in res:
            row["dense_s_per_sweep"] = res["dense"][1]
            row["dense_over_pairs"] = res["dense"][1] / res["pairs"][1]
            row["max_rotation_difference"] = float(np.abs(res["dense"][0]
                                                          - res["pairs"][0]).max())
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                          for k, v in row.items()}), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "jointdiag", "rows": rows}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
