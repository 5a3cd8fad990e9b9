"""The driver: a run as Dask futures submitted in dependency order, resumable from its store.

``run_collection`` discovers the input shapes, creates (or reopens and checks) the store,
and submits

    scan batches -> grouping -> level-1 group solves -> inter-latent maps (12) ->
    upper-level solves -> composition (10)

from the client (no tasks launching tasks).  Dependencies are expressed by passing the
upstream futures as arguments, so the scheduler starts every task as soon as its inputs
are done; large arrays go through the store, only small summaries through the graph.
Every task checks its own store node first and returns at once when it is finished and
verified, so rerunning the same command resumes a crashed or killed run.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import socket
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from distributed import Client, LocalCluster, as_completed
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ..config import Config, refinement_defaults
from ..errors import FmapflowError, InputError
from ..geometry.mesh import find_shape_files
from ..locations import as_location, is_url
from ..log import get_logger, quiet_dask
from ..maps.correspondence import read_point_correspondences
from ..maps.probe import AUTO, resolve_matcher, spread_indices
from ..maps.registry import ShapeFacts
from ..network.grouping import grouping_graph, levels_for
from ..network.hierarchy import Hierarchy, plan_hierarchy
from . import tasks
from .access import task_nodes
from .clusters import cluster_client
from .lock import store_lock
from .schema import SHAPES, level_path, network_path
from .scores import edge_batches
from .store import RunStore
from .stored import COMPOSE_BATCH

__all__ = ["connect", "run_collection", "COMPOSE_BATCH", "SCAN_BATCH"]

log = get_logger("fmapflow.workflow.run")

SCAN_BATCH = 32  # shapes per scan task (~0.1 s each: tasks of a few seconds)
RETRIES = 2  # transient failures (a worker lost mid-task is rescheduled anyway)
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"  # connect()'s default scheduler (DaskJob pods)


def _main_script() -> str | None:
    """The file of the main module when Python runs a script (``python script.py``)."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if path and getattr(main, "__spec__", None) is None and path.endswith(".py"):
        return path
    return None


def _refuse_worker_reimport() -> None:
    """Fail at once inside a worker process that is still importing the user's script.

    A spawned process re-imports the main module before it runs; Python refuses to start
    processes until that is over (the flag tested is the one multiprocessing checks), so
    a LocalCluster could not start here anyway: say why instead of Dask's tracebacks,
    before anything touches the store.
    """
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        script = getattr(sys.modules.get("__mp_main__"), "__file__", None) or "the script"
        raise FmapflowError(
            f"{script} calls run_collection (or connect) at module level, so every Dask "
            "worker process re-runs it when it starts: put the call under "
            '`if __name__ == "__main__":`')


