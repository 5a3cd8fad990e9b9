"""Benchmark: the functional map network on SHREC'07 and camel-gallop, against pyFM.

SHREC'07 (``../shared/data/shrec07``, Kim et al. 2011 protocol): for every class and every
ordered pair of its 20 shapes, the ground-truth feature points of the source are mapped to
the target and the geodesic error / sqrt(target area) is measured (a left/right flip
counts as an error).  The pairwise matcher of a class is the one ``fmapflow run`` would
use (``--matcher auto``, the default: the probe on the 10 shapes a run probes; rigid for
fourleg and airplane, spectral for human and armadillo); ``--matcher spectral`` gives
the earlier benchmarks.  Methods, all measured in one run on the same initial maps:

(a) ``initial``: the matcher's initial maps (:mod:`fmapflow.maps.initial`), dense look-up
    of the feature points through the matcher's own map;
    ``initial_k30`` is the same maps as the network sees them: the least-squares K = 30
    functional map of the pair's sample correspondences, converted to a point map;
(b) ``lowrank``: the recovered maps of (7) alone (block X_ij of the solution);
(c) ``network``: (7) followed by the latent bases (8)-(9), ``X_ij = Y_j^+ Y_i``;
    ``network_zoomout``: (c) refined pair by pair with ZoomOut (K 30 -> 60, on the
    matcher's refinement points): not part of the paper, an upper bound of what a final
    point-map refinement adds;
    ``refined``: (c) followed by fmapflow's consistent refinement
    (:func:`fmapflow.network.refine.consistent_zoomout`, K 30 -> ``Config.refine_size``
    in steps of ``refine_step`` on ``refine_points`` farthest vertices per shape, the D2
    kNN pair graph of ``refine_knn`` neighbours, as a run does), point maps by latent
    embeddings (:func:`~fmapflow.network.refine.latent_pointmap`), with the run's rule
    for the refinement's last step (orthogonal latent bases,
    :func:`fmapflow.config.refined_orthogonal`: spectral only); ``refined_orth`` /
    ``refined_raw``: with / without that step, for comparison.  The refinement runs for
    every matcher (K 30 -> 60); ``default`` is what a single-level run with the matcher's
    defaults gives (:func:`fmapflow.config.refinement_defaults`: refined or ``network``);
(d) ``pyfm``: pyFM's functional map network (``pyFM.FMN``: consistent latent basis and
    consistent ZoomOut, Huang et al. 2020), fed the initial functional maps of the same
    matcher (``X_ij`` = the pull-back fmap of the reverse match, in pyFM's convention
    ``maps[(i, j)] : F_i -> F_j``, ``(K_j, K_i)``), from ``M_init`` = 20 to 60 in steps of
    5 with ICSM weights; point maps from its final complete vertex maps.

Function transfer (``*_fn``): a Gaussian bump of geodesic width 0.05 sqrt(area) at every
ground-truth point of the source, carried by the functional map (``network``: X_ij of (c)
at K = 30; ``refined*``: ``Y_j^+ Y_i`` at K = 60; ``refined_raw_coarse``: the coarse
latent functions of ``refined_raw`` at K = 30, :meth:`fmapflow.network.MapNetwork.coarse`),
located on the target by its maximum and scored like a point.  A stored run carries
functions (:meth:`fmapflow.workflow.stored.StoredNetwork.functional_map`) by ``refined``
when its bases are orthogonal, else, single-level, by the solution before the refinement
(``network``), deeper, by ``refined_raw_coarse``.

Functional maps are converted to point maps by spectral nearest neighbours in the K = 30
basis (``X_ij`` is ``(K_j, K_i)``: ``evecs_i[v] @ X_ij^T`` is looked up among the rows of
``evecs_j``).

camel-gallop (``../shared/data/camel_gallop``): the network and pyFM are fed the 30 noisy
point maps of pyFM's own example (the network: at 60 farthest-point samples per shape;
pyFM: as functional maps).  No exact ground truth exists: the target vertex nearest in 3D
(the frames share a world frame) serves as an approximate one, on 100 farthest-point
vertices per source, geodesic error / sqrt(area) on the 30 mapped pairs.

pyFM is a benchmark-only dependency: ``.venv/bin/pip install pyfmaps``.  Without it (d) is
skipped with a message.

Run pinned to one core (a quick subset first)::

    taskset -c 1 .venv/bin/python benchmarks/bench_shrec07_network.py --quick
    taskset -c 1 .venv/bin/python benchmarks/bench_shrec07_network.py

Writes ``benchmarks/results/shrec07_network.json`` and PNG curves
``benchmarks/results/shrec07_network_<class>.png`` (gitignored).  The data are read in
place, never copied; ``--cache-dir`` may store the computed bases (outside the repo).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from fmapflow.config import (  # noqa: E402
    Config,
    refined_orthogonal,
    refinement_defaults,
    refines_matcher,
)
from fmapflow.evaluation.datasets import camel_gallop, data_root, shrec07_class  # noqa: E402
from fmapflow.evaluation.geodesic import geodesic_distances  # noqa: E402
from fmapflow.evaluation.metrics import (  # noqa: E402
    KIM_THRESHOLDS,
    correspondence_errors,
    kim_curve,
)
from fmapflow.geometry import Basis, compute_basis, load_shape, sample_vertices  # noqa: E402
from fmapflow.geometry.descriptors import d2_descriptor  # noqa: E402
from fmapflow.geometry.sampling import farthest_point_sample  # noqa: E402
from fmapflow.maps import spectral_match as sm  # noqa: E402
from fmapflow.maps.correspondence import least_squares_map  # noqa: E402
from fmapflow.maps.initial import (  # noqa: E402
    dense_maps,
    functional_pair_correspondences,
    match_samples,
    prepare_matching,
)
from fmapflow.maps.probe import AUTO, spread_indices  # noqa: E402
from fmapflow.maps.registry import matcher_names, shape_facts  # noqa: E402
from fmapflow.maps.zoomout import zoomout  # noqa: E402
from fmapflow.network import (  # noqa: E402
    MapNetwork,
    PairCorrespondences,
    extract_latent,
    recover_maps,
)
from fmapflow.network.grouping import latent_graph  # noqa: E402
from fmapflow.network.refine import consistent_zoomout, latent_pointmap  # noqa: E402

CLASSES = ("human", "fourleg", "armadillo", "airplane")
K_MATCH = 100  # eigenpairs of the matcher (descriptors)
K_NET = 30  # the network's functional space (paper)
METHODS = ("initial", "initial_k30", "lowrank", "network", "network_zoomout", "refined",
           "refined_orth", "refined_raw", "default", "pyfm", "network_fn", "refined_fn",
           "refined_orth_fn", "refined_raw_fn", "refined_raw_coarse_fn")
BUMP = 0.05  # width of the transferred bumps, in units of sqrt(source area)
# symmetry / reliability experiments: options of match_samples
VARIANTS = {
    "orient": {"n_candidates": 1, "round_trip": None},
    "orient_rt05": {"n_candidates": 1, "round_trip": 0.05},
    "orient_rt10": {"n_candidates": 1, "round_trip": 0.10},
    "cand2": {"n_candidates": 2, "round_trip": None},
    "cand2_rt05": {"n_candidates": 2, "round_trip": 0.05},
}
# the full run of benchmarks/results/shrec07_network.json used "orient" for its main table;
# its variant table then showed the round-trip filter better on every class measured
DEFAULT_VARIANT = "orient_rt05"
# relative singular-value cut of (9): the library default 0.1 gives L = 71-72 > K = 30 on
# 8 SHREC'07 humans and a network worse than (7) alone (0.50 vs 0.56-0.58 within 0.10);
# 0.3 gives L = 37-39 and 0.61-0.63 (same measurement).  Used for (c).
SIGMA_CUT = 0.3
# how (9) chooses L (--latent-rank): a run's default on these manifold meshes is "gap"
LATENT_RANK = ["gap"]
PYFM_OPTIONS = {"M_init": 20, "nit": 8, "step": 5, "subsample": 1000, "weight_type": "icsm",
                "isometric": True}


def have_pyfm() -> bool:
    try:
        import pyFM.FMN  # noqa: F401
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------


def _basis(mesh, key: str, cache_dir: Path | None) -> tuple[Basis, float]:
    cached = cache_dir / f"{key}_k{K_MATCH}.npz" if cache_dir else None
    if cached is not None and cached.is_file():
        with np.load(cached) as z:
            return Basis.from_arrays(dict(z)), float("nan")
    t0 = time.perf_counter()
    basis = compute_basis(mesh, k=K_MATCH, method="cotan")
    dt = time.perf_counter() - t0
    if cached is not None:
        np.savez(cached, **basis.to_arrays())
    return basis, dt


def truncate(basis: Basis, k: int) -> Basis:
    """The first k eigenpairs of a basis (the same eigenfunctions, same signs)."""
    return replace(basis, evecs=np.asarray(basis.evecs[:, :k]), evals=np.asarray(basis.evals[:k]))


def prepare(meshes, keys, cache_dir, n_samples, *, matcher: str | None = "spectral"):
    out = []
    for mesh, key in zip(meshes, keys, strict=True):
        basis, basis_s = _basis(mesh, key, cache_dir)
        samples = sample_vertices(mesh, n_samples)
        t0 = time.perf_counter()
        md = None if matcher is None else prepare_matching(
            mesh, samples, matcher=matcher, basis=basis if matcher == "spectral" else None)
        spec_s = time.perf_counter() - t0
        out.append({"mesh": mesh, "basis": basis, "net_basis": truncate(basis, K_NET),
                    "samples": samples, "md": md, "basis_s": basis_s, "spectral_s": spec_s})
    return out


# --------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------


def run_network(shapes, pairs, matches):
    bases = [s["net_basis"] for s in shapes]
    data = [s["md"] for s in shapes]
    C, D = functional_pair_correspondences(bases, data, pairs, matches)
    corr = PairCorrespondences.from_arrays(pairs, C, D,
                                           basis_sizes=np.array([b.K for b in bases]))
    t0 = time.perf_counter()
    rec = recover_maps(corr)
    t1 = time.perf_counter()
    lat = extract_latent(rec.X, corr.basis_sizes, sigma_cut=globals()["SIGMA_CUT"],
                         rank=LATENT_RANK[0])
    t2 = time.perf_counter()
    net = MapNetwork(Y=lat.Y, Y_pinv=lat.Y_pinv, basis_sizes=corr.basis_sizes)
    return {"corr": corr, "rec": rec, "net": net, "latent_dim": int(lat.latent_dim),
            "recovery_s": t1 - t0, "extraction_s": t2 - t1,
            "recovery_iterations": int(rec.iterations)}


def fmap_points(X, shapes, trees, i, j, verts):
    """Point map of source vertices through X_ij (K_j, K_i) by spectral nearest neighbour."""
    ev_i = shapes[i]["net_basis"].evecs
    q = np.asarray(ev_i[verts, : X.shape[1]]) @ X.T
    return trees[j].query(q)[1].astype(np.int64)


def zoomout_points(X, shapes, i, j, verts, k_end=60):
    """ZoomOut (K 30 -> k_end) of X_ij on the matcher's refinement points, then look-up."""
    src, dst = shapes[i]["md"].payload, shapes[j]["md"].payload
    P0 = np.asarray(X).T  # pull-back (K_i, K_j) of the push-forward X_ij
    P, sub_map = zoomout(P0, dst.sub_evecs, src.sub_evecs, k_end=k_end, step=10,
                         weights_tgt=src.sub_weights)
    match = sm.PairMatch(src.shape_id, dst.shape_id, P, sub_map, float("nan"))
    return sm.map_vertices(match, src, dst, verts, feature_weight=0.0)


