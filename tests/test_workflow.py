"""The multi-level workflow on Dask with its Zarr store: results, resume, damage, clusters.

One small generated collection (16 chairs, two levels of groups of 8) keeps every run to
seconds; the big runs are in benchmarks/bench_multilevel.py.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fmapflow.config import Config
from fmapflow.errors import FmapflowError, InputError
from fmapflow.synth.collection import write_collection
from fmapflow.workflow.access import open_network, run_status, transfer_vertices
from fmapflow.workflow.run import run_collection
from fmapflow.workflow.store import RunStore

distributed = pytest.importorskip("distributed")

CFG = Config(levels=2, group_size=8, basis_size=20, samples=40, interlatent_pairs=64)
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def chairs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("chairs")
    write_collection(root, family="chairs", count=16, seed=3)
    return root


@pytest.fixture(scope="module")
def finished(client, chairs, tmp_path_factory) -> tuple[Path, dict]:
    store = tmp_path_factory.mktemp("runs") / "ref.zarr"
    summary = run_collection(chairs / "shapes", store, config=CFG, client=client)
    return store, summary


def _computed(summary: dict) -> dict[str, int]:
    return {k: v["computed"] for k, v in summary["stages"].items()}


def test_run_finishes_with_a_consistent_network(finished):
    store, summary = finished
    assert summary["finished"] and summary["levels"] == 2
    assert summary["n_shapes"] == 16 and not summary["set_aside"]
    assert _computed(summary)["level 1"] == 2
    net = open_network(store)
    assert net.n_shapes == 16 and net.latent_dim > 0
    # (10) composes Y_i = Ybar_k Y_{i,k} and Y_i^+ = pinv(Y_i).  Prop. 3 consistency
    # needs row-orthogonal Y_i, which the composition keeps only approximately once the
    # unified latent dimension exceeds K (README): cycles through both level-1 groups must
    # still be nearly consistent, and exactly so when every Y_i has full row rank.
    rng = np.random.default_rng(1)
    errs = [net.cycle_error(*rng.choice(16, 3, replace=False)) for _ in range(200)]
    assert np.median(errs) < 0.02, np.median(errs)
    if net.latent_dim <= CFG.basis_size:
        assert np.max(errs) < 1e-3
    st = run_status(store, verify=True)
    assert st["finished"] and st["stages"]["level 1"] == {"done": 2, "total": 2}
    # the timeline: one entry per computed task, on a worker, finished after it ran
    tl = summary["timeline"]
    assert len(tl) == sum(_computed(summary).values())
    assert {s for s, *_ in tl} == {s for s, n in _computed(summary).items() if n}
    assert all(w != "local" and 0 < sec <= end + 1e-3 for _, w, end, sec in tl)


def test_rerun_skips_everything_and_changes_nothing(finished, client, chairs):
    store, _ = finished
    before = open_network(store)
    again = run_collection(chairs / "shapes", store, config=CFG, client=client)
    assert sum(_computed(again).values()) == 0
    after = open_network(store)
    np.testing.assert_array_equal(before.Y, after.Y)


def test_grouping_uses_stored_match_scores(finished, client, chairs, tmp_path, caplog):
    from fmapflow.network.grouping import grouping_graph
    from fmapflow.network.hierarchy import plan_hierarchy

    store, _ = finished
    st = RunStore(store, mode="r")
    d2 = np.asarray(st.root["shapes/d2"][...])
    edges = np.asarray(st.root["shapes/grouping_edges"][...])
    costs = np.asarray(st.root["shapes/grouping_costs"][...])
    # the scored pairs are the grouping graph's, every one scored
    np.testing.assert_array_equal(edges, grouping_graph(d2, group_size=CFG.group_size,
                                                        k=CFG.grouping_knn))
    assert np.isfinite(costs).all() and (costs > 0).all()
    # the run's level-1 groups are region growing on those scores
    h = plan_hierarchy(d2, levels=2, group_size=CFG.group_size, knn=CFG.grouping_knn,
                       seed=CFG.seed, edge_costs=costs)
    assert st.meta["hierarchy"]["levels"][0] == h.levels[0]
    # a run killed after the scores, before the plan, reuses them
    copy = tmp_path / "replan.zarr"
    shutil.copytree(store, copy)
    rs = RunStore(copy, mode="r+")
    meta = dict(rs.root.attrs["fmapflow"])
    del meta["hierarchy"]
    rs.root.attrs["fmapflow"] = meta
    with caplog.at_level("INFO", logger="fmapflow"):
        again = run_collection(chairs / "shapes", copy, config=CFG, client=client)
    assert again["finished"] and sum(_computed(again).values()) == 0
    assert "grouping scores: already done" in caplog.text
    assert RunStore(copy, mode="r").meta["hierarchy"]["levels"][0] == h.levels[0]


def test_damaged_and_missing_blocks_are_recomputed(finished, client, chairs, tmp_path):
    store = tmp_path / "copy.zarr"
    shutil.copytree(finished[0], store)
    before = open_network(store)
    # a truncated chunk in one level-1 group, a lost marker in the upper level
    chunk = next((store / "levels/1/0/Y/c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.write_bytes(chunk.read_bytes()[:10])
    shutil.rmtree(store / "levels/2/0/_done")
    assert RunStore(store).finished("levels/1/0") is None
    assert RunStore(store).finished("levels/1/1") is not None
    again = run_collection(chairs / "shapes", store, config=CFG, client=client)
    done = _computed(again)
    assert done["level 1"] == 1 and done["init 2"] == 0 and done["level 2"] == 1
    np.testing.assert_allclose(open_network(store).Y, before.Y, atol=1e-10)


def test_silently_zeroed_block_is_detected(finished, tmp_path):
    store = tmp_path / "zeroed.zarr"
    shutil.copytree(finished[0], store)
    st = RunStore(store, mode="r+")
    y = st.root["levels/1/1/Y"]
    y[0] = 0.0  # valid chunk, wrong content: only the digest can tell
    assert st.finished("levels/1/1") is None
    assert st.finished("levels/1/0") is not None


def test_changed_configuration_is_refused(finished, client, chairs):
    with pytest.raises(InputError, match="basis_size"):
        run_collection(chairs / "shapes", finished[0], config=replace(CFG, basis_size=12),
                       client=client)


def test_bad_shape_is_set_aside(client, chairs, tmp_path):
    src = tmp_path / "in"
    shutil.copytree(chairs / "shapes", src)
    for p in sorted(src.iterdir())[8:]:
        p.unlink()
    (src / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    summary = run_collection(src, tmp_path / "s.zarr", config=replace(CFG, levels=1),
                             client=client)
    assert summary["n_shapes"] == 8
    (bad,) = summary["set_aside"]
    assert bad["id"] == "broken" and bad["path"].endswith("broken.obj") and bad["reason"]
    with pytest.raises(InputError, match="set aside"):
        transfer_vertices(tmp_path / "s.zarr", "broken", "chair_000000", [0])


def test_transfer_across_groups(finished, chairs):
    store, _ = finished
    from fmapflow.synth.chairs import true_correspondence
    from fmapflow.synth.collection import load_truth

    groups = RunStore(store).meta["hierarchy"]["levels"][0]
    ids = RunStore(store).meta["shapes"]["ids"]
    a, b = ids[groups[0][0]], ids[groups[1][0]]
    verts = np.arange(0, 400, 7)
    out = transfer_vertices(store, a, b, verts)
    assert out.shape == verts.shape
    # the same shape maps (nearly) onto itself
    self_map = transfer_vertices(store, a, a, verts)
    ta, tb = load_truth(chairs / "truth" / f"{a}.npz"), load_truth(chairs / "truth" / f"{b}.npz")
    true = true_correspondence(ta, tb, vertices=verts)
    from fmapflow.geometry import load_shape

    va = load_shape(chairs / "shapes" / f"{a}.obj").vertices
    vb = load_shape(chairs / "shapes" / f"{b}.obj").vertices
    scale_a, scale_b = np.ptp(va, axis=0).max(), np.ptp(vb, axis=0).max()
    assert np.median(np.linalg.norm(va[self_map] - va[verts], axis=1)) < 0.05 * scale_a
    ok = true >= 0
    err = np.linalg.norm(vb[out[ok]] - vb[true[ok]], axis=1)
    assert np.median(err) < 0.15 * scale_b
    # the CLI prints the same ids
    cli = subprocess.run(
        [sys.executable, "-m", "fmapflow.cli", "-q", "transfer", "--store", str(store),
         "--source", a, "--target", b, "--vertices", ",".join(map(str, verts))],
        capture_output=True, text=True, env=ENV, check=True,
    )
    assert [int(x) for x in cli.stdout.split()] == out.tolist()


def test_transfer_rejects_bad_vertices(finished):
    store, _ = finished
    ids = RunStore(store).meta["shapes"]["ids"]
    with pytest.raises(InputError, match="out of range"):
        transfer_vertices(store, ids[0], ids[1], [10**7])
    with pytest.raises(InputError, match="no shape"):
        transfer_vertices(store, "nope", ids[1], [0])


# -- a real cluster: `dask scheduler` + two `dask worker` subprocesses ------------------
def _dask_bin() -> str:
    exe = Path(sys.executable).with_name("dask")
    if not exe.exists():
        pytest.skip("the `dask` command is not installed beside this Python")
    return str(exe)


@pytest.fixture
def cluster(tmp_path):
    dask = _dask_bin()
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen(
        [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address",
         "127.0.0.1:0", "--scheduler-file", str(sched_file)],
        env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )]
    for _ in range(100):
        if sched_file.exists():
            break
        time.sleep(0.2)
    for k in range(2):
        procs.append(subprocess.Popen(
            [dask, "worker", "--scheduler-file", str(sched_file), "--nthreads", "1",
             "--name", f"w{k}", "--host", "127.0.0.1", "--no-dashboard"],
            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        ))
    yield sched_file, procs
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


def _wait_for(predicate, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise TimeoutError
        time.sleep(0.2)


def _markers(store: Path, pattern: str = "levels/1/*/_done") -> int:
    return len(list(store.glob(pattern)))


def test_real_cluster_survives_a_killed_worker(cluster, chairs, finished, tmp_path):
    sched_file, procs = cluster
    store = tmp_path / "cluster.zarr"
    result: dict = {}

    def drive():
        try:
            result["summary"] = run_collection(chairs / "shapes", store, config=CFG,
                                               scheduler_file=str(sched_file))
        except Exception as exc:  # surfaced by the assertion below
            result["error"] = exc

    t = threading.Thread(target=drive)
    t.start()
    # kill one worker (its whole process group, nanny included) while level 1 runs
    _wait_for(lambda: (store / "levels/1").is_dir())
    time.sleep(1.0)
    os.killpg(procs[1].pid, signal.SIGKILL)
    t.join(timeout=600)
    assert "error" not in result, result.get("error")
    assert result["summary"]["finished"]
    # same network as the run on the embedded cluster
    np.testing.assert_allclose(open_network(store).Y, open_network(finished[0]).Y, atol=1e-10)


def test_killed_driver_resumes_without_recomputing(cluster, chairs, finished, tmp_path):
    sched_file, _ = cluster
    store = tmp_path / "resume.zarr"
    cmd = [sys.executable, "-m", "fmapflow.cli", "-q", "run", "--input", str(chairs / "shapes"),
           "--store", str(store), "--scheduler-file", str(sched_file), "--levels", "2",
           "--group-size", "8", "--basis-size", "20", "--samples", "40",
           "--interlatent-pairs", "64"]
    driver = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    _wait_for(lambda: _markers(store) >= 1, timeout=300)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    time.sleep(3.0)  # tasks already running on the workers may still finish
    finished_before = _markers(store)
    summary = run_collection(chairs / "shapes", store,
                             config=Config(**{**CFG.__dict__}), scheduler_file=str(sched_file))
    assert summary["finished"]
    assert summary["stages"]["level 1"]["skipped"] >= finished_before >= 1
    assert summary["stages"]["level 1"]["computed"] == 2 - summary["stages"]["level 1"]["skipped"]
    np.testing.assert_allclose(open_network(store).Y, open_network(finished[0]).Y, atol=1e-10)


def test_scheduler_options_are_validated(tmp_path, chairs):
    with pytest.raises((InputError, FmapflowError), match="scheduler file"):
        run_collection(chairs / "shapes", tmp_path / "x.zarr", config=CFG,
                       scheduler_file=str(tmp_path / "missing.json"))


def _truth_pairs(chairs: Path, ids: list[str], count: int, seed: int = 7):
    """``count`` random ordered shape pairs (a, b) of the generated collection, with 80
    random vertices of a that have a counterpart on b, their true images, and b's mesh."""
    from fmapflow.geometry import load_shape
    from fmapflow.synth.chairs import true_correspondence
    from fmapflow.synth.collection import load_truth

    rng = np.random.default_rng(seed)
    for _ in range(count):
        a, b = (ids[k] for k in rng.choice(len(ids), 2, replace=False))
        mesh = load_shape(chairs / "shapes" / f"{b}.obj")
        verts = rng.choice(load_shape(chairs / "shapes" / f"{a}.obj").n_vertices, 80,
                           replace=False)
        true = true_correspondence(load_truth(chairs / "truth" / f"{a}.npz"),
                                   load_truth(chairs / "truth" / f"{b}.npz"), vertices=verts)
        ok = true >= 0
        yield a, b, mesh, verts[ok], true[ok]


