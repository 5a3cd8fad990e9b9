"""Match scores of the grouping graph (fmapflow.workflow.scores)."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from fmapflow.geometry import load_shape
from fmapflow.geometry.descriptors import d2_descriptor
from fmapflow.network.grouping import grouping_graph, region_growing
from fmapflow.synth.collection import write_collection
from fmapflow.workflow.scores import edge_batches, score_edges_task


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed")
    write_collection(root, family="mixed", count=40, seed=2)
    man = json.loads((root / "manifest.json").read_text())["shapes"]
    ids = sorted(man)
    return ids, [str(root / man[i]["shape"]) for i in ids], np.array(
        [man[i]["family"] for i in ids])


def _purity(groups, labels):
    return sum(Counter(labels[g].tolist()).most_common(1)[0][1] for g in groups) / len(labels)


def test_scores_keep_families_apart(mixed):
    ids, paths, family = mixed
    d2 = np.stack([d2_descriptor(load_shape(p), n_pairs=32768) for p in paths])
    edges = grouping_graph(d2, group_size=10)
    res = score_edges_task(list(zip(ids, paths, strict=True)), edges, {"seed": 0})
    costs = res["costs"]
    assert costs.shape == (len(edges),) and np.isfinite(costs).all() and not res["failed"]
    same = family[edges[:, 0]] == family[edges[:, 1]]
    # a rigid residual is lower between shapes of one family than across families
    assert np.median(costs[same]) < np.median(costs[~same])
    # measured on this collection (40 chairs, stools, tables; seed 2): family purity
    # 0.65 with D2 alone, 0.85 with the scores
    p_d2 = _purity(region_growing(d2, group_size=10), family)
    p_scores = _purity(region_growing(d2, group_size=10, edge_costs=costs), family)
    assert p_scores >= 0.78 and p_scores >= p_d2 + 0.1, (p_d2, p_scores)


def test_a_copy_scores_lower_than_another_family(mixed, tmp_path):
    ids, paths, family = mixed
    chair = paths[int(np.flatnonzero(family == "chairs")[0])]
    table = paths[int(np.flatnonzero(family == "tables")[0])]
    # the chair turned and scaled: the similarity alignment undoes it
    s = load_shape(chair)
    c, t = np.cos(0.7), np.sin(0.7)
    V = 1.7 * np.asarray(s.vertices) @ np.array([[c, 0, t], [0, 1, 0], [-t, 0, c]]).T
    copy = tmp_path / "copy.off"
    copy.write_text(f"OFF\n{len(V)} {len(s.faces)} 0\n"
                    + "".join(f"{a} {b} {d}\n" for a, b, d in V)
                    + "".join(f"3 {a} {b} {d}\n" for a, b, d in np.asarray(s.faces)))
    res = score_edges_task([("chair", chair), ("copy", str(copy)), ("table", table)],
                           np.array([[0, 1], [0, 2]]), {"seed": 0})
    assert res["costs"][0] < 0.5 * res["costs"][1], res["costs"]


def test_unreadable_shape_gives_nan_not_an_error(mixed, tmp_path):
    ids, paths, _ = mixed
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\nnonsense\n")
    res = score_edges_task([("a", paths[0]), ("b", paths[1]), ("bad", str(bad))],
                           np.array([[0, 1], [0, 2], [2, 1]]), {})
    assert np.isfinite(res["costs"][0]) and np.isnan(res["costs"][1:]).all()
    assert [f["id"] for f in res["failed"]] == ["bad"] and res["failed"][0]["reason"]


def test_edge_batches_cover_every_pair_once():
    rng = np.random.default_rng(0)
    x = rng.random((300, 16))
    x /= x.sum(axis=1, keepdims=True)
    edges = grouping_graph(x, group_size=30)
    batches = edge_batches(edges, 300, batch_shapes=32)
    rows = np.sort(np.concatenate(batches))
    assert np.array_equal(rows, np.arange(len(edges)))
    # the order keeps batches local: a batch touches far fewer shapes than all of them
    touched = [np.unique(edges[b]).size for b in batches]
    assert max(touched) < 200 and np.mean(touched) < 120, touched
    assert edge_batches(np.empty((0, 2), np.int64), 5) == []