def refine_config(matcher: str) -> Config:
    """The refinement a run of ``matcher`` does on these meshes, switched on where the
    matcher leaves it off (``--refine-size`` of the spectral default, 60)."""
    size, _ = refinement_defaults(Config(matcher=matcher), [True])
    if size <= K_NET:
        size, _ = refinement_defaults(Config(matcher="spectral"), [True])
    return Config(matcher=matcher, refine_size=size)


def run_refined(shapes, res, d2, matcher, *, orthogonal=None):
    """The run's consistent refinement of the network of ``res`` (:func:`refine_config`);
    ``orthogonal``: the run's rule (:func:`fmapflow.config.refined_orthogonal`) when None,
    ``False`` without the final step, for comparison."""
    cfg = refine_config(matcher)
    if orthogonal is None:
        orthogonal = refined_orthogonal(cfg)
    ev = [np.asarray(s["basis"].evecs[: s["mesh"].n_vertices])[
        farthest_point_sample(s["mesh"].vertices, cfg.refine_points, seed=cfg.seed)]
        for s in shapes]
    pairs = latent_graph(d2, graph="knn", k=cfg.refine_knn)
    t0 = time.perf_counter()
    ref = consistent_zoomout(ev, res["net"].Y, res["net"].Y_pinv, pairs,
                             k_end=cfg.refine_size, step=cfg.refine_step,
                             orthogonal=orthogonal)
    return ref, time.perf_counter() - t0