def test_hierarchy_is_close_to_the_single_level_solve(finished, client, chairs, tmp_path):
    """Where both are feasible, two levels give maps about as good as one level."""
    single = tmp_path / "single.zarr"
    run_collection(chairs / "shapes", single, config=replace(CFG, levels=1), client=client)
    ids = RunStore(single).meta["shapes"]["ids"]
    hits = {"single": [], "hierarchy": []}
    agree = []
    for a, b, mesh, verts, true in _truth_pairs(chairs, ids, 16):
        imgs = {}
        for name, store in (("single", single), ("hierarchy", finished[0])):
            imgs[name] = transfer_vertices(store, a, b, verts)
            err = np.linalg.norm(mesh.vertices[imgs[name]] - mesh.vertices[true], axis=1)
            hits[name].append(err / np.sqrt(mesh.area) <= 0.10)
        gap = np.linalg.norm(mesh.vertices[imgs["single"]] - mesh.vertices[imgs["hierarchy"]],
                             axis=1) / np.sqrt(mesh.area)
        agree.append(gap <= 0.10)
    acc = {k: float(np.mean(np.concatenate(v))) for k, v in hits.items()}
    assert acc["single"] > 0.6
    assert acc["hierarchy"] >= acc["single"] - 0.05, acc
    assert np.mean(np.concatenate(agree)) > 0.8


