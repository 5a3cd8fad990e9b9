"""MapNetwork: maps from latent bases (eq. 4-6), transfer, cycles, NET.npz round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fmapflow.errors import InputError
from fmapflow.network.latent import extract_latent
from fmapflow.network.mapnet import MapNetwork
from fmapflow.synth.planted import planted_network, true_map


@pytest.fixture(scope="module")
def solved():
    """A planted network on a sparse (knn) pair graph and the network extracted from its
    exact, complete X* (as (7) would complete it; the recovery solver is tested elsewhere).
    The correspondences exist only on the graph's pairs, the maps for all pairs."""
    N, K, L = 10, 8, 12
    rng = np.random.default_rng(0)
    ks = rng.integers(6, K + 1, N)
    net = planted_network(
        N, basis_size=ks, latent_dim=L, presence=0.8, row_scale_spread=0.3,
        pairs="knn", degree=2, seed=3, n_corr=4,
    )
    ks = net.corr.basis_sizes
    Kp = int(ks.max())
    X = np.linalg.pinv(net.Y).reshape(N * Kp, L) @ np.swapaxes(net.Y, 0, 1).reshape(L, -1)
    res = extract_latent(X, ks)
    ids = [f"shape{n:02d}" for n in range(N)]
    mn = MapNetwork.from_latent(res, ks, shape_ids=ids, meta={"mu": 100.0, "source": "test"})
    return net, mn


def test_maps_outside_the_graph_equal_true_maps(solved):
    net, mn = solved
    in_graph = {tuple(p) for p in net.corr.pairs.tolist()}
    ks = net.corr.basis_sizes
    outside = 0
    for i in range(mn.n_shapes):
        for j in range(mn.n_shapes):
            Xij = mn.map(i, j)
            assert Xij.shape == (ks[j], ks[i])
            T = true_map(net.Y, ks, i, j)
            assert np.linalg.norm(Xij - T) <= 1e-8 * max(1.0, np.linalg.norm(T))
            outside += (i, j) not in in_graph and i != j
    assert outside > 0  # the knn graph leaves pairs out; (5) still gives their maps
    assert np.allclose(mn.map("shape03", "shape07"), mn.map(3, 7))
    assert np.allclose(mn.map(-1, 0), mn.map(mn.n_shapes - 1, 0))


def test_transfer_and_block_matrix(solved):
    net, mn = solved
    ks = net.corr.basis_sizes
    f = np.random.default_rng(1).standard_normal(ks[2])
    F = np.random.default_rng(2).standard_normal((ks[2], 3))
    assert np.allclose(mn.transfer(f, 2, 5), mn.map(2, 5) @ f)
    assert mn.transfer(F, "shape02", 5).shape == (ks[5], 3)
    with pytest.raises(ValueError, match="shape"):
        mn.transfer(np.ones(ks[2] + 1), 2, 5)
    B = mn.to_block_matrix()
    Kp = mn.K
    assert B.shape == (mn.n_shapes * Kp,) * 2
    # Block row j, block column i holds X_ij (conventions).
    assert np.allclose(B[5 * Kp : 5 * Kp + ks[5], 2 * Kp : 2 * Kp + ks[2]], mn.map(2, 5))


def test_cycle_error(solved):
    net, mn = solved
    rng = np.random.default_rng(4)
    for _ in range(10):
        i, j, k = (int(v) for v in rng.choice(mn.n_shapes, 3, replace=False))
        assert mn.cycle_error(i, j, k) < 1e-6
    # Mixing the latent space of one shape breaks Definition 2 on its loops.
    Y = np.array(mn.Y)
    Q, _ = np.linalg.qr(rng.standard_normal((mn.latent_dim,) * 2))
    Y[4] = 0.5 * (Q @ Y[4] + Y[4])
    bad = MapNetwork(Y=Y, Y_pinv=np.linalg.pinv(Y), basis_sizes=mn.basis_sizes)
    errs = [bad.cycle_error(4, j, k) for j, k in [(0, 1), (2, 3), (5, 6)]]
    assert max(errs) > 1e-2


def test_support_property(solved):
    net, mn = solved
    S = mn.support()
    assert sorted(map(tuple, S.T.astype(int))) == sorted(map(tuple, net.support.T.astype(int)))