def choose_class_matcher(meshes, d2, requested: str) -> tuple[str, dict | None]:
    """The matcher of a run on the class: ``requested``, or for ``"auto"`` the probe on
    the shapes a run would probe (spread over the collection by D2, as
    :func:`fmapflow.workflow.run` picks them)."""
    if requested != "auto":
        return requested, None
    pick = spread_indices(d2, AUTO.n_shapes, seed=Config().seed)
    facts = [shape_facts(m) for m in meshes]
    manifold = [f.manifold for f in facts]
    single = Config(levels=1)  # as a single-level run weighs it (workflow probe_task)
    name = AUTO.choose(facts, [meshes[k] for k in pick],
                       refined=lambda matcher: refines_matcher(single, manifold, matcher))
    return name, getattr(AUTO, "last", None)


def dense_fmaps(data, shapes, pairs, k):
    """Per ordered pair (i, j), the pull-back ``F_i -> F_j`` ``(k, k)`` of the matcher's
    dense map ``j -> i`` (all vertices of j; unmapped vertices left out of the projection),
    pyFM's input convention."""
    rev = np.ascontiguousarray(pairs[:, ::-1])
    out = {}
    for (j, i), T in zip(rev, dense_maps(data, rev), strict=True):
        bi, bj = shapes[i]["basis"], shapes[j]["basis"]
        ok = T >= 0
        Ej = np.asarray(bj.evecs[: bj.n_vertices, :k])[ok]
        w = np.asarray(bj.mass[: bj.n_vertices])[ok]
        Ei = np.asarray(bi.evecs[: bi.n_vertices, :k])[T[ok]]
        out[(int(i), int(j))] = Ej.T @ (w[:, None] * Ei)
    return out


