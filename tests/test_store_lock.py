"""The run store's guards: a file given as --store, the driver's lock, damaged blocks.

One tiny run (3 chairs, one level, K=8) is shared by the module; tests that damage a store
or run on it work on a copy.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import fmapflow
import fmapflow.cli
from fmapflow.errors import InputError
from fmapflow.synth.collection import write_collection

pytest.importorskip("distributed")

CFG = fmapflow.Config(levels=1, samples=20, basis_size=8)
LOCK = ".fmapflow.lock"


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path]:
    """(shapes folder, finished store)."""
    d = tmp_path_factory.mktemp("lock")
    write_collection(d, family="chairs", count=3, seed=0)
    store = d / "run.zarr"
    fmapflow.run_collection(d / "shapes", store, config=CFG, workers=1)
    return d / "shapes", store


def _copy(store: Path, tmp_path: Path) -> Path:
    out = tmp_path / "copy.zarr"
    shutil.copytree(store, out)
    return out


def _write_lock(store: Path, pid: int, host: str | None = None) -> Path:
    store.mkdir(parents=True, exist_ok=True)
    lock = store / LOCK
    lock.write_text(json.dumps({"host": host or socket.gethostname(), "pid": pid,
                                "started": "2026-12-20T16:05:00Z",
                                "command": "fmapflow run --input x --store y"}))
    return lock


@pytest.fixture
def live_pid():
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield p.pid
    p.kill()
    p.wait()


# -- a file given as the store ---------------------------------------------------------------
@pytest.mark.parametrize("command", ["run", "status", "transfer"])
def test_a_file_as_store_is_an_input_error(run, tmp_path, caplog, capsys, command):
    shapes, _ = run
    f = tmp_path / "results.txt"
    f.write_text("not a store\n")
    argv = {
        "run": ["run", "--input", str(shapes), "--store", str(f), "--levels", "1",
                "--workers", "1"],
        "status": ["status", "--store", str(f)],
        "transfer": ["transfer", "--store", str(f), "--source", "a", "--target", "b",
                     "--vertices", "0"],
    }[command]
    with caplog.at_level(logging.ERROR):
        assert fmapflow.cli.main(argv) == 1
    assert f"{f}: is a file, not a store folder" in caplog.text
    assert "Traceback" not in caplog.text + capsys.readouterr().err
    assert f.read_text() == "not a store\n"


def test_create_and_open_refuse_a_file_and_a_path_under_a_file(tmp_path):
    from fmapflow.workflow.store import RunStore

    f = tmp_path / "results.txt"
    f.write_text("x")
    with pytest.raises(InputError, match="is a file, not a store folder"):
        RunStore.create(f, config=CFG, inputs={"ids": [], "paths": []})
    with pytest.raises(InputError, match="is a file, not a store folder"):
        RunStore(f)
    with pytest.raises(InputError, match=f"{f} is a file, not a folder"):
        RunStore.create(f / "run.zarr", config=CFG, inputs={"ids": [], "paths": []})


# -- the lock ----------------------------------------------------------------------------------
def test_the_lock_is_held_during_a_run_and_gone_after_it(run, tmp_path, monkeypatch):
    import fmapflow.workflow.run as wrun

    shapes, store = run
    assert not (store / LOCK).exists()  # after the fixture's normal run
    seen = {}

    def fake_run(client, st, *args, **kwargs):
        seen.update(json.loads((st.path / LOCK).read_text()))
        return {"finished": True}

    monkeypatch.setattr(wrun, "_run", fake_run)
    copy = _copy(store, tmp_path)
    assert fmapflow.run_collection(shapes, copy, config=CFG, client=object())["finished"]
    assert seen["pid"] == os.getpid() and seen["host"] == socket.gethostname()
    assert seen["started"].endswith("Z") and seen["command"]
    assert not (copy / LOCK).exists()


def test_the_lock_is_released_after_a_failed_or_interrupted_run(run, tmp_path, monkeypatch):
    import fmapflow.workflow.run as wrun

    shapes, store = run
    copy = _copy(store, tmp_path)
    with pytest.raises(InputError, match="basis_size"):  # fails inside the lock
        fmapflow.run_collection(shapes, copy, config=fmapflow.Config(
            levels=1, samples=20, basis_size=12), client=object())
    assert not (copy / LOCK).exists()

    def interrupted(*args, **kwargs):
        assert (copy / LOCK).exists()
        raise KeyboardInterrupt

    monkeypatch.setattr(wrun, "_run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        fmapflow.run_collection(shapes, copy, config=CFG, client=object())
    assert not (copy / LOCK).exists()


def test_a_live_holder_stops_a_second_run_before_any_work(run, tmp_path, live_pid):
    shapes, _ = run
    store = tmp_path / "new.zarr"
    lock = _write_lock(store, live_pid)
    held = lock.read_text()
    with pytest.raises(InputError) as err:
        fmapflow.run_collection(shapes, store, config=CFG, workers=1)
    msg = str(err.value)
    assert f"held by pid {live_pid} on host {socket.gethostname()}" in msg
    assert "since 2026-12-20T16:05:00Z (fmapflow run --input x --store y)" in msg
    assert f"remove {lock} if that run is dead" in msg
    assert lock.read_text() == held  # the holder's lock is left alone
    assert os.listdir(store) == [LOCK]  # nothing computed, no store created


def test_a_lock_of_another_host_counts_as_held(run, tmp_path):
    shapes, store = run
    copy = _copy(store, tmp_path)
    _write_lock(copy, 1, host="elsewhere.invalid")
    running = fmapflow.run_status(copy)["running"]
    assert running["host"] == "elsewhere.invalid" and running["stale"] is False
    with pytest.raises(InputError, match="on host elsewhere.invalid .*another host"):
        fmapflow.run_collection(shapes, copy, config=CFG, workers=1)
    assert (copy / LOCK).exists()


def test_a_stale_lock_is_taken_over(run, tmp_path, caplog):
    shapes, store = run
    copy = _copy(store, tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _write_lock(copy, dead.pid)
    assert fmapflow.run_status(copy)["running"]["stale"] is True
    with caplog.at_level(logging.WARNING, logger="fmapflow"):
        summary = fmapflow.run_collection(shapes, copy, config=CFG, workers=1)
    assert summary["finished"]
    assert f"taking over the lock of a run that is no longer running (held by pid {dead.pid}" \
        in caplog.text
    assert not (copy / LOCK).exists()


def test_wait_waits_until_the_holder_releases_the_lock(run, tmp_path, live_pid, monkeypatch,
                                                        caplog):
    import fmapflow.workflow.lock as wlock

    monkeypatch.setattr(wlock, "POLL_SECONDS", 0.2)
    shapes, store = run
    copy = _copy(store, tmp_path)
    lock = _write_lock(copy, live_pid)
    out: dict = {}

    def second():
        try:
            out["summary"] = fmapflow.run_collection(shapes, copy, config=CFG, workers=1,
                                                     wait=True)
        except BaseException as exc:  # reported below
            out["error"] = exc

    with caplog.at_level(logging.INFO, logger="fmapflow"):
        t = threading.Thread(target=second)
        t.start()
        time.sleep(1.0)
        assert t.is_alive() and not out
        assert json.loads(lock.read_text())["pid"] == live_pid
        lock.unlink()  # the first run ends
        t.join(timeout=300)
    assert not t.is_alive() and "error" not in out, out
    assert out["summary"]["finished"]
    assert caplog.text.count("waiting for it to finish") == 1  # logged once, not per poll
    assert not lock.exists()


def _stamp(seconds_ago: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(time.time() - seconds_ago))


def _write_beating_lock(store: Path, *, host: str, pid: int, seconds_ago: float) -> Path:
    lock = _write_lock(store, pid, host=host)
    info = json.loads(lock.read_text())
    lock.write_text(json.dumps({**info, "token": "other", "heartbeat": _stamp(seconds_ago),
                                "stale_after": 600}))
    return lock


def test_a_lock_with_a_fresh_heartbeat_is_held_whatever_the_host(run, tmp_path):
    shapes, store = run
    copy = _copy(store, tmp_path)
    _write_beating_lock(copy, host="pod-3.invalid", pid=1, seconds_ago=30)
    assert fmapflow.run_status(copy)["running"]["stale"] is False
    with pytest.raises(InputError, match=r"on host pod-3.invalid .*; last heartbeat 3\d s ago "
                                         r"\(stale after 600 s without one\)"):
        fmapflow.run_collection(shapes, copy, config=CFG, workers=1)
    assert json.loads((copy / LOCK).read_text())["token"] == "other"


@pytest.mark.parametrize("host", ["pod-3.invalid", None])
def test_a_lock_whose_heartbeat_stopped_is_taken_over(run, tmp_path, caplog, host):
    """Another host's dead run, or this container restarted with the same pid (1) alive."""
    shapes, store = run
    copy = _copy(store, tmp_path)
    _write_beating_lock(copy, host=host or socket.gethostname(), pid=1, seconds_ago=3600)
    assert fmapflow.run_status(copy)["running"]["stale"] is True
    with caplog.at_level(logging.WARNING, logger="fmapflow"):
        summary = fmapflow.run_collection(shapes, copy, config=CFG, workers=1)
    assert summary["finished"]
    assert "taking over the lock of a run that is no longer running (held by pid 1" in caplog.text
    assert not (copy / LOCK).exists()


