"""Benchmark: field libraries against fmapflow's hand-written parts, side by side in one run.

Three comparisons, each against the hand-written code measured in the same invocation:

(a) geodesics (``fmapflow.evaluation.geodesic``): potpourri3d's heat method
    (``MeshHeatMethodDistanceSolver``, intrinsic-Delaunay "robust" mode and the plain
    cotan mode) against fmapflow's own heat method on the same meshes and sources, with
    the default ``"unfolded"`` Dijkstra for context.  Cases: a unit icosphere (exact
    geodesic = great-circle arc) and the first shape of every SHREC'07 class (sources =
    its feature points, reference = the exact polyhedral geodesics of pygeodesic, the MMP
    algorithm, when it is installed).  Figures: wall time for all sources (and per source),
    mean / p95 relative error where the reference exceeds 0.03 sqrt(area), max absolute
    error / sqrt(area).
(b) Laplacians for soups (``fmapflow.geometry.laplacian.knn_graph_laplacian``, the kNN
    basis of ``compute_basis(method="knn")``): robust-laplacian's
    ``point_cloud_laplacian`` on the same points, and ``mesh_laplacian`` on the raw soup.
    Both operators go through the same eigensolver (``laplacian_eigenpairs``, K = 30) with
    masses normalized to unit total area as fmapflow does (unit-area coordinates, mass sum
    1: sphere eigenvalues l(l+1) 4 pi).  Cases: a unit sphere sampled as a point cloud
    (each operator with its own masses), a unit icosphere and generated chairs through the
    kNN basis pipeline (the basis's distinct points and Monte-Carlo masses; robust uses its
    own masses).  Figures: operator and eigensolve time, eigenvalue relative error on the
    sphere, principal angles between the K-dimensional spans at the same points (against
    the exact spherical-harmonic span on the sphere; on chairs against each other, with
    kNN k=12 vs k=16 as the nuisance baseline).
(c) graph cuts (``fmapflow.apps.mrf``): alpha-expansion with PyMaxflow against the scipy
    max-flow fallback on the MRFs that ``cosegment`` (method "refined") builds on the face
    graphs of 6 generated chairs with an oracle network (the set-up of
    ``tests/test_coseg.py``).  Figures: time per shape, energy and label agreement.

Every time is the median of ``--repeats`` runs, the compared calls taken in turn (round-robin)
so that load on a shared machine hits them alike; ratios are hand-written / library.

Usage (one core, low priority)::

    nice -n 19 taskset -c 0 .venv/bin/python benchmarks/bench_libraries.py
    .venv/bin/python benchmarks/bench_libraries.py --skip laplacian maxflow --repeats 5

Needs potpourri3d, robust-laplacian, PyMaxflow; pygeodesic (``pip install pygeodesic``)
for the exact SHREC'07 reference, else those errors are not reported.
"""

from __future__ import annotations

import os

# One core: set before numpy/scipy load their BLAS.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from importlib.metadata import PackageNotFoundError, version  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import Delaunay  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fmapflow.evaluation.geodesic import (  # noqa: E402
    _mesh_arrays,
    heat_geodesics,
    mesh_graph_geodesics,
)
from fmapflow.geometry import compute_basis, shape_from_arrays  # noqa: E402
from fmapflow.geometry.basis import _merge_duplicates, laplacian_eigenpairs  # noqa: E402
from fmapflow.geometry.laplacian import knn_graph_laplacian  # noqa: E402

K = 30