def test_index_errors(solved):
    _, mn = solved
    with pytest.raises(KeyError):
        mn.map("nope", 0)
    with pytest.raises(IndexError):
        mn.map(0, mn.n_shapes)
    with pytest.raises(TypeError):
        mn.map(0.5, 1)
    anon = MapNetwork(Y=mn.Y, Y_pinv=mn.Y_pinv, basis_sizes=mn.basis_sizes)
    with pytest.raises(KeyError, match="no shape ids"):
        anon.map("shape00", 1)


def test_save_load_round_trip(solved, tmp_path):
    _, mn = solved
    path = tmp_path / "NET.npz"
    mn.save(path)
    assert path.exists() and not list(tmp_path.glob("*.tmp"))
    back = MapNetwork.load(path)
    assert np.array_equal(back.Y, mn.Y) and np.array_equal(back.Y_pinv, mn.Y_pinv)
    assert np.array_equal(back.basis_sizes, mn.basis_sizes)
    assert back.shape_ids == mn.shape_ids and back.meta == mn.meta
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {"Y", "Y_pinv", "latent_dim", "basis_size", "shape_ids", "meta"}
        assert z["shape_ids"].dtype.kind == "U" and int(z["latent_dim"]) == mn.latent_dim
    # An exact name is kept (np.savez would append ".npz" to a bare name).
    other = tmp_path / "net.out"
    mn.save(other)
    assert other.exists() and MapNetwork.load(other).n_shapes == mn.n_shapes


def test_minimal_file_as_written_by_solve(tmp_path):
    """Only the keys documented for `fmapflow solve --output`: Y, Y_pinv, latent_dim."""
    rng = np.random.default_rng(0)
    Y = rng.standard_normal((3, 4, 5))
    path = tmp_path / "min.npz"
    np.savez(path, Y=Y, Y_pinv=np.linalg.pinv(Y), latent_dim=4)
    mn = MapNetwork.load(path)
    assert mn.shape_ids is None and mn.meta == {} and list(mn.basis_sizes) == [5, 5, 5]