def test_user_correspondences_replace_automatic_ones(client, chairs, tmp_path):
    from fmapflow.maps.correspondence import PointCorrespondences, write_point_correspondences
    from fmapflow.synth.chairs import true_correspondence
    from fmapflow.synth.collection import load_truth

    src = tmp_path / "in"
    src.mkdir()
    ids = [p.stem for p in sorted((chairs / "shapes").iterdir())[:6]]
    for sid in ids:
        shutil.copy(chairs / "shapes" / f"{sid}.obj", src)
    truth = {sid: load_truth(chairs / "truth" / f"{sid}.npz") for sid in ids}
    from fmapflow.geometry import load_shape, sample_vertices

    mapping = {}
    for a in ids:
        v = sample_vertices(load_shape(src / f"{a}.obj"), 40)
        for b in ids:
            if a != b:
                t = true_correspondence(truth[a], truth[b], vertices=v)
                mapping[(a, b)] = np.stack([v[t >= 0], t[t >= 0]], axis=1)
    corr = tmp_path / "mine.csv"
    write_point_correspondences(corr, PointCorrespondences.from_pairs(mapping))
    cfg = replace(CFG, levels=1, correspondences=str(corr))
    run_collection(src, tmp_path / "u.zarr", config=cfg, client=client)
    m = RunStore(tmp_path / "u.zarr").marker("levels/1/0")["summary"]
    assert m["user_pairs"] == 30 and m["pairs"] == 30
    # ground-truth input: the network maps the other vertices nearly right
    # ground-truth input: the network maps other vertices about as well as (or better
    # than) the network of automatic correspondences on the same shapes (K = 20 limits both)
    run_collection(src, tmp_path / "auto.zarr", config=replace(CFG, levels=1), client=client)
    rng = np.random.default_rng(1)
    acc = {"user": [], "auto": []}
    for a, b in [(ids[0], ids[1]), (ids[2], ids[3]), (ids[4], ids[5])]:
        verts = rng.choice(len(truth[a]["part"]), 200, replace=False)
        true = true_correspondence(truth[a], truth[b], vertices=verts)
        mesh = load_shape(src / f"{b}.obj")
        for name in acc:
            out = transfer_vertices(tmp_path / f"{'u' if name == 'user' else name}.zarr", a, b,
                                    verts[true >= 0])
            err = np.linalg.norm(mesh.vertices[out] - mesh.vertices[true[true >= 0]], axis=1)
            acc[name].append(np.mean(err / np.sqrt(mesh.area) <= 0.10))
    user, auto = np.mean(acc["user"]), np.mean(acc["auto"])
    assert user > 0.6 and user >= auto - 0.05, acc
    # a vertex beyond the file is an error naming the file, the pair and the vertex
    bad = tmp_path / "bad.csv"
    bad.write_text(f"source_id,source_vertex,target_id,target_vertex\n{a},99999999,{b},0\n")
    with pytest.raises(FmapflowError, match=r"bad\.csv: pair .* vertex 99999999"):
        run_collection(src, tmp_path / "b.zarr", client=client,
                       config=replace(CFG, levels=1, correspondences=str(bad)))


