"""Run monitoring: the logged dashboard link answers with the bokeh dashboard during a run,
and the progress display (live bars on a terminal or when asked, log lines otherwise)."""

from __future__ import annotations

import importlib.util
import io
import logging
import threading
import time
import urllib.request

import pytest

import fmapflow
from fmapflow import cli
from fmapflow.synth.collection import write_collection
from fmapflow.workflow import run as run_mod
from fmapflow.workflow.run import connect, run_collection

HAS_BOKEH = importlib.util.find_spec("bokeh") is not None


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


class _Records(logging.Handler):
    """Collects records; no StreamHandler, whose level LocalCluster lowers to WARNING while
    it runs (``silence_logs``), pytest's capture handlers included."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _get(url: str) -> tuple[int, str]:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.status, r.read().decode("utf-8", "replace")


@pytest.mark.skipif(not HAS_BOKEH, reason="bokeh is not installed: no Dask dashboard "
                    "(pip install 'dask[diagnostics]')")
def test_dashboard_answers_during_run(tmp_path, caplog, capsys):
    write_collection(tmp_path / "in", family="chairs", count=4, seed=0)
    caplog.set_level(logging.INFO, logger="fmapflow")
    records = _Records()
    run_log = logging.getLogger("fmapflow.workflow.run")
    run_log.addHandler(records)
    out: dict = {}
    try:
        with connect(workers=1, dashboard="127.0.0.1:0") as client:
            link = client.dashboard_link
            _watch_run(tmp_path, client, link, records, out)
    finally:
        run_log.removeHandler(records)
    if "error" in out:
        raise out["error"]
    assert 200 in out["answers"], f"{link} did not answer 200 (got {out['answers']})"
    assert out["during"], "the dashboard did not answer while the run was going on"
    # the bars did not disturb the resumable loop, the timeline or the summary
    s = out["summary"]
    assert s["finished"] and s["n_shapes"] == 4
    assert set(s["stage_finished_at"]) == {"level 1", "compose"}
    assert {row[0] for row in s["timeline"]} == {"level 1", "compose"}
    err = capsys.readouterr().err
    assert "compose: 100%" in err and "1/1" in err  # the live bar of each stage


def _watch_run(tmp_path, client, link: str, records: _Records, out: dict) -> None:
    """Run in a thread; meanwhile poll ``link`` (up to 10 s) until the bokeh page answers."""
    assert link.startswith("http://127.0.0.1:") and not link.startswith("http://127.0.0.1:0/")
    # the link that is logged is the one the scheduler really serves
    assert any(f"dashboard {link}" in m for m in records.messages), records.messages

    def work():
        try:
            out["summary"] = run_collection(
                tmp_path / "in", tmp_path / "s.zarr", client=client, progress=True,
                config=fmapflow.Config(levels=1, samples=20, basis_size=8))
        except BaseException as exc:  # re-raised in the test thread
            out["error"] = exc

    t = threading.Thread(target=work, daemon=True)
    t.start()
    out["answers"], out["during"] = [], False
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        alive = t.is_alive()  # when the request starts
        try:
            status, body = _get(link)
        except OSError:  # not serving yet
            time.sleep(0.2)
            continue
        out["answers"].append(status)
        if status == 200 and "bokeh.min.js" in body:  # not the "Dask needs bokeh" page
            out["during"] = alive
            break
        time.sleep(0.2)
    t.join(60)
    assert not t.is_alive(), "the run did not end within 60 s"


def test_not_a_tty_logs_lines_only(caplog, capsys, monkeypatch):
    monkeypatch.delenv(run_mod.PROGRESS_ENV, raising=False)
    caplog.set_level(logging.INFO, logger="fmapflow")
    bars = run_mod._show_bars(None)  # pytest's stderr is no terminal
    assert bars is False
    prog = run_mod._Progress({"level 1": 2, "compose": 1}, bars=bars)
    assert not prog.bars
    for stage in prog.track(iter(["level 1", "level 1", "compose"])):
        prog.update(stage, skipped=stage == "compose")
    msgs = [r.getMessage() for r in caplog.records]
    assert any("[####################] level 1 2/2, compose 1/1" in m for m in msgs)
    assert "stage compose finished (0 computed, 1 already done)" in msgs
    assert "%|" not in capsys.readouterr().err


def test_progress_true_draws_bars(caplog, capsys):
    caplog.set_level(logging.INFO, logger="fmapflow")
    from tqdm import tqdm

    bars = run_mod._show_bars(True)
    prog = run_mod._Progress({"level 1": 2, "compose": 1}, bars=bars)
    assert set(prog.bars) == {"level 1", "compose"}
    assert all(isinstance(b, tqdm) for b in prog.bars.values())
    for stage in prog.track(iter(["level 1", "compose", "level 1"])):
        prog.update(stage, skipped=False)
    err = capsys.readouterr().err
    assert "level 1: 100%" in err and "2/2" in err and "compose: 100%" in err
    msgs = [r.getMessage() for r in caplog.records]
    assert "stage level 1 finished (2 computed, 0 already done)" in msgs
    assert not any("[####" in m for m in msgs)  # the bars replace the throttled lines
    assert all(b.disable for b in prog.bars.values())  # closed when the loop ended


def test_progress_choice(monkeypatch, caplog):
    monkeypatch.delenv(run_mod.PROGRESS_ENV, raising=False)
    monkeypatch.setattr("sys.stderr", _Tty())
    caplog.set_level(logging.INFO, logger="fmapflow")
    assert run_mod._show_bars(None) is True  # a terminal
    assert run_mod._show_bars(False) is False
    monkeypatch.setenv(run_mod.PROGRESS_ENV, "0")
    assert run_mod._show_bars(None) is False
    assert run_mod._show_bars(True) is True  # the keyword (--progress) wins
    monkeypatch.delenv(run_mod.PROGRESS_ENV)
    caplog.set_level(logging.WARNING, logger="fmapflow")  # -q
    assert run_mod._show_bars(None) is False
    monkeypatch.setattr("sys.stderr", io.StringIO())
    monkeypatch.setenv(run_mod.PROGRESS_ENV, "1")
    assert run_mod._show_bars(None) is True


@pytest.mark.parametrize(("flag", "want"), [(None, None), ("--progress", True),
                                             ("--no-progress", False)])
def test_cli_passes_progress(monkeypatch, tmp_path, flag, want):
    seen: dict = {}

    def fake_run(input, store, **kw):
        seen.update(kw)
        return {"set_aside": [], "n_shapes": 0, "latent_dim": None, "levels": 1}

    monkeypatch.setattr(cli.commands, "run_collection", fake_run)
    argv = ["run", "--input", str(tmp_path), "--store", str(tmp_path / "s.zarr")]
    assert cli.main(argv + ([flag] if flag else [])) == 0
    assert seen["progress"] is want
