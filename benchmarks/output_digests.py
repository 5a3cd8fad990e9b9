"""Digests of what users get out of fmapflow, to show that a refactoring changed nothing.

Runs the public commands as a user would and hashes their outputs:

- ``fmapflow run`` on a generated collection (default 120 chairs, 2 levels, 2 workers),
  then ``fmapflow transfer`` of every vertex of a fixed, seeded list of shape pairs (same
  group and across groups): one SHA-256 per pair over the printed target ids;
- ``fmapflow solve`` (paper's ADMM default) on a planted network written as ``CORR.npz``:
  the SHA-256 of the ``Y`` and ``Y_pinv`` arrays of ``NET.npz``.

Usage::

    python benchmarks/output_digests.py --work /tmp/digests --out before.json
    # ... change the code ...
    python benchmarks/output_digests.py --work /tmp/digests2 --check before.json
    # a reference made before the guided point maps became the default:
    python benchmarks/output_digests.py --work /tmp/digests2 --check before.json \
        --transfer-args "--conversion embedding"

``--check`` exits 1 and lists what differs.  The collection and the planted input are
rebuilt in ``--work`` by the same generators with the same seeds (their own digests are
recorded too, so a changed generator is told apart from a changed solver).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PY = sys.executable
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _array_sha(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return _sha(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())


def _fmapflow(*args: str) -> str:
    cmd = [PY, "-m", "fmapflow.cli", "-q", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, env=ENV)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr}")
    return res.stdout


def _tree_sha(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def collection_digests(work: Path, *, count: int, workers: int, pairs: int,
                       run_args: tuple[str, ...] = (),
                       transfer_args: tuple[str, ...] = ()) -> dict:
    coll = work / "collection"
    store = work / "run.zarr"
    t0 = time.perf_counter()
    _fmapflow("generate", "--family", "chairs", "--count", str(count), "--seed", "0",
              "--out", str(coll))
    _fmapflow("run", "--input", str(coll / "shapes"), "--store", str(store),
              "--workers", str(workers), *run_args)
    t_run = time.perf_counter() - t0
    status = json.loads(_fmapflow("status", "--store", str(store), "--json"))
    meta = json.loads((store / "zarr.json").read_text())["attributes"]["fmapflow"]
    ids = meta["shapes"]["ids"]
    groups = meta["hierarchy"]["levels"][0]
    g_of = {ids[s]: g for g, mem in enumerate(groups) for s in mem}
    rng = np.random.default_rng(12345)
    chosen: list[tuple[str, str]] = []
    while len(chosen) < pairs:
        a, b = (ids[k] for k in rng.choice(len(ids), 2, replace=False))
        chosen.append((a, b))
    out = {}
    for a, b in chosen:
        n = sum(1 for line in (coll / "shapes" / f"{a}.obj").read_text().splitlines()
                if line.startswith("v "))
        vf = work / "vertices.txt"
        vf.write_text("".join(f"{v}\n" for v in range(n)))
        printed = _fmapflow("transfer", "--store", str(store), "--source", a, "--target", b,
                            "--vertices-file", str(vf), *transfer_args)
        kind = "same group" if g_of[a] == g_of[b] else "across groups"
        out[f"{a}->{b}"] = {"kind": kind, "vertices": n, "sha256": _sha(printed.encode())}
    return {
        "collection_sha256": _tree_sha(coll / "shapes"),
        "levels": status.get("levels"), "groups": status.get("groups"),
        "run_seconds": round(t_run, 1),
        "transfer": out,
    }


def planted_digests(work: Path) -> dict:
    from fmapflow.synth.planted import planted_network

    corr_path = work / "planted_corr.npz"
    net_path = work / "planted_net.npz"
    pn = planted_network(12, basis_size=10, latent_dim=12, presence=0.8,
                         outlier_fraction=0.2, seed=7)
    pn.corr.save(corr_path)
    _fmapflow("solve", "--input", str(corr_path), "--output", str(net_path))
    with np.load(net_path, allow_pickle=False) as z:
        Y, Yp = z["Y"], z["Y_pinv"]
    with np.load(corr_path, allow_pickle=False) as z:
        corr_sha = _sha(b"".join(_array_sha(z[k]).encode() for k in sorted(z.files)))
    return {"input_sha256": corr_sha, "Y": _array_sha(Y), "Y_pinv": _array_sha(Yp),
            "latent_dim": int(Y.shape[1])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", required=True, help="scratch folder (collection, store)")
    ap.add_argument("--count", type=int, default=120, help="generated chairs (default 120)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster workers (default 2)")
    ap.add_argument("--pairs", type=int, default=16, help="transferred pairs (default 16)")
    ap.add_argument("--out", default=None, help="write the digests as JSON here")
    ap.add_argument("--run-args", default="", help="extra options of `fmapflow run`, e.g. "
                    "'--grouping d2' to compare with a reference made before that default")
    ap.add_argument("--transfer-args", default="", help="extra options of `fmapflow "
                    "transfer`, e.g. '--conversion embedding' to compare with a reference "
                    "made before the guided conversion became the default")
    ap.add_argument("--check", default=None, help="compare against this JSON; exit 1 if not "
                    "identical")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    res = {
        "benchmark": "output_digests",
        "command": " ".join(sys.argv),
        "date": time.strftime("%Y-%m-%d"),
        "git": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=HERE).stdout.strip(),
        "planted_solve": planted_digests(work),
        "generated_transfer": collection_digests(work, count=args.count,
                                                 workers=args.workers, pairs=args.pairs,
                                                 run_args=tuple(shlex.split(args.run_args)),
                                                 transfer_args=tuple(
                                                     shlex.split(args.transfer_args))),
    }
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.check:
        ref = json.loads(Path(args.check).read_text())
        diffs = []
        if ref["planted_solve"] != res["planted_solve"]:
            diffs.append(f"planted solve: {ref['planted_solve']} != {res['planted_solve']}")
        rt, nt = ref["generated_transfer"], res["generated_transfer"]
        for key in ("collection_sha256", "levels", "groups"):
            if rt[key] != nt[key]:
                diffs.append(f"{key}: {rt[key]} != {nt[key]}")
        for pair, v in rt["transfer"].items():
            got = nt["transfer"].get(pair, {}).get("sha256")
            if got != v["sha256"]:
                diffs.append(f"transfer {pair} ({v['kind']}): differs")
        same = len(rt["transfer"]) - sum(d.startswith("transfer") for d in diffs)
        print(f"{same}/{len(rt['transfer'])} transfer digests identical; planted solve "
              f"{'identical' if ref['planted_solve'] == res['planted_solve'] else 'DIFFERS'}")
        for d in diffs:
            print("DIFF", d)
        return 1 if diffs else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