def _median_time(fn, repeats):
    """(median seconds, all seconds, last result) of ``repeats`` calls of ``fn``."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def _interleaved(fns, repeats):
    """{name: (median seconds, all seconds, last result)}, the calls taken round-robin
    (one call of each per round), so that a change of load on the shared machine hits all
    of them alike."""
    times = {k: [] for k in fns}
    out = {}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            out[k] = fn()
            times[k].append(time.perf_counter() - t0)
    return {k: (statistics.median(times[k]), times[k], out[k]) for k in fns}


def _pkg(name):
    try:
        return version(name)
    except PackageNotFoundError:
        return None


# ---------------------------------------------------------------------------------------------
# (a) geodesics
# ---------------------------------------------------------------------------------------------


def _geo_errors(d, ref, area):
    s = np.sqrt(area)
    mask = np.isfinite(ref) & (ref > 0.03 * s)
    rel = np.abs(d - ref)[mask] / ref[mask]
    return {
        "mean_rel": float(rel.mean()),
        "p95_rel": float(np.quantile(rel, 0.95)),
        "max_abs_over_sqrt_area": float(np.abs(d - ref)[mask].max() / s),
    }


def _pp3d_plain(V, F, src):
    import potpourri3d as pp3d

    solver = pp3d.MeshHeatMethodDistanceSolver(V, F, use_robust=False)
    return np.stack([solver.compute_distance(int(s)) for s in src])


def _exact_pygeodesic(V, F, src):
    import pygeodesic.geodesic as pg

    g = pg.PyGeodesicAlgorithmExact(V, F)
    return np.stack([g.geodesicDistances(np.array([int(s)]))[0] for s in src])


def geodesic_case(name, V, F, src, area, exact, repeats):
    V, F, src = _mesh_arrays(V, F, src)
    methods = {
        "fmapflow_heat": lambda: heat_geodesics(V, F, src, backend="fmapflow"),
        "pp3d_heat_robust": lambda: heat_geodesics(V, F, src, backend="potpourri3d"),
        "pp3d_heat_plain": lambda: _pp3d_plain(V, F, src),
        "fmapflow_unfolded": lambda: mesh_graph_geodesics(V, F, src, unfold=True),
    }
    ref_name = "analytic"
    if exact is None:
        try:
            t_ref, _, exact = _median_time(lambda: _exact_pygeodesic(V, F, src), 1)
            ref_name = f"pygeodesic exact ({t_ref:.1f} s)"
        except ImportError:
            exact, ref_name = None, "none (pygeodesic not installed)"
    out = {"case": name, "n_vertices": int(len(V)), "n_faces": int(len(F)),
           "n_sources": int(len(src)), "reference": ref_name, "methods": {}}
    fns = dict(methods)
    fns.update({f"{m}/1": (lambda m=m: _one_source(m, V, F, src)) for m in methods})
    timed = _interleaved(fns, repeats)
    for m in methods:
        t, ts, d = timed[m]
        row = {"total_s": t, "times_s": ts, "per_source_s": t / len(src),
               "one_source_s": timed[f"{m}/1"][0]}
        if exact is not None:
            row.update(_geo_errors(d, exact, area))
        out["methods"][m] = row
    base = out["methods"]["fmapflow_heat"]["total_s"]
    out["ratio_fmapflow_heat_over_pp3d_robust"] = base / out["methods"]["pp3d_heat_robust"][
        "total_s"]
    out["ratio_fmapflow_heat_over_pp3d_robust_one_source"] = (
        out["methods"]["fmapflow_heat"]["one_source_s"]
        / out["methods"]["pp3d_heat_robust"]["one_source_s"])
    return out


def _one_source(method, V, F, src):
    s1 = src[:1]
    if method == "fmapflow_heat":
        return heat_geodesics(V, F, s1, backend="fmapflow")
    if method == "pp3d_heat_robust":
        return heat_geodesics(V, F, s1, backend="potpourri3d")
    if method == "pp3d_heat_plain":
        return _pp3d_plain(V, F, s1)
    return mesh_graph_geodesics(V, F, s1, unfold=True)


def bench_geodesics(repeats, shrec_classes):
    cases = []
    m = trimesh.creation.icosphere(subdivisions=4)  # 2562 vertices
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    src = np.random.default_rng(4).choice(len(V), 20, replace=False)
    Vn = V / np.linalg.norm(V, axis=1, keepdims=True)
    exact = np.arccos(np.clip(Vn[src] @ Vn.T, -1.0, 1.0))
    cases.append(geodesic_case("icosphere4 (unit sphere)", V, F, src, 4 * np.pi, exact, repeats))
    _print_geo(cases[-1])
    # A flat triangular lattice stretched 6x (~160-degree angles; exact = Euclidean), the
    # case of tests/test_metrics.py where intrinsic Delaunay matters.
    nx = ny = 30
    P = np.array([(i + 0.5 * (j % 2), j * np.sqrt(3) / 2) for j in range(ny) for i in range(nx)])
    V = np.c_[6.0 * P[:, 0], P[:, 1], np.zeros(len(P))]
    F = Delaunay(P).simplices
    src = np.array([0, len(P) // 2 + nx // 2, len(P) - 1])
    exact = np.linalg.norm(V[src][:, None] - V[None], axis=2)
    area = float(np.ptp(V[:, 0]) * np.ptp(V[:, 1]))
    cases.append(geodesic_case("stretched lattice (obtuse, flat)", V, F, src, area, exact,
                               repeats))
    _print_geo(cases[-1])
    from fmapflow.evaluation.datasets import data_root, shrec07_class
    from fmapflow.geometry import load_shape

    if data_root() is None:
        print("SHREC'07 data not found: analytic case only")
        return cases
    for cls in shrec_classes:
        s = shrec07_class(cls).shapes[0]
        mesh = load_shape(s.mesh_path)
        cases.append(geodesic_case(f"shrec07 {cls}/{s.id}", mesh.vertices, mesh.faces,
                                   s.points, mesh.area, None, repeats))
        _print_geo(cases[-1])
    return cases


def _print_geo(c):
    print(f"\n[geodesics] {c['case']}: {c['n_vertices']} vertices, {c['n_sources']} sources, "
          f"reference {c['reference']}")
    for m, r in c["methods"].items():
        err = (f"mean rel {r['mean_rel']:.4f}  p95 {r['p95_rel']:.4f}  "
               f"max/sqrtA {r['max_abs_over_sqrt_area']:.4f}") if "mean_rel" in r else ""
        print(f"  {m:18s} all {r['total_s']:.3f} s ({1e3 * r['per_source_s']:.1f} ms/source)"
              f"  one source {r['one_source_s']:.3f} s  {err}")
    print(f"  fmapflow heat / pp3d robust: {c['ratio_fmapflow_heat_over_pp3d_robust']:.2f}x "
          f"(one source {c['ratio_fmapflow_heat_over_pp3d_robust_one_source']:.2f}x)")


# ---------------------------------------------------------------------------------------------
# (b) Laplacians
# ---------------------------------------------------------------------------------------------


def _robust_pc(P):
    import robust_laplacian

    L, M = robust_laplacian.point_cloud_laplacian(P)
    return L.tocsr(), np.asarray(M.diagonal())


def _principal_cosines(A, B, mass):
    """Cosines of the principal angles between span(A) and span(B) under diag(mass)."""
    w = np.sqrt(mass)[:, None]
    qa = np.linalg.qr(w * A)[0]
    qb = np.linalg.qr(w * B)[0]
    return np.clip(scipy.linalg.svdvals(qa.T @ qb), 0.0, 1.0)


def _span_stats(cos, prefix=""):
    return {f"{prefix}mean_cos2": float(np.mean(cos**2)),
            f"{prefix}min_cos": float(cos.min()),
            f"{prefix}n_cos_above_0.9": int(np.sum(cos > 0.9))}


def _sphere_truth(P):
    """Eigenvalues l(l+1) 4 pi at unit area (l <= 5, 36 of them) and the harmonic span of
    degree <= 4 (25 functions: the monomials of degree <= 4 restricted to the sphere)."""
    lam = np.concatenate([np.full(2 * ell + 1, ell * (ell + 1) * 4 * np.pi) for ell in range(6)])
    Pn = P / np.linalg.norm(P, axis=1, keepdims=True)
    cols = [Pn[:, 0] ** a * Pn[:, 1] ** b * Pn[:, 2] ** c
            for a in range(5) for b in range(5) for c in range(5) if a + b + c <= 4]
    Y = np.stack(cols, axis=1)
    q, r = np.linalg.qr(Y)
    keep = np.abs(np.diag(r)) > 1e-8 * np.abs(r).max()
    return lam, q[:, keep]


def _operator_pair(P, mass_fm, repeats, knn=12):
    """kNN (fmapflow) and robust point-cloud operators on the same unit-area points, each
    through laplacian_eigenpairs; mass_fm None = the kNN default masses."""
    ops = _interleaved({"knn": lambda: knn_graph_laplacian(P, k=knn, mass=mass_fm),
                        "robust": lambda: _robust_pc(P)}, repeats)
    (t_op, _, (W, m)), (r_op, _, (L, M)) = ops["knn"], ops["robust"]
    m = m / m.sum()
    mass_sum = float(M.sum())
    M = M / M.sum()
    eig = _interleaved({"knn": lambda: laplacian_eigenpairs(W, m, K),
                        "robust": lambda: laplacian_eigenpairs(L, M, K)}, repeats)
    (t_eig, _, (ev, vec)), (r_eig, _, (rev, rvec)) = eig["knn"], eig["robust"]
    return {
        "knn": {"operator_s": t_op, "eig_s": t_eig, "total_s": t_op + t_eig,
                "evals": ev, "evecs": vec, "mass": m},
        "robust": {"operator_s": r_op, "eig_s": r_eig, "total_s": r_op + r_eig,
                   "evals": rev, "evecs": rvec, "mass": M, "mass_sum_unit_area": mass_sum},
    }


def _sphere_report(name, P, res):
    lam, Y = _sphere_truth(P)
    out = {"case": name, "n_points": int(len(P)), "methods": {}}
    for meth, r in res.items():
        ev = r["evals"]
        rel = np.abs(ev[1:25] - lam[1:25]) / lam[1:25]
        cos = _principal_cosines(r["evecs"][:, :25], Y, res["knn"]["mass"])
        row = {k: r[k] for k in ("operator_s", "eig_s", "total_s")}
        row.update({"evals_1_24_mean_rel_err": float(rel.mean()),
                    "evals_1_24_max_rel_err": float(rel.max()),
                    "evals_over_truth_1_8": (ev[1:9] / lam[1:9]).round(4).tolist(),
                    "n_zero_evals": int(np.sum(ev < 1e-6 * ev[-1]))})
        row.update(_span_stats(cos, "harmonic_span25_"))
        if "mass_sum_unit_area" in r:
            row["mass_sum_unit_area"] = r["mass_sum_unit_area"]
        out["methods"][meth] = row
    out["ratio_knn_over_robust_total"] = res["knn"]["total_s"] / res["robust"]["total_s"]
    return out


def _basis_points(shape):
    """The distinct unit-area points of the kNN basis and their Monte-Carlo masses."""
    t, _, b = _median_time(lambda: compute_basis(shape, k=K, method="knn"), 1)
    scaled = np.asarray(b.points) * b.scale
    first, group = _merge_duplicates(scaled, 1e-9 * np.linalg.norm(np.ptp(scaled, axis=0)))
    mass = np.bincount(group, weights=b.mass, minlength=len(first))
    return b, scaled[first], mass, t, group[: b.n_vertices]


def _mesh_laplacian_zeros(V, F):
    import robust_laplacian

    L, M = robust_laplacian.mesh_laplacian(np.asarray(V, float), np.asarray(F))
    m = np.asarray(M.diagonal())
    ev, _ = laplacian_eigenpairs(L.tocsr(), m / m.sum(), K)
    return int(np.sum(ev < 1e-6 * max(ev[-1], 1e-12))), ev


def bench_laplacians(repeats, n_chairs):
    out = []
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 3))
    P = X / np.linalg.norm(X, axis=1, keepdims=True) / np.sqrt(4 * np.pi)  # unit area
    out.append(_sphere_report("sphere point cloud, 4000 uniform points (own masses)",
                              P, _operator_pair(P, None, repeats)))
    _print_lap(out[-1])

    ico = trimesh.creation.icosphere(subdivisions=3)
    sph = shape_from_arrays(np.asarray(ico.vertices), np.asarray(ico.faces), shape_id="ico3")
    b, Pu, mu, tb, _ = _basis_points(sph)
    rep = _sphere_report(f"icosphere3 through the kNN basis ({len(Pu)} points)",
                         Pu, _operator_pair(Pu, mu, repeats))
    rep["compute_basis_knn_s"] = tb
    out.append(rep)
    _print_lap(out[-1])

    from fmapflow.synth.chairs import generate_shape

    at_vertices = []  # per chair: generated shape, K-bases at its vertices per operator
    for i in range(n_chairs):
        g = generate_shape("chairs", i, seed=0)
        shape = shape_from_arrays(g.vertices, g.faces, shape_id=g.id)
        b, Pu, mu, tb, vgroup = _basis_points(shape)
        res = _operator_pair(Pu, mu, repeats)
        t16, _, (W16, m16) = _median_time(lambda Pu=Pu, mu=mu: knn_graph_laplacian(
            Pu, k=16, mass=mu), 1)
        ev16, vec16 = laplacian_eigenpairs(W16, m16 / m16.sum(), K)
        kn, rb = res["knn"], res["robust"]
        cos_rk = _principal_cosines(kn["evecs"], rb["evecs"], kn["mass"])
        cos_16 = _principal_cosines(kn["evecs"], vec16, kn["mass"])
        cos_rk10 = _principal_cosines(kn["evecs"][:, :10], rb["evecs"][:, :10], kn["mass"])
        cos_1610 = _principal_cosines(kn["evecs"][:, :10], vec16[:, :10], kn["mass"])
        nz_mesh, _ = _mesh_laplacian_zeros(g.vertices, g.faces)
        row = {
            "case": f"chair {g.id}", "n_points": int(len(Pu)),
            "n_components": int(shape.n_components), "compute_basis_knn_s": tb,
            "methods": {
                m: {"operator_s": r["operator_s"], "eig_s": r["eig_s"],
                    "total_s": r["total_s"], "evals_1_5": r["evals"][1:6].round(3).tolist(),
                    "evals_29": float(r["evals"][-1]),
                    "n_zero_evals": int(np.sum(r["evals"] < 1e-6 * r["evals"][-1]))}
                for m, r in res.items()
            },
            "span30_robust_vs_knn": _span_stats(cos_rk),
            "span30_knn16_vs_knn12": _span_stats(cos_16),
            "span10_robust_vs_knn": _span_stats(cos_rk10),
            "span10_knn16_vs_knn12": _span_stats(cos_1610),
            "robust_mesh_laplacian_on_soup_n_zero_evals": nz_mesh,
            "ratio_knn_over_robust_total": kn["total_s"] / rb["total_s"],
        }
        out.append(row)
        _print_chair(row)
        at_vertices.append((g, {"knn": kn["evecs"][vgroup], "robust": rb["evecs"][vgroup],
                                "knn16": vec16[vgroup]}))
    if len(at_vertices) > 1:
        out.append(_map_fit(at_vertices))
    return out


def _map_fit(at_vertices):
    """How well each operator's bases carry functions between chairs: the relative
    residual of the least-squares functional map ``Phi_j[T] C ~ Phi_i`` under the
    generator's ground-truth vertex correspondence T (vertices of parts present on both)."""
    from fmapflow.synth.chairs import true_correspondence

    res = {}
    for i, (gi, bi) in enumerate(at_vertices):
        for j, (gj, bj) in enumerate(at_vertices):
            if i == j:
                continue
            T = true_correspondence(gi, gj)
            ok = T >= 0
            for m in bi:
                for k in (10, K):
                    A, B = bj[m][T[ok], :k], bi[m][ok, :k]
                    C = np.linalg.lstsq(A, B, rcond=None)[0]
                    r = np.linalg.norm(A @ C - B) / np.linalg.norm(B)
                    res.setdefault(f"{m}_K{k}", []).append(float(r))
    out = {"case": f"functional-map fit between {len(at_vertices)} chairs (ordered pairs)",
           "median_rel_residual": {m: float(np.median(v)) for m, v in res.items()},
           "rel_residuals": res}
    print(f"\n[laplacian] {out['case']}: median relative residual of Phi_j[T] C ~ Phi_i")
    for m, v in out["median_rel_residual"].items():
        print(f"  {m:12s} {v:.4f}")
    return out


