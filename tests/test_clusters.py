"""Cluster deployment: SLURM/PBS job scripts (dask-jobqueue), the Dask Operator manifests.

No batch system or Kubernetes here: the job scripts are rendered without submitting (the
schedulers listen on 127.0.0.1 only), one SLURM run goes through a stand-in ``sbatch`` that
runs the job script on this machine, and the manifests in deploy/kubernetes/ are checked
against the operator's own spec builder, controller and CRD schemas.
"""

from __future__ import annotations

import os
import shlex
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from fmapflow.cli import build_parser
from fmapflow.cli.commands import _cluster_from
from fmapflow.errors import InputError
from fmapflow.workflow.clusters import THREAD_ENV, dashboard_link, make_cluster
from fmapflow.workflow.run import SCHEDULER_ENV, connect, run_collection

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "kubernetes"
SIZES = dict(jobs=8, cores=16, memory="32GiB", walltime="04:00:00")
LOOPBACK = dict(host="127.0.0.1", dashboard="127.0.0.1:0")  # scheduler and dashboard


def _worker_line(script: str) -> list[str]:
    lines = [ln for ln in script.splitlines() if "distributed.cli.dask_worker" in ln
             or " worker " in f" {ln} "]
    assert len(lines) == 1, script
    return shlex.split(lines[0], posix=False)


@pytest.fixture
def no_batch_system(monkeypatch, tmp_path):
    """PATH without sbatch/qsub: making a cluster and rendering its script must not call
    them (only scaling submits)."""
    pytest.importorskip("dask_jobqueue", reason="dask-jobqueue not installed (.[hpc])")
    bindir = tmp_path / "empty-bin"
    bindir.mkdir()
    monkeypatch.setenv("PATH", str(bindir))


# --- dask-jobqueue ----------------------------------------------------------------------


def test_slurm_job_script(no_batch_system):
    with make_cluster("slurm", **SIZES, queue="compute", account="proj42",
                      job_extra=["--constraint=haswell"], **LOOPBACK) as cluster:
        script = cluster.job_script()
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        assert cluster.dashboard_link.startswith("http://127.0.0.1:")
        assert not cluster.workers  # nothing submitted
        bound = {s.getsockname()[0] for s in cluster.scheduler.http_server._sockets.values()}
        assert bound == {"127.0.0.1"}
    head = [ln for ln in script.splitlines() if ln.startswith("#SBATCH")]
    for line in ["#SBATCH -p compute", "#SBATCH -A proj42", "#SBATCH -n 1",
                 "#SBATCH --cpus-per-task=16", "#SBATCH --mem=32G", "#SBATCH -t 04:00:00",
                 "#SBATCH --constraint=haswell", "#SBATCH -J fmapflow-worker"]:
        assert line in head, script
    exports = [f"export {k}=1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")]
    lines = script.splitlines()
    cmd = _worker_line(script)
    for e in exports:
        assert lines.index(e) < lines.index(next(ln for ln in lines if "dask_worker" in ln))
    # `python -m distributed.cli.dask_worker` is the `dask worker` command (never the
    # removed dask-worker executable), one single-threaded process per core
    assert cmd[:3] == [sys.executable, "-m", "distributed.cli.dask_worker"]
    assert "dask-worker" not in cmd
    assert cmd[3] == address
    opts = dict(zip(cmd[4:], cmd[5:], strict=False))  # each token -> the next
    assert opts["--nthreads"] == "1" and opts["--nworkers"] == "16"
    assert opts["--memory-limit"] == "2.00GiB"  # 32 GiB / 16
    assert "--nanny" in cmd


def test_dashboard_link():
    """Dask's link names the scheduler's host (the login node's address, which the compute
    nodes use) although the dashboard listens on the loopback: the logged link is where it
    listens."""
    from types import SimpleNamespace

    fake = SimpleNamespace(scheduler=SimpleNamespace(http_server=SimpleNamespace(port=8790)),
                           dashboard_link="http://10.0.0.5:8790/status")
    assert dashboard_link(fake, "127.0.0.1:8787") == "http://127.0.0.1:8790/status"
    assert dashboard_link(fake, ":8787") == fake.dashboard_link
    assert dashboard_link(fake, None) == fake.dashboard_link