@contextlib.contextmanager
def connect(
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
    memory_limit: str | None = None,
    dashboard: str | None = "127.0.0.1:8787",
    cluster: Any = None,
) -> Iterator[Any]:
    """A Dask client: to an existing scheduler, batch jobs, or an embedded ``LocalCluster``.

    Parameters
    ----------
    workers : int, optional
        Workers of the embedded cluster (one thread each, separate processes); default:
        the number of cores.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``).
    scheduler_file : str, optional
        Scheduler file written by ``dask scheduler --scheduler-file``.
    memory_limit : str, optional
        Per-worker memory limit of the embedded cluster (default: total / workers).
    dashboard : str, optional
        Dashboard address of the embedded cluster (default 127.0.0.1:8787; another free
        port is used if that one is taken; None disables it).
    cluster : dict or Cluster, optional
        Batch jobs: the keywords of :func:`fmapflow.workflow.clusters.make_cluster`
        (``{"kind": "slurm", "jobs": 8, "cores": 16, "memory": "32GiB", "walltime":
        "04:00:00"}``), the cluster made, scaled to ``jobs`` and closed (jobs cancelled) at
        the end; or a Dask cluster object of yours, used as it is and not closed.

    With none of ``scheduler``, ``scheduler_file``, ``cluster``, ``workers``, the scheduler
    named by ``$DASK_SCHEDULER_ADDRESS`` is used when that is set (a Dask Operator DaskJob
    sets it in its job pod); else a LocalCluster starts.
    """
    quiet_dask()
    if scheduler and scheduler_file:
        raise InputError("give --scheduler or --scheduler-file, not both")
    if cluster is not None:
        if scheduler or scheduler_file or workers:
            raise InputError("give --cluster or one of --scheduler, --scheduler-file, "
                             "--workers, not both")
        with cluster_client(cluster, dashboard) as client:
            yield client
        return
    if not (scheduler or scheduler_file or workers) and os.environ.get(SCHEDULER_ENV):
        scheduler = os.environ[SCHEDULER_ENV]
        log.info("scheduler from $%s: %s", SCHEDULER_ENV, scheduler)
    if scheduler or scheduler_file:
        if scheduler_file and not Path(scheduler_file).is_file():
            raise InputError(f"{scheduler_file}: scheduler file not found")
        client = Client(address=scheduler, scheduler_file=scheduler_file, timeout="30s")
        # on SLURM / Kubernetes the driver may start before the workers
        try:
            client.wait_for_workers(1, timeout=300)
        except TimeoutError as exc:
            client.close()
            raise FmapflowError(
                f"no Dask worker joined {client.scheduler.address} within 300 s") from exc
        try:
            n = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        except TypeError:  # older distributed
            n = len(client.scheduler_info().get("workers", {}))
        log.info("connected to %s (%d workers); dashboard %s", client.scheduler.address, n,
                 client.dashboard_link)
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    kwargs: dict[str, Any] = {
        "n_workers": n, "threads_per_worker": 1, "processes": True,
        # never listen beyond this machine unless the user starts a cluster themselves
        "host": "127.0.0.1", "dashboard_address": _free_dashboard(dashboard),
    }
    if dashboard is None:
        # the scheduler still serves its health routes over HTTP, by default on 8787:
        # an ephemeral loopback port instead, so side-by-side runs do not fight over it
        kwargs["scheduler_kwargs"] = {"dashboard": False, "dashboard_address": "127.0.0.1:0"}
    if memory_limit:
        kwargs["memory_limit"] = memory_limit
    _refuse_worker_reimport()
    try:
        cluster = LocalCluster(**kwargs)
    except RuntimeError as exc:  # "Nanny failed to start": a worker died starting up
        script = _main_script()
        raise FmapflowError(
            f"the LocalCluster workers could not start ({exc})"
            + (f"; if {script} calls run_collection or connect at module level, put the "
               'call under `if __name__ == "__main__":` (each worker imports the script '
               "again)" if script else "")
        ) from exc
    with cluster, Client(cluster) as client:
        log.info("LocalCluster with %d workers x 1 thread at %s; dashboard %s", n,
                 cluster.scheduler_address, client.dashboard_link)
        yield client


def _free_dashboard(address: str | None) -> str | None:
    """``address``, or the same host on a free port when its port is taken (a second run
    beside the first): distributed would pick one too, but with a bare UserWarning."""
    if not address or ":" not in address:
        return address
    host, _, port = address.rpartition(":")
    if not port.isdigit() or int(port) == 0:
        return address
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sk:
        try:
            sk.bind((host or "127.0.0.1", int(port)))
        except OSError:
            log.info("dashboard port %s is taken (another run?): using a free one", port)
            return f"{host}:0"
    return address


PROGRESS_ENV = "FMAPFLOW_PROGRESS"  # 0 / 1: force the live bars off / on


def _show_bars(progress: bool | None) -> bool:
    """Whether to draw live bars: ``progress`` if given, else ``$FMAPFLOW_PROGRESS`` (0/1),
    else when stderr is a terminal and the progress lines would be logged (not ``-q``)."""
    if progress is not None:
        return bool(progress)
    env = os.environ.get(PROGRESS_ENV, "").strip().lower()
    if env in ("0", "false", "no", "off"):
        return False
    if env in ("1", "true", "yes", "on"):
        return True
    try:
        tty = sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stderr
        tty = False
    return tty and log.isEnabledFor(logging.INFO)