def test_embedded_cluster_is_loopback_and_without_dashboard_takes_no_fixed_port():
    """connect(dashboard=None) with 8787 taken: no 'port in use' fallback (the scheduler's
    HTTP routes go to an ephemeral port) and every listener is on 127.0.0.1."""
    import socket
    import warnings

    from fmapflow.workflow.run import connect

    with socket.socket() as busy:
        busy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            busy.bind(("127.0.0.1", 8787))
        except OSError:
            pass  # already taken by someone else: just as good for this test
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with connect(workers=1, dashboard=None) as c:
                assert c.submit(sum, [1, 2]).result() == 3
                sched = c.cluster.scheduler
                assert sched.address.startswith("tcp://127.0.0.1:")
                assert sched.http_server.port != 8787
                info = c.scheduler_info()
                assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
    assert not [w for w in caught if "already in use" in str(w.message)]


def test_taken_dashboard_port_moves_quietly(caplog):
    """A second run beside a first (its dashboard port taken) gets another port, says so in
    the log, and prints no bare 'already in use' warning."""
    import socket
    import warnings

    from fmapflow.workflow.run import connect

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with warnings.catch_warnings(record=True) as caught, \
                caplog.at_level("INFO", logger="fmapflow"):
            warnings.simplefilter("always")
            with connect(workers=1, dashboard=f"127.0.0.1:{port}") as c:
                assert c.cluster.scheduler.http_server.port != port
                assert c.dashboard_link and f":{port}/" not in c.dashboard_link
    assert not [w for w in caught if "already in use" in str(w.message)]
    assert f"dashboard port {port} is taken" in caplog.text


