"""Runs on object storage: ``--input`` and ``--store`` as ``s3://`` URLs.

A ``moto`` S3 server runs as a separate process (how s3fs tests itself), and everything
talks to it over HTTP through s3fs: the driver, the LocalCluster's worker processes and
the readers.  Nothing is patched.  One small run (4 chairs, one level, K=8) on S3 is shared
by the module and compared with the same run on local files.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import fmapflow
import fmapflow.cli
from fmapflow.errors import InputError
from fmapflow.locations import Location, as_location
from fmapflow.synth.collection import write_collection

pytest.importorskip("distributed")
s3fs = pytest.importorskip("s3fs")
pytest.importorskip("moto.server")

CFG = fmapflow.Config(levels=1, samples=20, basis_size=8)
BUCKET = "fmapflow-test"
LOCK = ".fmapflow.lock"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3():
    """An S3 endpoint (moto server process) with one bucket: the storage options."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            urllib.request.urlopen(f"{url}/moto-api/", timeout=1)
            break
        except OSError:
            time.sleep(0.1)
    else:  # pragma: no cover
        proc.kill()
        pytest.fail("the moto server did not start")
    opts = {"key": "testing", "secret": "testing", "endpoint_url": url}
    fs = s3fs.S3FileSystem(**opts, skip_instance_cache=True)
    fs.mkdir(BUCKET)
    yield opts
    proc.kill()
    proc.wait()


def _fs(opts) -> s3fs.S3FileSystem:
    return s3fs.S3FileSystem(**opts, skip_instance_cache=True)


@pytest.fixture(scope="module")
def runs(s3, tmp_path_factory):
    """(storage options, local shapes folder, local store, S3 shapes URL, S3 store URL,
    the S3 run's summary)."""
    d = tmp_path_factory.mktemp("s3")
    write_collection(d, family="chairs", count=4, seed=0)
    shapes = d / "shapes"
    local = d / "run.zarr"
    fmapflow.run_collection(shapes, local, config=CFG, workers=1)
    fs = _fs(s3)
    fs.put(str(shapes) + "/", f"{BUCKET}/shapes/", recursive=True)
    url_shapes, url_store = f"s3://{BUCKET}/shapes", f"s3://{BUCKET}/run.zarr"
    summary = fmapflow.run_collection(url_shapes, url_store, config=CFG, workers=1,
                                      storage_options=s3)
    return s3, shapes, local, url_shapes, url_store, summary


def test_a_run_on_s3_equals_the_same_run_on_local_files(runs):
    opts, shapes, local, url_shapes, url_store, summary = runs
    assert summary["finished"] and summary["n_shapes"] == 4
    assert summary["store"] == url_store
    fs = _fs(opts)
    assert fs.exists(f"{BUCKET}/run.zarr/zarr.json")
    assert not fs.exists(f"{BUCKET}/run.zarr/{LOCK}")  # released at the end
    a = fmapflow.open_store(local)
    b = fmapflow.open_store(url_store, storage_options=opts)
    assert a.ids == b.ids
    assert all(p.startswith(f"{url_shapes}/") for p in b.meta["shapes"]["paths"])
    for s in a.ids:
        for t in a.ids:
            np.testing.assert_array_equal(a.functional_map(s, t), b.functional_map(s, t))
    v = [0, 5, 17]
    np.testing.assert_array_equal(a.transfer(a.ids[0], a.ids[1], v),
                                  b.transfer(b.ids[0], b.ids[1], v))
    # the mesh is read back from S3 through the storage options
    assert b.mesh(b.ids[2], check=True).n_vertices == a.mesh(a.ids[2]).n_vertices


def test_rerunning_resumes_without_recomputing(runs):
    opts, _, _, url_shapes, url_store, _ = runs
    again = fmapflow.run_collection(url_shapes, url_store, config=CFG, workers=1,
                                    storage_options=opts)
    assert again["finished"]
    assert all(v["computed"] == 0 for v in again["stages"].values()), again["stages"]


def test_a_lost_chunk_is_reported_and_only_its_node_redone(runs):
    opts, _, _, url_shapes, url_store, _ = runs
    fs = _fs(opts)
    chunks = sorted(k for k in fs.find(f"{BUCKET}/run.zarr/levels/1/0/evecs") if "/c/" in k)
    assert chunks
    fs.rm(chunks[0])  # a missing chunk would read as zeros: the marker must catch it
    status = fmapflow.run_status(url_store, storage_options=opts)
    assert [d["node"] for d in status["damaged"]] == ["levels/1/0"]
    assert "evecs: file c/" in status["damaged"][0]["reason"]
    again = fmapflow.run_collection(url_shapes, url_store, config=CFG, workers=1,
                                    storage_options=opts)
    assert [r["node"] for r in again["redone"]] == ["levels/1/0"]
    assert again["stages"]["level 1"] == {"computed": 1, "skipped": 0}
    assert again["stages"]["compose"]["computed"] == 0  # its inputs are unchanged
    assert fmapflow.run_status(url_store, storage_options=opts)["damaged"] == []