def _print_lap(c):
    print(f"\n[laplacian] {c['case']}")
    for m, r in c["methods"].items():
        print(f"  {m:7s} operator {r['operator_s']:.3f} s  eig {r['eig_s']:.3f} s  "
              f"evals 1-24 mean rel err {r['evals_1_24_mean_rel_err']:.4f} "
              f"(max {r['evals_1_24_max_rel_err']:.4f})  harmonic span25 mean cos^2 "
              f"{r['harmonic_span25_mean_cos2']:.4f} (min cos {r['harmonic_span25_min_cos']:.3f})"
              f"  zeros {r['n_zero_evals']}")
        print(f"          evals/truth 1-8: {r['evals_over_truth_1_8']}")
    print(f"  knn / robust total time: {c['ratio_knn_over_robust_total']:.2f}x")


def _print_chair(r):
    print(f"\n[laplacian] {r['case']}: {r['n_points']} points, {r['n_components']} components, "
          f"compute_basis knn {r['compute_basis_knn_s']:.2f} s")
    for m, x in r["methods"].items():
        print(f"  {m:7s} operator {x['operator_s']:.3f} s  eig {x['eig_s']:.3f} s  "
              f"evals 1-5 {x['evals_1_5']}  eval 29 {x['evals_29']:.1f}  zeros "
              f"{x['n_zero_evals']}")
    for k in ("span30_robust_vs_knn", "span30_knn16_vs_knn12", "span10_robust_vs_knn",
              "span10_knn16_vs_knn12"):
        s = r[k]
        print(f"  {k:22s} mean cos^2 {s['mean_cos2']:.3f}  min cos {s['min_cos']:.3f}  "
              f"cos>0.9: {s['n_cos_above_0.9']}")
    print(f"  robust mesh_laplacian on the soup: {r['robust_mesh_laplacian_on_soup_n_zero_evals']}"
          f" zero eigenvalues of {K};  knn / robust time {r['ratio_knn_over_robust_total']:.2f}x")


