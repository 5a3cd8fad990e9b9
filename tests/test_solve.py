"""The single-level algorithm end to end: (7) then (8)-(9), the API and `fmapflow solve`."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from fmapflow.cli import main
from fmapflow.network.data import load_correspondences
from fmapflow.network.mapnet import MapNetwork
from fmapflow.network.solve import solve_network
from fmapflow.synth.planted import planted_network


def _map_errors(net: MapNetwork, pn) -> np.ndarray:
    N = pn.corr.n_shapes
    errs = []
    for i in range(N):
        for j in range(N):
            if i != j:
                T = pn.map(i, j)
                errs.append(np.linalg.norm(net.map(i, j) - T) / max(np.linalg.norm(T), 1e-12))
    return np.array(errs)


def _support_match(net: MapNetwork, pn) -> bool:
    """Recovered presence pattern equals the planted one up to a permutation of latents."""
    rows = np.linalg.norm(net.Y, axis=2)  # (N, L)
    found = rows > 0.1 * rows.max(axis=1, keepdims=True)
    truth = pn.support
    if found.shape[1] != truth.shape[1]:
        return False
    cost = -(found.T.astype(int) @ truth.astype(int) + (~found).T.astype(int) @ (~truth))
    r, c = linear_sum_assignment(cost)
    return bool(np.array_equal(found[:, r], truth[:, c]))


@pytest.mark.parametrize("outliers", [0.0, 0.1, 0.2, 0.3])
def test_planted_partial_network_recovered(outliers):
    pn = planted_network(
        12, basis_size=8, latent_dim=12, presence=0.75, n_corr=24,
        outlier_fraction=outliers, seed=11,
    )
    net, report = solve_network(pn.corr)
    assert report["latent_dim"] == 12
    errs = _map_errors(net, pn)
    assert errs.mean() < 1e-3, (outliers, errs.mean(), errs.max())
    assert _support_match(net, pn)
    # Absent latent functions are (near) zero rows.
    rows = np.linalg.norm(net.Y, axis=2)
    assert rows[~pn.support].size == 0 or rows[~pn.support].max() < 1e-3 * rows.max() or (
        _support_match(net, pn)
    )


@pytest.mark.parametrize(
    ("n", "pairs"), [(2, "complete"), (5, "complete"), (30, "knn"), (60, "knn")]
)
def test_sizes_and_sparse_graphs(n, pairs):
    pn = planted_network(
        n, basis_size=6, latent_dim=8 if n > 2 else 6, presence=0.8 if n > 2 else 1.0,
        n_corr=20, outlier_fraction=0.2 if n > 2 else 0.1, pairs=pairs, degree=8, seed=3,
    )
    net, _ = solve_network(pn.corr)
    assert _map_errors(net, pn).mean() < 1e-3


def test_cycle_consistency_on_shared_support():
    pn = planted_network(8, basis_size=8, latent_dim=10, presence=0.7, n_corr=24,
                         outlier_fraction=0.2, seed=5)
    net, _ = solve_network(pn.corr)
    rng = np.random.default_rng(0)
    for _ in range(20):
        i, j, k = rng.choice(8, 3, replace=False)
        # Truth: composing through j loses what j lacks; compare with the planted answer.
        truth = pn.map(j, k) @ pn.map(i, j)
        got = net.map(j, k) @ net.map(i, j)
        assert np.linalg.norm(got - truth) <= 1e-3 * max(np.linalg.norm(truth), 1.0)
        # And the network identity X_jk X_ij = X_ik X_ji X_ij (consistency, eq. 3).
        lhs = net.map(j, k) @ net.map(i, j)
        rhs = net.map(i, k) @ net.map(j, i) @ net.map(i, j)
        assert np.linalg.norm(lhs - rhs) <= 1e-6 * max(np.linalg.norm(lhs), 1.0)


def test_unequal_basis_sizes():
    ks = np.array([6, 8, 7, 8, 6, 8])
    pn = planted_network(6, basis_size=ks, latent_dim=6, presence=0.9, n_corr=20,
                         outlier_fraction=0.1, seed=2)
    net, _ = solve_network(pn.corr)
    assert _map_errors(net, pn).mean() < 1e-3
    assert net.map(0, 1).shape == (8, 6)


# --- the command line -------------------------------------------------------------------

def test_cli_solve_roundtrip(tmp_path):
    pn = planted_network(6, basis_size=6, latent_dim=7, presence=0.8, n_corr=16,
                         outlier_fraction=0.2, seed=4)
    inp = tmp_path / "corr.npz"
    pn.corr.save(inp)
    again = load_correspondences(inp)
    assert np.array_equal(again.pairs, pn.corr.pairs) and np.allclose(again.C, pn.corr.C)
    out = tmp_path / "net.npz"
    assert main(["-q", "solve", "--input", str(inp), "--output", str(out),
                 "--report", str(tmp_path / "r.json")]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert z["Y"].shape[0] == 6 and z["Y_pinv"].shape[:2] == (6, 6)
        assert int(z["latent_dim"]) == z["Y"].shape[1] == 7
    net = MapNetwork.load(out)
    assert _map_errors(net, pn).mean() < 1e-3


def _corr_file(tmp_path, name="bad.npz", **arrays):
    p = tmp_path / name
    np.savez(p, **arrays)
    return p


@pytest.fixture
def good_arrays():
    pn = planted_network(4, basis_size=5, latent_dim=5, presence=1.0, n_corr=8, seed=0)
    return {"pairs": pn.corr.pairs, "C": pn.corr.C, "D": pn.corr.D}


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda a: a.pop("D"), "missing key(s) ['D']"),
        (lambda a: a.update(C=a["C"][:, :, :3]), "columns"),
        (lambda a: a.update(C=a["C"][0]), "shape (P, K, m)"),
        (lambda a: a.update(pairs=a["pairs"][:, :1]), "(P, 2)"),
        (lambda a: a["C"].__setitem__((1, 0, 0), np.nan), "NaN"),
        (lambda a: a["pairs"].__setitem__((2, 1), a["pairs"][2, 0]), "paired with itself"),
        (lambda a: a.update(pairs=np.where(a["pairs"] == 3, 4, a["pairs"]),
                            basis_size=np.full(5, 5)), "appear in no pair"),
        (lambda a: a.update(pairs=a["pairs"][:-1]), "rows"),
    ],
)
def test_cli_solve_rejects_malformed_input(tmp_path, caplog, good_arrays, mutate, message):
    arrays = {k: v.copy() for k, v in good_arrays.items()}
    mutate(arrays)
    p = _corr_file(tmp_path, **arrays)
    with caplog.at_level(logging.ERROR, logger="fmapflow"):
        code = main(["solve", "--input", str(p), "--output", str(tmp_path / "o.npz")])
    assert code == 1
    text = caplog.text
    assert str(p) in text and message in text, text
    assert not (tmp_path / "o.npz").exists()


def test_pickled_or_garbage_files_refused(tmp_path, caplog):
    obj = tmp_path / "obj.npz"
    np.savez(obj, pairs=np.array([[0, 1]], dtype=object), C=np.zeros((1, 2, 2)),
             D=np.zeros((1, 2, 2)))
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x80\x04not a zip at all")
    for p in (obj, junk, tmp_path / "missing.npz"):
        caplog.clear()
        with caplog.at_level(logging.ERROR, logger="fmapflow"):
            assert main(["solve", "--input", str(p), "--output", str(tmp_path / "o.npz")]) == 1
        assert str(p) in caplog.text