class _Progress:
    """Progress per stage (done/total): throttled log lines, or with ``bars`` one live tqdm
    bar per stage on stderr (the log lines then go above the bars, the throttled ones are
    left out)."""

    def __init__(self, totals: dict[str, int], every: float = 5.0, *, bars: bool = False):
        self.totals = totals
        self.done = dict.fromkeys(totals, 0)
        self.skipped = dict.fromkeys(totals, 0)
        self.every = every
        self.t0 = self.last = time.perf_counter()
        self.last_done: dict[str, float] = {}
        self.bars: dict[str, Any] = {}
        if bars:
            width = max(map(len, totals), default=0)
            self.bars = {s: tqdm(total=n, desc=s.ljust(width), position=k, unit="task",
                                 file=sys.stderr, dynamic_ncols=True, leave=True)
                         for k, (s, n) in enumerate(totals.items())}

    def track(self, futures: Any) -> Iterator[Any]:
        """Iterate ``futures`` (``as_completed``); with bars, log records are written above
        them meanwhile, and the bars are closed when the loop ends (also on an error)."""
        if not self.bars:
            yield from futures
            return
        try:
            with logging_redirect_tqdm():
                yield from futures
        finally:
            self.close()

    def close(self) -> None:
        for b in self.bars.values():  # top first: the final bars stay, in stage order
            b.close()

    def update(self, stage: str, skipped: bool) -> None:
        self.last_done[stage] = time.perf_counter() - self.t0
        self.done[stage] += 1
        self.skipped[stage] += bool(skipped)
        now = time.perf_counter()
        finished = self.done[stage] == self.totals[stage]
        if self.bars:
            bar = self.bars[stage]
            if self.skipped[stage]:
                bar.set_postfix_str(f"{self.skipped[stage]} already done", refresh=False)
            bar.update(1)
            if finished:
                log.info("stage %s finished (%d computed, %d already done)", stage,
                         self.done[stage] - self.skipped[stage], self.skipped[stage])
            return
        if finished or now - self.last >= self.every:
            self.last = now
            parts = [f"{s} {self.done[s]}/{self.totals[s]}" for s in self.totals]
            n_done, n_all = sum(self.done.values()), sum(self.totals.values())
            bar = "#" * round(20 * n_done / n_all) if n_all else ""
            log.info("[%6.0f s] [%-20s] %s", now - self.t0, bar, ", ".join(parts))
            if finished:
                log.info("stage %s finished (%d computed, %d already done)", stage,
                         self.done[stage] - self.skipped[stage], self.skipped[stage])


def _resolve(client, store: RunStore, cfg: Config, d2: np.ndarray,
             manifold: list[bool]) -> Config:
    """The configuration with ``levels`` and ``matcher`` chosen (stored as "resolved");
    ``matcher="auto"`` runs the probe (:class:`fmapflow.maps.probe.ProbePolicy`) as a
    task and keeps its scores in the store (``matcher_probe``)."""
    ids = store.meta["shapes"]["ids"]
    levels = cfg.levels or levels_for(len(ids), group_size=cfg.group_size)
    if cfg.matcher != "auto" or not AUTO.n_shapes:
        facts = [ShapeFacts(id=i, manifold=m) for i, m in zip(ids, manifold, strict=True)]
        return _with_refinement(replace(cfg, levels=levels,
                                        matcher=resolve_matcher(cfg.matcher, facts)),
                                manifold)
    paths = store.meta["shapes"]["paths"]
    pick = spread_indices(d2, AUTO.n_shapes, seed=cfg.seed)
    fut = client.submit(tasks.probe_task, [(ids[k], paths[k]) for k in pick], manifold,
                        asdict(replace(cfg, levels=levels)),
                        dict(store.location.storage_options), pure=False,
                        key=f"probe-{uuid.uuid4().hex[:8]}")
    res = fut.result()
    store.set_meta(matcher_probe={"matcher": res["matcher"], "seconds": res["seconds"],
                                  **(res["probe"] or {})})
    log.info("matcher probe: %s in %.1f s", res["matcher"], res["seconds"])
    return _with_refinement(replace(cfg, levels=levels, matcher=res["matcher"]), manifold)


def _with_refinement(cfg: Config, manifold: list[bool]) -> Config:
    """``refine_size`` and ``latent_rank`` left to the data (None) resolved by
    :func:`fmapflow.config.refinement_defaults` from the scanned meshes."""
    size, rank = refinement_defaults(cfg, manifold)
    if cfg.refine_size is None:
        log.info("consistent refinement: %s (the default of the %s matcher in a run of %d "
                 "level%s on %s; --refine-size sets it)",
                 f"K = {cfg.basis_size} -> {size}" if size > cfg.basis_size else "off",
                 cfg.matcher, cfg.levels, "" if cfg.levels == 1 else "s",
                 "manifold meshes" if all(manifold) else "meshes that are not all manifold")
    return replace(cfg, refine_size=size, latent_rank=rank)


