"""Example workflow: a collection on SLURM (or PBS) batch jobs, from Python (dask-jobqueue).

What ``fmapflow run --cluster slurm`` does, written out.  Run it on the login node: the
Dask scheduler lives in this process and the workers, one single-threaded process per core
of each job, connect back to it, so the compute nodes must reach the login node
(``--interface ib0`` picks the network).  The dashboard stays on the login node's loopback
(``ssh -L 8787:127.0.0.1:8787 LOGIN-NODE``, then http://127.0.0.1:8787).  Input and store on
a filesystem every node sees; the Python of this process (a venv on that filesystem) is the
one the jobs start.

    pip install 'fmapflow[hpc]'
    python workflows/slurm_run.py --input /shared/shapes --store /shared/run.zarr \\
        --jobs 8 --cores 16 --memory 32GiB --walltime 04:00:00 [--queue Q] [--account A]
    python workflows/slurm_run.py ... --dry-run     # print the job script, submit nothing

The jobs are cancelled when the run ends (also on an error or Ctrl-C).  Resumable: when the
jobs hit their walltime or the run stops, rerun the same command; finished work is read back
from the store.  Options not given come from the ``jobqueue.slurm`` section of the Dask
configuration (``~/.config/dask/jobqueue.yaml``), if the site has one.
"""

from __future__ import annotations

import argparse
import json

from fmapflow.log import configure, get_logger
from fmapflow.workflow.clusters import make_cluster
from fmapflow.workflow.run import run_collection


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", help="folder of meshes or a manifest (shared filesystem)")
    ap.add_argument("--store", help="Zarr store to create or resume (shared filesystem)")
    ap.add_argument("--kind", choices=["slurm", "pbs"], default="slurm",
                    help="batch system (default slurm)")
    ap.add_argument("--jobs", type=int, default=2, help="batch jobs (default 2)")
    ap.add_argument("--cores", type=int, default=None, help="cores per job")
    ap.add_argument("--memory", default=None, help="memory per job, e.g. 32GiB")
    ap.add_argument("--walltime", default=None, help="time limit per job, HH:MM:SS")
    ap.add_argument("--queue", default=None, help="partition / queue")
    ap.add_argument("--account", default=None, help="account to charge")
    ap.add_argument("--job-extra", action="append", default=[], metavar="DIRECTIVE",
                    help="another #SBATCH/#PBS directive, e.g. --job-extra=--constraint=cpu")
    ap.add_argument("--interface", default=None, help="network interface, e.g. ib0")
    ap.add_argument("--dry-run", action="store_true",
                    help="print the job script and exit (nothing is submitted)")
    args = ap.parse_args()
    configure(0)
    opts = dict(jobs=args.jobs, cores=args.cores, memory=args.memory, walltime=args.walltime,
                queue=args.queue, account=args.account, job_extra=args.job_extra,
                interface=args.interface)
    if args.dry_run:
        # the scheduler starts (its address goes into the script) but no job is submitted
        with make_cluster(args.kind, **opts) as cluster:
            print(cluster.job_script())
        return
    if not (args.input and args.store):
        ap.error("--input and --store are required (except with --dry-run)")
    # connect(cluster=...) makes the cluster, scales it to --jobs, closes it at the end
    summary = run_collection(args.input, args.store, cluster={"kind": args.kind, **opts})
    get_logger("workflows.slurm_run").info(
        "network of %d shapes in %s: %s", summary["n_shapes"], args.store,
        json.dumps(summary["stages"]))


if __name__ == "__main__":
    main()