def bump_points(X, shapes, i, j, rows_i):
    """Function transfer: a Gaussian bump (geodesic width ``BUMP`` sqrt(area)) at every
    ground-truth point of shape i, carried to j by the functional map X (K_j, K_i) in
    the bases' first K_i / K_j eigenfunctions, located by its maximum on j."""
    bi, bj = shapes[i]["basis"], shapes[j]["basis"]
    ki, kj = X.shape[1], X.shape[0]
    Ei = np.asarray(bi.evecs)[: rows_i.shape[1], :ki]
    Ej = np.asarray(bj.evecs)[: bj.n_vertices, :kj]
    sigma = BUMP * np.sqrt(shapes[i]["mesh"].area)
    f = np.exp(-0.5 * (rows_i.T / sigma) ** 2)  # (n_i, points)
    coef = Ei.T @ (np.asarray(bi.mass)[: len(Ei), None] * f)
    return np.argmax(Ej @ (X @ coef), axis=0)


def refined_points(ref, shapes, i, j, verts):
    bi, bj = shapes[i]["basis"], shapes[j]["basis"]
    return latent_pointmap(np.asarray(bi.evecs)[verts], ref.Y_pinv[i],
                           np.asarray(bj.evecs[: bj.n_vertices]), ref.Y_pinv[j])


def network_maps(res, i, j):
    K = res["corr"].K
    return {"lowrank": res["rec"].X[j * K:(j + 1) * K, i * K:(i + 1) * K],
            "network": res["net"].map(i, j)}


# --------------------------------------------------------------------------------------
# pyFM
# --------------------------------------------------------------------------------------


def run_pyfm(shapes, fmaps: dict, options: dict):
    """pyFM's FMN + consistent ZoomOut; returns (p2p dict (i, j) -> (n_i,) i->j, seconds)."""
    import scipy.sparse as sparse
    from pyFM.FMN import FMN
    from pyFM.mesh import TriMesh

    meshes = []
    for s in shapes:
        b = s["basis"]
        tm = TriMesh(np.asarray(s["mesh"].vertices), np.asarray(s["mesh"].faces))
        # our unit-area cotan basis: mass-orthonormal evecs, masses summing to 1
        tm.mass = sparse.diags(np.asarray(b.mass[: b.n_vertices]))
        tm.eigenvalues = np.asarray(b.evals)
        tm.eigenvectors = np.asarray(b.evecs[: b.n_vertices])
        meshes.append(tm)
    opts = dict(options)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fmn = FMN(meshes, maps_dict={k: v[: opts["M_init"], : opts["M_init"]]
                                     for k, v in fmaps.items()})
        fmn.zoomout_refine(nit=opts["nit"], step=opts["step"], subsample=opts["subsample"],
                           isometric=opts["isometric"], weight_type=opts["weight_type"],
                           M_init=opts["M_init"], n_jobs=1, verbose=False)
    dt = time.perf_counter() - t0
    # zoomout_refine leaves the final maps fmn.maps[(i, j)] : F_i -> F_j, (M, M), computed
    # from the last iteration's complete consistent point maps (its point maps are reset).
    return {k: np.asarray(v) for k, v in fmn.maps.items()}, dt


def pyfm_points(maps, shapes, i, j, verts):
    """Point map i -> j of source vertices from pyFM's final fmaps.

    ``maps[(i, j)] : F_i -> F_j`` (M_j, M_i) pushes ``evecs_i[v]`` forward; without that
    edge, ``maps[(j, i)]`` (M_i, M_j) is the pull-back of the map i -> j:
    ``evecs_j[T(v)] ~ evecs_i[v] @ maps[(j, i)]``.
    """
    i, j = int(i), int(j)
    FM = maps[(i, j)].T if (i, j) in maps else maps[(j, i)]
    k = FM.shape[0]
    bi, bj = shapes[i]["basis"], shapes[j]["basis"]
    q = np.asarray(bi.evecs[verts, :k]) @ FM
    return cKDTree(np.asarray(bj.evecs[: bj.n_vertices, :k])).query(q)[1].astype(np.int64)


