"""`fmapflow coseg` on a run store: fmapflow.apps.coseg_io and the CLI subcommand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fmapflow.cli import main
from fmapflow.config import Config
from fmapflow.errors import InputError
from fmapflow.evaluation.datasets import read_seg
from fmapflow.geometry.mesh import read_trimesh
from fmapflow.workflow.store import RunStore


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path, list[str]]:
    from fmapflow.synth.collection import write_collection
    from fmapflow.workflow import connect, run_collection

    root = tmp_path_factory.mktemp("coseg_io")
    write_collection(root / "coll", family="chairs", count=6, seed=0)
    store = root / "run.zarr"
    # dashboard=None: no fight over port 8787 with another cluster on the box
    with connect(workers=1, dashboard=None) as client:
        summary = run_collection(root / "coll" / "shapes", store, client=client,
                                 config=Config(levels=1, basis_size=20, samples=40))
    assert summary["finished"]
    return store, root / "coll", list(RunStore(store).meta["shapes"]["ids"])


@pytest.fixture(scope="module")
def segmented(run, tmp_path_factory) -> Path:
    store, _, _ = run
    out = tmp_path_factory.mktemp("coseg_out") / "seg"
    assert main(["-q", "coseg", "--store", str(store), "--out", str(out)]) == 0
    return out


def test_one_seg_per_shape_with_one_label_per_file_face(run, segmented):
    _, coll, ids = run
    doc = json.loads((segmented / "coseg.json").read_text())
    assert sorted(doc["segmented"]) == sorted(ids)
    assert doc["n_groups"] == len(doc["groups"]) >= 1  # the subspaces of (14)
    G = doc["n_parts"]
    assert G == len(doc["parts"]) >= 2 and doc["method"] == "refined"
    for sid in ids:
        lab = read_seg(segmented / f"{sid}.seg")
        n_file = len(read_trimesh(coll / "shapes" / f"{sid}.obj").faces)
        assert lab.shape == (n_file,)
        assert lab.size == read_seg(coll / "labels" / f"{sid}.seg").size
        used = set(np.unique(lab).tolist()) - {-1}
        assert used and used <= set(doc["presence"][sid]) <= set(range(G))
        assert doc["label_counts"][sid] == {str(k): int((lab == k).sum())
                                            for k in np.unique(lab)}


def test_labels_are_consistent_ids_across_shapes(run, segmented):
    _, _, ids = run
    doc = json.loads((segmented / "coseg.json").read_text())
    per = [set(np.unique(read_seg(segmented / f"{s}.seg")).tolist()) - {-1} for s in ids]
    union = set().union(*per)
    assert union <= set(range(doc["n_parts"]))  # one label space for the collection
    assert set.intersection(*per)  # some part is found, with the same label, on every shape
    # groups are disjoint sets of latent functions; parts partition the prototypes
    flat = [x for g in doc["groups"] for x in g]
    assert len(flat) == len(set(flat))
    protos = sorted(x for g in doc["parts"] for x in g)
    assert protos == list(range(doc["clustering"]["n_prototypes"]))


def test_labels_recover_generated_parts(run, segmented):
    """The written labels against the generator's part labels (area-weighted accuracy after
    the best one-to-one label matching, the paper's Table 1 measure)."""
    from fmapflow.evaluation.metrics import coseg_accuracy

    _, coll, ids = run
    pred = [read_seg(segmented / f"{s}.seg") for s in ids]
    truth = [read_seg(coll / "labels" / f"{s}.seg") for s in ids]
    areas = []
    for s in ids:
        m = read_trimesh(coll / "shapes" / f"{s}.obj")
        V, F = np.asarray(m.vertices), np.asarray(m.faces)
        areas.append(np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]),
                                    axis=1) / 2)
    acc = coseg_accuracy(pred, truth, areas)
    # measured on this 6-chair run: 0.77 with 4 parts (the 7 true labels)
    assert acc >= 0.65, acc


def test_json_and_png(segmented):
    doc = json.loads((segmented / "coseg.json").read_text())
    for key in ("groups", "presence", "label_counts", "energies", "seconds"):
        assert key in doc
    lat = doc["latent"]  # an unrefined run: the network as stored
    assert lat["view"] == "coarse" and lat["basis_size"] == 20 and lat["latent_dim"] >= 1
    png = segmented / "coseg.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


def test_shape_limit_keeps_the_full_run_labels(run, segmented, tmp_path):
    store, _, _ = run
    doc = json.loads((segmented / "coseg.json").read_text())
    out = tmp_path / "two"
    assert main(["-q", "coseg", "--store", str(store), "--out", str(out), "--shapes", "2",
                 "--no-plot"]) == 0
    small = json.loads((out / "coseg.json").read_text())
    assert small["segmented"] == doc["segmented"][:2] and not (out / "coseg.png").exists()
    assert small["groups"] == doc["groups"] and small["parts"] == doc["parts"]
    for sid in small["segmented"]:
        np.testing.assert_array_equal(read_seg(out / f"{sid}.seg"),
                                      read_seg(segmented / f"{sid}.seg"))