def test_the_holder_renews_its_heartbeat_and_notices_a_lost_lock(tmp_path, monkeypatch,
                                                                 caplog):
    import fmapflow.workflow.lock as wlock

    monkeypatch.setattr(wlock, "HEARTBEAT_SECONDS", 0.2)
    store = tmp_path / "s.zarr"
    with caplog.at_level(logging.ERROR, logger="fmapflow"), wlock.store_lock(store) as lock:
        first = json.loads(lock.read_text())
        assert first["heartbeat"] == first["started"] and first["token"]
        deadline = time.time() + 10
        while json.loads(lock.read_text())["heartbeat"] == first["started"]:
            assert time.time() < deadline, "the heartbeat was not renewed"
            time.sleep(0.1)
        now = json.loads(lock.read_text())
        assert now["token"] == first["token"] and now["started"] == first["started"]
        lock.write_text(json.dumps({**now, "token": "someone else"}))  # taken over
        deadline = time.time() + 10
        while "taken over by another run" not in caplog.text:
            assert time.time() < deadline, "the lost lock was not noticed"
            time.sleep(0.1)
    assert json.loads(lock.read_text())["token"] == "someone else"  # not removed: not ours


def test_run_wait_option():
    args = fmapflow.cli.build_parser().parse_args(
        ["run", "--input", "x", "--store", "y", "--wait"])
    assert args.wait is True


