"""Pure pieces of the workflow layer: no scheduler, no store."""

from __future__ import annotations

import numpy as np

from fmapflow.network.grouping import latent_graph
from fmapflow.workflow.upper import _contract, init_tasks, keep_member_spaces


def test_contract_clips_singular_values_at_one():
    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    s = np.array([9.0, 1.5, 1.0, 0.4, 0.0])
    X = U[:, :5] * s @ V.T
    out = np.linalg.svd(_contract(X), compute_uv=False)
    np.testing.assert_allclose(out, [1.0, 1.0, 1.0, 0.4, 0.0], atol=1e-12)


def test_member_spaces_are_kept_whole():
    rng = np.random.default_rng(1)
    dims = np.array([4, 3, 4])
    Kmax, L = 4, 5
    Y = np.zeros((3, L, Kmax))
    for k, d in enumerate(dims):
        Q, _ = np.linalg.qr(rng.normal(size=(L, d)))
        Y[k, :, :d] = Q
    # member 0 loses one direction entirely, member 2 keeps only a weak trace of one
    v = np.linalg.svd(Y[0, :, :4])[2][-1]
    Y[0, :, :4] -= np.outer(Y[0, :, :4] @ v, v)
    w = np.linalg.svd(Y[2, :, :4])[2][0]
    Y[2, :, :4] -= 0.9 * np.outer(Y[2, :, :4] @ w, w)
    out, pinv, added = keep_member_spaces(Y, dims)
    assert added == [1, 0, 1] and out.shape == (3, L + 2, Kmax)
    for k, d in enumerate(dims):
        block = out[k, :, :d]
        # full column rank and an exact left inverse: within-member maps survive
        assert np.linalg.matrix_rank(block) == d
        np.testing.assert_allclose(pinv[k][:d] @ block, np.eye(d), atol=1e-10)
        assert not out[k, :, d:].any()
    # the new rows belong to their member only
    assert not out[1, L:].any() and not out[0, L + 1:].any() and not out[2, L:L + 1].any()
    # directions already well represented are untouched
    np.testing.assert_array_equal(out[:, :L], Y)


def test_init_tasks_cover_every_edge_once():
    rng = np.random.default_rng(0)
    edges = latent_graph(rng.random((25, 8)), graph="knn", k=4)
    tasks = init_tasks(edges)
    got = [(a, b) for a, bs in tasks.items() for b in bs]
    # every unordered edge of the (symmetric) graph exactly once, owned by its smaller end
    want = sorted({(min(a, b), max(a, b)) for a, b in edges.tolist()})
    assert sorted(got) == want
    assert len(got) == len(edges) // 2
    assert all(a < b for a, b in got)