def test_pbs_job_script(no_batch_system):
    with make_cluster("pbs", **SIZES, queue="workq", account="proj42",
                      job_extra=["-l place=scatter"], **LOOPBACK) as cluster:
        script = cluster.job_script()
    head = [ln for ln in script.splitlines() if ln.startswith("#PBS")]
    for line in ["#PBS -q workq", "#PBS -A proj42", "#PBS -l select=1:ncpus=16:mem=32GB",
                 "#PBS -l walltime=04:00:00", "#PBS -l place=scatter"]:
        assert line in head, script
    assert "export OMP_NUM_THREADS=1" in script and "export OPENBLAS_NUM_THREADS=1" in script
    cmd = _worker_line(script)
    assert cmd[1:3] == ["-m", "distributed.cli.dask_worker"]
    assert "--nworkers" in cmd and cmd[cmd.index("--nworkers") + 1] == "16"


def test_job_script_options(no_batch_system):
    """processes splits the cores; the user's prologue follows the thread settings."""
    with make_cluster("slurm", jobs=1, cores=8, memory="16GiB", walltime="01:00:00",
                      processes=4, host="127.0.0.1", dashboard=None,
                      job_script_prologue=["source /shared/venv/bin/activate"]) as cluster:
        script = cluster.job_script()
    cmd = _worker_line(script)
    assert cmd[cmd.index("--nthreads") + 1] == "2" and cmd[cmd.index("--nworkers") + 1] == "4"
    assert script.index("export OMP_NUM_THREADS=1") < script.index("source /shared/venv")


@pytest.mark.parametrize("kw, match", [
    (dict(kind="sge"), "expected one of"),
    (dict(jobs=0), "--jobs"),
    (dict(cores=None, memory=None), "needs --cores and --memory"),
    (dict(cores=16, processes=5), "do not split"),
    (dict(memory="lots"), "--cluster slurm"),
])
def test_make_cluster_errors(no_batch_system, kw, match):
    args = {"kind": "slurm", **SIZES, **LOOPBACK, **kw}
    with pytest.raises(InputError, match=match):
        make_cluster(args.pop("kind"), **args)