def test_bad_store_exits_1(tmp_path):
    assert main(["-q", "coseg", "--store", str(tmp_path / "nope.zarr"),
                 "--out", str(tmp_path / "o")]) == 1
    (tmp_path / "junk").mkdir()
    assert main(["-q", "coseg", "--store", str(tmp_path / "junk"),
                 "--out", str(tmp_path / "o")]) == 1


def test_number_of_parts_can_be_forced_or_floored(run, tmp_path):
    store, _, _ = run
    out = tmp_path / "forced"
    assert main(["-q", "coseg", "--store", str(store), "--out", str(out), "--parts", "2",
                 "--merge-effect", "0", "--no-plot"]) == 0
    assert json.loads((out / "coseg.json").read_text())["n_parts"] == 2
    # no number of clusters reaches a silhouette above 1: one part
    out = tmp_path / "floored"
    assert main(["-q", "coseg", "--store", str(store), "--out", str(out), "--min-silhouette",
                 "1.01", "--no-plot"]) == 0
    doc = json.loads((out / "coseg.json").read_text())
    assert doc["n_parts"] == 1
    assert all(set(c) <= {"0", "-1"} for c in doc["label_counts"].values())


def test_refined_run_is_cosegmented_at_its_basis_size(run, tmp_path):
    """A refined single-level run (K 20 -> 30) is co-segmented at its basis size through
    the group's own solution of (7)-(8), kept beside the refined network
    (StoredNetwork.basis_network): its labels beat those read through the whole refined
    network, whose high-frequency latent functions scatter the parts.  Measured here: 0.77
    against 0.46 (through the refined network's coarse latent functions, before: 0.61).
    ``latent="all"`` reads the whole refined network."""
    from fmapflow.apps import coseg_io
    from fmapflow.evaluation.metrics import coseg_accuracy
    from fmapflow.workflow import connect, run_collection
    from fmapflow.workflow.stored import open_store

    _, coll, _ = run
    store = tmp_path / "refined.zarr"
    with connect(workers=1, dashboard=None) as client:
        run_collection(coll / "shapes", store, client=client,
                       config=Config(levels=1, basis_size=20, samples=40, refine_size=30,
                                     refine_step=5, refine_points=150))
    st = open_store(store)
    assert st.network.K == 30
    net = coseg_io.coseg_network(st)
    # a single-level run: the group's own solution of (7)-(8), kept beside the refined one
    solved = RunStore(store).read("levels/1/0", "members", "Y_solved", "Y_pinv_solved")
    assert net.K == 20 and net.latent_dim == solved["Y_solved"].shape[1]
    assert list(net.shape_ids) == list(st.network.shape_ids)
    pos = {st.ids[int(k)]: p for p, k in enumerate(solved["members"])}
    for s in st.network.shape_ids:
        np.testing.assert_array_equal(net.Y[net.index(s)], solved["Y_solved"][pos[s]])
    xr = pytest.importorskip("xarray")
    ds = xr.open_zarr(store, group="levels/1/0", consolidated=False)
    assert ds["Y_solved"].dims == ("member", "solved_latent", "basis_eigen")
    assert ds.sizes["basis_eigen"] == 20 and ds.sizes["eigen"] == 30
    # functions travel by it too (no orthogonal bases here: the matcher is not spectral)
    from fmapflow.config import refined_orthogonal

    assert not refined_orthogonal(st.config)
    a, b = st.network.shape_ids[:2]
    X = st.functional_map(a, b)
    assert X.shape == (30, 30) and not X[20:].any() and not X[:, 20:].any()
    np.testing.assert_array_equal(X[:20, :20], net.map(a, b))

    def accuracy(out):
        truth, areas, pred = [], [], []
        for s in out["ids"]:
            m = read_trimesh(coll / "shapes" / f"{s}.obj")
            V, F = np.asarray(m.vertices), np.asarray(m.faces)
            areas.append(np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]],
                                                 V[F[:, 2]] - V[F[:, 0]]), axis=1) / 2)
            truth.append(read_seg(coll / "labels" / f"{s}.seg"))
            pred.append(out["file_labels"][s])
        return coseg_accuracy(pred, truth, areas)

    out = coseg_io.cosegment_run(store)
    assert out["inputs"][out["ids"][0]]["coeffs"].shape[1] == 20
    assert out["latent"] == {"view": "coarse", "basis_size": 20,
                             "latent_dim": net.latent_dim}
    coarse = accuracy(out)
    whole = accuracy(coseg_io.cosegment_run(store, latent="all"))
    assert coarse >= 0.7 and coarse >= whole + 0.15, (coarse, whole)
    assert coseg_io.coseg_network(st, "all").K == 30
    with pytest.raises(InputError, match="latent must be one of"):
        coseg_io.coseg_network(st, "fine")
