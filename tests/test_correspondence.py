"""Functional correspondences, the least-squares map (1) and point-correspondence files."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from fmapflow.errors import InputError
from fmapflow.maps.correspondence import (
    POINT_CORR_COLUMNS,
    PointCorrespondences,
    functional_correspondences,
    least_squares_map,
    normalize_correspondences,
    read_point_correspondences,
    write_point_correspondences,
)
from fmapflow.network.data import PairCorrespondences, stack_pair_correspondences


def _planted(rng, Ki=10, Kj=8, m=40):
    X = rng.standard_normal((Kj, Ki))
    C = rng.standard_normal((Ki, m)) * np.exp(rng.standard_normal(m))  # uneven magnitudes
    return X, C, X @ C


# ---------------------------------------------------------------- normalization (sec. 2.1)


def test_normalization_equal_columns_unit_sigma_and_map_preserved():
    rng = np.random.default_rng(0)
    X, C, D = _planted(rng)
    C[:, 5] = 0.0  # a zero source function carries no information
    D[:, 5] = rng.standard_normal(D.shape[0])
    Cn, Dn = functional_correspondences(C, D)
    norms = np.linalg.norm(Cn, axis=0)
    nz = np.arange(C.shape[1]) != 5
    np.testing.assert_allclose(norms[nz], norms[nz][0], rtol=1e-12)
    assert np.linalg.norm(Cn, 2) == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(X @ Cn, Dn, atol=1e-12)
    assert not Cn[:, 5].any() and not Dn[:, 5].any()
    # Inputs are not modified.
    assert C[:, 5].sum() == 0 and D[:, 5].any()


def test_normalization_all_zero_and_no_normalize():
    C = np.zeros((4, 3))
    D = np.ones((5, 3))
    Cn, Dn = normalize_correspondences(C, D)
    assert not Cn.any() and not Dn.any()
    rng = np.random.default_rng(1)
    C = rng.standard_normal((4, 3))
    Cr, Dr = functional_correspondences(C, 2 * C, normalize=False)
    np.testing.assert_array_equal(Cr, C)
    assert Cr is not C


@pytest.mark.parametrize(
    ("C", "D", "msg"),
    [
        (np.ones((3, 4)), np.ones((3, 5)), "columns"),
        (np.ones(3), np.ones(3), "2-D"),
        (np.full((2, 2), np.nan), np.ones((2, 2)), "NaN"),
    ],
)
def test_functional_correspondences_rejects_bad_arrays(C, D, msg):
    with pytest.raises(ValueError, match=msg):
        functional_correspondences(C, D)


# ---------------------------------------------------------------- least squares (eq. 1)


def test_least_squares_recovers_planted_map_exactly():
    rng = np.random.default_rng(3)
    X, C, D = _planted(rng)
    C, D = normalize_correspondences(C, D)
    np.testing.assert_allclose(least_squares_map(C, D), X, atol=1e-9)


def test_least_squares_regularized_matches_normal_equations():
    rng = np.random.default_rng(4)
    X, C, D = _planted(rng, m=15)
    reg = 0.3
    ref = np.linalg.solve(C @ C.T + reg * np.eye(C.shape[0]), C @ D.T).T
    np.testing.assert_allclose(least_squares_map(C, D, reg=reg), ref, atol=1e-9)
    with pytest.raises(ValueError, match="reg"):
        least_squares_map(C, D, reg=-1)


def test_least_squares_underdetermined_is_min_norm_and_exact_on_data():
    rng = np.random.default_rng(5)
    X, C, D = _planted(rng, Ki=10, Kj=6, m=4)
    Xh = least_squares_map(C, D)
    np.testing.assert_allclose(Xh @ C, D, atol=1e-9)
    # Minimum norm: rows lie in the span of C's columns.
    P = C @ np.linalg.pinv(C)
    np.testing.assert_allclose(Xh @ P, Xh, atol=1e-9)


def test_least_squares_is_hurt_by_outliers_unlike_a_robust_l21_fit():
    """Why the paper replaces (1) by the L2,1 data term of (7)."""
    rng = np.random.default_rng(6)
    X, C, D = _planted(rng, Ki=10, Kj=10, m=60)
    C, D = normalize_correspondences(C, D)
    bad = rng.choice(60, 12, replace=False)  # 20 % outlier correspondences
    D = D.copy()
    D[:, bad] = rng.standard_normal((10, 12)) * np.linalg.norm(D, axis=0).mean() / np.sqrt(10)
    err_ls = np.linalg.norm(least_squares_map(C, D) - X) / np.linalg.norm(X)
    assert err_ls > 0.1
    # A few IRLS steps on sum_k ||X c_k - d_k|| (the L2,1 term alone) recover the map.
    Xr = least_squares_map(C, D)
    for _ in range(60):
        r = np.linalg.norm(Xr @ C - D, axis=0)
        w = 1.0 / np.sqrt(np.maximum(r, 1e-10))
        Xr = least_squares_map(C * w, D * w)
    err_l21 = np.linalg.norm(Xr - X) / np.linalg.norm(X)
    assert err_l21 < 1e-3 < err_ls


# ---------------------------------------------------------------- stacking


def test_stack_pair_correspondences_normalizes_and_pads():
    rng = np.random.default_rng(7)
    pairs = np.array([[0, 1], [1, 0], [1, 2]])
    ks = np.array([4, 5, 3])
    Cs, Ds, Xs = [], [], []
    for (i, j), m in zip(pairs, (6, 9, 7), strict=True):
        X = rng.standard_normal((ks[j], ks[i]))
        C = rng.standard_normal((ks[i], m)) * 10
        Cs.append(C)
        Ds.append(X @ C)
        Xs.append(X)
    corr = stack_pair_correspondences(pairs, Cs, Ds, basis_sizes=ks)
    assert isinstance(corr, PairCorrespondences)
    assert corr.C.shape == (3, 5, 9)
    for p, (i, j) in enumerate(pairs):
        c = corr.C[p, : ks[i]]
        d = corr.D[p, : ks[j]]
        assert np.linalg.norm(c, 2) == pytest.approx(1.0)
        np.testing.assert_allclose(Xs[p] @ c, d, atol=1e-10)
        assert not corr.C[p, ks[i] :].any()
    with pytest.raises(InputError, match="mypairs"):
        stack_pair_correspondences(pairs, Cs, Ds[:2], basis_sizes=ks, source="mypairs")
    with pytest.raises(InputError, match="pair 1"):
        stack_pair_correspondences(pairs, Cs, [Ds[0], Ds[1][:, :3], Ds[2]], basis_sizes=ks)


# ---------------------------------------------------------------- point-correspondence files


def _example() -> PointCorrespondences:
    return PointCorrespondences.from_pairs(
        {
            ("1", "2"): np.array([[0, 5], [3, 4], [9, 0]]),
            ("2", "1"): np.array([[5, 0]]),
            ("chair,a", 'b"q'): np.array([[1, 2]]),  # ids needing CSV quoting
        }
    )


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_point_correspondence_round_trip(tmp_path, suffix):
    corr = _example()
    path = tmp_path / f"corr{suffix}"
    write_point_correspondences(path, corr)
    back = read_point_correspondences(path)
    for k in POINT_CORR_COLUMNS:
        np.testing.assert_array_equal(getattr(back, k), getattr(corr, k))
    assert back.source_vertex.dtype == np.int64
    assert len(back) == 5
    groups = back.by_pair()
    assert list(groups) == [("1", "2"), ("2", "1"), ("chair,a", 'b"q')]
    np.testing.assert_array_equal(groups[("1", "2")], [[0, 5], [3, 4], [9, 0]])
    assert back.shape_ids() == ["1", "2", 'b"q', "chair,a"]


def test_csv_format_is_the_documented_one(tmp_path):
    path = tmp_path / "c.csv"
    write_point_correspondences(path, {("a", "b"): np.array([[1, 2]])})
    assert path.read_text().splitlines() == [",".join(POINT_CORR_COLUMNS), "a,1,b,2"]
    # Comments, blank lines, spaces and a BOM are accepted.
    path.write_text(
        "\ufeff# my matches\n\nsource_id, source_vertex ,target_id,target_vertex\n a , 7, b ,8\n",
        encoding="utf-8",
    )
    c = read_point_correspondences(path, n_vertices={"a": 10, "b": 9})
    assert c.source_id.tolist() == ["a"] and c.target_vertex.tolist() == [8]


@pytest.mark.parametrize(
    ("text", "msg"),
    [
        ("", "empty file"),
        ("src,sv,tgt,tv\na,1,b,2\n", "bad header"),
        ("source_id,source_vertex,target_id,target_vertex\n", "no correspondences"),
        ("source_id,source_vertex,target_id,target_vertex\na,1,b\n", r"c\.csv:2: expected 4"),
        ("source_id,source_vertex,target_id,target_vertex\na,1.5,b,2\n", "not an integer"),
        ("source_id,source_vertex,target_id,target_vertex\na,x,b,2\n", "not an integer"),
        ("source_id,source_vertex,target_id,target_vertex\na,1,b,+2\n", "not an integer"),
        ("source_id,source_vertex,target_id,target_vertex\na,1,b,--2\n", "not an integer"),
        ("source_id,source_vertex,target_id,target_vertex\na,1,b,2\na,-1,b,2\n", r":3:.*negative"),
        ("source_id,source_vertex,target_id,target_vertex\n,1,b,2\n", "empty source_id"),
        ("source_id,source_vertex,target_id,target_vertex\na,1,a,2\n", "paired with itself"),
    ],
)
def test_bad_csv_files(tmp_path, text, msg):
    path = tmp_path / "c.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=msg) as exc:
        read_point_correspondences(path)
    assert str(path) in str(exc.value)


def test_range_checks_and_bad_npz(tmp_path):
    path = tmp_path / "c.csv"
    write_point_correspondences(path, {("a", "b"): np.array([[1, 2], [3, 9]])})
    with pytest.raises(InputError, match=r"c\.csv:3: target_vertex 9 out of range"):
        read_point_correspondences(path, n_vertices={"a": 10, "b": 9})
    with pytest.raises(InputError, match="'b' is not a shape"):
        read_point_correspondences(path, n_vertices={"a": 10})

    npz = tmp_path / "c.npz"
    np.savez(npz, source_id=np.array(["a"]), source_vertex=np.array([1.5]),
             target_id=np.array(["b"]), target_vertex=np.array([1]))
    with pytest.raises(InputError, match="'source_vertex' must hold integers"):
        read_point_correspondences(npz)
    np.savez(npz, source_id=np.array(["a"]), source_vertex=np.array([1]))
    with pytest.raises(InputError, match="missing key"):
        read_point_correspondences(npz)
    np.savez(npz, source_id=np.array(["a", "a"]), source_vertex=np.array([1, 2]),
             target_id=np.array(["b"]), target_vertex=np.array([1]))
    with pytest.raises(InputError, match="different lengths"):
        read_point_correspondences(npz)
    npz.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable .npz"):
        read_point_correspondences(npz)
    with pytest.raises(InputError, match="no such file"):
        read_point_correspondences(tmp_path / "missing.csv")
    (tmp_path / "c.json").write_text("{}")
    with pytest.raises(InputError, match="use .csv or .npz"):
        read_point_correspondences(tmp_path / "c.json")


def test_writer_refuses_what_the_reader_would_refuse(tmp_path, caplog):
    with pytest.raises(InputError, match="negative"):
        write_point_correspondences(tmp_path / "w.csv", {("a", "b"): np.array([[-1, 2]])})
    with pytest.raises(InputError, match="no correspondences"):
        write_point_correspondences(tmp_path / "w.csv", {})
    with pytest.raises(InputError, match="use .csv or .npz"):
        write_point_correspondences(tmp_path / "w.txt", {("a", "b"): np.array([[1, 2]])})
    with caplog.at_level(logging.WARNING, logger="fmapflow"):
        write_point_correspondences(tmp_path / "w.csv", {("a", "b"): np.array([[1, 2], [1, 2]])})
    assert "duplicated" in caplog.text
