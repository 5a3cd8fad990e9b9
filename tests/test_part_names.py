"""Named parts: ``--part seat`` as well as ``--part 0`` (explore), part names in coseg.json."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

import fmapflow
from fmapflow.apps.explore import load_region
from fmapflow.cli import main
from fmapflow.errors import InputError
from fmapflow.workflow.store import RunStore

CONFIG = dict(levels=1, samples=20, basis_size=10)


@pytest.fixture(scope="module")
def client():
    from fmapflow.workflow import connect

    # dashboard=None: no fight over port 8787 with another cluster on the box
    with connect(workers=1, dashboard=None) as c:
        yield c


def _run(shapes: Path, store: Path, client) -> list[str]:
    summary = fmapflow.run_collection(shapes, store, client=client,
                                      config=fmapflow.Config(**CONFIG))
    assert summary["finished"]
    return list(RunStore(store).meta["shapes"]["ids"])


@pytest.fixture(scope="module")
def run(tmp_path_factory, client):
    """(collection dir, store, shape ids, label table {name: label}) of a generated run."""
    from fmapflow.synth.collection import write_collection

    root = tmp_path_factory.mktemp("part_names")
    coll = root / "coll"
    write_collection(coll, family="chairs", count=4, seed=0)
    store = root / "run.zarr"
    ids = _run(coll / "shapes", store, client)
    table = {v: int(k) for k, v in json.loads((coll / "labels.json").read_text())["labels"].items()}
    return coll, store, ids, table


@pytest.fixture(scope="module")
def bare(run, tmp_path_factory, client):
    """The same collection copied without labels.json, and a run of the copy."""
    coll, _, _, _ = run
    root = tmp_path_factory.mktemp("bare")
    for sub in ("shapes", "labels"):
        shutil.copytree(coll / sub, root / "coll" / sub)
    assert not (root / "coll" / "labels.json").exists()
    store = root / "run.zarr"
    return root / "coll", store, _run(root / "coll" / "shapes", store, client)


def _seat_shape(coll: Path, ids, label: int) -> str:
    from fmapflow.evaluation.datasets import read_seg

    return next(s for s in ids if (read_seg(coll / "labels" / f"{s}.seg") == label).any())


def test_named_part_selects_the_faces_of_its_number(run):
    coll, store, ids, table = run
    sid = _seat_shape(coll, ids, table["seat"])
    by_number = load_region(store, sid, part=table["seat"])
    assert by_number.face_mask.any() and not by_number.face_mask.all()
    for spelling in ("seat", "Seat", "SEATS", str(table["seat"])):
        reg = load_region(store, sid, part=spelling)
        assert reg.kind == "part"
        np.testing.assert_array_equal(reg.face_mask, by_number.face_mask)
        np.testing.assert_allclose(reg.g, by_number.g)
    assert load_region(store, sid, part="seat").summary()["part"] == {
        "labels": [table["seat"]], "name": "seat"}
    # the table beside an explicit --labels file works too
    reg = load_region(store, sid, part="seat", labels=coll / "labels" / f"{sid}.seg")
    np.testing.assert_array_equal(reg.face_mask, by_number.face_mask)


def test_unknown_name_lists_the_known_names(run):
    _, store, ids, table = run
    with pytest.raises(InputError, match="sofa") as err:
        load_region(store, ids[0], part="sofa")
    msg = str(err.value)
    assert "labels.json" in msg
    for name in ("seat", "back", "leg"):
        assert name in msg
    assert main(["-q", "explore", "retrieve", "--store", str(store), "--query", ids[0],
                 "--part", "sofa", "--out", str(store.parent / "sofa"), "--no-plot"]) == 1


def test_name_without_a_table_says_where_and_how(bare):
    coll, store, ids = bare
    with pytest.raises(InputError, match="label table") as err:
        load_region(store, ids[0], part="seat")
    msg = str(err.value)
    assert str(coll / "labels.json") in msg and "--part-names" in msg
    load_region(store, ids[0], part=0)  # numbers need no table


def test_part_names_file_on_a_copy_without_labels_json(run, bare, tmp_path):
    _, _, _, table = run
    coll, store, ids = bare
    sid = _seat_shape(coll, ids, table["seat"])
    want = load_region(store, sid, part=table["seat"]).face_mask
    by_name = tmp_path / "by_name.json"  # {"name": label}
    by_name.write_text(json.dumps({"Sitting_Board": table["seat"], "backrest": 1}))
    by_label = tmp_path / "by_label.json"  # {"label": "name"}
    by_label.write_text(json.dumps({str(table["seat"]): "sitting board", "1": "backrest"}))
    for f in (by_name, by_label):
        reg = load_region(store, sid, part="sitting board", part_names=f)
        np.testing.assert_array_equal(reg.face_mask, want)
    with pytest.raises(InputError, match="backrest"):
        load_region(store, sid, part="seat", part_names=by_name)
    out = tmp_path / "q"
    assert main(["-q", "explore", "retrieve", "--store", str(store), "--query", sid,
                 "--part", "Sitting-Board", "--part-names", str(by_label), "--out", str(out),
                 "--no-plot"]) == 0
    region = json.loads((out / "retrieval.json").read_text())["region"]
    assert region["faces"] == int(want.sum())


def test_cli_retrieve_with_a_named_part(run, tmp_path):
    coll, store, ids, table = run
    sid = _seat_shape(coll, ids, table["seat"])
    out = tmp_path / "q"
    assert main(["-q", "explore", "retrieve", "--store", str(store), "--query", sid,
                 "--part", "seat", "--top", "3", "--out", str(out), "--no-plot"]) == 0
    res = json.loads((out / "retrieval.json").read_text())
    want = load_region(store, sid, part=table["seat"])
    assert res["region"]["kind"] == "part"
    assert res["region"]["faces"] == int(want.face_mask.sum())
    assert res["region"]["part"]["name"] == "seat"
    assert len(res["results"]) == 3


def test_coseg_names_the_parts_from_the_ground_truth(run, bare, tmp_path, caplog):
    _, store, _, table = run
    out = tmp_path / "seg"
    with caplog.at_level(logging.INFO, logger="fmapflow"):
        assert main(["coseg", "--store", str(store), "--out", str(out), "--no-plot"]) == 0
    doc = json.loads((out / "coseg.json").read_text())
    names = doc["part_names"]
    assert names and set(names) <= {str(k) for k in range(doc["n_parts"])}
    assert set(names.values()) <= set(table)
    line = next(r.getMessage() for r in caplog.records if "parts over" in r.getMessage())
    assert all(n in line for n in names.values())
    # no label table beside the shapes: nothing is named, the rest is unchanged
    _, bare_store, _ = bare
    assert main(["-q", "coseg", "--store", str(bare_store), "--out", str(tmp_path / "b"),
                 "--no-plot"]) == 0
    assert "part_names" not in json.loads((tmp_path / "b" / "coseg.json").read_text())
