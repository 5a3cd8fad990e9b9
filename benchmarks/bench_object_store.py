"""Benchmark: a run on object storage (s3:// through s3fs) against the same run on local files.

A ``moto`` S3 server process stands in for S3 on this machine, so the figures measure
fmapflow's own overhead on an object store (HTTP requests per node, listings, no renames),
not a real network.  In one invocation, taken in turn:

- ``fmapflow run`` of a generated collection with input and store local, then both on S3;
- the resumed run (everything finished: every task checks its node and skips);
- ``fmapflow status`` (the cheap check: one listing per node);
- reading the whole network and 50 transfers through :func:`fmapflow.open_store`.

Usage::

    .venv/bin/python benchmarks/bench_object_store.py --count 40 --workers 2
"""

from __future__ import annotations

import argparse
import json
import platform
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

import fmapflow
from fmapflow.synth.collection import write_collection

RESULTS = Path(__file__).parent / "results"


def _moto() -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=1)
            return proc, url
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise SystemExit("the moto server did not start")


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=40, help="generated chairs")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "object_store.json"))
    args = ap.parse_args()
    import s3fs

    proc, endpoint = _moto()
    try:
        opts = {"key": "bench", "secret": "bench", "endpoint_url": endpoint}
        fs = s3fs.S3FileSystem(**opts, skip_instance_cache=True)
        fs.mkdir("bench")
        work = Path(tempfile.mkdtemp(prefix="fmapflow-objstore-"))
        write_collection(work, family="chairs", count=args.count, seed=0)
        fs.put(str(work / "shapes") + "/", "bench/shapes/", recursive=True)
        cfg = fmapflow.Config(levels=2, group_size=20)
        places = {"local": (work / "shapes", work / "run.zarr", None),
                  "s3": ("s3://bench/shapes", "s3://bench/run.zarr", opts)}
        rows: dict[str, dict[str, float]] = {k: {} for k in places}
        for step in ("run", "resume"):
            for name, (inp, store, so) in places.items():
                _, rows[name][step] = _timed(lambda inp=inp, store=store, so=so:
                                             fmapflow.run_collection(
                                                 inp, store, config=cfg,
                                                 workers=args.workers, storage_options=so,
                                                 progress=False))
        for name, (_, store, so) in places.items():
            st, rows[name]["status"] = _timed(lambda store=store, so=so:
                                              fmapflow.run_status(store, storage_options=so))
            assert st["finished"]

            def read(store=store, so=so):
                run = fmapflow.open_store(store, storage_options=so)
                _ = run.network
                rng = np.random.default_rng(0)
                for _k in range(50):
                    a, b = rng.choice(run.ids, 2, replace=False)
                    run.transfer(a, b, [0, 1, 2])
                return run

            _, rows[name]["read network + 50 transfers"] = _timed(read)
        a = fmapflow.open_store(places["local"][1])
        b = fmapflow.open_store(places["s3"][1], storage_options=opts)
        same = all(np.array_equal(a.functional_map(s, t), b.functional_map(s, t))
                   for s, t in zip(a.ids[:-1], a.ids[1:], strict=True))
    finally:
        proc.kill()
    ratios = {k: rows["s3"][k] / rows["local"][k] for k in rows["local"]}
    for k in rows["local"]:
        print(f"{k:<28} local {rows['local'][k]:8.2f} s   s3 {rows['s3'][k]:8.2f} s   "
              f"s3/local {ratios[k]:5.2f}")
    print(f"the same maps on S3 and local: {same}")
    out = {"count": args.count, "workers": args.workers, "config": {"levels": 2,
           "group_size": 20}, "seconds": rows, "s3_over_local": ratios,
           "identical_maps": same, "machine": platform.platform(),
           "date": time.strftime("%Y-%m-%d")}
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