# -- damaged blocks ----------------------------------------------------------------------------
def _truncate(f: Path) -> None:
    b = f.read_bytes()
    with open(f, "wb") as fh:
        fh.write(b[: len(b) // 2])


def _first_chunk(array: Path) -> Path:
    return next(p for p in sorted((array / "c").rglob("*")) if p.is_file())


def test_truncated_block_is_flagged_by_status_and_redone_by_run(run, tmp_path, caplog,
                                                                 capsys):
    shapes, store = run
    copy = _copy(store, tmp_path)
    _truncate(_first_chunk(copy / "levels/1/0/evecs"))

    cheap = fmapflow.run_status(copy)
    assert not cheap["finished"]
    assert cheap["stages"]["level 1"] == {"done": 0, "total": 1}
    assert [d["node"] for d in cheap["damaged"]] == ["levels/1/0"]
    assert "evecs" in cheap["damaged"][0]["reason"]
    assert "truncated" in cheap["damaged"][0]["reason"]

    full = fmapflow.run_status(copy, verify=True)
    assert not full["finished"] and full["checked"] == "digests"
    assert [d["node"] for d in full["damaged"]] == ["levels/1/0"]

    capsys.readouterr()
    assert fmapflow.cli.main(["status", "--store", str(copy), "--verify", "--json"]) == 3
    printed = json.loads(capsys.readouterr().out)
    assert isinstance(printed["damaged"], list)
    assert printed["damaged"][0]["node"] == "levels/1/0"
    assert fmapflow.cli.main(["status", "--store", str(copy)]) == 3
    assert "damaged  levels/1/0: evecs" in capsys.readouterr().out

    run_obj = fmapflow.open_store(store)
    a, b = run_obj.ids[0], run_obj.ids[1]
    before = run_obj.transfer(a, b, range(20))
    with caplog.at_level(logging.WARNING, logger="fmapflow"):
        summary = fmapflow.run_collection(shapes, copy, config=CFG, workers=1)
    assert summary["finished"]
    assert [r["node"] for r in summary["redone"]] == ["levels/1/0"]
    assert "evecs" in summary["redone"][0]["reason"]
    assert "redoing levels/1/0: evecs" in caplog.text
    assert summary["stages"]["level 1"] == {"computed": 1, "skipped": 0}
    np.testing.assert_array_equal(fmapflow.open_store(copy).transfer(a, b, range(20)), before)
    after = fmapflow.run_status(copy, verify=True)
    assert after["finished"] and after["damaged"] == []


def test_block_only_the_digest_catches_is_listed_by_verify_and_redone(run, tmp_path, caplog):
    """Same file sizes, other content: only ``--verify`` and the tasks' own check see it."""
    import zarr

    shapes, store = run
    copy = _copy(store, tmp_path)
    y = zarr.open_array(str(copy / "network/0/Y"), mode="r+")
    y[0] = 0.0
    marker = zarr.open_group(str(copy / "network/0/_done"), mode="r+")
    files = dict(marker.attrs["files"])  # pretend the sizes still match
    files["Y"] = {p.relative_to(copy / "network/0/Y").as_posix(): p.stat().st_size
                  for p in (copy / "network/0/Y").rglob("*") if p.is_file()}
    marker.attrs["files"] = files

    assert fmapflow.run_status(copy)["finished"]  # the cheap check cannot tell
    full = fmapflow.run_status(copy, verify=True)
    assert full["damaged"] == [{"node": "network/0", "stage": "compose",
                                "reason": "Y: content does not match its digest"}]
    with caplog.at_level(logging.WARNING, logger="fmapflow"):
        summary = fmapflow.run_collection(shapes, copy, config=CFG, workers=1)
    assert summary["redone"] == [{"node": "network/0",
                                  "reason": "Y: content does not match its digest"}]
    assert "redid network/0: Y: content does not match its digest" in caplog.text
    assert fmapflow.run_status(copy, verify=True)["damaged"] == []