def _scan(client, store: RunStore, ids: list[str], paths: list[str], cfg: Config, *,
          bars: bool = False) -> None:
    """Stage 0 (skipped when the store has it): load, validate, D2."""
    if "shapes" in store.meta:
        log.info("scan: already done (%d shapes, %d set aside)", len(store.meta["shapes"]["ids"]),
                 len(store.meta["shapes"]["failures"]))
        return
    items = list(zip(ids, paths, strict=True))
    batches = [items[k: k + SCAN_BATCH] for k in range(0, len(items), SCAN_BATCH)]
    cfgd = asdict(cfg)
    opts = dict(store.location.storage_options)
    futs = [client.submit(tasks.scan_batch, b, cfgd, opts, retries=RETRIES, pure=False,
                          key=f"scan-{k}-{uuid.uuid4().hex[:8]}") for k, b in enumerate(batches)]
    prog = _Progress({"scan": len(futs)}, bars=bars)
    results: dict[str, dict] = {}
    for fut in prog.track(as_completed(futs)):
        for r in fut.result():
            results[r["id"]] = r
        prog.update("scan", False)
    ok = [r for sid in ids if (r := results[sid])["ok"]]
    failures = [{"id": sid, "path": p, "reason": results[sid]["error"]}
                for sid, p in zip(ids, paths, strict=True) if not results[sid]["ok"]]
    for f in failures:
        log.warning("set aside %s (%s): %s", f["id"], f["path"], f["reason"])
    if not ok:
        raise InputError("no usable shape in the input: " + "; ".join(
            f"{f['path']}: {f['reason']}" for f in failures[:5]))
    by_id = dict(zip(ids, paths, strict=True))
    store.write_driver_array("shapes/d2", SHAPES, np.array([r["d2"] for r in ok]))
    store.write_driver_array("shapes/n_vertices", SHAPES,
                             np.array([r["n_vertices"] for r in ok], np.int64))
    store.write_driver_array("shapes/manifold", SHAPES,
                             np.array([r["manifold"] for r in ok], np.int8))
    store.set_meta(shapes={"ids": [r["id"] for r in ok],
                           "paths": [by_id[r["id"]] for r in ok], "failures": failures})


def _grouping_costs(client, store: RunStore, cfg: Config, d2: np.ndarray, *,
                    bars: bool = False) -> np.ndarray | None:
    """Match scores of the level-1 grouping graph (``cfg.grouping="rigid"``), computed by
    :func:`~fmapflow.workflow.scores.score_edges_task` batches and kept in the store (a
    rerun reuses them); None when the grouping uses D2 alone or makes one group."""
    if cfg.grouping != "rigid" or cfg.levels == 1:
        return None
    edges = grouping_graph(d2, group_size=cfg.group_size, k=cfg.grouping_knn)
    if not len(edges):
        return None
    if store.has("shapes/grouping_costs") and store.has("shapes/grouping_edges"):
        kept = np.asarray(store.root["shapes/grouping_edges"][...])
        if kept.shape == edges.shape and (kept == edges).all():
            log.info("grouping scores: already done (%d shape pairs)", len(edges))
            return np.asarray(store.root["shapes/grouping_costs"][...])
    ids, paths = store.meta["shapes"]["ids"], store.meta["shapes"]["paths"]
    cfgd, opts = asdict(cfg), dict(store.location.storage_options)
    t0 = time.perf_counter()
    futs, rows_of = [], {}
    for b, rows in enumerate(edge_batches(edges, len(ids))):
        used, local = np.unique(edges[rows], return_inverse=True)
        fut = client.submit(tasks.score_edges_task, [(ids[k], paths[k]) for k in used],
                            local.reshape(-1, 2), cfgd, opts, retries=RETRIES, pure=False,
                            key=f"scores-{b}-{uuid.uuid4().hex[:8]}")
        futs.append(fut)
        rows_of[fut.key] = rows
    costs = np.full(len(edges), np.nan)
    prog = _Progress({"grouping scores": len(futs)}, bars=bars)
    failed: dict[str, str] = {}
    for fut in prog.track(as_completed(futs)):
        res = fut.result()
        costs[rows_of[fut.key]] = res["costs"]
        failed.update({f["id"]: f["reason"] for f in res["failed"]})
        prog.update("grouping scores", False)
    for sid, why in failed.items():
        log.warning("grouping scores: %s could not be aligned (%s); its pairs count as "
                    "dissimilar", sid, why)
    store.write_driver_array("shapes/grouping_edges", SHAPES, edges)
    store.write_driver_array("shapes/grouping_costs", SHAPES, costs)
    dt = time.perf_counter() - t0
    log.info("grouping scores: %d shape pairs in %.1f s (%d tasks)", len(edges), dt, len(futs))
    return costs


