#!/usr/bin/env bash
# A local Dask cluster for fmapflow: one scheduler and N single-threaded worker processes,
# all bound to 127.0.0.1, running in the background.
#
#   deploy/local/start-cluster.sh start DIR [NWORKERS]   # default 2 workers
#   fmapflow run --input shapes --store out/run.zarr --scheduler-file DIR/scheduler.json
#   deploy/local/start-cluster.sh stop DIR
#
# DIR receives scheduler.json, the pid files and the logs.  Ports: SCHEDULER_PORT (default
# 8786) and DASHBOARD_PORT (default 8787); 0 picks free ports (the scheduler file and the
# printed dashboard link tell which).  Stop only kills the processes this script started.
set -euo pipefail

usage() {
    echo "usage: $0 start DIR [NWORKERS] | $0 stop DIR" >&2
    exit 2
}

[[ $# -ge 2 ]] || usage
action=$1
dir=$2
nworkers=${3:-2}
sched_file="$dir/scheduler.json"

stop_pidfile() {
    local pidfile=$1 pid
    [[ -f "$pidfile" ]] || return 0
    pid=$(cat "$pidfile")
    if kill -0 "$pid" 2>/dev/null; then
        kill "$pid"
        for _ in $(seq 50); do
            kill -0 "$pid" 2>/dev/null || break
            sleep 0.2
        done
    fi
    rm -f "$pidfile"
}

case "$action" in
start)
    command -v dask >/dev/null || { echo "dask not found: activate the fmapflow environment" >&2; exit 1; }
    mkdir -p "$dir"
    if [[ -f "$dir/scheduler.pid" ]] && kill -0 "$(cat "$dir/scheduler.pid")" 2>/dev/null; then
        echo "a cluster is already running from $dir (stop it first)" >&2
        exit 1
    fi
    rm -f "$sched_file"
    export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
    nohup dask scheduler --host 127.0.0.1 --port "${SCHEDULER_PORT:-8786}" \
        --dashboard-address "127.0.0.1:${DASHBOARD_PORT:-8787}" \
        --scheduler-file "$sched_file" >"$dir/scheduler.log" 2>&1 &
    echo $! >"$dir/scheduler.pid"
    for _ in $(seq 150); do
        [[ -s "$sched_file" ]] && break
        kill -0 "$(cat "$dir/scheduler.pid")" 2>/dev/null || { cat "$dir/scheduler.log" >&2; exit 1; }
        sleep 0.2
    done
    [[ -s "$sched_file" ]] || { echo "scheduler did not start, see $dir/scheduler.log" >&2; exit 1; }
    nohup dask worker --scheduler-file "$sched_file" --host 127.0.0.1 --no-dashboard \
        --nthreads 1 --nworkers "$nworkers" --memory-limit 2GiB \
        --local-directory "$dir/workers" >"$dir/workers.log" 2>&1 &
    echo $! >"$dir/workers.pid"
    read -r address dashboard < <(python3 -c '
import json, sys
info = json.load(open(sys.argv[1]))
print(info["address"], info.get("services", {}).get("dashboard", ""))' "$sched_file")
    echo "scheduler: $address ($nworkers workers starting)"
    echo "dashboard: http://127.0.0.1:$dashboard/status"
    echo "run:       fmapflow run --input DIR --store PATH.zarr --scheduler-file $sched_file"
    echo "stop:      $0 stop $dir"
    ;;
stop)
    stop_pidfile "$dir/workers.pid"
    stop_pidfile "$dir/scheduler.pid"
    rm -f "$sched_file"
    echo "stopped the cluster of $dir"
    ;;
*)
    usage
    ;;
esac