# ---------------------------------------------------------------------------------------------
# (c) graph cuts
# ---------------------------------------------------------------------------------------------


def coseg_mrfs(n_chairs=6):
    """The (unary, edges, weights) that cosegment's MRF solves on generated chairs."""
    import fmapflow.apps.coseg as cs
    from fmapflow.geometry import sample_vertices
    from fmapflow.geometry.basis import face_integrals
    from fmapflow.maps.functional import point_correspondences
    from fmapflow.network import PairCorrespondences, solve_network
    from fmapflow.synth.chairs import generate_shape, true_correspondence

    gens = [generate_shape("chairs", i, seed=0) for i in range(n_chairs)]
    shapes = [shape_from_arrays(g.vertices, g.faces, shape_id=g.id) for g in gens]
    bases = [compute_basis(s, k=K) for s in shapes]
    samples = [sample_vertices(s, 100) for s in shapes]
    pairs = np.array([(i, j) for i in range(n_chairs) for j in range(n_chairs) if i != j])
    C, D = [], []
    for i, j in pairs:
        c, d = point_correspondences(bases[i], bases[j], samples[i], true_correspondence(
            gens[i], gens[j], vertices=samples[i]))
        C.append(c)
        D.append(d)
    net, _ = solve_network(PairCorrespondences.from_arrays(
        pairs, C, D, basis_sizes=[b.K for b in bases]))
    adj = [cs.face_adjacency(g.vertices, g.faces, return_lengths=True) for g in gens]
    captured = []
    orig = cs.alpha_expansion

    def record(U, e, w, **kw):
        captured.append((np.array(U), np.array(e), np.array(w)))
        return orig(U, e, w, **kw)

    cs.alpha_expansion = record
    try:
        cs.cosegment(net, [face_integrals(b) for b in bases], [a[0] for a in adj],
                     [a[1] for a in adj], evals=[b.evals for b in bases],
                     face_areas=[s.face_areas for s in shapes],
                     edge_lengths=[a[2] for a in adj])
    finally:
        cs.alpha_expansion = orig
    return [g.id for g in gens], captured


