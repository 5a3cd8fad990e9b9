"""Automatic spectral pair maps: descriptors, the fit, ZoomOut, orientation, end to end.

Synthetic "creatures": a subdivided icosphere stretched into an ellipsoid with Gaussian
bumps (a head, a tail, legs).  One creature is asymmetric; the other is exactly mirror-
symmetric (left/right legs), so intrinsic descriptors cannot tell its sides apart.  Each is
matched to a copy that is subdivided (different mesh), vertex-permuted, rotated and
translated, with known ground truth.  A SHREC'07 pair is used too when the shared data
are present.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fmapflow.geometry import compute_basis, sample_vertices, shape_from_arrays
from fmapflow.geometry.spectral import hks, normalize_descriptors, wks
from fmapflow.maps import spectral_match as sm
from fmapflow.maps.pointmap import pointmap_to_fmap
from fmapflow.maps.zoomout import nearest_rows, zoomout, zoomout_energy

# Legs of the creatures: (x, y, z) directions of the bumps on the unit sphere, and heights.
_SYMMETRIC_BUMPS = [
    ((1.0, 0.0, 0.3), 0.9),  # head (front, a bit up)
    ((-1.0, 0.0, 0.1), 0.5),  # tail
    ((0.5, 0.6, -0.6), 0.6),  # front left leg
    ((0.5, -0.6, -0.6), 0.6),  # front right leg
    ((-0.5, 0.6, -0.6), 0.6),  # back left leg
    ((-0.5, -0.6, -0.6), 0.6),  # back right leg
    ((0.0, 0.0, 1.0), 0.25),  # hump (breaks up/down)
]
# Asymmetric: the left legs longer than the right, an ear on one side.
_ASYMMETRIC_BUMPS = [
    ((1.0, 0.0, 0.3), 0.9),
    ((-1.0, 0.0, 0.1), 0.5),
    ((0.5, 0.6, -0.6), 0.8),
    ((0.5, -0.6, -0.6), 0.45),
    ((-0.5, 0.6, -0.6), 0.7),
    ((-0.5, -0.6, -0.6), 0.5),
    ((0.0, 0.0, 1.0), 0.25),
    ((0.7, 0.45, 0.55), 0.35),
]


def _creature(bumps, subdivisions: int = 4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = np.asarray(m.vertices, dtype=float)
    u = V / np.linalg.norm(V, axis=1, keepdims=True)
    r = np.ones(len(V))
    for direction, height in bumps:
        d = np.asarray(direction, dtype=float)
        d /= np.linalg.norm(d)
        r += height * np.exp(-((1.0 - u @ d) / 0.04) ** 2 * 0.5)
    V = u * r[:, None] * np.array([1.6, 1.0, 0.8])
    return V, np.asarray(m.faces)


def _remeshed_copy(V, F, seed):
    """Subdivided, permuted, rotated and translated copy; returns it and the vertex map."""
    V2, F2 = trimesh.remesh.subdivide(V, F)  # originals keep their indices, new ones appended
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(V2))  # new vertex u is old vertex perm[u]
    inv = np.argsort(perm)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    V3 = V2[perm] @ R.T + rng.standard_normal(3)
    return V3, inv[F2], inv[: len(V)], R


@pytest.fixture(scope="module")
def asym_pair():
    V, F = _creature(_ASYMMETRIC_BUMPS)
    V2, F2, truth, R = _remeshed_copy(V, F, seed=1)
    a = shape_from_arrays(V, F, shape_id="a")
    b = shape_from_arrays(V2, F2, shape_id="b")
    return a, b, truth, R


@pytest.fixture(scope="module")
def sym_pair():
    V, F = _creature(_SYMMETRIC_BUMPS)
    V2, F2, truth, R = _remeshed_copy(V, F, seed=2)
    # Mirror partner of every source vertex (y -> -y) on the source mesh.
    mirror = nearest_rows(V * np.array([1.0, -1.0, 1.0]), V)
    a = shape_from_arrays(V, F, shape_id="sa")
    b = shape_from_arrays(V2, F2, shape_id="sb")
    return a, b, truth, R, mirror


@pytest.fixture(scope="module")
def asym_spectral(asym_pair):
    a, b, _, _ = asym_pair
    return sm.precompute_shape(a), sm.precompute_shape(b)


@pytest.fixture(scope="module")
def sym_bases(sym_pair):
    a, b, _, _, _ = sym_pair
    return compute_basis(a, k=100), compute_basis(b, k=100)


@pytest.fixture(scope="module")
def sym_spectral(sym_pair, sym_bases):
    a, b, _, _, _ = sym_pair
    return sm.precompute_shape(a, sym_bases[0]), sm.precompute_shape(b, sym_bases[1])


def _errors(shape_dst, R, pred, truth_pts):
    """Euclidean error (copy frame, rotated back) over sqrt(area): geodesic for small errors."""
    Vd = shape_dst.vertices
    return np.linalg.norm(Vd[pred] - Vd[truth_pts], axis=1) / np.sqrt(shape_dst.area)


# --------------------------------------------------------------------------------------
# Descriptors
# --------------------------------------------------------------------------------------


def test_hks_wks_shapes_and_invariance(asym_pair):
    a, _, _, _ = asym_pair
    ba = compute_basis(a, k=60)
    # A rigidly moved, vertex-permuted copy (same mesh) has the same descriptors, permuted.
    rng = np.random.default_rng(0)
    perm = rng.permutation(a.n_vertices)
    inv = np.argsort(perm)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    c = shape_from_arrays(a.vertices[perm] @ R.T + 3.0, inv[a.faces], shape_id="c")
    bc = compute_basis(c, k=60)
    for fn, d in ((lambda b: hks(b, n_times=12), 12), (lambda b: wks(b, n_energies=40), 40)):
        Da, Dc = fn(ba), fn(bc)
        assert Da.shape == (a.n_vertices, d) and np.all(Da > 0)
        np.testing.assert_allclose(Dc, Da[perm], rtol=1e-6, atol=1e-9)
    N = normalize_descriptors(wks(ba, n_energies=10), ba.mass)
    np.testing.assert_allclose(ba.mass @ (N * N), 1.0)
    # Unit-area scaling: a uniformly scaled shape has the same WKS.
    s = shape_from_arrays(a.vertices * 7.0, a.faces, shape_id="s")
    np.testing.assert_allclose(wks(compute_basis(s, k=60)), wks(ba), rtol=1e-6, atol=1e-9)


# --------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------


def test_fit_fmap_matches_dense_least_squares():
    """The closed forms equal the explicitly vectorized least-squares problem."""
    rng = np.random.default_rng(3)
    k, d, f = 5, 9, 3
    A, B = rng.standard_normal((k, d)), rng.standard_normal((k, d))
    ls, ld = np.sort(rng.random(k)) * 50, np.sort(rng.random(k)) * 50
    Os, Od = rng.standard_normal((f, k, k)), rng.standard_normal((f, k, k))
    w_lap, w_or = 0.7, 2.5
    for sign in (1.0, -1.0):
        for use in (False, True):
            ops = {"ops_src": Os, "ops_dst": Od} if use else {}
            P = sm.fit_fmap(A, B, ls, ld, **ops, w_lap=w_lap, w_orient=w_or, orient_sign=sign)
            # Rows of the stacked system M vec(P) = y (row-major vec).
            nA = np.sum(A * A)
            rows = [np.kron(np.eye(k), B.T) / np.sqrt(nA)]
            rhs = [A.ravel() / np.sqrt(nA)]
            mask = sm.laplacian_mask(ls, ld)
            rows.append(np.diag(np.sqrt(w_lap * mask.ravel())))
            rhs.append(np.zeros(k * k))
            if use:
                wo = w_or / np.sum(Os * Os)
                for Osf, Odf in zip(Os, Od, strict=True):
                    M = np.kron(np.eye(k), Odf.T) - sign * np.kron(Osf, np.eye(k))
                    rows.append(np.sqrt(wo) * M)
                    rhs.append(np.zeros(k * k))
            ref = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
            np.testing.assert_allclose(P.ravel(), ref, rtol=1e-8, atol=1e-10)


def _fit_energy(P, A, B, ls, ld, Os, Od, w_lap, w_or):
    e = np.sum((P @ B - A) ** 2) / np.sum(A * A) + w_lap * np.sum(sm.laplacian_mask(ls, ld) * P**2)
    r = np.einsum("ij,fjl->fil", P, Od) - np.einsum("fij,jl->fil", Os, P)
    return e + w_or * np.sum(r * r) / np.sum(Os * Os)


def test_orthogonal_refine_is_orthogonal_and_descends():
    rng = np.random.default_rng(4)
    k, d, f = 8, 30, 4
    Q = np.linalg.qr(rng.standard_normal((k, k)))[0]
    B = rng.standard_normal((k, d))
    A = Q @ B + 0.05 * rng.standard_normal((k, d))
    ls = ld = np.sort(rng.random(k)) * 40
    Os = rng.standard_normal((f, k, k))
    Od = np.einsum("ji,fjl,lm->fim", Q, Os, Q)  # Q Od = Os Q: Q is orientation-preserving
    P0 = Q + 0.3 * rng.standard_normal((k, k))
    e0 = _fit_energy(sm.orthogonal_refine(P0, A, B, ls, ld, n_iter=0, ops_src=Os, ops_dst=Od,
                                          w_orient=5.0), A, B, ls, ld, Os, Od, 1.0, 5.0)
    prev = e0
    for n in (2, 5, 20):
        P = sm.orthogonal_refine(
            P0, A, B, ls, ld, ops_src=Os, ops_dst=Od, w_lap=1.0, w_orient=5.0, n_iter=n
        )
        np.testing.assert_allclose(P.T @ P, np.eye(k), atol=1e-10)
        e = _fit_energy(P, A, B, ls, ld, Os, Od, 1.0, 5.0)
        assert e <= prev + 1e-9
        prev = e
    assert np.abs(P - Q).max() < 0.1


def test_orientation_operators_antisymmetric_and_flip(asym_pair):
    a, _, _, _ = asym_pair
    b = compute_basis(a, k=40)
    f = b.evecs[:, 1:4] + 0.1 * b.evecs[:, 5:8]  # smooth test functions
    O = sm.orientation_operators(b, a.faces, f, k=20)
    assert O.shape == (3, 20, 20)
    # int phi_i <X, grad phi_j> with a divergence-free X is antisymmetric (up to
    # discretization error).
    for Of in O:
        assert np.linalg.norm(Of + Of.T) < 0.05 * np.linalg.norm(Of)
    # Reversing the faces reverses the orientation.
    O_rev = sm.orientation_operators(b, a.faces[:, ::-1], f, k=20)
    np.testing.assert_allclose(O_rev, -O, atol=1e-12)


# --------------------------------------------------------------------------------------
# ZoomOut
# --------------------------------------------------------------------------------------


def test_nearest_rows_brute_force():
    rng = np.random.default_rng(5)
    q, db = rng.standard_normal((70, 6)), rng.standard_normal((300, 6))
    d = ((q[:, None, :] - db[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(nearest_rows(q, db), d.argmin(1))


def test_zoomout_improves_perturbed_map(asym_pair, asym_spectral):
    a, b, truth, R = asym_pair
    sa, sb = asym_spectral
    # Exact pull-back (b -> a functions) of the ground-truth map a -> b, from the point
    # subsets: P = pinv(evecs_a[sub]) evecs_b[truth[sub]].
    Es, Ed = sa.sub_evecs, sb.sub_evecs
    pulled = sb.evecs[truth[sa.sub]]
    W = sa.sub_weights[:, None]
    P_true = np.linalg.solve((Es * W).T @ Es, (Es * W).T @ pulled)
    k0 = 10
    rng = np.random.default_rng(6)
    P0 = P_true[:k0, :k0] + 0.25 * rng.standard_normal((k0, k0))  # ~40 % right
    before = nearest_rows(Es[:, :k0] @ P0, Ed[:, :k0])
    P, after = zoomout(P0, Ed, Es, k_end=40, weights_tgt=sa.sub_weights)
    assert P.shape == (40, 40) and after.shape == (len(sa.sub),)
    true_img = truth[sa.sub]
    ok_before = np.mean(_errors(b, R, sb.sub[before], true_img) < 0.05)
    ok_after = np.mean(_errors(b, R, sb.sub[after], true_img) < 0.05)
    assert ok_after > ok_before + 0.3 and ok_after > 0.9, (ok_before, ok_after)
    # The refined map is closer to a point map than the perturbed one.
    assert zoomout_energy(P[:k0, :k0], Ed, Es) < zoomout_energy(P0, Ed, Es)


def test_zoomout_features_option(asym_spectral):
    sa, sb = asym_spectral
    P0 = np.eye(8)
    with pytest.raises(ValueError, match="both"):
        zoomout(P0, sb.sub_evecs, sa.sub_evecs, k_end=12, features_src=sb.sub_feat)
    P, pm = zoomout(
        P0, sb.sub_evecs, sa.sub_evecs, k_end=12, step=2,
        features_src=sb.sub_feat, features_tgt=sa.sub_feat,
    )
    assert P.shape == (12, 12) and pm.min() >= 0 and pm.max() < len(sb.sub)


# --------------------------------------------------------------------------------------
# End to end
# --------------------------------------------------------------------------------------


def test_match_pair_remeshed_copy(asym_pair, asym_spectral):
    a, b, truth, R = asym_pair
    sa, sb = asym_spectral
    samples = sample_vertices(a, 60)
    for kw in ({}, {"refine": None}, {"orientation": False}):
        (match,) = sm.match_pair(sa, sb, **kw)
        pred = sm.map_vertices(match, sa, sb, samples)
        err = _errors(b, R, pred, truth[samples])
        assert np.mean(err < 0.05) > 0.9, (kw, np.mean(err < 0.05))
    # Dense look-up restricted to a few cells agrees with the exhaustive search.
    (match,) = sm.match_pair(sa, sb)
    v = np.arange(0, a.n_vertices, 7)
    agree = sm.map_vertices(match, sa, sb, v) == sm.map_vertices(match, sa, sb, v, exact=True)
    assert agree.mean() > 0.95
    out = sm.sample_correspondences(sa, sb, samples)
    assert out.shape == (1, 60) and out.dtype == np.int64


def test_orientation_breaks_planted_symmetry(sym_pair, sym_bases, sym_spectral):
    """Exact left/right symmetry: only orientation tells the map from its mirror image."""
    a, b, truth, R, mirror = sym_pair
    sa, sb = sym_spectral
    k = 20
    # The true map and its mirror image as pull-back functional maps: the descriptors fit
    # both equally well, the orientation operators tell them apart.
    mass_a = sym_bases[0].mass
    P_true = pointmap_to_fmap(truth, sb.evecs[:, :k], sa.evecs[:, :k], mass_a)
    P_mirror = pointmap_to_fmap(truth[mirror], sb.evecs[:, :k], sa.evecs[:, :k], mass_a)
    res = [np.linalg.norm(P @ sb.desc[:k] - sa.desc[:k]) for P in (P_true, P_mirror)]
    assert abs(res[0] - res[1]) < 0.1 * max(res)
    o_true = sm.orientation_score(P_true, sa.ops, sb.ops, k=k)
    o_mirror = sm.orientation_score(P_mirror, sa.ops, sb.ops, k=k)
    assert o_true < 0.5 < 1.5 < o_mirror, (o_true, o_mirror)

    samples = sample_vertices(a, 60)
    off = np.abs(a.vertices[samples, 1]) > 0.15  # on the plane, map and mirror agree
    right, mirrored = {}, {}
    for orient in (True, False):
        (match,) = sm.match_pair(sa, sb, orientation=orient)
        pred = sm.map_vertices(match, sa, sb, samples)
        right[orient] = np.mean(_errors(b, R, pred, truth[samples])[off] < 0.05)
        mirrored[orient] = np.mean(_errors(b, R, pred, truth[mirror[samples]])[off] < 0.05)
    print(f"planted symmetry: right / mirrored samples with orientation {right[True]:.2f} / "
          f"{mirrored[True]:.2f}, without {right[False]:.2f} / {mirrored[False]:.2f}")
    assert right[True] > 0.9 and mirrored[True] < 0.1
    # Without orientation the side is a coin toss per antisymmetric eigenfunction: here the
    # map comes out (partly) mirrored.
    assert right[False] < 0.9


def test_symmetric_candidate(sym_pair, sym_spectral):
    a, b, truth, R, mirror = sym_pair
    sa, sb = sym_spectral
    assert sb.symmetry is not None and sb.symmetry_residual < 0.3
    samples = sample_vertices(a, 60)
    off = np.abs(a.vertices[samples, 1]) > 0.15
    out = sm.sample_correspondences(sa, sb, samples, n_candidates=2)
    assert out.shape == (2, 60)
    matches = sm.match_pair(sa, sb, n_candidates=2)
    assert matches[0].orientation < matches[1].orientation
    assert not matches[0].symmetric and matches[1].symmetric
    # The first candidate is right, the second its mirror image.
    assert np.mean(_errors(b, R, out[0], truth[samples])[off] < 0.05) > 0.9
    assert np.mean(_errors(b, R, out[1], truth[mirror[samples]])[off] < 0.05) > 0.8


def test_no_orientation_for_unoriented_shapes(box_soup):
    s = sm.precompute_shape(box_soup, k_desc=40, k_max=30, k_fit=20, n_sub=200)
    assert s.ops is None and s.symmetry is None
    (m,) = sm.match_pair(s, s, k_final=30)
    assert np.isnan(m.orientation)


def test_shrec07_pair_if_available():
    from fmapflow.evaluation.datasets import data_root, shrec07_class
    from fmapflow.evaluation.geodesic import geodesic_distances
    from fmapflow.evaluation.metrics import correspondence_errors
    from fmapflow.geometry import load_shape

    root = data_root()
    if root is None or not (root / "shrec07" / "fourleg").is_dir():
        pytest.skip("shared SHREC'07 data not present")
    cls = shrec07_class("fourleg", root)
    s1, s2 = cls.shape("399"), cls.shape("400")  # two small meshes (3.9k / 3.7k vertices)
    m1, m2 = load_shape(s1.mesh_path, shape_id=s1.id), load_shape(s2.mesh_path, shape_id=s2.id)
    p1, p2 = sm.precompute_shape(m1, symmetry=False), sm.precompute_shape(m2, symmetry=False)
    D = geodesic_distances(m2.vertices, m2.faces, s2.points)
    ok = {}
    for orient in (True, False):
        (match,) = sm.match_pair(p1, p2, orientation=orient)
        pred = sm.map_vertices(match, p1, p2, s1.points)
        err = correspondence_errors(pred, s2.points, D, m2.area)
        ok[orient] = (np.mean(err <= 0.10), np.mean(err <= 0.25))
    # A real, non-isometric pair (two different animals): measured 0.57 / 0.86 with the
    # orientation terms, 0.10 / 0.52 without (fraction within 0.10 / 0.25).
    assert ok[True][1] > 0.7 and ok[True][0] > ok[False][0] + 0.2, ok


def test_round_trip_error(asym_pair, asym_spectral):
    a, _, _, _ = asym_pair
    sa, sb = asym_spectral
    fwd, bwd = sm.match_pair(sa, sb)[0], sm.match_pair(sb, sa)[0]
    samples = sample_vertices(a, 60)
    rt = sm.round_trip_error(fwd, bwd, sa, sb, samples)
    assert rt.shape == (60,) and np.mean(rt < 0.05) > 0.9
    with pytest.raises(ValueError, match="directions"):
        sm.round_trip_error(fwd, fwd, sa, sb, samples)


def test_singular_normal_equations_give_the_minimum_norm_fit():
    """Few descriptors and equal eigenvalues leave entries of P free (the normal equations
    are singular, as on a polygon soup's kNN basis): the fit sets them to zero, the
    pseudo-inverse (minimum-norm) solution, instead of failing in Cholesky."""
    from fmapflow.maps.spectral_fit import _solve_psd, fit_fmap

    rng = np.random.default_rng(4)
    G = rng.normal(size=(12, 5))
    H = G @ G.T  # PSD of rank 5
    b = H @ rng.normal(size=12)  # in its range
    np.testing.assert_allclose(_solve_psd(H, b), np.linalg.pinv(H) @ b, rtol=1e-5, atol=1e-6)
    k = 6
    A, B = rng.normal(size=(k, 2)), rng.normal(size=(k, 2))  # 2 descriptors for 36 entries
    ev = np.ones(k)  # equal eigenvalues: no Laplacian penalty anywhere
    ops = np.zeros((1, k, k))
    for kw in ({}, {"ops_src": ops, "ops_dst": ops}):
        P = fit_fmap(A, B, ev, ev, **kw)
        assert np.all(np.isfinite(P))
        np.testing.assert_allclose(P @ B, A, atol=1e-6)  # the descriptors are met exactly