# --------------------------------------------------------------------------------------
# Scores
# --------------------------------------------------------------------------------------


def summarize(errs: dict[str, list], times: dict) -> dict:
    out = {}
    for name, es in errs.items():
        if not es:
            continue
        E = np.concatenate(es)
        out[name] = {
            "within_0.05": float(np.mean(E <= 0.05)),
            "within_0.10": float(np.mean(E <= 0.10)),
            "within_0.25": float(np.mean(E <= 0.25)),
            "curve": kim_curve(E).tolist(),
        }
    out["_times"] = times
    return out


def plot(curves: dict, path: Path, title: str) -> None:
    from fmapflow.evaluation.plots import plot_kim_curves

    plot_kim_curves({k: (KIM_THRESHOLDS, np.array(v["curve"])) for k, v in curves.items()
                     if not k.startswith("_")}, path, title=title)


# --------------------------------------------------------------------------------------
# SHREC'07
# --------------------------------------------------------------------------------------


def shrec_class(name, root, cache, args, pyfm_ok):
    cls = shrec07_class(name, root)
    meshes, points, rows = [], [], []
    for s in cls.shapes[: args.shapes]:
        mesh = load_shape(s.mesh_path, shape_id=s.id)
        pts = mesh.map_vertex_ids(s.points) if mesh.source_vertex_ids is not None else s.points
        meshes.append(mesh)
        points.append(pts)
        rows.append(geodesic_distances(mesh.vertices, mesh.faces, pts))
    cfg0 = Config()
    d2 = np.stack([d2_descriptor(m, n_pairs=cfg0.d2_pairs, seed=cfg0.seed) for m in meshes])
    matcher, probe = choose_class_matcher(meshes, d2, args.matcher)
    print(f"  matcher: {matcher}" + (" (the probe's choice)" if probe else ""), flush=True)
    shapes = prepare(meshes, [f"{name}_{m.id}" for m in meshes], cache, args.samples,
                     matcher=matcher)
    spectral = matcher == "spectral"
    N = len(shapes)
    pairs = np.array([(i, j) for i in range(N) for j in range(N) if i != j], dtype=np.int64)
    trees = [cKDTree(np.asarray(s["net_basis"].evecs[: s["mesh"].n_vertices])) for s in shapes]
    data = [s["md"] for s in shapes]

    def err(j, pred, i):
        return correspondence_errors(pred, points[j], rows[j], meshes[j].area)

    # (a) the matcher's own dense maps, and its pull-back fmaps for pyFM
    errs: dict[str, list] = {m: [] for m in METHODS}
    t0 = time.perf_counter()
    primary = {}
    if spectral:
        for i, j in pairs:
            primary[(i, j)] = sm.match_pair(data[i].payload, data[j].payload)[0]
        for i, j in pairs:
            pred = sm.map_vertices(primary[(i, j)], data[i].payload, data[j].payload,
                                   points[i])
            errs["initial"].append(err(j, pred, i))
    else:
        dense = dense_maps(data, pairs, vertices=[points[i] for i, _ in pairs])
        for (i, j), pred in zip(pairs, dense, strict=True):
            errs["initial"].append(err(j, pred, i))
    t_match = time.perf_counter() - t0

    entry = {"matcher": matcher, "probe": probe,
             "n_shapes": N, "n_pairs": len(pairs), "n_points": int(cls.n_points),
             "n_vertices": [m.n_vertices for m in meshes], "variants": {}}
    times = {
        "basis_s_per_shape": float(np.nanmean([s["basis_s"] for s in shapes]))
        if np.isfinite([s["basis_s"] for s in shapes]).any() else None,
        "spectral_precompute_s_per_shape": float(np.mean([s["spectral_s"] for s in shapes])),
        "match_pair_ms_per_pair": 1e3 * t_match / len(pairs),
    }
    # symmetry / reliability variants: (b) and (c) for each
    default = None
    # the variants are options of the spectral matcher; others run with their defaults
    variants = args.variants if spectral else ["matcher"]
    default_variant = args.default_variant if spectral else "matcher"
    for v in variants:
        t0 = time.perf_counter()
        M = match_samples(data, pairs, **VARIANTS.get(v, {}))
        t_ms = time.perf_counter() - t0
        res = run_network(shapes, pairs, M)
        ve = {"lowrank": [], "network": []}
        for i, j in pairs:
            for meth, X in network_maps(res, i, j).items():
                ve[meth].append(err(j, fmap_points(X, shapes, trees, i, j, points[i]), i))
        kept = float(np.mean(M[:, : args.samples] >= 0))
        r = summarize(ve, {"match_samples_ms_per_pair": 1e3 * t_ms / len(pairs),
                           "recovery_s": res["recovery_s"], "extraction_s": res["extraction_s"],
                           "recovery_iterations": res["recovery_iterations"],
                           "latent_dim": res["latent_dim"], "primary_kept": kept})
        entry["variants"][v] = r
        print(f"  [{v:12s}] lowrank <=0.10 {r['lowrank']['within_0.10']:.3f}  network <=0.05 "
              f"{r['network']['within_0.05']:.3f} <=0.10 {r['network']['within_0.10']:.3f}  "
              f"kept {kept:.2f}  match {1e3 * t_ms / len(pairs):.1f} ms/pair, rec "
              f"{res['recovery_s']:.1f}s ext {res['extraction_s']:.1f}s", flush=True)
        if v == default_variant:
            default = (M, res)
    if default is None:
        M = match_samples(data, pairs, **VARIANTS[default_variant])
        default = (M, run_network(shapes, pairs, M))
    M, res = default
    times.update({"match_samples_ms_per_pair": entry["variants"].get(
        default_variant, {}).get("_times", {}).get("match_samples_ms_per_pair"),
        "recovery_s": res["recovery_s"], "extraction_s": res["extraction_s"],
        "latent_dim": res["latent_dim"]})
    t0 = time.perf_counter()
    for p, (i, j) in enumerate(pairs):
        X0 = least_squares_map(res["corr"].C[p], res["corr"].D[p])
        errs["initial_k30"].append(err(j, fmap_points(X0, shapes, trees, i, j, points[i]), i))
        for meth, X in network_maps(res, i, j).items():
            errs[meth].append(err(j, fmap_points(X, shapes, trees, i, j, points[i]), i))
            if meth == "network" and spectral:  # on the spectral matcher's points
                errs["network_zoomout"].append(err(j, zoomout_points(X, shapes, i, j,
                                                                     points[i]), i))
    times["network_zoomout_ms_per_pair"] = 1e3 * (time.perf_counter() - t0) / len(pairs)
    rcfg = refine_config(matcher)
    orth, times["refine_s"] = run_refined(shapes, res, d2, matcher, orthogonal=True)
    raw = run_refined(shapes, res, d2, matcher, orthogonal=False)[0]
    entry["refined_orthogonal"] = refined_orthogonal(rcfg)
    variants = {"refined": orth if entry["refined_orthogonal"] else raw,
                "refined_orth": orth, "refined_raw": raw}
    coarse_raw = MapNetwork(Y=raw.Y, Y_pinv=raw.Y_pinv,
                            basis_sizes=np.full(N, raw.Y.shape[2])).coarse(K_NET)
    # what a single-level run with the matcher's defaults gives: refined or not
    entry["default_refined"] = refinement_defaults(
        Config(matcher=matcher, levels=1), [shape_facts(m).manifold for m in meshes])[0] > K_NET
    for i, j in pairs:
        for key, r in variants.items():
            errs[key].append(err(j, refined_points(r, shapes, i, j, points[i]), i))
            X = r.Y_pinv[j] @ r.Y[i]
            errs[key + "_fn"].append(err(j, bump_points(X, shapes, i, j, rows[i]), i))
        X = network_maps(res, i, j)["network"]
        errs["default"].append(errs["refined"][-1] if entry["default_refined"] else
                               err(j, fmap_points(X, shapes, trees, i, j, points[i]), i))
        errs["network_fn"].append(err(j, bump_points(X, shapes, i, j, rows[i]), i))
        # the coarse latent functions, which carry functions in a refined run of several
        # levels without orthogonal bases (a single-level one carries them by "network")
        errs["refined_raw_coarse_fn"].append(err(j, bump_points(
            coarse_raw.map(i, j), shapes, i, j, rows[i]), i))
    # (d) pyFM, fed the matcher's fmaps: maps[(i, j)] = F_i -> F_j = pull-back of j -> i
    if pyfm_ok:
        fm = {(int(i), int(j)): primary[(j, i)].fmap for i, j in pairs} if spectral else \
            dense_fmaps(data, shapes, pairs, K_NET)
        p2p, t_pyfm = run_pyfm(shapes, fm, PYFM_OPTIONS)
        times["pyfm_s"] = t_pyfm
        for i, j in pairs:
            pred = pyfm_points(p2p, shapes, i, j, points[i])
            errs["pyfm"].append(err(j, pred, i))
    entry["methods"] = summarize(errs, times)
    entry["default_variant"] = default_variant
    return entry