def test_upright_matcher_runs_two_levels(client, chairs, tmp_path):
    """``matcher="upright"``: the level-1 groups store their representatives' normals with
    the rigid data, and the hierarchy's maps are as good as the rigid matcher's."""
    store = tmp_path / "upright.zarr"
    summary = run_collection(chairs / "shapes", store, config=replace(CFG, matcher="upright"),
                             client=client)
    assert summary["finished"] and not summary["set_aside"]
    st = RunStore(store)
    assert st.meta["config"]["matcher"] == "upright"
    assert st.has("levels/1/0/rep_rigid_normals")
    normals = st.read("levels/1/0", "rep_rigid_normals")["rep_rigid_normals"]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    hits = []
    for a, b, mesh, verts, true in _truth_pairs(chairs, st.meta["shapes"]["ids"], 12):
        img = transfer_vertices(store, a, b, verts)
        err = np.linalg.norm(mesh.vertices[img] - mesh.vertices[true], axis=1)
        hits.append(err / np.sqrt(mesh.area) <= 0.10)
    assert float(np.mean(np.concatenate(hits))) > 0.6


def test_refined_run_is_exactly_consistent_and_maps_well(client, chairs, finished, tmp_path):
    """Consistent refinement on (K 20 -> 30): every stored map is 30 x 30, the composed
    network is cycle-consistent to round-off across groups (all Y_i invertible), and the
    transfer of the refined run is about as good as the unrefined one's."""
    from fmapflow import open_store
    from fmapflow.synth.chairs import true_correspondence
    from fmapflow.synth.collection import load_truth

    cfg = replace(CFG, refine_size=30, refine_step=5, refine_points=150)
    store = tmp_path / "refined.zarr"
    summary = run_collection(chairs / "shapes", store, config=cfg, client=client)
    assert summary["finished"]
    st = open_store(store)
    assert st.config["refine_size"] == 30
    # rigid and upright runs, refined or not, convert with the matcher's alignment
    assert st.config["matcher"] in ("rigid", "upright")  # auto's choice here
    assert st.point_conversion() == "parts"
    net = st.network
    assert net.Y.shape[1:] == (30, 30) and net.latent_dim == 30
    g1 = RunStore(store).marker("levels/1/0")["summary"]
    assert g1["refine"]["sizes"] == [25, 30] and g1["solved_latent_dim"] > 0
    up = RunStore(store).marker("levels/2/0")["summary"]
    assert up["refine"]["representatives"] > 2 and up["latent_dim"] == 30
    # orthogonal composed latent maps (refine step 4) for a near-isometric matcher only:
    # Y_i^+ = Y_i^T, Y_i Y_i^T = I; else the exact pseudo-inverses
    from fmapflow.config import refined_orthogonal

    if refined_orthogonal(st.config):
        assert np.allclose(net.Y_pinv, np.swapaxes(net.Y, 1, 2))
        assert np.allclose(np.einsum("nlk,nmk->nlm", net.Y, net.Y), np.eye(30), atol=1e-10)
    else:
        assert np.allclose(net.Y_pinv, np.linalg.pinv(net.Y, rcond=1e-9), atol=1e-8)
    groups = RunStore(store).meta["hierarchy"]["levels"][0]
    ids = st.ids
    rng = np.random.default_rng(2)
    for _ in range(20):
        i, j = rng.choice(groups[0], 2, replace=False)
        k = int(rng.choice(groups[1]))
        assert net.cycle_error(ids[i], ids[k], ids[j]) < 1e-8

    def median_error(path):
        s = open_store(path)
        errs = []
        for a in groups[0][:3]:
            for b in groups[1][:3]:
                sa, sb = ids[a], ids[b]
                verts = np.arange(0, 300, 5)
                # the same conversion for both runs: refinement against none
                out = s.transfer(sa, sb, verts, conversion="embedding")
                true = true_correspondence(load_truth(chairs / "truth" / f"{sa}.npz"),
                                           load_truth(chairs / "truth" / f"{sb}.npz"),
                                           vertices=verts)
                vb = s.mesh(sb).vertices
                ok = true >= 0
                errs.append(np.linalg.norm(vb[s.mesh(sb).map_vertex_ids(out[ok])]
                                           - vb[s.mesh(sb).map_vertex_ids(true[ok])], axis=1)
                            / np.sqrt(s.mesh(sb).area))
        return float(np.median(np.concatenate(errs)))

    assert median_error(store) < 1.5 * median_error(finished[0]) + 0.01

    if not refined_orthogonal(st.config):
        # functions travel through the coarse latent functions (StoredNetwork.functional_map),
        # in the leading basis_size block of a (K, K) map.  Those maps are bounded as maps
        # between unit-area shapes are; the refined ones amplify some functions (spectral
        # norms 8.8 median, 137 at most here; 525 / 36577 on COSEG's chairs at K = 60)
        kb = int(st.config["basis_size"])
        coarse = net.coarse(kb)
        with pytest.raises(InputError):  # kept by single-level runs only
            RunStore(store).read("levels/1/0", "Y_solved")
        for a in groups[0]:
            for b in groups[1]:
                sa, sb = ids[a], ids[b]
                X = st.functional_map(sa, sb)
                assert X.shape == (30, 30) and not X[kb:].any() and not X[:, kb:].any()
                np.testing.assert_allclose(X[:kb, :kb], coarse.map(sa, sb), atol=1e-12)
                assert np.linalg.norm(X, 2) < 4.0


