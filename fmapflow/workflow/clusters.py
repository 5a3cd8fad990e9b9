"""Dask clusters on batch systems (SLURM, PBS) through ``dask-jobqueue``.

:func:`make_cluster` builds a ``SLURMCluster`` / ``PBSCluster`` laid out like the embedded
``LocalCluster`` of :func:`fmapflow.workflow.run.connect`: every batch job runs one
single-threaded worker process per core (``processes=cores``), with
``OMP/OPENBLAS/MKL_NUM_THREADS=1`` exported in the job script, so threaded BLAS does not
oversubscribe the node.  ``fmapflow run --cluster slurm --jobs 8 ...`` calls it through
``connect(cluster=...)``, which scales the cluster to ``jobs`` jobs and closes it (the jobs
are cancelled) when the run ends.

Network choices:

* The scheduler runs in the driver process (usually on a login node) and the workers on the
  compute nodes, so the scheduler's comm port must be reachable from them: it listens where
  dask-jobqueue puts it, i.e. on ``interface`` (``--interface ib0``; same option for the
  workers; ``jobqueue.<kind>.interface`` of the Dask configuration when not given) or on
  ``host`` (``scheduler_options={"host": ...}``, the scheduler only), otherwise on all
  interfaces with the address of the default route advertised; the port is a free one.
* The dashboard listens on the loopback of the driver's machine (``127.0.0.1:8787``; reach it
  with ``ssh -L 8787:127.0.0.1:8787 LOGIN-NODE``), not on dask-jobqueue's default ``:8787``
  (all interfaces of a shared login node).  ``dashboard="HOST:PORT"`` chooses another
  address, ``dashboard=None`` turns it off.

Nothing is submitted until the cluster is scaled: ``make_cluster(...).job_script()``
renders the job script without ``sbatch`` / ``qsub``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import dask
from distributed import Client

from ..errors import InputError
from ..log import get_logger

log = get_logger("fmapflow.workflow.clusters")

__all__ = ["KINDS", "THREAD_ENV", "cluster_client", "dashboard_link", "make_cluster"]

#: batch systems supported, with their dask-jobqueue cluster class
KINDS = {"slurm": "SLURMCluster", "pbs": "PBSCluster"}

#: exported at the top of every job script (the Dask nanny sets them too, for its workers)
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

DASHBOARD = "127.0.0.1:8787"
JOB_NAME = "fmapflow-worker"
# spill and scratch on the node's local disk, not on the shared filesystem (expanded by the
# job's shell)
LOCAL_DIRECTORY = "${TMPDIR:-/tmp}"


def _jobqueue():
    try:
        import dask_jobqueue
    except ImportError as exc:
        raise InputError(
            "--cluster slurm/pbs needs dask-jobqueue: pip install 'fmapflow[hpc]'") from exc
    return dask_jobqueue


def make_cluster(
    kind: str,
    *,
    jobs: int,
    cores: int | None,
    memory: str | None,
    walltime: str | None,
    queue: str | None = None,
    account: str | None = None,
    processes: int | None = None,
    job_extra: Iterable[str] = (),
    interface: str | None = None,
    host: str | None = None,
    dashboard: str | None = DASHBOARD,
    scheduler_options: dict[str, Any] | None = None,
    **kw: Any,
):
    """A dask-jobqueue cluster for ``kind`` (``"slurm"`` or ``"pbs"``), not yet scaled.

    Parameters
    ----------
    kind : {"slurm", "pbs"}
        The batch system.
    jobs : int
        Batch jobs the run will use (checked here; :func:`~fmapflow.workflow.run.connect`
        scales the cluster to it, so does ``cluster.scale(jobs=jobs)``).
    cores : int or None
        Cores per job (``#SBATCH --cpus-per-task`` / ``#PBS -l select=1:ncpus=``).
    memory : str or None
        Memory per job, e.g. ``"32GiB"`` (shared equally by its worker processes).
    walltime : str or None
        Time limit per job, ``HH:MM:SS``.
    queue, account : str, optional
        Partition/queue and account (``-p``/``-q``, ``-A``).
    processes : int, optional
        Worker processes per job; default ``cores`` (one single-threaded worker per core).
    job_extra : iterable of str
        More directives, without the prefix (``"--constraint=haswell"`` becomes
        ``#SBATCH --constraint=haswell``; ``"-l place=scatter"`` becomes ``#PBS -l ...``).
    interface : str, optional
        Network interface of the scheduler and the workers (``"ib0"``).
    host : str, optional
        Address the scheduler listens on (instead of ``interface``).
    dashboard : str or None
        Dashboard address of the scheduler (default ``127.0.0.1:8787``, another port when
        that one is taken); None: no dashboard.
    scheduler_options : dict, optional
        More keywords of :class:`distributed.Scheduler` (override the above).
    **kw
        Passed to the dask-jobqueue class (``log_directory``, ``local_directory``,
        ``job_script_prologue`` (appended to the thread settings), ``security``, ...).

    ``None`` for ``cores``, ``memory``, ``walltime``, ``queue``, ``account``, ``interface``
    takes the value of the ``jobqueue.<kind>`` section of the Dask configuration (a site's
    ``~/.config/dask/jobqueue.yaml``); its ``scheduler-options`` and
    ``job-script-prologue`` are kept, under the ones given here.

    Returns
    -------
    dask_jobqueue.SLURMCluster or dask_jobqueue.PBSCluster
        With its scheduler running in this process; no job submitted yet.

    Raises
    ------
    InputError
        Unknown ``kind``, bad sizes, dask-jobqueue not installed, or the batch system's
        options rejected by dask-jobqueue.
    """
    if kind not in KINDS:
        raise InputError(f"--cluster {kind!r}: expected one of local, {', '.join(KINDS)}")
    if not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"--jobs {jobs!r}: expected a positive number of batch jobs")
    jq = _jobqueue()

    def conf(key: str, default: Any = None) -> Any:
        return dask.config.get(f"jobqueue.{kind}.{key}", default)

    cores = cores if cores is not None else conf("cores")
    memory = memory if memory is not None else conf("memory")
    if not cores or not memory:
        raise InputError(
            f"--cluster {kind} needs --cores and --memory per job (or jobqueue.{kind}.cores "
            "and .memory in the Dask configuration)")
    if not isinstance(cores, int) or cores < 1:
        raise InputError(f"--cores {cores!r}: expected a positive number of cores per job")
    processes = processes or conf("processes") or cores
    if processes > cores:
        raise InputError(f"{processes} worker processes per job but only {cores} cores")
    if cores % processes:
        raise InputError(f"{cores} cores do not split into {processes} processes of whole "
                         "threads")

    sched = {"dashboard_address": dashboard or "127.0.0.1:0"}
    if dashboard is None:
        sched["dashboard"] = False
    sched.update(conf("scheduler-options") or {})
    if dashboard is not None:
        sched["dashboard_address"] = dashboard
    if host is not None:
        sched["host"] = host
    sched.update(scheduler_options or {})

    prologue = [*(conf("job-script-prologue") or []),
                *(f"export {k}={v}" for k, v in THREAD_ENV.items()),
                *kw.pop("job_script_prologue", ())]
    kw.setdefault("job_name", JOB_NAME)
    if conf("local-directory") is None:
        kw.setdefault("local_directory", LOCAL_DIRECTORY)
    extra = list(job_extra)
    cls = getattr(jq, KINDS[kind])
    try:
        return cls(
            cores=cores, memory=memory, processes=processes, walltime=walltime,
            queue=queue, account=account, interface=interface,
            job_extra_directives=extra or None, job_script_prologue=prologue,
            scheduler_options=sched, **kw,
        )
    except ValueError as exc:  # dask-jobqueue's checks of its keywords
        raise InputError(f"--cluster {kind}: {exc}") from exc



def dashboard_link(cluster: Any, dashboard: str | None) -> str:
    """The dashboard's link where it really listens: Dask's ``dashboard_link`` names the
    scheduler's host even when the dashboard is bound to the loopback."""
    host = (dashboard or "").rpartition(":")[0].strip("[]")
    port = getattr(getattr(cluster.scheduler, "http_server", None), "port", None)
    if dashboard is None or not port or host in ("", "0.0.0.0", "::"):
        return cluster.dashboard_link
    return f"http://{host}:{port}/status"


@contextlib.contextmanager
def cluster_client(cluster: Any, dashboard: str | None = DASHBOARD) -> Iterator[Any]:
    """A client of a batch-system cluster (what ``connect(cluster=...)`` does).

    ``cluster`` is either the keywords of :func:`make_cluster` (``kind`` and ``jobs``
    included): the cluster is made here, scaled to ``jobs`` jobs, and closed at the end,
    which cancels its jobs; or a Dask cluster object of the caller's, used as it is and not
    closed.  Tasks wait for the workers, so the run starts while the jobs are still queued.
    """
    if not isinstance(cluster, Mapping):
        with Client(cluster) as client:
            log.info("running on %s; dashboard %s", cluster, client.dashboard_link)
            yield client
        return
    opts = {"dashboard": dashboard, **cluster}
    kind = opts.pop("kind", None)
    if kind is None:
        raise InputError("cluster: the keywords of make_cluster need 'kind' (slurm or pbs)")
    made = make_cluster(kind, **opts)
    with made, Client(made) as client:
        made.scale(jobs=opts["jobs"])
        log.info("%s: %d jobs submitted (%s), scheduler %s; dashboard %s; the tasks start "
                 "as their workers join", kind.upper(), opts["jobs"], made.job_name,
                 made.scheduler_address, dashboard_link(made, opts["dashboard"]))
        log.debug("job script:\n%s", made.job_script())
        yield client