def test_a_live_lock_on_s3_stops_a_second_run_and_a_stale_one_is_taken_over(runs, caplog):
    opts, _, _, url_shapes, url_store, _ = runs
    fs = _fs(opts)
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    held = {"host": "pod-7.invalid", "pid": 1, "started": now, "command": "fmapflow run",
            "token": "x", "heartbeat": now, "stale_after": 600}
    fs.pipe_file(f"{BUCKET}/run.zarr/{LOCK}", json.dumps(held).encode())
    with pytest.raises(InputError, match=r"held by pid 1 on host pod-7.invalid .*last "
                                         r"heartbeat \d+ s ago \(stale after 600 s"):
        fmapflow.run_collection(url_shapes, url_store, config=CFG, workers=1,
                                storage_options=opts)
    assert json.loads(fs.cat_file(f"{BUCKET}/run.zarr/{LOCK}"))["token"] == "x"  # untouched
    assert fmapflow.run_status(url_store, storage_options=opts)["running"]["stale"] is False
    old = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() - 3600))
    fs.pipe_file(f"{BUCKET}/run.zarr/{LOCK}", json.dumps({**held, "heartbeat": old}).encode())
    assert fmapflow.run_status(url_store, storage_options=opts)["running"]["stale"] is True
    import logging

    with caplog.at_level(logging.WARNING, logger="fmapflow"):
        again = fmapflow.run_collection(url_shapes, url_store, config=CFG, workers=1,
                                        storage_options=opts)
    assert again["finished"]
    assert "taking over the lock of a run that is no longer running" in caplog.text
    assert not fs.exists(f"{BUCKET}/run.zarr/{LOCK}")


def test_only_one_of_two_creators_gets_an_s3_lock(s3):
    loc = as_location(f"s3://{BUCKET}/locks/one.lock", s3)
    loc.create(b"first")
    with pytest.raises(FileExistsError):
        loc.create(b"second")
    assert loc.read_bytes() == b"first"
    loc.remove()
    assert loc.read_bytes() is None


def test_the_environment_alone_reaches_the_store_as_on_a_cluster(runs, monkeypatch):
    """Credentials and endpoint from AWS_* variables (what workers inherit), no options."""
    opts, _, _, _, url_store, _ = runs
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", opts["key"])
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", opts["secret"])
    monkeypatch.setenv("AWS_ENDPOINT_URL", opts["endpoint_url"])
    import fsspec

    fsspec.filesystem("s3").clear_instance_cache()
    st = fmapflow.open_store(url_store)
    assert len(st.ids) == 4
    assert st.transfer(st.ids[1], st.ids[0], [3]).shape == (1,)


def test_the_cli_reads_an_s3_store_and_xarray_opens_its_nodes(runs, capsys):
    opts, _, _, _, url_store, _ = runs
    arg = json.dumps(opts)
    assert fmapflow.cli.main(["status", "--store", url_store, "--storage-options", arg]) == 0
    assert "finished" in capsys.readouterr().out
    st = fmapflow.open_store(url_store, storage_options=opts)
    assert fmapflow.cli.main(["transfer", "--store", url_store, "--storage-options", arg,
                              "--source", st.ids[0], "--target", st.ids[1],
                              "--vertices", "0,5"]) == 0
    printed = [int(x) for x in capsys.readouterr().out.split()]
    assert printed == list(st.transfer(st.ids[0], st.ids[1], [0, 5]))
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(url_store, group="levels/1/0", consolidated=False,
                      storage_options=opts)
    assert ds["evecs"].dims == ("vertex", "eigen") and ds.sizes["eigen"] == CFG.basis_size
    local = xr.open_zarr(runs[2], group="levels/1/0", consolidated=False)
    np.testing.assert_array_equal(ds["Y"].values, local["Y"].values)  # the same run


def test_bad_urls_are_input_errors_naming_them(s3, tmp_path):
    with pytest.raises(InputError, match=f"s3://{BUCKET}/nothing-here: collection source "
                                         "not found"):
        fmapflow.run_collection(f"s3://{BUCKET}/nothing-here", tmp_path / "r.zarr",
                                config=CFG, storage_options=s3)
    with pytest.raises(InputError, match=f"s3://{BUCKET}/no-store: not a fmapflow store"):
        fmapflow.open_store(f"s3://{BUCKET}/no-store", storage_options=s3)
    with pytest.raises(InputError, match="nosuchproto://x/y: Protocol not known"):
        as_location("nosuchproto://x/y").exists()


def test_locations_keep_local_paths_and_hide_their_options():
    loc = as_location("s3://b/runs/run.zarr/", {"secret": "hunter2"})
    assert loc.url == "s3://b/runs/run.zarr" and str(loc) == loc.url
    assert "hunter2" not in repr(loc)
    assert loc.child("level1", "g0").url == "s3://b/runs/run.zarr/level1/g0"
    assert loc.parent.url == "s3://b/runs" and loc.name == "run.zarr"
    local = as_location(Path("out") / "run.zarr")
    assert local.local and local.path == Path("out/run.zarr")
    assert as_location("file:///tmp/x").path == Path("/tmp/x")
    assert isinstance(as_location(loc), Location) and as_location(loc) is loc
    with pytest.raises(TypeError):
        os.fspath(loc)
