"""User-facing rough edges of the command line: linked input folders, a closed stdout pipe,
option spellings (--out, -v / -q after the command), the error for unusable vertex ids,
and scripts without ``if __name__ == "__main__":``."""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

import fmapflow
from fmapflow.cli import main
from fmapflow.errors import FmapflowError
from fmapflow.geometry.mesh import find_shape_files
from fmapflow.synth.collection import write_collection
from fmapflow.synth.planted import planted_network

CONFIG = {"levels": 1, "samples": 20, "basis_size": 8}
LOOSE = "chair_000000"  # its file vertex 3 is referenced by no face


@pytest.fixture(scope="module")
def run(tmp_path_factory, write_off):
    """A finished 3-shape run; shapes/grp/ holds two of them (one an OFF file with an
    unreferenced vertex 3), shapes/ the third."""
    d = tmp_path_factory.mktemp("edges")
    write_collection(d / "gen", family="chairs", count=3, seed=0)
    shapes = d / "shapes"
    (shapes / "grp").mkdir(parents=True)
    m = trimesh.load(d / "gen" / "shapes" / f"{LOOSE}.obj", force="mesh", process=False)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    v = np.insert(v, 3, v.mean(axis=0), axis=0)  # new vertex 3, in no face
    write_off(shapes / "grp" / f"{LOOSE}.off", v.tolist(), np.where(f >= 3, f + 1, f))
    (d / "gen" / "shapes" / "chair_000001.obj").rename(shapes / "grp" / "chair_000001.obj")
    (d / "gen" / "shapes" / "chair_000002.obj").rename(shapes / "chair_000002.obj")
    store = d / "run.zarr"
    fmapflow.run_collection(shapes, store, config=fmapflow.Config(**CONFIG), workers=1)
    return {"dir": d, "shapes": shapes, "store": str(store), "n_loose": len(v)}


@pytest.fixture
def keep_log_level():
    level = logging.getLogger("fmapflow").level
    yield
    logging.getLogger("fmapflow").setLevel(level)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "fmapflow.cli", *args]