# --------------------------------------------------------------------------------------
# camel-gallop
# --------------------------------------------------------------------------------------


def camel(root, cache, args, pyfm_ok):
    cg = camel_gallop(root)
    meshes = [load_shape(p, shape_id=sid) for sid, p in zip(cg.ids, cg.mesh_paths, strict=True)]
    for m in meshes:
        if m.source_vertex_ids is not None:
            raise RuntimeError(f"{m.id}: cleaning changed the vertices; maps would not apply")
    shapes = prepare(meshes, list(cg.ids), cache, args.samples)
    pairs = cg.pairs()
    trees = [cKDTree(np.asarray(s["net_basis"].evecs[: s["mesh"].n_vertices])) for s in shapes]
    given = {(int(i), int(j)): cg.maps[(cg.ids[i], cg.ids[j])] for i, j in pairs}
    # approximate ground truth: 3D nearest neighbour (shared world frame)
    evalv = [farthest_point_sample(m.vertices, 100, seed=0) for m in meshes]
    vtrees = [cKDTree(m.vertices) for m in meshes]
    truth, rows = {}, {}
    for i, j in pairs:
        t = vtrees[j].query(meshes[i].vertices[evalv[i]])[1].astype(np.int64)
        truth[(i, j)] = t
        rows[(i, j)] = geodesic_distances(meshes[j].vertices, meshes[j].faces, t)

    def err(i, j, pred):
        return correspondence_errors(pred, truth[(i, j)], rows[(i, j)], meshes[j].area)

    errs: dict[str, list] = {m: [] for m in METHODS}
    M = np.stack([given[(int(i), int(j))][shapes[i]["samples"]] for i, j in pairs])
    res = run_network(shapes, pairs, M)
    for p, (i, j) in enumerate(pairs):
        v = evalv[i]
        errs["initial"].append(err(i, j, given[(int(i), int(j))][v]))
        X0 = least_squares_map(res["corr"].C[p], res["corr"].D[p])
        errs["initial_k30"].append(err(i, j, fmap_points(X0, shapes, trees, i, j, v)))
        for meth, X in network_maps(res, i, j).items():
            errs[meth].append(err(i, j, fmap_points(X, shapes, trees, i, j, v)))
            if meth == "network":
                errs["network_zoomout"].append(err(i, j, zoomout_points(X, shapes, i, j, v)))
    cfg0 = Config()
    d2 = np.stack([d2_descriptor(m, n_pairs=cfg0.d2_pairs, seed=cfg0.seed) for m in meshes])
    ref, t_ref = run_refined(shapes, res, d2, "spectral")
    for i, j in pairs:
        errs["refined"].append(err(i, j, refined_points(ref, shapes, i, j, evalv[i])))
    times = {"basis_s_per_shape": float(np.nanmean([s["basis_s"] for s in shapes]))
             if np.isfinite([s["basis_s"] for s in shapes]).any() else None,
             "recovery_s": res["recovery_s"], "extraction_s": res["extraction_s"],
             "latent_dim": res["latent_dim"]}
    if pyfm_ok:
        fm = {}
        for (i, j), T in given.items():
            # T: i -> j (n_i,) pulls back functions on j to i: the fmap F_j -> F_i, pyFM's
            # edge (j, i), (K_i, K_j) = evecs_i^T M_i evecs_j[T]
            b_i, b_j = shapes[i]["basis"], shapes[j]["basis"]
            k = PYFM_OPTIONS["M_init"]
            ev_i = np.asarray(b_i.evecs[: b_i.n_vertices, :k])
            ev_j = np.asarray(b_j.evecs[: b_j.n_vertices, :k])
            fm[(j, i)] = ev_i.T @ (np.asarray(b_i.mass[: b_i.n_vertices])[:, None] * ev_j[T])
        p2p, t_pyfm = run_pyfm(shapes, fm, PYFM_OPTIONS)
        times["pyfm_s"] = t_pyfm
        for i, j in pairs:
            errs["pyfm"].append(err(i, j, pyfm_points(p2p, shapes, i, j, evalv[i])))
    return {"n_shapes": len(meshes), "n_pairs": len(pairs),
            "ground_truth": "3D nearest neighbour (approximate), 100 FPS vertices per source",
            "methods": summarize(errs, times)}


