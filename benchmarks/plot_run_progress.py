"""Plot the stage progress of a ``fmapflow run`` from its log: tasks done against time.

The driver logs a progress line at most every 5 s and whenever a stage finishes::

    12:00:05 INFO    fmapflow.workflow.run: [   856 s] [##   ] level 1 50/280, init 2 0/255, ...

This script reads those lines (any log of ``fmapflow run`` or of
``benchmarks/bench_multilevel.py``), and draws one curve per stage, the fraction of its tasks
done against the seconds since the stage's run started, as a PNG; with ``--json`` it also
writes the parsed series.  A resumed run starts its clock again: the last run in the log is
drawn unless ``--all``.

``--gantt JSON PNG`` also draws every computed task as a bar on its worker's row, from the
``timeline`` of a run summary (``fmapflow run``'s returned summary, or a benchmark JSON that
holds one): idle gaps show where the scheduler, not the CPU, was the limit.

Example::

    .venv/bin/python benchmarks/plot_run_progress.py /tmp/b8401/log.txt \\
        --out benchmarks/results/multilevel_8401_progress.png
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

LINE = re.compile(r"fmapflow\.workflow\.run: \[\s*(\d+) s\] \[[# ]*\] (.*)$")
STAGE = re.compile(r"([a-z]+(?: \d+)?) (\d+)/(\d+)")


def parse(lines) -> list[dict]:
    """Runs in the log, each ``{"t": [...], "stages": {name: {"total", "done": [...]}}}``.

    A new run begins where the clock goes back (the scan and the solve stages are
    separate progress sequences of one run; both are kept, under their own names)."""
    runs: list[dict] = []
    cur = None
    last_t = -1.0
    last_names: tuple = ()
    offset = 0.0
    for line in lines:
        m = LINE.search(line)
        if not m:
            continue
        t, rest = float(m.group(1)), m.group(2)
        stages = [(s, int(d), int(n)) for s, d, n in STAGE.findall(rest)]
        if not stages:
            continue
        names = tuple(s for s, _, _ in stages)
        again = t < last_t and names == last_names  # the same stages from 0 s: a rerun
        rescan = names[0] == "scan" and bool(last_names) and last_names[0] != "scan"
        if cur is None or again or rescan:
            cur = {"t": [], "stages": {}}
            runs.append(cur)
            offset = 0.0
        elif t < last_t:
            # the next progress sequence of the same run (scan -> solve): continue the clock
            offset = cur["t"][-1] if cur["t"] else 0.0
        last_t, last_names = t, names
        tt = t + offset
        for s, d, n in stages:
            st = cur["stages"].setdefault(s, {"total": n, "t": [], "done": []})
            st["t"].append(tt)
            st["done"].append(d)
        cur["t"].append(tt)
    return runs


def plot(run: dict, path: Path, title: str) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, st in run["stages"].items():
        frac = [d / st["total"] for d in st["done"]] if st["total"] else st["done"]
        ax.plot([x / 60.0 for x in st["t"]], frac, label=f"{name} ({st['total']} tasks)")
    ax.set_xlabel("minutes since the run started")
    ax.set_ylabel("fraction of the stage's tasks done")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def find_timelines(doc) -> list:
    """Every ``"timeline"`` list of a run summary or a benchmark JSON, in document order
    (``bench_multilevel.py --speedup`` holds two runs: 1 worker, then N)."""
    if isinstance(doc, dict):
        if isinstance(doc.get("timeline"), list):
            return [doc["timeline"]]
        return [t for v in doc.values() for t in find_timelines(v)]
    if isinstance(doc, list):
        return [t for v in doc for t in find_timelines(v)]
    return []


def plot_gantt(timeline: list, path: Path, title: str) -> Path:
    """One row per worker, one bar per computed task (its start = finish - task seconds)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    workers = sorted({w for _, w, _, _ in timeline}, key=str)
    stages = list(dict.fromkeys(s for s, _, _, _ in timeline))
    colours = {s: f"C{k % 10}" for k, s in enumerate(stages)}
    fig = Figure(figsize=(9.0, 1.2 + 0.5 * len(workers)), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for row, w in enumerate(workers):
        for stage in stages:
            bars = [((end - sec) / 60.0, sec / 60.0) for s, ww, end, sec in timeline
                    if ww == w and s == stage]
            if bars:
                ax.broken_barh(bars, (row - 0.4, 0.8), color=colours[stage],
                               label=stage if row == 0 or stage not in
                               ax.get_legend_handles_labels()[1] else None)
    ax.set_yticks(range(len(workers)), [str(w) for w in workers])
    ax.set_xlabel("minutes since submission")
    ax.legend(fontsize=7, loc="upper right", ncols=min(4, len(stages)))
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("log", type=Path, help="log of fmapflow run / bench_multilevel.py")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--json", type=Path, help="also write the parsed series")
    p.add_argument("--title", default=None)
    p.add_argument("--all", action="store_true", help="one PNG per run in the log")
    p.add_argument("--gantt", type=Path, nargs=2, metavar=("JSON", "PNG"),
                   help="also draw the tasks per worker from the 'timeline' of a run "
                   "summary or benchmark JSON")
    p.add_argument("--gantt-run", type=int, default=-1, metavar="I",
                   help="which run's timeline when the JSON holds several (default -1: "
                   "the last, e.g. the N-worker run of --speedup)")
    args = p.parse_args(argv)
    if args.gantt:
        src, png = args.gantt
        try:
            timelines = find_timelines(json.loads(src.read_text()))
        except (OSError, ValueError) as exc:
            print(f"{src}: {exc}", file=sys.stderr)
            return 2
        if timelines and not -len(timelines) <= args.gantt_run < len(timelines):
            print(f"{src}: --gantt-run {args.gantt_run}, but it holds {len(timelines)} "
                  "timelines", file=sys.stderr)
            return 2
        timeline = timelines[args.gantt_run] if timelines else None
        if not timeline:
            print(f"{src}: no 'timeline' (runs before it was recorded have none)",
                  file=sys.stderr)
            return 2
        print(f"wrote {plot_gantt(timeline, png, args.title or f'{src.name}: tasks per worker')}")
    try:
        runs = parse(args.log.read_text(errors="replace").splitlines())
    except OSError as exc:
        print(f"{args.log}: {exc.strerror}", file=sys.stderr)
        return 2
    if not runs:
        print(f"{args.log}: no progress lines of fmapflow.workflow.run", file=sys.stderr)
        return 2
    chosen = runs if args.all else runs[-1:]
    for k, run in enumerate(chosen):
        out = args.out if len(chosen) == 1 else args.out.with_stem(f"{args.out.stem}-{k}")
        plot(run, out, args.title or f"{args.log.name}: progress per stage")
        print(f"wrote {out}")
    if args.json:
        args.json.write_text(json.dumps(chosen if args.all else chosen[0], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
