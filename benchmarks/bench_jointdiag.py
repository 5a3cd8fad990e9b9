"""Benchmark: joint diagonalization (the un-mixing of (9)) at growing latent dimension L.

``fmapflow.network.jointdiag.joint_diagonalize`` applies each round of disjoint Jacobi
rotations either as one dense product (``update="dense"``, O(N L^3) per round, O(N L^4)
per sweep) or as 2 x 2 updates of the touched rows (``update="pairs"``, O(N L^3) per
sweep).  On N nearly jointly diagonalizable symmetric matrices (a common rotation of
random diagonals plus 1e-3 symmetric noise), without the warm start, this prints seconds
per sweep of both (the dense one only up to ``--dense-max``), their ratio, and checks that
both give the same rotation.

Then the plateau rule (``rtol``): on matrices far from jointly diagonalizable, the shape
of an upper level's padded latent spaces (``--plateau-l`` = 184, ``--plateau-n`` = 30, a
common rotation of random diagonals plus ``--plateau-noise`` symmetric noise), sweeps,
seconds and the final off-diagonal objective with the default stopping rules against the
``tol`` rule alone (``rtol=0``, up to ``max_sweeps`` = 100).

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


def problem(L: int, N: int, seed: int = 0, noise: float = 1e-3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.normal(size=(L, L)))[0]
    out = []
    for _ in range(N):
        E = noise * rng.normal(size=(L, L))
        out.append(Q @ np.diag(rng.random(L)) @ Q.T + E + E.T)
    return np.stack(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[40, 115, 300])
    ap.add_argument("--n", type=int, default=6, help="matrices (shapes)")
    ap.add_argument("--sweeps", type=int, default=5, help="sweeps timed per run")
    ap.add_argument("--dense-max", type=int, default=300)
    ap.add_argument("--plateau-l", type=int, default=184)
    ap.add_argument("--plateau-n", type=int, default=30)
    ap.add_argument("--plateau-noise", type=float, default=0.1)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/jointdiag.json"))
    args = ap.parse_args(argv)
    rows = []
    for L in args.sizes:
        A = problem(L, args.n)
        res = {}
        for upd in ("pairs", "dense") if L <= args.dense_max else ("pairs",):
            t0 = time.perf_counter()
            O, sweeps = joint_diagonalize(A, update=upd, warm_start=False, tol=0.0,
                                          rtol=0.0, max_sweeps=args.sweeps)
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
    plateau = None
    if args.plateau_l:
        A = problem(args.plateau_l, args.plateau_n, seed=1, noise=args.plateau_noise)

        def off(O):
            B = O.T[None] @ A @ O[None]
            return float(np.sum(B**2) - np.sum(np.einsum("nii->ni", B) ** 2))

        plateau = {"L": args.plateau_l, "N": args.plateau_n, "noise": args.plateau_noise,
                   "off_start": off(np.eye(args.plateau_l))}
        for name, kw in (("tol rule alone (rtol=0)", {"rtol": 0.0}), ("default", {})):
            t0 = time.perf_counter()
            O, sweeps = joint_diagonalize(A, **kw)
            plateau[name] = {"sweeps": sweeps, "seconds": time.perf_counter() - t0,
                             "off": off(O)}
            print(name, json.dumps(plateau[name]), flush=True)
        a, b = plateau["default"], plateau["tol rule alone (rtol=0)"]
        plateau["time_ratio"] = a["seconds"] / b["seconds"]
        plateau["objective_ratio"] = a["off"] / b["off"]
        print(f"plateau rule: {a['sweeps']} sweeps against {b['sweeps']}, time x"
              f"{plateau['time_ratio']:.2f}, objective x{plateau['objective_ratio']:.4f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "jointdiag", "rows": rows,
                                    "plateau": plateau}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