def bench_maxflow(repeats):
    from fmapflow.apps.mrf import alpha_expansion, potts_energy

    t0 = time.perf_counter()
    ids, mrfs = coseg_mrfs()
    setup = time.perf_counter() - t0
    rows = []
    print(f"\n[graph cuts] {len(mrfs)} MRFs of cosegment on generated chairs "
          f"(set-up {setup:.1f} s)")
    for sid, (U, e, w) in zip(ids, mrfs, strict=True):
        row = {"shape": sid, "n_faces": int(U.shape[0]), "n_labels": int(U.shape[1]),
               "n_edges": int(len(e))}
        timed = _interleaved({b: (lambda b=b, U=U, e=e, w=w: alpha_expansion(
            U, e, w, backend=b)) for b in ("scipy", "pymaxflow")}, repeats)
        z = {}
        for b, (t, ts, z[b]) in timed.items():
            row[b] = {"s": t, "times_s": ts, "energy": potts_energy(U, e, w, z[b])}
        row["same_labels"] = bool(np.array_equal(z["scipy"], z["pymaxflow"]))
        row["energy_rel_diff"] = abs(row["scipy"]["energy"] - row["pymaxflow"]["energy"]) / abs(
            row["pymaxflow"]["energy"])
        row["ratio_scipy_over_pymaxflow"] = row["scipy"]["s"] / row["pymaxflow"]["s"]
        rows.append(row)
        print(f"  {sid}: {row['n_faces']} faces x {row['n_labels']} labels, {row['n_edges']} "
              f"edges: scipy {row['scipy']['s']:.3f} s, PyMaxflow {row['pymaxflow']['s']:.3f} s"
              f" ({row['ratio_scipy_over_pymaxflow']:.1f}x), "
              f"energy {row['pymaxflow']['energy']:.4f}"
              f" (rel diff {row['energy_rel_diff']:.1e}), same labels {row['same_labels']}")
    tot = {b: sum(r[b]["s"] for r in rows) for b in ("scipy", "pymaxflow")}
    print(f"  all shapes: scipy {tot['scipy']:.3f} s, PyMaxflow {tot['pymaxflow']:.3f} s "
          f"({tot['scipy'] / tot['pymaxflow']:.1f}x)")
    return {"setup_s": setup, "shapes": rows, "total_s": tot,
            "ratio_scipy_over_pymaxflow_total": tot["scipy"] / tot["pymaxflow"]}


# ---------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip", nargs="*", default=[], choices=["geodesic", "laplacian",
                                                               "maxflow"])
    ap.add_argument("--shrec-classes", nargs="*",
                    default=["airplane", "armadillo", "fourleg", "human"])
    ap.add_argument("--chairs", type=int, default=6, help="generated chairs in (b)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/libraries.json")
    a = ap.parse_args(argv)
    res = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "date": time.strftime("%Y-%m-%d"),
        "platform": platform.platform(), "python": platform.python_version(),
        "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")},
        "versions": {p: _pkg(p) for p in ("numpy", "scipy", "potpourri3d", "robust-laplacian",
                                          "PyMaxflow", "pygeodesic")},
        "repeats": a.repeats,
    }
    if "geodesic" not in a.skip:
        res["geodesics"] = bench_geodesics(a.repeats, a.shrec_classes)
    if "laplacian" not in a.skip:
        res["laplacians"] = bench_laplacians(a.repeats, a.chairs)
    if "maxflow" not in a.skip:
        res["graph_cuts"] = bench_maxflow(max(a.repeats, 5))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1, default=float) + "\n")
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