def test_missing_dask_jobqueue(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask_jobqueue", None)  # import raises ImportError
    with pytest.raises(InputError, match=r"pip install 'fmapflow\[hpc\]'"):
        make_cluster("slurm", **SIZES)


def test_cli_cluster_options(monkeypatch):
    parser = build_parser()
    args = parser.parse_args([
        "run", "--input", "in", "--store", "out.zarr", "--cluster", "slurm", "--jobs", "8",
        "--cores", "16", "--memory", "32GiB", "--walltime", "04:00:00", "--queue", "q",
        "--account", "a", "--job-extra=--constraint=haswell", "--job-extra=--gres=tmp:1"])
    assert _cluster_from(args) == {
        "kind": "slurm", "jobs": 8, "cores": 16, "memory": "32GiB", "walltime": "04:00:00",
        "queue": "q", "account": "a", "job_extra": ["--constraint=haswell", "--gres=tmp:1"]}
    local = parser.parse_args(["run", "--input", "in", "--store", "s", "--workers", "2"])
    assert _cluster_from(local) is None
    with pytest.raises(InputError, match="--jobs is for --cluster slurm or pbs"):
        _cluster_from(parser.parse_args(["run", "--input", "i", "--store", "s", "--jobs", "2"]))
    with pytest.raises(InputError, match="needs --jobs"):
        _cluster_from(parser.parse_args(["run", "--input", "i", "--store", "s",
                                         "--cluster", "pbs"]))
    # _cmd_run hands it to run_collection
    seen = {}

    def fake_run(*a, **kw):
        seen.update(kw)
        raise InputError("stop here")

    monkeypatch.setattr("fmapflow.cli.commands.run_collection", fake_run)
    from fmapflow.cli import main

    assert main(["run", "--input", "i", "--store", "s", "--cluster", "pbs", "--jobs", "2",
                 "--cores", "4", "--memory", "8GiB"]) == 1
    assert seen["cluster"]["kind"] == "pbs" and seen["cluster"]["jobs"] == 2


def test_connect_refuses_cluster_with_scheduler():
    with pytest.raises(InputError, match="not both"), \
            connect(cluster={"kind": "slurm", **SIZES}, scheduler="tcp://127.0.0.1:1"):
        pass


FAKE_SBATCH = """#!/usr/bin/env bash
# stand-in for sbatch: run the job script on this machine in its own session, the job id
# being that session's pid; its stdout/stderr go to $FAKE_SLURM_DIR/job-ID.log
set -euo pipefail
n=$(ls "$FAKE_SLURM_DIR" | wc -l)
cp "$1" "$FAKE_SLURM_DIR/script-$n.sh"
setsid bash "$FAKE_SLURM_DIR/script-$n.sh" >"$FAKE_SLURM_DIR/job-$n.log" 2>&1 </dev/null &
echo "$!" >"$FAKE_SLURM_DIR/script-$n.pid"
echo "Submitted batch job $!"
"""
FAKE_SCANCEL = """#!/usr/bin/env bash
# stand-in for scancel: end the job's session (started by the fake sbatch above)
kill -TERM -- "-$1" 2>/dev/null || true
"""


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture
def fake_slurm(no_batch_system, tmp_path, monkeypatch):
    """Stand-in sbatch/scancel on PATH (no real one): the job directory, and the process
    groups of the jobs are killed at the end if still alive (only those it started)."""
    bindir = Path(os.environ["PATH"])
    jobs = tmp_path / "jobs"
    jobs.mkdir()
    for name, text in [("sbatch", FAKE_SBATCH), ("scancel", FAKE_SCANCEL)]:
        (bindir / name).write_text(text)
        (bindir / name).chmod(stat.S_IRWXU)
    # bash, cp, setsid ... for the stand-ins
    monkeypatch.setenv("PATH", f"{bindir}:/usr/bin:/bin")
    monkeypatch.setenv("FAKE_SLURM_DIR", str(jobs))
    yield jobs
    for pgid in _job_groups(jobs):
        if _group_alive(pgid):
            os.killpg(pgid, signal.SIGKILL)


def _job_groups(jobs: Path) -> list[int]:
    return [int(p.read_text()) for p in sorted(jobs.glob("script-*.pid"))]


def _wait_cancelled(jobs: Path) -> None:
    deadline = time.monotonic() + 30
    while any(map(_group_alive, _job_groups(jobs))) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(map(_group_alive, _job_groups(jobs))), "the jobs were not cancelled"


# one job of 2 single-threaded workers, everything on the loopback interface
FAKE_JOB = {"kind": "slurm", "jobs": 1, "cores": 2, "memory": "4GiB", "walltime": "00:10:00",
            "interface": "lo", "dashboard": "127.0.0.1:0"}


@pytest.mark.slow
def test_slurm_workers_through_fake_sbatch(fake_slurm, tmp_path):
    """connect(cluster=...) submits the job; its script's workers join the scheduler with
    one thread each and single-threaded BLAS; closing cancels the job."""
    spec = {**FAKE_JOB, "local_directory": str(tmp_path / "scratch")}
    with connect(cluster=spec, dashboard=None) as client:
        client.wait_for_workers(2, timeout=120)
        assert len(_job_groups(fake_slurm)) == 1
        info = client.scheduler_info(n_workers=-1)["workers"]
        assert len(info) == 2
        assert all(w["nthreads"] == 1 for w in info.values())
        assert all(a.startswith("tcp://127.0.0.1:") for a in info)
        env = client.run(lambda: {k: os.environ.get(k) for k in THREAD_ENV})
        assert all(e == THREAD_ENV for e in env.values())
    _wait_cancelled(fake_slurm)


@pytest.mark.slow
def test_run_collection_on_fake_slurm(fake_slurm, tmp_path):
    """A whole (small) run on batch jobs: run_collection(cluster=...) as `fmapflow run
    --cluster slurm` calls it."""
    from fmapflow.config import Config
    from fmapflow.synth.collection import write_collection

    write_collection(tmp_path / "chairs", family="chairs", count=8, seed=3)
    cfg = Config(levels=1, group_size=8, basis_size=20, samples=40)
    summary = run_collection(tmp_path / "chairs" / "shapes", tmp_path / "run.zarr", config=cfg,
                             cluster=FAKE_JOB)
    assert summary["finished"] and summary["n_shapes"] == 8
    _wait_cancelled(fake_slurm)


def test_workflow_script_dry_run(no_batch_system):
    pytest.importorskip("dask_jobqueue")
    out = subprocess.run(
        [sys.executable, str(ROOT / "workflows" / "slurm_run.py"), "--dry-run", "--jobs", "2",
         "--cores", "4", "--memory", "8GiB", "--walltime", "00:30:00", "--interface", "lo"],
        capture_output=True, text=True, timeout=120, env={**os.environ, "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert "#SBATCH --cpus-per-task=4" in out.stdout
    assert "distributed.cli.dask_worker tcp://127.0.0.1:" in out.stdout


# --- DASK_SCHEDULER_ADDRESS (the DaskJob's job pod) ---------------------------------------


def test_connect_uses_dask_scheduler_address(monkeypatch):
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address="127.0.0.1:0") as cluster:
        monkeypatch.setenv(SCHEDULER_ENV, cluster.scheduler_address)
        with connect() as client:
            assert client.scheduler.address == cluster.scheduler_address


# --- Kubernetes: the Dask Operator ---------------------------------------------------------


@pytest.fixture(scope="module")
def operator():
    return pytest.importorskip(
        "dask_kubernetes.operator",
        reason="dask-kubernetes not installed (pip install 'fmapflow[k8s]')")


def _load(name: str) -> dict:
    return yaml.safe_load((K8S / name).read_text())


def _container(pod_spec: dict, name: str) -> dict:
    (c,) = [c for c in pod_spec["containers"] if c["name"] == name]
    return c


def _args(obj) -> list[list[str]]:
    """Every container's args and command in a manifest."""
    if isinstance(obj, dict):
        found = [obj[k] for k in ("args", "command") if isinstance(obj.get(k), list)]
        return found + [a for v in obj.values() for a in _args(v)]
    if isinstance(obj, list):
        return [a for v in obj for a in _args(v)]
    return []


def test_daskcluster_matches_spec_builder(operator):
    mine = _load("daskcluster.yaml")
    worker = _container(mine["spec"]["worker"]["spec"], "worker")
    ref = operator.make_cluster_spec(
        mine["metadata"]["name"], image=worker["image"],
        n_workers=mine["spec"]["worker"]["replicas"], resources=worker["resources"],
        env=THREAD_ENV | {"MKL_NUM_THREADS": "1"}, worker_command="dask worker")
    assert (mine["apiVersion"], mine["kind"]) == (ref["apiVersion"], ref["kind"])
    assert set(ref["spec"]) <= set(mine["spec"])
    assert mine["spec"]["idleTimeout"] == ref["spec"]["idleTimeout"]
    assert mine["spec"]["worker"]["replicas"] == ref["spec"]["worker"]["replicas"]
    for role in ("worker", "scheduler"):
        ref_c = _container(ref["spec"][role]["spec"], role)
        my_c = _container(mine["spec"][role]["spec"], role)
        assert set(ref_c) <= set(my_c), f"{role}: {set(ref_c) - set(my_c)} missing"
        assert my_c["image"] == ref_c["image"]
        assert my_c["ports"] == ref_c["ports"]
        assert all(e in my_c["env"] for e in ref_c["env"])
        for probe in ("readinessProbe", "livenessProbe"):
            assert my_c.get(probe) == ref_c.get(probe)
        # the builder's command, with `dask scheduler` for its (removed) dask-scheduler;
        # fmapflow's options after it
        ref_args = ref_c["args"]
        if ref_args[0] in ("dask-scheduler", "dask-worker"):
            ref_args = ["dask", ref_args[0].split("-")[1], *ref_args[1:]]
        assert my_c["args"][: len(ref_args)] == ref_args, role
    assert _container(mine["spec"]["worker"]["spec"], "worker")["resources"] == worker[
        "resources"]
    assert mine["spec"]["scheduler"]["service"] == ref["spec"]["scheduler"]["service"]
    wargs = worker["args"]
    assert wargs[wargs.index("--nthreads") + 1] == "1"
    assert "--nworkers" not in wargs  # one worker per pod: replicas scale it


def test_manifests_use_dask_subcommands():
    for name in ("daskcluster.yaml", "daskjob.yaml", "daskjob-s3.yaml", "driver-job.yaml",
                 "legacy/scheduler.yaml", "legacy/worker.yaml"):
        for doc in yaml.safe_load_all((K8S / name).read_text()):
            for args in _args(doc):
                assert "dask-scheduler" not in args and "dask-worker" not in args, name
                if args[0] == "dask":
                    assert args[1] in ("scheduler", "worker"), (name, args)


def test_daskjob_cluster_is_daskcluster(operator):
    """One cluster definition: the DaskJob's differs from daskcluster.yaml only in the name
    its scheduler Service selects."""
    cluster, job = _load("daskcluster.yaml"), _load("daskjob.yaml")
    name = job["metadata"]["name"]
    spec = job["spec"]["cluster"]["spec"]
    assert spec["scheduler"]["service"]["selector"]["dask.org/cluster-name"] == name
    expected = yaml.safe_load(yaml.safe_dump(cluster["spec"]))
    expected["scheduler"]["service"]["selector"]["dask.org/cluster-name"] = name
    assert spec == expected


def test_operator_pods(operator):
    """What the operator's controller makes of the manifests: the job pod gets
    DASK_SCHEDULER_ADDRESS and runs `fmapflow run` without a scheduler option (so connect()
    takes that variable); workers get DASK_WORKER_NAME for their --name."""
    ctl = pytest.importorskip("dask_kubernetes.operator.controller.controller")
    job = _load("daskjob.yaml")
    name, ns = job["metadata"]["name"], "science"
    pod = ctl.build_job_pod_spec(name, name, ns, job["spec"]["job"]["spec"], {}, {})
    c = _container(pod["spec"], "job")
    env = {e["name"]: e["value"] for e in c["env"]}
    assert env[SCHEDULER_ENV] == f"tcp://{name}-scheduler.{ns}.svc.cluster.local:8786"
    assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == "1"
    assert c["args"][:2] == ["fmapflow", "run"]
    args = build_parser().parse_args(c["args"][1:])
    assert (args.scheduler, args.scheduler_file, args.workers, args.cluster) == (
        None, None, None, "local")
    assert {m["mountPath"] for m in c["volumeMounts"]} == {"/data"}
    assert args.input.startswith("/data/") and args.store.startswith("/data/")

    cluster = _load("daskcluster.yaml")
    dep = ctl.build_worker_deployment_spec(
        "fmapflow-default", ns, "fmapflow", "abc123", cluster["spec"]["worker"]["spec"], {}, {})
    w = _container(dep["spec"]["template"]["spec"], "worker")
    names = {e["name"] for e in w["env"]}
    assert {"DASK_WORKER_NAME", SCHEDULER_ENV} <= names
    assert "$(DASK_WORKER_NAME)" in w["args"]
    # the driver Job of daskcluster.yaml talks to the Service the operator creates
    svc = ctl.SCHEDULER_NAME_TEMPLATE.format(cluster_name=cluster["metadata"]["name"])
    drv = _container(_load("driver-job.yaml")["spec"]["template"]["spec"], "driver")
    assert f"tcp://{svc}:8786" in drv["command"]


def test_object_storage_daskjob(operator):
    """daskjob-s3.yaml: the job pod runs `fmapflow run` on s3:// URLs with no data volume,
    and the workers (which write the store) get the same credentials Secret as the driver;
    apart from that its cluster is daskjob.yaml's."""
    ctl = pytest.importorskip("dask_kubernetes.operator.controller.controller")
    job, ref = _load("daskjob-s3.yaml"), _load("daskjob.yaml")
    name = job["metadata"]["name"]
    pod = ctl.build_job_pod_spec(name, name, "science", job["spec"]["job"]["spec"], {}, {})
    c = _container(pod["spec"], "job")
    args = build_parser().parse_args(c["args"][1:])
    assert args.input.startswith("s3://") and args.store.startswith("s3://")
    assert "volumes" not in pod["spec"] and "volumeMounts" not in c
    secret = c["envFrom"]
    worker = _container(job["spec"]["cluster"]["spec"]["worker"]["spec"], "worker")
    assert worker["envFrom"] == secret == [{"secretRef": {"name": "fmapflow-s3"}}]
    assert {m["mountPath"] for m in worker["volumeMounts"]} == {"/tmp"}
    # the rest of the cluster is the volume-based DaskJob's
    mine = yaml.safe_load(yaml.safe_dump(job["spec"]["cluster"]["spec"]))
    theirs = yaml.safe_load(yaml.safe_dump(ref["spec"]["cluster"]["spec"]))
    for spec in (mine, theirs):
        w = _container(spec["worker"]["spec"], "worker")
        w.pop("envFrom", None)
        w["volumeMounts"] = [m for m in w["volumeMounts"] if m["name"] != "data"]
        spec["worker"]["spec"]["volumes"] = [v for v in spec["worker"]["spec"]["volumes"]
                                             if v["name"] != "data"]
        spec["scheduler"]["service"]["selector"].pop("dask.org/cluster-name")
    assert mine == theirs


def _schema_errors(value, schema: dict, path: str = "spec") -> list[str]:
    """Type, required and unknown-field errors of ``value`` under a CRD's structural
    schema (an unknown field is not rejected by the API server but silently dropped)."""
    if value is None:
        return [] if schema.get("nullable") else [f"{path}: null"]
    t = schema.get("type")
    errors: list[str] = []
    if t == "object" or "properties" in schema:
        if not isinstance(value, dict):
            return [f"{path}: expected an object"]
        errors += [f"{path}.{r}: required" for r in schema.get("required", ())
                   if r not in value]
        props, extra = schema.get("properties"), schema.get("additionalProperties")
        for k, v in value.items():
            if props is not None and k in props:
                errors += _schema_errors(v, props[k], f"{path}.{k}")
            elif isinstance(extra, dict):
                errors += _schema_errors(v, extra, f"{path}.{k}")
            elif props is not None and not schema.get("x-kubernetes-preserve-unknown-fields"):
                errors.append(f"{path}.{k}: unknown field")
    elif t == "array":
        if not isinstance(value, list):
            return [f"{path}: expected a list"]
        for i, v in enumerate(value):
            errors += _schema_errors(v, schema.get("items", {}), f"{path}[{i}]")
    else:
        ok = {"string": str, "integer": int, "boolean": bool, "number": (int, float)}.get(t)
        if ok and (not isinstance(value, ok) or (t != "boolean" and isinstance(value, bool))):
            errors.append(f"{path}: {value!r} is not a {t}")
    return errors


def _crd_spec_schema(operator, kind: str) -> dict:
    crds = Path(operator.__file__).parent / "deployment/helm/dask-kubernetes-operator/crds"
    path = crds / f"{kind.lower()}.yaml"
    if not path.is_file():
        pytest.skip(f"{path.name}: the operator's CRD is not shipped in this dask-kubernetes")
    crd = yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    (version,) = [v for v in crd["spec"]["versions"] if v.get("storage", True)]
    return version["schema"]["openAPIV3Schema"]["properties"]["spec"]


@pytest.mark.parametrize("name", ["daskcluster.yaml", "daskjob.yaml", "daskjob-s3.yaml"])
def test_manifest_matches_crd_schema(operator, name):
    doc = _load(name)
    assert doc["apiVersion"] == "kubernetes.dask.org/v1"
    schema = _crd_spec_schema(operator, doc["kind"])
    assert _schema_errors(doc["spec"], schema) == []
    # the check sees a misspelt field and a bare number where Kubernetes wants a quantity
    bad = yaml.safe_load(yaml.safe_dump(doc["spec"]))
    pod = bad["worker"]["spec"] if "worker" in bad else bad["cluster"]["spec"]["worker"]["spec"]
    pod["containers"][0]["volumeMount"] = pod["containers"][0].pop("volumeMounts")
    pod["containers"][0]["resources"]["requests"]["cpu"] = 1
    errs = _schema_errors(bad, schema)
    assert len(errs) == 2 and "volumeMount: unknown field" in errs[0] + errs[1]


def test_kustomizations_list_existing_files():
    for kust in (K8S / "kustomization.yaml", K8S / "legacy" / "kustomization.yaml"):
        for res in yaml.safe_load(kust.read_text())["resources"]:
            assert (kust.parent / res).is_file(), (kust, res)
