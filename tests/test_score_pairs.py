"""Pairs of a multi-level run by the level that joins them (fmapflow.demos.score)."""

from __future__ import annotations

from itertools import permutations
from types import SimpleNamespace

import numpy as np

from fmapflow.demos.score import group_paths, hierarchy_pairs

# 10 shapes; level 1: four groups; level 2: two groups of two; level 3: the top
LEVELS = [[[0, 1, 2], [3, 4], [5, 6, 7], [8, 9]], [[0, 2], [1, 3]], [[0, 1]]]


def _run(set_aside=()):
    ids = [f"s{k}" for k in range(10)]
    kept = [s for k, s in enumerate(ids) if k not in set_aside]
    return SimpleNamespace(meta={"hierarchy": {"levels": LEVELS}}, ids=ids,
                           network=SimpleNamespace(shape_ids=kept))


def _level(a: int, b: int) -> int:
    g1 = {s: g for g, mem in enumerate(LEVELS[0]) for s in mem}
    g2 = {g: G for G, mem in enumerate(LEVELS[1]) for g in mem}
    if g1[a] == g1[b]:
        return 1
    return 2 if g2[g1[a]] == g2[g1[b]] else 3


def test_group_paths_follow_the_hierarchy():
    paths = group_paths(_run())
    assert paths["s0"] == (0, 0, 0) and paths["s4"] == (1, 1, 0)
    assert paths["s6"] == (2, 0, 0) and paths["s9"] == (3, 1, 0)


def test_every_pair_of_a_level_and_only_those():
    # asking for more pairs than a level has returns each of its pairs exactly once
    cats = hierarchy_pairs(_run(), 1000, np.random.default_rng(0))
    assert list(cats) == ["level 1", "level 2", "level 3"]
    for L in (1, 2, 3):
        want = {(f"s{a}", f"s{b}") for a, b in permutations(range(10), 2) if _level(a, b) == L}
        got = cats[f"level {L}"]
        assert len(got) == len(set(got)) and set(got) == want


def test_pairs_are_drawn_uniformly_within_a_level():
    # level 3 joins the level-2 groups of 6 and 4 shapes: 48 ordered pairs, of sources
    # with 4 or 6 partners; each pair must come with the same chance 1/48
    counts: dict = {}
    rng = np.random.default_rng(1)
    for _ in range(400):
        for p in hierarchy_pairs(_run(), 5, rng)["level 3"]:
            counts[p] = counts.get(p, 0) + 1
    assert len(counts) == 48
    freq = {p: c / (400 * 5) for p, c in counts.items()}
    # drawing the source uniformly and then a partner would give the pairs of 4-partner
    # sources (the group of 6) 1/40 each and the others 1/60: 0.0083 apart on average;
    # uniform pairs: 0 +- 0.001 (2000 draws)
    g6 = {"s0", "s1", "s2", "s5", "s6", "s7"}
    share6 = np.mean([f for (a, _), f in freq.items() if a in g6])
    share4 = np.mean([f for (a, _), f in freq.items() if a not in g6])
    assert abs(share6 - share4) < 0.002, (share6, share4)
    assert max(abs(f - 1 / 48) for f in freq.values()) < 0.012


def test_set_aside_shapes_are_left_out():
    cats = hierarchy_pairs(_run(set_aside=(3,)), 1000, np.random.default_rng(0))
    assert all("s3" not in p for pairs in cats.values() for p in pairs)
    # group [3, 4] keeps one shape: no level-1 pair inside it
    assert ("s4", "s3") not in cats["level 1"] and len(cats["level 1"]) == 6 + 0 + 6 + 2


def test_same_group_pairs_are_filled_in_large_collections():
    # 4 groups of 50 would give 1 random pair in 4 within a group; of 400 groups of 2,
    # 1 in 800: the draw must still deliver n same-group pairs, and only such pairs
    from fmapflow.demos.score import sample_pairs

    ids = [f"s{k}" for k in range(800)]
    groups = [ids[k:k + 2] for k in range(0, 800, 2)]
    run = SimpleNamespace(level1_groups=groups, network=SimpleNamespace(shape_ids=ids))
    cats = sample_pairs(run, 30, np.random.default_rng(0))
    assert len(cats["same group"]) == 30 and len(cats["across groups"]) == 30
    g_of = {s: g for g, mem in enumerate(groups) for s in mem}
    assert all(g_of[a] == g_of[b] and a != b for a, b in cats["same group"])
    assert all(g_of[a] != g_of[b] for a, b in cats["across groups"])
    assert len(set(cats["same group"])) > 25  # drawn over many groups, not one