def test_rigid_runs_are_refined_by_default_on_one_level_of_manifolds(client, chairs, finished,
                                                                     tmp_path):
    """The default refinement follows the matcher, the depth and the meshes
    (fmapflow.config.refinement_defaults): a single-level rigid run of manifold meshes is
    refined to 60 and keeps its solution before the refinement for the applications; the
    generated chairs (polygon soups) are not refined, in one level or two."""
    import trimesh

    from fmapflow import open_store

    deep = open_store(finished[0])
    assert deep.config["levels"] == 2 and deep.config["refine_size"] == 0
    soups = tmp_path / "soups.zarr"
    cfg = replace(CFG, levels=1, matcher="rigid", refine_points=150)
    assert run_collection(chairs / "shapes", soups, config=cfg, client=client)["finished"]
    assert open_store(soups).config["refine_size"] == 0
    folder = tmp_path / "blobs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(5):  # ellipsoids: single-component manifold meshes
        m = trimesh.creation.icosphere(subdivisions=3)
        m.apply_scale(1.0 + 0.3 * rng.random(3))
        m.export(folder / f"blob{k}.off")
    store = tmp_path / "blobs.zarr"
    assert run_collection(folder, store, config=cfg, client=client)["finished"]
    st = open_store(store)
    assert st.config["refine_size"] == 60 and st.network.K == 60
    g1 = RunStore(store).marker("levels/1/0")["summary"]
    assert g1["refine"]["sizes"][-1] == 60
    basis = st.basis_network
    assert basis.K == CFG.basis_size and basis.meta.get("solved") == CFG.basis_size
