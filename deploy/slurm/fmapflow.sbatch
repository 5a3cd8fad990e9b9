#!/usr/bin/env bash
# fmapflow on SLURM: one job holds the Dask scheduler (first node), one `dask worker`
# per task (one single-threaded process per CPU) and the driver (`fmapflow run`).
#
#   sbatch --export=ALL,INPUT=/shared/shapes,STORE=/shared/run.zarr deploy/slurm/fmapflow.sbatch
#
# INPUT and STORE must be on a filesystem that every node sees.  Resubmitting the same
# command resumes: finished work is read back from the store.  Activate the environment
# that has fmapflow installed before sbatch (the job inherits it), or set VENV.
#SBATCH --job-name=fmapflow
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --mem-per-cpu=2500M
#SBATCH --time=24:00:00
#SBATCH --output=fmapflow-%j.log
set -euo pipefail

: "${INPUT:?set INPUT to the folder of input meshes (shared filesystem)}"
: "${STORE:?set STORE to the Zarr store path (shared filesystem)}"
if [[ -n "${VENV:-}" ]]; then
    # shellcheck disable=SC1091
    source "$VENV/bin/activate"
fi
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1

rundir="${RUNDIR:-$(dirname "$STORE")/.fmapflow-slurm}/$SLURM_JOB_ID"
sched_file="$rundir/scheduler.json"
mkdir -p "$rundir"
head_node=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)

cleanup() {
    # only the job steps started below: workers first, then the scheduler
    for pid in ${worker_pid:-} ${scheduler_pid:-}; do
        kill "$pid" 2>/dev/null || true
        wait "$pid" 2>/dev/null || true
    done
}
trap cleanup EXIT

# Scheduler on the internal address of the first node (set DASK_INTERFACE=ib0 etc. to pick
# a network); the dashboard is reached with `ssh -L 8787:$head_node:8787 login-node`.
iface_args=()
host_args=(--host "$head_node")
if [[ -n "${DASK_INTERFACE:-}" ]]; then
    iface_args=(--interface "$DASK_INTERFACE")
    host_args=("${iface_args[@]}")
fi
srun --nodes=1 --ntasks=1 --cpus-per-task=1 --overlap --nodelist="$head_node" \
    dask scheduler "${host_args[@]}" \
    --dashboard-address "$head_node:8787" --scheduler-file "$sched_file" &
scheduler_pid=$!
for _ in $(seq 120); do
    [[ -s "$sched_file" ]] && break
    sleep 1
done
[[ -s "$sched_file" ]] || { echo "the scheduler did not start" >&2; exit 1; }

srun --ntasks="$SLURM_NTASKS" --cpus-per-task="$SLURM_CPUS_PER_TASK" --overlap \
    dask worker --scheduler-file "$sched_file" ${iface_args[@]+"${iface_args[@]}"} \
    --nthreads 1 --nworkers "$SLURM_CPUS_PER_TASK" --memory-limit 2GiB \
    --local-directory "${TMPDIR:-/tmp}" &
worker_pid=$!

# The driver runs in the batch step: it submits the tasks and writes the store metadata.
# FMAPFLOW_ARGS: extra options, e.g. "--group-size 30 --basis-size 30" (word-split on purpose).
# shellcheck disable=SC2086
fmapflow run --input "$INPUT" --store "$STORE" --scheduler-file "$sched_file" \
    ${FMAPFLOW_ARGS:-}
