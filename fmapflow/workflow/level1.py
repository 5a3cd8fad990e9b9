"""Stage 0 and level 1 of a run: the scan of the inputs, and the groups of shapes.

``scan_batch`` loads and validates shapes and computes their D2 descriptors (paper 3.2);
``solve_shape_group`` computes a level-1 group: bases (paper 2.1), samples, pairwise
initial correspondences of the run's matcher (:mod:`fmapflow.maps.registry`), then the
single-level algorithm (7)+(8) (:func:`fmapflow.network.solve.solve_single_level`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from distributed import get_worker

from ..config import Config, keeps_solved_network, refined_orthogonal, refines_matcher
from ..errors import FmapflowError, InputError, ShapeError
from ..geometry import compute_basis, load_shape, sample_vertices
from ..geometry.descriptors import d2_descriptor
from ..geometry.sampling import farthest_point_sample
from ..log import get_logger
from ..maps.correspondence import read_point_correspondences
from ..maps.functional import point_correspondences
from ..maps.initial import dense_maps, match_samples, prepare_matching
from ..maps.matcher import Matcher
from ..maps.probe import AUTO, ProbePolicy
from ..maps.registry import ShapeFacts, get_matcher
from ..network.data import PairCorrespondences
from ..network.grouping import latent_graph
from ..network.refine import consistent_zoomout
from ..network.solve import solve_single_level
from .allocator import worker_task
from .schema import LEVEL1, level_path
from .store import RunStore, open_task

__all__ = ["EXTRACTION_TOL", "LEVEL1_TOL", "probe_task", "scan_batch", "solve_shape_group",
           "worker_name"]

log = get_logger("fmapflow.workflow.tasks")

# Stopping tolerances of (7) on level-1 groups and of (8) at every level.  1e-3 instead of
# the solvers' default 1e-4 halves the ADMM iterations and the Gauss-Newton steps at the
# same accuracy (benchmarks/bench_multilevel.py measures the full run).
LEVEL1_TOL = 1e-3
EXTRACTION_TOL = 1e-3


def worker_name() -> str:
    """Name of the Dask worker running the task ("local" outside a worker)."""
    try:
        return get_worker().name
    except Exception:  # not in a worker
        return "local"


# -- stage 0: scan ------------------------------------------------------------------------
@worker_task
def scan_batch(items: list[tuple[str, str]], config: dict,
               storage_options: dict | None = None) -> list[dict[str, Any]]:
    """Load and validate shapes, compute their D2 descriptors (paper 3.2).

    Parameters
    ----------
    items : list of (id, path)
        Paths or fsspec URLs.
    config : dict
        :class:`~fmapflow.config.Config` as a dict.
    storage_options : dict, optional
        fsspec options for URLs (:mod:`fmapflow.locations`).

    Returns
    -------
    list of dict
        Per shape ``{"id", "ok", "d2", "n_vertices", "manifold"}`` or ``{"id", "ok": False,
        "error"}`` for a shape set aside.
    """
    cfg = Config(**config)
    out = []
    for sid, path in items:
        try:
            s = load_shape(path, shape_id=sid, storage_options=storage_options)
            d2 = d2_descriptor(s, n_pairs=cfg.d2_pairs, seed=cfg.seed)
            out.append({
                "id": sid, "ok": True, "d2": d2.tolist(), "n_vertices": s.n_vertices,
                "manifold": bool(s.is_manifold_mesh and s.n_components == 1),
            })
        except ShapeError as exc:
            out.append({"id": sid, "ok": False, "error": exc.reason})
        except Exception as exc:  # a shape must never take the batch down with it
            out.append({"id": sid, "ok": False, "error": f"{type(exc).__name__}: {exc}"})
    return out


# -- the matcher probe (matcher="auto") --------------------------------------------------
@worker_task
def probe_task(items: list[tuple[str, str]], manifold: list[bool], config: dict,
               storage_options: dict | None = None) -> dict:
    """Choose the run's matcher by the ``auto`` policy (:data:`fmapflow.maps.probe.AUTO`).

    Parameters
    ----------
    items : list of (id, path)
        The probe's shapes (spread over the collection by D2).
    manifold : list of bool
        For every shape of the collection: single-component manifold mesh (the scan's).
    config : dict
        With ``levels`` resolved: the refinement each matcher would get
        (:func:`fmapflow.config.refinement_defaults`) weighs its probe score
        (``ProbePolicy.refine_gain``).
    storage_options : dict, optional
        fsspec options for URLs.

    Returns
    -------
    dict
        ``{"matcher", "probe": scores and choice (or None), "seconds"}``.
    """
    t0 = time.perf_counter()
    shapes = []
    for sid, path in items:
        try:
            shapes.append(load_shape(path, shape_id=sid, storage_options=storage_options))
        except (ShapeError, FmapflowError) as exc:  # the scan kept it; a probe can skip it
            log.warning("matcher probe: skipping %s (%s)", sid, exc)
    facts = [ShapeFacts(id=str(k), manifold=bool(m)) for k, m in enumerate(manifold)]
    cfg = Config(**config)
    name = (AUTO.choose(facts, shapes,
                        refined=lambda matcher: refines_matcher(cfg, manifold, matcher))
            if isinstance(AUTO, ProbePolicy) else AUTO.choose(facts, shapes))
    probe = getattr(AUTO, "last", None)
    return {"matcher": name, "probe": probe, "seconds": time.perf_counter() - t0}


# -- bases and samples --------------------------------------------------------------------
def truncate_basis(basis, k: int):
    """The first k eigenpairs of a basis."""
    return replace(basis, evecs=basis.evecs[:, :k], evals=basis.evals[:k])


def network_basis(shape, cfg: Config, matcher: Matcher):
    """(network basis with K = ``cfg.basis_size``, the matcher's larger basis or None).

    A matcher that wants more eigenpairs than the network (``Matcher.basis_size``) gets
    them from one eigensolve whose first K eigenpairs are the network's basis.
    """
    b, big, _ = group_bases(shape, cfg, matcher)
    return b, big


def group_bases(shape, cfg: Config, matcher: Matcher):
    """(basis with K = ``basis_size``, the matcher's basis or None, the stored basis with
    ``Config.network_size`` eigenpairs): all from one eigensolve of the largest size."""
    k = max(cfg.network_size, matcher.basis_size or 0)
    full = compute_basis(shape, k=k, seed=cfg.seed, knn=cfg.knn, max_points=cfg.basis_points)
    return (truncate_basis(full, cfg.basis_size),
            full if matcher.basis_size is not None else None,
            truncate_basis(full, cfg.network_size))


@dataclass
class _Members:
    """The usable members of a group: meshes, bases, samples (shapes that fail are set
    aside in ``failed``)."""

    shapes: list = field(default_factory=list)
    bases: list = field(default_factory=list)
    bases_big: list = field(default_factory=list)
    bases_net: list = field(default_factory=list)
    samples: list = field(default_factory=list)
    kept: list = field(default_factory=list)
    failed: list = field(default_factory=list)


def _load_members(store: RunStore, members: list[int], cfg: Config,
                  matcher: Matcher) -> _Members:
    ids = store.meta["shapes"]["ids"]
    paths = store.meta["shapes"]["paths"]
    out = _Members()
    for idx in members:
        try:
            s = load_shape(paths[idx], shape_id=ids[idx],
                           storage_options=store.location.storage_options)
            b, big, net = group_bases(s, cfg, matcher)
            smp = sample_vertices(s, cfg.samples, seed=cfg.seed)
        except (ShapeError, FmapflowError, np.linalg.LinAlgError, ValueError) as exc:
            reason = getattr(exc, "reason", None) or f"{type(exc).__name__}: {exc}"
            log.warning("set aside shape %s: %s", ids[idx], reason)
            out.failed.append({"id": ids[idx], "path": paths[idx], "reason": reason})
            continue
        out.shapes.append(s)
        out.bases.append(b)
        out.bases_big.append(big)
        out.bases_net.append(net)
        out.samples.append(smp)
        out.kept.append(idx)
    return out


def prepare_all(shapes, samples, matcher: str, bases_big, seed: int) -> list:
    """The matcher's per-shape data of several shapes."""
    return [
        prepare_matching(s, smp, matcher=matcher, basis=b, seed=seed)
        for s, smp, b in zip(shapes, samples, bases_big, strict=True)
    ]


# -- pairs and correspondences -------------------------------------------------------------
def _group_pairs(n: int, descriptors: np.ndarray | None = None, k: int = 0) -> np.ndarray:
    """Ordered pairs of a group: all of them (the paper's single-level setting), or both
    directions of a connected D2 kNN graph when ``k > 0``."""
    if k <= 0 or n <= k + 1 or descriptors is None:
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        keep = i != j
        return np.stack([i[keep], j[keep]], axis=1)
    return latent_graph(descriptors, graph="knn", k=k)


def _user_pairs(cfg: Config, shapes) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """The user's point correspondences between members of a group, by local pair index,
    as vertex ids of the loaded (cleaned) meshes.  A vertex id beyond the file's vertices
    is an error naming the file; a correspondence whose vertex was removed by cleaning is
    skipped (source) or maps to nothing (target)."""
    pos = {s.id: k for k, s in enumerate(shapes)}
    out = {}
    for (a, b), rows in read_point_correspondences(cfg.correspondences).by_pair().items():
        if a not in pos or b not in pos:
            continue
        i, j = pos[a], pos[b]
        for sh, col, name in ((shapes[i], 0, a), (shapes[j], 1, b)):
            n_file = (sh.n_vertices if sh.source_vertex_ids is None
                      else int(sh.source_vertex_ids.max()) + 1)
            if rows[:, col].max() >= n_file:
                raise InputError(
                    f"{cfg.correspondences}: pair ({a}, {b}): vertex {int(rows[:, col].max())} "
                    f"of shape {name} is out of range (it has {n_file} vertices)")
        src = shapes[i].map_vertex_ids(rows[:, 0])
        dst = shapes[j].map_vertex_ids(rows[:, 1])
        keep = src >= 0
        if keep.any():
            out[(i, j)] = (src[keep], dst[keep])
    return out


def pad_columns(blocks: list[np.ndarray]) -> list[np.ndarray]:
    """Zero-pad 2-D blocks to the largest column count (zero columns are no-ops of the
    L2,1 data terms of (7) and (12))."""
    m_max = max(b.shape[1] for b in blocks)
    return [np.pad(b, ((0, 0), (0, m_max - b.shape[1]))) for b in blocks]


def _correspondences(store: RunStore, node: str, m: _Members, cfg: Config):
    """(PairCorrespondences of the group, matching data or None, statistics)."""
    n = len(m.kept)
    user = _user_pairs(cfg, m.shapes) if cfg.correspondences else {}
    d2 = store.root["shapes/d2"].oindex[np.asarray(m.kept)] if cfg.pair_knn else None
    pairs = _group_pairs(n, d2, cfg.pair_knn)
    if user:
        # the user's correspondences instead of automatic ones; members they do not
        # cover keep their automatic pairs so that every shape is in the graph
        covered = {i for ij in user for i in ij}
        auto = [tuple(p) for p in pairs if p[0] not in covered or p[1] not in covered]
        pairs = np.array(sorted(set(user) | set(auto)), dtype=np.int64)
    t1 = time.perf_counter()
    todo = np.array([p for p in map(tuple, pairs) if p not in user], dtype=np.int64)
    match_data = None
    if len(todo):
        match_data = prepare_all(m.shapes, m.samples, cfg.matcher, m.bases_big, cfg.seed)
        matched = match_samples(match_data, todo.reshape(-1, 2))
    else:
        matched = []
    found = {tuple(p): np.asarray(x) for p, x in zip(todo, matched, strict=True)}
    pulled = _pullbacks(m, match_data, todo) if cfg.initial == "dense" and len(todo) else {}
    t_match = time.perf_counter() - t1
    Cs, Ds = [], []
    K = cfg.basis_size
    for i, j in map(tuple, pairs):
        if (i, j) in pulled:
            C, D = np.eye(K), pulled[(i, j)]
        elif (i, j) in user:
            # the user's points have no counterpart where they say so: "maps to zero"
            src, dst = user[(i, j)]
            C, D = point_correspondences(m.bases[i], m.bases[j], src, dst, missing="zero")
        else:
            # the round-trip filter marks unreliable matches: left out, not "maps to zero"
            C, D = point_correspondences(m.bases[i], m.bases[j], m.samples[i], found[(i, j)],
                                         missing="drop")
        Cs.append(C)
        Ds.append(D)
    matches = np.concatenate([x.ravel() for x in found.values()]) if found else np.zeros(1)
    corr = PairCorrespondences.from_arrays(
        pairs, np.stack(pad_columns(Cs)), np.stack(pad_columns(Ds)),
        basis_sizes=np.full(n, cfg.basis_size), source=node,
    )
    stats = {"pairs": int(len(pairs)), "user_pairs": len(user),
             "dropped": float(np.mean(np.asarray(matches) < 0)), "match_seconds": t_match}
    return corr, match_data, stats


def _pullbacks(m: _Members, match_data, todo: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """``X_ij = Phi_j^T M_j Phi_i[T_ji]`` (K, K) for every pair of ``todo``: the matcher's
    dense map ``T_ji`` of every vertex of j to shape i, pulled back into the reduced bases
    (the least-squares functional map of all vertices, mass-weighted)."""
    rev = np.ascontiguousarray(todo[:, ::-1])
    maps = dict(zip(map(tuple, rev.tolist()), dense_maps(match_data, rev), strict=True))
    mass = [vertex_mass(s, b) for s, b in zip(m.shapes, m.bases, strict=True)]
    out = {}
    for i, j in map(tuple, todo.tolist()):
        T = maps[(j, i)]
        Pi = np.asarray(m.bases[i].evecs[: m.bases[i].n_vertices])
        Pj = np.asarray(m.bases[j].evecs[: m.bases[j].n_vertices])
        img = np.where((T >= 0)[:, None], Pi[np.maximum(T, 0)], 0.0)
        out[(i, j)] = Pj.T @ (mass[j][:, None] * img)
    return out


def refinement_points(shape, cfg: Config) -> np.ndarray:
    """The vertices the consistent refinement's point maps run on (farthest points)."""
    return farthest_point_sample(np.asarray(shape.vertices), min(cfg.refine_points,
                                                                 shape.n_vertices),
                                 seed=cfg.seed)


def refine_group(store: RunStore, m: _Members, Y: np.ndarray, Yp: np.ndarray, cfg: Config):
    """Consistent ZoomOut of a solved group from K = ``basis_size`` to ``refine_size``
    (:func:`fmapflow.network.refine.consistent_zoomout`) on the D2 kNN pair graph."""
    t0 = time.perf_counter()
    ev = [np.asarray(b.evecs[: b.n_vertices])[refinement_points(s, cfg)]
          for s, b in zip(m.shapes, m.bases_net, strict=True)]
    d2 = store.root["shapes/d2"].oindex[np.asarray(m.kept)] if cfg.refine_knn else None
    pairs = _group_pairs(len(m.kept), d2, cfg.refine_knn)
    res = consistent_zoomout(ev, Y, Yp, pairs, k_end=cfg.refine_size, step=cfg.refine_step,
                             orthogonal=refined_orthogonal(cfg))
    return res.Y, res.Y_pinv, {"pairs": int(len(pairs)), "sizes": res.sizes,
                               "disagreement": res.residuals,
                               "seconds": time.perf_counter() - t0}


# -- representatives ------------------------------------------------------------------------
def reps_count(cfg: Config) -> int:
    """Shapes per side so that side x side >= the pairs of (12)."""
    return int(np.ceil(np.sqrt(cfg.interlatent_pairs)))


def choose(n: int, r: int, seed) -> list[int]:
    """r of range(n), seeded, sorted."""
    rng = np.random.default_rng(seed)
    return sorted(int(x) for x in rng.choice(n, min(r, n), replace=False))


def _representative_arrays(m: _Members, reps: list[int], match_data, cfg: Config,
                           matcher: Matcher) -> dict[str, np.ndarray]:
    """The representatives' cleaned meshes, and the matcher's per-shape data when it keeps
    any: the inter-latent tasks of the levels above sample their shape pairs from these
    shapes and would otherwise re-read, re-clean and re-prepare them for every edge."""
    extra = {}
    if matcher.stored_prefix is not None:
        rep_data = ([match_data[p] for p in reps] if match_data is not None else
                    prepare_all([m.shapes[p] for p in reps], [m.samples[p] for p in reps],
                                cfg.matcher, [None] * len(reps), cfg.seed))
        arrays = matcher.to_arrays([d.payload for d in rep_data])
        extra = {f"rep_{matcher.stored_prefix}{k}": v for k, v in arrays.items()}
    rep_v = [np.asarray(m.shapes[p].vertices) for p in reps]
    rep_f = [np.asarray(m.shapes[p].faces) for p in reps]
    return {
        "reps": np.asarray(reps, dtype=np.int64),
        "rep_vertices": np.concatenate(rep_v),
        "rep_faces": np.concatenate(rep_f).astype(np.int64),
        "rep_offsets": np.array([[0, 0]] + np.cumsum(
            [[len(v), len(f)] for v, f in zip(rep_v, rep_f, strict=True)], axis=0
        ).tolist(), dtype=np.int64),
        **extra,
    }


def vertex_mass(shape, basis) -> np.ndarray:
    """Lumped mass of every vertex, summing to 1: the basis's own mass when its points are
    the mesh vertices (cotangent bases, kNN bases on the vertices), else the lumped vertex
    areas (a kNN basis on surface samples, extended to the vertices: orthonormal in this
    mass up to the extension's error)."""
    if basis.mass.shape[0] == basis.n_vertices:
        return np.asarray(basis.mass, dtype=np.float64)
    a = shape.vertex_areas
    return a / a.sum()


def _basis_arrays(m: _Members) -> dict[str, np.ndarray]:
    bases = m.bases_net
    offsets = np.concatenate([[0], np.cumsum([b.n_vertices for b in bases])]).astype(np.int64)
    # file vertex id of every stored vertex (meshes may lose vertices to cleaning)
    vids = np.concatenate([
        np.arange(s.n_vertices) if s.source_vertex_ids is None else s.source_vertex_ids
        for s in m.shapes
    ]).astype(np.int64)
    return {
        "members": np.asarray(m.kept, dtype=np.int64),
        "samples": np.stack(m.samples).astype(np.int64),
        "evals": np.stack([np.asarray(b.evals) for b in bases]),
        "evecs": np.concatenate([np.asarray(b.evecs[: b.n_vertices]) for b in bases]
                                ).astype(np.float32),
        "mass": np.concatenate([vertex_mass(s, b) for s, b in zip(m.shapes, bases,
                                                                    strict=True)]),
        "offsets": offsets,
        "vertex_ids": vids,
    }


# -- stage 1: level-1 groups of shapes --------------------------------------------------
@worker_task
def solve_shape_group(
    store_path: str, group: int, members: list[int], config: dict, *deps: Any
) -> dict[str, Any]:
    """Level-1 group: bases, samples, initial correspondences, (7) and (8).

    Shapes whose basis fails are set aside (listed in the result) and the group is solved
    without them.  Writes ``levels/1/<group>``.
    """
    node = level_path(1, group)
    store, skipped = open_task(store_path, node)
    if skipped is not None:
        return skipped
    t0 = time.perf_counter()
    cfg = Config(**config)
    matcher = get_matcher(cfg.matcher)
    m = _load_members(store, members, cfg, matcher)
    t_basis = time.perf_counter() - t0
    n = len(m.kept)
    if n == 0:
        raise FmapflowError(f"group {group}: every shape failed: {m.failed}")
    match_data = None
    solved: dict[str, np.ndarray] = {}
    if n == 1:
        Y = np.eye(cfg.network_size)[None]
        Yp = np.eye(cfg.network_size)[None]
        stats: dict[str, Any] = {"pairs": 0}
    else:
        corr, match_data, stats = _correspondences(store, node, m, cfg)
        res = solve_single_level(corr, tol=LEVEL1_TOL, sigma_cut=cfg.sigma_cut, mu=cfg.mu,
                                 extraction_tol=EXTRACTION_TOL,
                                 latent_rank=cfg.latent_rank or "cut")
        Y, Yp = res.Y, res.Y_pinv
        r = res.report
        stats.update({
            "recovery_seconds": r["recovery_seconds"],
            "recovery_iterations": r["recovery_iterations"],
            "extraction_seconds": r["extraction_seconds"],
            "extraction_iterations": r["extraction_iterations"],
            "solved_latent_dim": int(Y.shape[1]),
        })
        if cfg.refining:
            if keeps_solved_network(cfg):
                # kept beside the refined network, whose bases are ill-conditioned: the
                # applications read it (StoredNetwork.basis_network)
                solved = {"Y_solved": Y, "Y_pinv_solved": Yp}
            Y, Yp, stats["refine"] = refine_group(store, m, Y, Yp, cfg)
    reps = choose(n, reps_count(cfg), [cfg.seed, 1, group])
    summary = {
        "level": 1, "group": group, "n": n, "latent_dim": int(Y.shape[1]),
        "failed": m.failed, "seconds": time.perf_counter() - t0, "basis_seconds": t_basis,
        "kinds": sorted({b.kind for b in m.bases}), "worker": worker_name(), **stats,
    }
    store.write_node(
        node, LEVEL1,
        {**_basis_arrays(m), "Y": Y, "Y_pinv": Yp, **solved,
         **_representative_arrays(m, reps, match_data, cfg, matcher)},
        {"summary": summary},
    )
    return {"status": "computed", "node": node, "redone": store.redo_reason, **summary}