def _env() -> dict[str, str]:
    """The environment of a user's shell: this checkout first; stdout buffered (with
    PYTHONUNBUFFERED a write cut short by the closed pipe is dropped silently)."""
    root = str(Path(fmapflow.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("PYTHONUNBUFFERED", None)
    return env


# -- 1. symbolic links in the input folder ------------------------------------------------
def test_run_follows_linked_folder_and_file(run, tmp_path, caplog):
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "grp").symlink_to(run["shapes"] / "grp", target_is_directory=True)
    (linked / "chair_000002.obj").symlink_to(run["shapes"] / "chair_000002.obj")
    (linked / "loop").symlink_to(linked, target_is_directory=True)  # visited once
    found = find_shape_files(linked)
    assert sorted(found) == ["chair_000000", "chair_000001", "chair_000002"]
    summary = tmp_path / "summary.json"
    caplog.set_level(logging.INFO, logger="fmapflow")
    # the same real files and ids as the finished run: `run` resumes it
    code = main(["run", "--input", str(linked), "--store", run["store"], "--workers", "1",
                 "--levels", "1", "--samples", "20", "--basis-size", "8",
                 "--summary", str(summary)])
    assert code == 0
    assert json.loads(summary.read_text())["n_shapes"] == 3
    assert "found 3 shape files in" in caplog.text
    assert "(1 linked folder, 1 linked file)" in caplog.text


# -- 2. stdout closed by its reader ---------------------------------------------------------
def test_status_json_into_closed_pipe_is_quiet(run):
    r, w = os.pipe()
    os.close(r)  # the reader is gone before anything is written: `... | true`
    try:
        proc = subprocess.run(_cli("status", "--store", run["store"], "--json"), stdout=w,
                              stderr=subprocess.PIPE, text=True, env=_env(), timeout=120)
    finally:
        os.close(w)
    assert "Traceback" not in proc.stderr
    assert "BrokenPipeError" not in proc.stderr
    assert proc.returncode == 141


def test_transfer_into_head_1_is_quiet(run, tmp_path):
    ids = tmp_path / "ids.txt"
    ids.write_text("0\n" * 100_000)  # ~400 kB of output: more than a pipe holds
    writer = subprocess.Popen(
        _cli("transfer", "--store", run["store"], "--source", "chair_000001",
             "--target", "chair_000002", "--vertices-file", str(ids)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    reader = subprocess.Popen([sys.executable, "-c", "import sys; print(sys.stdin.readline())"],
                              stdin=writer.stdout, stdout=subprocess.PIPE, text=True)
    writer.stdout.close()  # only the reader holds the read end now
    line, _ = reader.communicate(timeout=120)
    err = writer.communicate(timeout=120)[1].decode()
    assert line.strip().isdigit()
    assert "Traceback" not in err
    assert "BrokenPipeError" not in err
    assert writer.returncode == 141


# -- 3. option spellings --------------------------------------------------------------------
def test_solve_out_and_output_both_write(tmp_path, capsys):
    corr = tmp_path / "corr.npz"
    planted_network(4, basis_size=4, latent_dim=4, seed=0).corr.save(corr)
    for opt in ("--out", "--output"):
        out = tmp_path / f"net{opt}.npz"
        assert main(["-q", "solve", "--input", str(corr), opt, str(out)]) == 0
        with np.load(out) as net:
            assert net["Y"].shape[0] == 4
    with pytest.raises(SystemExit):
        main(["solve", "--help"])
    assert "--out OUT, --output OUT" in capsys.readouterr().out


def test_verbosity_after_the_command(run, capsys, keep_log_level):
    assert main(["status", "--store", run["store"], "-q"]) == 0
    assert logging.getLogger("fmapflow").level == logging.WARNING
    assert "finished" in capsys.readouterr().out
    assert main(["status", "--store", run["store"], "--json", "-v"]) == 0
    assert logging.getLogger("fmapflow").level == logging.DEBUG
    assert json.loads(capsys.readouterr().out)["finished"]
    assert main(["-v", "status", "--store", run["store"]]) == 0  # before it still works
    assert logging.getLogger("fmapflow").level == logging.DEBUG


# -- 4. vertex ids that cannot be transferred -------------------------------------------------
def test_transfer_names_removed_and_out_of_range_vertices(run, caplog, capsys):
    base = ["transfer", "--store", run["store"], "--source", LOOSE, "--target", "chair_000001"]
    assert main([*base, "--vertices", "0,3"]) == 1
    msg = caplog.text
    assert "vertex 3 was removed by cleaning (unreferenced by any face)" in msg
    assert f"vertices 0..{run['n_loose'] - 1} are usable except 3" in msg
    caplog.clear()
    assert main([*base, "--vertices", "99999"]) == 1
    assert (f"vertex 99999 is out of range (the file has {run['n_loose']} vertices)"
            in caplog.text)
    assert main([*base, "--vertices", "0,2,4"]) == 0  # the other ids still work
    assert len(capsys.readouterr().out.split()) == 3


# -- 5. scripts that call run_collection at module level ----------------------------------------
def test_run_collection_documents_main_guard():
    doc = fmapflow.run_collection.__doc__
    assert "Notes" in doc
    assert 'if __name__ == "__main__":' in doc
    assert "bootstrapping phase" in doc


def test_run_collection_refuses_inside_a_starting_worker(tmp_path, monkeypatch):
    # what a spawned worker re-importing an unguarded script looks like to multiprocessing
    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True, raising=False)
    with pytest.raises(FmapflowError, match='if __name__ == "__main__":'):
        fmapflow.run_collection(tmp_path / "none", tmp_path / "s.zarr", workers=1)
    assert not (tmp_path / "s.zarr").exists()