def _write(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def test_bad_files_raise_input_error(solved, tmp_path):
    _, mn = solved
    good = {
        "Y": np.asarray(mn.Y), "Y_pinv": np.asarray(mn.Y_pinv), "latent_dim": mn.latent_dim,
        "basis_size": np.asarray(mn.basis_sizes), "shape_ids": np.array(mn.shape_ids),
        "meta": np.array(json.dumps(mn.meta)),
    }

    def bad(name, match, **changes):
        arrays = {**good, **changes}
        arrays = {k: v for k, v in arrays.items() if v is not None}
        p = _write(tmp_path / f"{name}.npz", **arrays)
        with pytest.raises(InputError, match=match) as info:
            MapNetwork.load(p)
        assert str(p) in str(info.value)

    bad("noY", "missing key", Y=None)
    bad("nopinv", "Y_pinv", Y_pinv=None)
    bad("nold", "latent_dim", latent_dim=None)
    bad("wrongld", "latent_dim", latent_dim=mn.latent_dim + 1)
    bad("shape", "Y_pinv", Y_pinv=good["Y_pinv"][:, :, :-1])
    bad("ndim", "shape", Y=good["Y"][0])
    Yn = good["Y"].copy()
    Yn[0, 0, 0] = np.nan
    bad("nan", "NaN", Y=Yn)
    bad("ks", "basis_size", basis_size=good["basis_size"][:-1])
    bad("ksrange", "basis_size", basis_size=good["basis_size"] + mn.K)
    Yp = good["Y"].copy()
    i = int(np.argmin(mn.basis_sizes))
    Yp[i, 0, -1] = 1.0
    if mn.basis_sizes[i] < mn.K:
        bad("pad", "beyond", Y=Yp)
    bad("ids", "unique", shape_ids=np.array(["a"] * mn.n_shapes))
    bad("idsnum", "unicode", shape_ids=np.arange(mn.n_shapes))
    bad("meta", "JSON", meta=np.array("{not json"))
    bad("dtype", "float", Y=good["Y"].astype(str))
    p = tmp_path / "pickled.npz"
    np.savez(p, Y=np.array([object()], dtype=object), Y_pinv=good["Y_pinv"], latent_dim=1)
    with pytest.raises(InputError, match="pickled|object|plain"):
        MapNetwork.load(p)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(InputError, match="junk.npz"):
        MapNetwork.load(junk)
    with pytest.raises(InputError, match="no such file"):
        MapNetwork.load(tmp_path / "absent.npz")


def test_constructor_validates():
    Y = np.ones((2, 3, 4))
    with pytest.raises(InputError, match="Y_pinv"):
        MapNetwork(Y=Y, Y_pinv=np.ones((2, 3, 4)), basis_sizes=np.array([4, 4]))
    with pytest.raises(InputError, match="meta"):
        MapNetwork(
            Y=Y, Y_pinv=np.linalg.pinv(Y), basis_sizes=np.array([4, 4]), meta={"x": object()}
        )
    mn = MapNetwork(Y=Y, Y_pinv=np.linalg.pinv(Y), basis_sizes=np.array([4, 4]))
    with pytest.raises(ValueError):
        mn.Y[0, 0, 0] = 2.0  # read-only arrays: the network is immutable


def _refined_like(N=6, k0=8, k=14, L0=6, extra=5, seed=0):
    """A network as a refinement may leave it: L0 coarse latent functions with most of
    their energy in the first k0 coefficients (plus a little above), and ``extra``
    high-frequency latent functions that live on one shape each, tiny elsewhere."""
    rng = np.random.default_rng(seed)
    A = np.zeros((N, k, L0 + extra))
    for i in range(N):
        Q = np.linalg.qr(rng.normal(size=(k0, k0)))[0][:, :L0]
        A[i, :k0, :L0] = Q / np.sqrt(N)
        A[i, k0:, :L0] = 0.05 * rng.normal(size=(k - k0, L0)) / np.sqrt(N)
        tail = 1e-4 * rng.normal(size=(k - k0, extra))
        tail[:, i % extra] = rng.normal(size=k - k0)  # shape i carries extra function i
        A[i, k0:, L0:] = tail
    A[:, :, L0:] /= np.linalg.norm(A[:, :, L0:], axis=(0, 1))
    Y = np.stack([np.linalg.pinv(a, rcond=1e-12) for a in A])
    return MapNetwork(Y=Y, Y_pinv=A, basis_sizes=np.full(N, k), shape_ids=None), k0, L0


def test_coarse_view_keeps_the_low_frequency_latent_functions():
    net, k0, L0 = _refined_like()
    assert max(np.linalg.cond(a) for a in net.Y_pinv) > 1e3  # the localized functions
    c = net.coarse(k0)
    assert c.K == k0 and c.latent_dim == L0 and c.meta["coarse"] == k0
    np.testing.assert_array_equal(c.Y_pinv, net.Y_pinv[:, :k0, :L0])
    assert max(np.linalg.cond(a) for a in c.Y_pinv) < 1.01  # orthonormal columns
    for i, j in [(0, 1), (2, 5), (4, 3)]:
        np.testing.assert_allclose(c.map(i, j), c.Y_pinv[j] @ np.linalg.pinv(c.Y_pinv[i]),
                                   atol=1e-12)
    # a network no larger than the size is returned as it is; so is an unrefined one
    assert net.coarse(net.K) is net and c.coarse(k0) is c
    # the coarse functions keep ~98 % of their energy below k0: kept at a stricter 0.95 too
    assert net.coarse(k0, min_energy=0.95).latent_dim == L0
    with pytest.raises(InputError, match="no latent function"):
        net.coarse(2, min_energy=1.0)
    for bad in ({"size": 0}, {"size": True}, {"size": k0, "min_energy": 0.0},
                {"size": k0, "min_energy": 1.5}):
        with pytest.raises(InputError):
            net.coarse(**bad)


def test_coarse_view_keeps_smaller_bases_padded():
    net, k0, L0 = _refined_like()
    A = np.array(net.Y_pinv)
    A[1, k0 - 2:] = 0.0  # shape 1 has K_1 = k0 - 2 eigenfunctions
    ks = np.full(net.n_shapes, net.K)
    ks[1] = k0 - 2
    Y = np.stack([np.linalg.pinv(a, rcond=1e-12) for a in A])
    Y = Y * (np.arange(net.K)[None, None, :] < ks[:, None, None])
    c = MapNetwork(Y=Y, Y_pinv=A, basis_sizes=ks).coarse(k0)  # validated on construction
    assert c.basis_sizes.tolist() == [k0, k0 - 2] + [k0] * (net.n_shapes - 2)
    assert not np.any(c.Y[1, :, k0 - 2:])
    assert c.map(0, 1).shape == (k0 - 2, k0)