# --------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------


def _table(name, methods):
    print(f"{name}:")
    for m in METHODS:
        if m in methods:
            r = methods[m]
            print(f"  {m:16s} <=0.05 {r['within_0.05']:.3f}  <=0.10 {r['within_0.10']:.3f}")
    print("  times", json.dumps({k: (round(v, 3) if isinstance(v, float) else v)
                                 for k, v in methods["_times"].items()}), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--classes", nargs="*", default=list(CLASSES), choices=CLASSES)
    ap.add_argument("--shapes", type=int, default=None, help="first N shapes per class")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--default-variant", default=DEFAULT_VARIANT, choices=list(VARIANTS))
    ap.add_argument("--no-camel", action="store_true")
    ap.add_argument("--no-pyfm", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="8 shapes of human and fourleg, default variant only, camel")
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--matcher", default="auto", choices=["auto", *matcher_names()],
                    help="the pairwise matcher (default %(default)s: the probe's choice per "
                    "class, as `fmapflow run` makes it; spectral: the earlier benchmarks)")
    ap.add_argument("--sigma-cut", type=float, default=None,
                    help=f"singular-value cut of (9) (default {SIGMA_CUT}; the paper and "
                    "`fmapflow run` use 0.1)")
    ap.add_argument("--latent-rank", choices=["gap", "cut"], default="gap",
                    help="how (9) chooses L (default %(default)s, as `fmapflow run` on "
                    "manifold meshes; cut: the paper's)")
    ap.add_argument("--data", default=None)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", default="benchmarks/results/shrec07_network.json")
    ap.add_argument("--plot-dir", default="benchmarks/results")
    args = ap.parse_args(argv)
    LATENT_RANK[0] = args.latent_rank
    if args.sigma_cut is not None:
        globals()["SIGMA_CUT"] = args.sigma_cut
    if args.quick:
        args.shapes = args.shapes or 8
        args.classes = ["human", "fourleg"]
        args.variants = [args.default_variant]
        if args.out == ap.get_default("out"):
            args.out = "benchmarks/results/shrec07_network_quick.json"
    root = data_root(args.data)
    if root is None or not (root / "shrec07").is_dir():
        print("SHREC'07 data not found (set $FMAPFLOW_DATA or --data)", file=sys.stderr)
        return 2
    pyfm_ok = have_pyfm() and not args.no_pyfm
    if not pyfm_ok and not args.no_pyfm:
        print("pyFM is not installed: (d) is skipped.  Install it with "
              "`.venv/bin/pip install pyfmaps` (benchmark-only dependency).", flush=True)
    cache = Path(args.cache_dir) if args.cache_dir else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    results = {
        "benchmark": "shrec07_network",
        "protocol": "Kim et al. 2011: feature points, geodesic error / sqrt(target area), "
                    "symmetric flips count as errors; all ordered pairs of each class",
        "command": "taskset -c 1 .venv/bin/python benchmarks/bench_shrec07_network.py "
                   + " ".join(argv if argv is not None else sys.argv[1:]),
        "sigma_cut": globals()["SIGMA_CUT"], "latent_rank": LATENT_RANK[0],
        "K_network": K_NET, "K_matcher": K_MATCH,
        "samples": args.samples,
        "variants": VARIANTS, "default_variant": args.default_variant,
        "pyfm": PYFM_OPTIONS if pyfm_ok else "not installed (pip install pyfmaps)",
        "thresholds": KIM_THRESHOLDS.tolist(),
        "machine": {"python": platform.python_version(),
                    "cpu_affinity": sorted(os.sched_getaffinity(0))},
        "classes": {},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.classes:
        print(f"{name}: loading and precomputing", flush=True)
        entry = shrec_class(name, root, cache, args, pyfm_ok)
        results["classes"][name] = entry
        _table(name, entry["methods"])
        if args.plot_dir:
            plot(entry["methods"], Path(args.plot_dir) / f"shrec07_network_{name}.png",
                 f"SHREC'07 {name}: {entry['n_pairs']} pairs")
        out.write_text(json.dumps(results, indent=1))
    if results["classes"]:
        keys = ("within_0.05", "within_0.10")
        results["mean_over_classes"] = {
            m: {k: float(np.mean([e["methods"][m][k] for e in results["classes"].values()]))
                for k in keys}
            for m in METHODS if all(m in e["methods"] for e in results["classes"].values())
        }
        print("mean over classes:", json.dumps(results["mean_over_classes"]))
    if not args.no_camel and (root / "camel_gallop").is_dir():
        print("camel_gallop: loading", flush=True)
        results["camel_gallop"] = camel(root, cache, args, pyfm_ok)
        _table("camel_gallop", results["camel_gallop"]["methods"])
        if args.plot_dir:
            plot(results["camel_gallop"]["methods"],
                 Path(args.plot_dir) / "camel_gallop_network.png",
                 "camel-gallop: 30 noisy maps (approximate ground truth)")
    out.write_text(json.dumps(results, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