def _plan(client, store: RunStore, cfg: Config, *,
          bars: bool = False) -> tuple[Config, Hierarchy]:
    if "hierarchy" in store.meta and "resolved" in store.meta:
        return Config(**store.meta["resolved"]), Hierarchy.from_json(store.meta["hierarchy"])
    d2 = store.root["shapes/d2"][...]
    manifold = [bool(x) for x in store.root["shapes/manifold"][...]]
    rcfg = _resolve(client, store, cfg, d2, manifold)
    costs = _grouping_costs(client, store, rcfg, d2, bars=bars)
    fut = client.submit(
        plan_hierarchy, d2, levels=rcfg.levels, group_size=rcfg.group_size,
        knn=rcfg.grouping_knn, latent=rcfg.latent_graph, latent_knn=rcfg.latent_knn,
        seed=rcfg.seed, edge_costs=costs, pure=False, key=f"grouping-{uuid.uuid4().hex[:8]}",
    )
    h = fut.result()
    nodes = [level_path(lvl + 1, g) for lvl, gs in enumerate(h.levels) for g in range(len(gs))]
    nodes += [f"{level_path(lvl + 1, g)}/init" for lvl in range(1, h.depth)
              for g in range(len(h.levels[lvl]))]
    n = d2.shape[0]
    nodes += [network_path(b) for b in range((n + COMPOSE_BATCH - 1) // COMPOSE_BATCH)]
    store.ensure_groups(nodes)
    sizes = [len(g) for g in h.levels[0]]
    log.info("hierarchy: %d levels; level 1: %d groups of %d-%d shapes%s", h.depth,
             len(h.levels[0]), min(sizes), max(sizes),
             "".join(f"; level {lvl + 1}: {len(h.levels[lvl])} groups"
                     for lvl in range(1, h.depth)))
    store.set_meta(resolved=asdict(rcfg), hierarchy=h.to_json())
    return rcfg, h


def run_collection(
    input: str | Path,
    store: str | Path,
    *,
    config: Config | None = None,
    client: Any = None,
    workers: int | None = None,
    scheduler: str | None = None,
    scheduler_file: str | None = None,
    cluster: Any = None,
    overwrite: bool = False,
    wait: bool = False,
    progress: bool | None = None,
    storage_options: dict | None = None,
) -> dict[str, Any]:
    """Compute the consistent map network of a collection into a store (resumable).

    Parameters
    ----------
    input : str or Path
        Folder of meshes, or a manifest (see :func:`fmapflow.geometry.find_shape_files`);
        a local path or an fsspec URL (``s3://bucket/shapes/``).
    store : str or Path
        The run's Zarr store (created, or resumed when it exists with the same
        configuration and inputs): a local path or an fsspec URL
        (``s3://bucket/runs/run.zarr``); its lock and resume work there too.
    config : Config, optional
        Paper defaults if omitted; ``levels=None`` chooses the depth from the size.
    client : distributed.Client, optional
        Use this client; otherwise :func:`connect` with ``workers`` / ``scheduler`` /
        ``scheduler_file`` / ``cluster`` (batch jobs, see there).
    overwrite : bool
        Delete an existing store and start again.
    wait : bool
        When another run holds the store's lock (``STORE/.fmapflow.lock``, see
        :mod:`fmapflow.workflow.lock`), wait for it to finish instead of raising.
    progress : bool, optional
        Live progress bars per stage on stderr (True) or throttled progress lines in the
        log (False); default (None): ``$FMAPFLOW_PROGRESS`` (0 / 1) if set, else bars when
        stderr is a terminal and INFO records of ``fmapflow`` are logged.
    storage_options : dict, optional
        fsspec options for the URLs of ``input`` and ``store`` (``{"endpoint_url": ...}``);
        they go to the workers with the tasks but are never written into the store.
        Credentials are better left to the environment (:mod:`fmapflow.locations`).

    Returns
    -------
    dict
        Summary: counts of computed and skipped tasks per stage, failures, timings;
        ``redone``: the nodes that had a completion marker but failed verification and
        were computed again, with the reason (``[{"node": ..., "reason": ...}]``).

    Raises
    ------
    InputError
        Bad input or options; the store path is a file; another live run holds the
        store (without ``wait``; the message names its pid, host and command).

    Notes
    -----
    The embedded ``LocalCluster`` starts its workers as new Python processes ("spawn"),
    and each of them imports the main module again.  A script must therefore call
    ``run_collection`` (and :func:`connect`) only under ``if __name__ == "__main__":``::

        import fmapflow

        if __name__ == "__main__":
            fmapflow.run_collection("shapes/", "out/run.zarr")

    Called at module level instead, every worker re-runs the script when it starts
    (everything above the call too) and reaches the call again while still starting up.
    Plain Dask then fails with pages of tracebacks from both processes: the worker's
    ``RuntimeError: An attempt has been made to start a new process before the current
    process has finished its bootstrapping phase`` and the script's ``RuntimeError:
    Nanny failed to start.``  fmapflow stops the worker's call before it touches the store
    (``FmapflowError: script.py calls run_collection (or connect) at module level, so every
    Dask worker process re-runs it when it starts: put the call under if __name__ ==
    "__main__":``) and the script fails with ``FmapflowError: the LocalCluster workers
    could not start (Nanny failed to start.); if script.py calls run_collection or connect
    at module level, put the call under if __name__ == "__main__": ...``.  The command
    line (``fmapflow run``) and notebooks are not affected, and neither is a run on an
    existing cluster (``client``, ``scheduler``).
    """
    _refuse_worker_reimport()
    cfg = config or Config()  # Config checks its own fields (matcher, latent graph)
    if cfg.correspondences:
        path = Path(cfg.correspondences).resolve()
        read_point_correspondences(path)  # a bad file fails here, before any work
        cfg = replace(cfg, correspondences=str(path))
    found = find_shape_files(input, storage_options=storage_options)
    if not found:
        raise InputError(f"{input}: no shape files found")
    ids = list(found)
    paths = [p if is_url(p) else str(Path(p).resolve()) for p in found.values()]
    where = as_location(store, storage_options)
    with store_lock(where, wait=wait):  # released on return, error and Ctrl-C
        st = RunStore.create(where, config=cfg, inputs={"ids": ids, "paths": paths},
                             overwrite=overwrite)
        bars = _show_bars(progress)
        if client is None:
            with connect(workers=workers, scheduler=scheduler,
                         scheduler_file=scheduler_file, cluster=cluster) as c:
                return _run(c, st, ids, paths, cfg, bars=bars)
        return _run(client, st, ids, paths, cfg, bars=bars)


def _run(client, st: RunStore, ids, paths, cfg: Config, *,
         bars: bool = False) -> dict[str, Any]:
    t0 = time.perf_counter()
    store_path = st.location  # with its storage options: the tasks reopen it
    _scan(client, st, ids, paths, cfg, bars=bars)
    rcfg, h = _plan(client, st, cfg, bars=bars)
    # nodes with a marker that fail the cheap check (file sizes) are said up front; the
    # tasks' full check (digests) reports the others in their results
    redone: dict[str, str] = {}
    for nodes in task_nodes(st).values():
        for node in nodes:
            problem = st.check(node, verify=False)[1]
            if problem is not None:
                redone[node] = problem
                log.warning("redoing %s: %s", node, problem)
    cfgd = asdict(rcfg)
    token = uuid.uuid4().hex[:8]
    stage_of: dict[str, str] = {}
    futs: list = []

    def submit(stage, fn, *args, key):
        f = client.submit(fn, *args, retries=RETRIES, pure=False, key=f"{key}-{token}")
        stage_of[f.key] = stage
        futs.append(f)
        return f

    below = [submit("level 1", tasks.solve_shape_group, store_path, g, members, cfgd,
                    key=f"solve-1-{g}") for g, members in enumerate(h.levels[0])]
    for lvl in range(1, h.depth):
        current = []
        for G, members in enumerate(h.levels[lvl]):
            nbrs = tasks.init_tasks(h.edges[lvl][G])
            inits = [
                # after every member of G: the maps are padded to the largest member
                submit(f"init {lvl + 1}", tasks.interlatent_task, store_path, lvl + 1, G, a,
                       nb, cfgd, *[below[m] for m in members],
                       key=f"init-{lvl + 1}-{G}-{a}")
                for a, nb in sorted(nbrs.items())
            ]
            current.append(submit(f"level {lvl + 1}", tasks.solve_latent_group, store_path,
                                  lvl + 1, G, cfgd, *inits, *[below[m] for m in members],
                                  key=f"solve-{lvl + 1}-{G}"))

        below = current
    top = below[0]
    n = len(st.meta["shapes"]["ids"])
    for b in range((n + COMPOSE_BATCH - 1) // COMPOSE_BATCH):
        shapes = list(range(b * COMPOSE_BATCH, min(n, (b + 1) * COMPOSE_BATCH)))
        submit("compose", tasks.compose_batch, store_path, b, shapes, top, key=f"compose-{b}")
    stages = list(dict.fromkeys(stage_of.values()))
    prog = _Progress({s: sum(1 for v in stage_of.values() if v == s) for s in stages},
                     bars=bars)
    results: list[dict] = []
    errors: list[dict] = []
    timeline: list[list] = []  # [stage, worker, finished at (s after submission), task s]
    for fut in prog.track(as_completed(futs)):
        stage = stage_of[fut.key]
        if fut.status == "error":
            exc = fut.exception()
            errors.append({"task": fut.key.rsplit("-", 1)[0], "stage": stage,
                           "error": f"{type(exc).__name__}: {exc}"})
            log.error("task %s failed: %s", fut.key, exc)
            prog.update(stage, False)
            continue
        r = fut.result()
        results.append(r)
        if r.get("redone") and r["node"] not in redone:
            redone[r["node"]] = r["redone"]
            log.warning("redid %s: %s", r["node"], r["redone"])
        if r.get("status") == "computed":
            timeline.append([stage, str(r.get("worker", "?")),
                             round(time.perf_counter() - prog.t0, 3),
                             round(float(r.get("seconds", 0.0)), 3)])
        prog.update(stage, r.get("status") == "skipped")
    summary = _summarize(st, results, errors, stages, stage_of, time.perf_counter() - t0,
                         redone=redone)
    # when each stage's last task finished (s after submission), and the task time spent
    summary["stage_finished_at"] = prog.last_done
    summary["timeline"] = timeline
    summary["stage_task_seconds"] = {
        s: float(sum(sec for st_, _, _, sec in timeline if st_ == s)) for s in stages
    }
    if errors:
        raise FmapflowError(
            f"{len(errors)} task(s) failed (first: {errors[0]['task']}: {errors[0]['error']}); "
            f"finished work is kept in {st.path}: fix the cause and rerun the same command "
            "to resume, `fmapflow status` shows the details"
        )
    return summary


def _stage_of_node(node: str) -> str:
    if node.startswith("network/"):
        return "compose"
    if "/init/" in node:
        return f"init {node.split('/')[1]}"
    return f"level {node.split('/')[1]}"


def _summarize(st, results, errors, stages, stage_of, seconds,
               redone: dict[str, str] | None = None) -> dict[str, Any]:
    computed = {r["node"] for r in results if r["status"] == "computed"}
    by_stage: dict[str, dict[str, int]] = {s: {"computed": 0, "skipped": 0} for s in stages}
    for r in results:
        stage = _stage_of_node(r["node"])
        by_stage.setdefault(stage, {"computed": 0, "skipped": 0})[r["status"]] += 1
    set_aside = list(st.meta["shapes"]["failures"])
    for r in results:
        set_aside.extend(r.get("failed", []))
    latent = [r["latent_dim"] for r in results if r["node"].startswith("network/")]
    summary = {
        "store": str(st.path),
        "n_inputs": len(st.meta["inputs"]["ids"]),
        "n_shapes": int(sum(r["n"] for r in results if r["node"].startswith("network/"))),
        "latent_dim": int(latent[0]) if latent else None,
        "levels": len(st.meta["hierarchy"]["levels"]),
        "stages": by_stage,
        "set_aside": set_aside,
        # had a marker, failed verification, computed again
        "redone": [{"node": node, "reason": why} for node, why in (redone or {}).items()
                   if node in computed],
        "errors": errors,
        "seconds": seconds,
        "finished": not errors,
    }
    st.set_meta(last_run=summary)
    log.info("run %s in %.1f s: %s", "finished" if not errors else "INCOMPLETE", seconds,
             ", ".join(f"{s}: {v['computed']} computed, {v['skipped']} skipped"
                       for s, v in by_stage.items()))
    return summary

