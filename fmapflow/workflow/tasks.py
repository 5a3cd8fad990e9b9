"""The tasks of a run: plain functions of (store path, indices, configuration).

Each runs in a Dask worker (or in the driver's process for a run without a cluster), reads
what it needs from the store and the input meshes, writes only inside its own store node
(:mod:`fmapflow.workflow.store`) and returns a small JSON-able summary.  A task whose node
is already finished and verified returns at once with ``status="skipped"``: rerunning a
crashed run recomputes only what is missing or damaged.

Stages (paper 3.2): ``scan_batch`` (load, validate, D2) -> ``solve_shape_group`` (bases,
samples, pairwise correspondences, (7), (8) on a level-1 group) -> ``interlatent_task``
((12) for the latent spaces of one group's member against its neighbours) ->
``solve_latent_group`` ((7), (8) on latent spaces) -> ``compose_batch`` ((10)).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..config import Config
from ..errors import FmapflowError, ShapeError
from ..geometry import compute_basis, load_shape, sample_vertices
from ..geometry.descriptors import d2_descriptor
from ..log import get_logger
from ..maps.functional import point_correspondences
from ..maps.initial import MatchData, match_samples
from ..maps.rigid import RIGID_ARRAY_NAMES, rigid_shape_from_arrays, rigid_shapes_to_arrays
from ..network.data import PairCorrespondences
from ..network.latent import extract_latent
from ..network.recovery import recover_maps
from .allocator import worker_task
from .store import RunStore, init_path, level_path, network_path

__all__ = [
    "scan_batch",
    "solve_shape_group",
    "interlatent_task",
    "solve_latent_group",
    "compose_batch",
    "composed_maps",
    "stored_basis",
]

log = get_logger("fmapflow.workflow.tasks")

# A spectral matcher wants more eigenpairs than the network's functional space.
SPECTRAL_BASIS = 100
# Accuracy of the inter-latent problems (12): an initialization, but still certified to
# be within this relative gap of the optimum (the CVXPY check of the tests is 1e-4).
INTERLATENT_TOL = 1e-4


def _contract(X: np.ndarray) -> np.ndarray:
    """Clip the singular values of an inter-latent map at 1.

    Latent bases are (softly) orthonormal, so a map between latent spaces is at most an
    isometry.  Directions of a source latent space that none of the sampled shape pairs
    excites are undetermined in (12) (the latent dimension exceeds K, so each shape sees
    only a K-dimensional slice) and come out with arbitrary gains (up to ~9 measured),
    which then dominate sigma_max in (9) at the next level and cut real latent functions.
    """
    U, s, Vt = np.linalg.svd(X, full_matrices=False)
    return (U * np.minimum(s, 1.0)) @ Vt


# Stopping tolerance of (7) on latent spaces.  The upper-level solve is one serial task
# (the speed-up's bound); on the 1000-chair level-2 problem (33 latent spaces, 418 pairs)
# 1e-3 took 135 ADMM iterations instead of 285 at the default 1e-4, and moved X by 0.7 %
# (3e-4: 200 iterations, 0.2 %).
UPPER_LEVEL_TOL = 1e-3

# Stopping tolerances of (7) on level-1 groups and of (8) at every level.  On a group of
# 30 generated chairs, 1e-3 instead of the solvers' default 1e-4 halved the ADMM iterations
# (70 -> 35) and the Gauss-Newton steps (50 -> 21) and changed the fraction of points
# within 0.10 by less than 0.002 (benchmarks/bench_multilevel.py measures the full run).
LEVEL1_TOL = 1e-3
EXTRACTION_TOL = 1e-3

# Directions of a member's latent space that the upper level maps with less gain than
# this get a latent function of their own (see keep_member_spaces).
KEEP_WEAK = 0.5

# Relative singular-value cut of the composed pseudo-inverses (extract_latent's rank_tol).
PINV_RCOND = 1e-2


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().name
    except Exception:  # not in a worker
        return "local"


# -- stage 0: scan ------------------------------------------------------------------------
@worker_task
def scan_batch(items: list[tuple[str, str]], config: dict) -> list[dict[str, Any]]:
    """Load and validate shapes, compute their D2 descriptors (paper 3.2).

    Parameters
    ----------
    items : list of (id, path)
    config : dict
        :class:`~fmapflow.config.Config` as a dict.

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
            s = load_shape(path, shape_id=sid)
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


# -- stored bases ---------------------------------------------------------------------------
@dataclass(frozen=True)
class StoredBasis:
    """The part of a :class:`~fmapflow.geometry.Basis` kept in the store: the
    eigenfunctions at the mesh vertices and the eigenvalues (enough for point
    correspondences (C, D) and for point-map look-ups)."""

    evecs: np.ndarray  # (n_vertices, K)
    evals: np.ndarray  # (K,)

    @property
    def K(self) -> int:
        return int(self.evecs.shape[1])

    @property
    def n_points(self) -> int:
        return int(self.evecs.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.evecs.shape[0])


def stored_basis(store: RunStore, group: int, position: int) -> StoredBasis:
    """Basis of member ``position`` of level-1 group ``group``."""
    node = level_path(1, group)
    off = store.read(node, "offsets")["offsets"]
    ev = store.root[f"{node}/evecs"][int(off[position]): int(off[position + 1])]
    evals = store.root[f"{node}/evals"][position]
    return StoredBasis(evecs=np.asarray(ev, dtype=np.float64), evals=np.asarray(evals))


def _pair_cd(basis_i, basis_j, src: np.ndarray, dst: np.ndarray, *, drop: bool = True):
    """(C, D) of matched samples (:func:`~fmapflow.maps.functional.point_correspondences`).
    ``dst == -1``: with ``drop`` (the default) the correspondence is left out: the
    round-trip filter marks *unreliable* matches, which must not become "maps to zero"
    constraints; without it the point has no counterpart and maps to the zero function."""
    return point_correspondences(basis_i, basis_j, src, dst, missing="drop" if drop else "zero")


# -- stage 1: level-1 groups of shapes --------------------------------------------------
def _group_pairs(n: int, descriptors: np.ndarray | None = None, k: int = 0) -> np.ndarray:
    """Ordered pairs of a group: all of them (the paper's single-level setting), or both
    directions of a connected D2 kNN graph when ``k > 0``."""
    if k <= 0 or n <= k + 1 or descriptors is None:
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        keep = i != j
        return np.stack([i[keep], j[keep]], axis=1)
    from ..network.grouping import latent_graph

    return latent_graph(descriptors, graph="knn", k=k)


def _user_pairs(cfg: Config, shapes) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """The user's point correspondences between members of a group, by local pair index,
    as vertex ids of the loaded (cleaned) meshes.  A vertex id beyond the file's vertices
    is an error naming the file; a correspondence whose vertex was removed by cleaning is
    skipped (source) or maps to nothing (target)."""
    from ..errors import InputError
    from ..maps.correspondence import read_point_correspondences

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


def _prepare(shapes, samples, matcher: str, bases_big, seed: int) -> list:
    from ..maps.initial import prepare_matching

    return [
        prepare_matching(s, smp, matcher=matcher, basis=b, seed=seed)
        for s, smp, b in zip(shapes, samples, bases_big, strict=True)
    ]


@worker_task
def solve_shape_group(
    store_path: str, group: int, members: list[int], config: dict, *deps: Any
) -> dict[str, Any]:
    """Level-1 group: bases, samples, initial correspondences, (7) and (8).

    Shapes whose basis fails are set aside (listed in the result) and the group is solved
    without them.  Writes ``levels/1/<group>``.
    """
    store = RunStore(store_path, mode="r+")
    node = level_path(1, group)
    done = store.finished(node)
    if done is not None:
        return {"status": "skipped", "node": node, **done.get("summary", {})}
    t0 = time.perf_counter()
    cfg = Config(**config)
    ids = store.meta["shapes"]["ids"]
    paths = store.meta["shapes"]["paths"]
    shapes, bases, bases_big, samples, kept, failed = [], [], [], [], [], []
    for idx in members:
        try:
            s = load_shape(paths[idx], shape_id=ids[idx])
            if cfg.matcher == "spectral":
                big = compute_basis(s, k=max(SPECTRAL_BASIS, cfg.basis_size), seed=cfg.seed,
                                    knn=cfg.knn, max_points=cfg.basis_points)
                b = replace(big, evecs=big.evecs[:, : cfg.basis_size],
                            evals=big.evals[: cfg.basis_size])
            else:
                big = None
                b = compute_basis(s, k=cfg.basis_size, seed=cfg.seed, knn=cfg.knn,
                                  max_points=cfg.basis_points)
            smp = sample_vertices(s, cfg.samples, seed=cfg.seed)
        except (ShapeError, FmapflowError, np.linalg.LinAlgError, ValueError) as exc:
            reason = getattr(exc, "reason", None) or f"{type(exc).__name__}: {exc}"
            log.warning("set aside shape %s: %s", ids[idx], reason)
            failed.append({"id": ids[idx], "path": paths[idx], "reason": reason})
            continue
        shapes.append(s)
        bases.append(b)
        bases_big.append(big)
        samples.append(smp)
        kept.append(idx)
    t_basis = time.perf_counter() - t0
    n = len(kept)
    if n == 0:
        raise FmapflowError(f"group {group}: every shape failed: {failed}")
    K = cfg.basis_size
    match_data = None
    if n == 1:
        Y = np.eye(K)[None]
        Yp = np.eye(K)[None]
        stats: dict[str, Any] = {"pairs": 0}
    else:
        user = _user_pairs(cfg, shapes) if cfg.correspondences else {}
        d2 = store.root["shapes/d2"].oindex[np.asarray(kept)] if cfg.pair_knn else None
        pairs = _group_pairs(n, d2, cfg.pair_knn)
        if user:
            # the user's correspondences instead of automatic ones; members they do not
            # cover keep their automatic pairs so that every shape is in the graph
            covered = {i for ij in user for i in ij}
            auto = [tuple(p) for p in pairs if p[0] not in covered or p[1] not in covered]
            pairs = np.array(sorted(set(user) | set(auto)), dtype=np.int64)
        else:
            auto = [tuple(p) for p in pairs]
        t1 = time.perf_counter()
        todo = np.array([p for p in map(tuple, pairs) if p not in user], dtype=np.int64)
        if len(todo):
            match_data = _prepare(shapes, samples, cfg.matcher, bases_big, cfg.seed)
            matched = match_samples(match_data, todo.reshape(-1, 2))
        else:
            matched = []
        found = {tuple(p): np.asarray(m) for p, m in zip(todo, matched, strict=True)}
        t_match = time.perf_counter() - t1
        Cs, Ds = [], []
        for i, j in map(tuple, pairs):
            if (i, j) in user:
                src, dst = user[(i, j)]
                C, D = _pair_cd(bases[i], bases[j], src, dst, drop=False)
            else:
                C, D = _pair_cd(bases[i], bases[j], samples[i], found[(i, j)])
            Cs.append(C)
            Ds.append(D)
        m_max = max(c.shape[1] for c in Cs)
        Cs = [np.pad(c, ((0, 0), (0, m_max - c.shape[1]))) for c in Cs]
        Ds = [np.pad(d, ((0, 0), (0, m_max - d.shape[1]))) for d in Ds]
        matches = np.concatenate([m.ravel() for m in found.values()]) if found else np.zeros(1)
        corr = PairCorrespondences.from_arrays(
            pairs, np.stack(Cs), np.stack(Ds), basis_sizes=np.full(n, K), source=node
        )
        t2 = time.perf_counter()
        rec = recover_maps(corr, tol=LEVEL1_TOL)
        t3 = time.perf_counter()
        lat = extract_latent(rec.X, corr.basis_sizes, sigma_cut=cfg.sigma_cut, mu=cfg.mu,
                             tol=EXTRACTION_TOL)
        t4 = time.perf_counter()
        Y, Yp = lat.Y, lat.Y_pinv
        stats = {
            "pairs": int(len(pairs)), "user_pairs": len(user),
            "dropped": float(np.mean(np.asarray(matches) < 0)),
            "match_seconds": t_match, "recovery_seconds": t3 - t2,
            "recovery_iterations": int(rec.iterations), "extraction_seconds": t4 - t3,
            "extraction_iterations": int(lat.iterations),
        }
    # Representatives: the shapes of this group that the inter-latent problems (12) of the
    # levels above sample their shape pairs from; their cleaned meshes are kept so those
    # tasks need not re-read and re-clean input files.
    reps = _choose(n, _reps_count(cfg), [cfg.seed, 1, group])
    rep_rigid = {}
    if cfg.matcher in ("rigid", "upright"):
        # their rigid matching data too: the inter-latent tasks would otherwise redo it
        # for every edge the group is on (a fifth of an inter-latent task)
        rep_data = ([match_data[p] for p in reps] if match_data is not None else
                    _prepare([shapes[p] for p in reps], [samples[p] for p in reps],
                             cfg.matcher, [None] * len(reps), cfg.seed))
        rep_rigid = {f"rep_rigid_{k}": v for k, v in
                     rigid_shapes_to_arrays([d.rigid for d in rep_data]).items()}
    rep_v = [np.asarray(shapes[p].vertices) for p in reps]
    rep_f = [np.asarray(shapes[p].faces) for p in reps]
    offsets = np.concatenate([[0], np.cumsum([b.n_vertices for b in bases])]).astype(np.int64)
    evecs = np.concatenate([np.asarray(b.evecs[: b.n_vertices]) for b in bases])
    # file vertex id of every stored vertex (meshes may lose vertices to cleaning)
    vids = np.concatenate([
        np.arange(s.n_vertices) if s.source_vertex_ids is None else s.source_vertex_ids
        for s in shapes
    ]).astype(np.int64)
    summary = {
        "level": 1, "group": group, "n": n, "latent_dim": int(Y.shape[1]),
        "failed": failed, "seconds": time.perf_counter() - t0, "basis_seconds": t_basis,
        "kinds": sorted({b.kind for b in bases}), "worker": _worker_name(), **stats,
    }
    store.write_node(
        node,
        {
            "members": np.asarray(kept, dtype=np.int64),
            "samples": np.stack(samples).astype(np.int64),
            "evals": np.stack([np.asarray(b.evals) for b in bases]),
            "evecs": evecs.astype(np.float32),
            "offsets": offsets,
            "vertex_ids": vids,
            "Y": Y, "Y_pinv": Yp,
            "reps": np.asarray(reps, dtype=np.int64),
            "rep_vertices": np.concatenate(rep_v),
            "rep_faces": np.concatenate(rep_f).astype(np.int64),
            "rep_offsets": np.array([[0, 0]] + np.cumsum(
                [[len(v), len(f)] for v, f in zip(rep_v, rep_f, strict=True)], axis=0
            ).tolist(), dtype=np.int64),
            **rep_rigid,
        },
        {"summary": summary},
    )
    return {"status": "computed", "node": node, **summary}


def _reps_count(cfg: Config) -> int:
    """Shapes per side so that side x side >= the pairs of (12)."""
    return int(np.ceil(np.sqrt(cfg.interlatent_pairs)))


def _choose(n: int, r: int, seed) -> list[int]:
    """r of range(n), seeded, sorted."""
    rng = np.random.default_rng(seed)
    return sorted(int(x) for x in rng.choice(n, min(r, n), replace=False))


def _representatives(store: RunStore, level: int, group: int, cfg: Config) -> list[int]:
    """Shape indices a group's side of (12) samples from: the level-1 representatives, or
    a seeded choice among those of its sub-groups."""
    h = store.meta["hierarchy"]
    if level == 1:
        d = store.read(level_path(1, group), "members", "reps")
        return [int(d["members"][p]) for p in d["reps"]]
    pool = [s for g in h["levels"][level - 1][group]
            for s in _representatives(store, level - 1, g, cfg)]
    return [pool[k] for k in _choose(len(pool), _reps_count(cfg), [cfg.seed, level, group])]


class _Level1Cache:
    """Level-1 node arrays read once per task (each group's representatives are used by
    many edges of an inter-latent task; reading them per shape re-decompressed whole
    chunks)."""

    NAMES = ("members", "reps", "rep_offsets", "rep_vertices", "rep_faces", "offsets",
             "evecs", "evals", "samples")

    def __init__(self, store: RunStore):
        self.store = store
        self.nodes: dict[int, dict[str, np.ndarray]] = {}

    RIGID = tuple(f"rep_rigid_{k}" for k in RIGID_ARRAY_NAMES)

    def node(self, group: int) -> dict[str, np.ndarray]:
        if group not in self.nodes:
            path = level_path(1, group)
            d = self.store.read(path, *self.NAMES)
            if self.store.has(f"{path}/{self.RIGID[0]}"):  # absent in older stores
                d.update(self.store.read(path, *self.RIGID))
                if self.store.has(f"{path}/rep_rigid_normals"):
                    d.update(self.store.read(path, "rep_rigid_normals"))
            self.nodes[group] = d
        return self.nodes[group]

    def rigid_data(self, group: int, shape: int, mesh, samples,
                   matcher: str = "rigid") -> MatchData | None:
        """Stored rigid matching data of a representative, or None if not stored (or,
        for the upright matcher, stored without normals)."""
        d = self.node(group)
        if self.RIGID[0] not in d or (matcher == "upright" and "rep_rigid_normals" not in d):
            return None
        pos = int(np.flatnonzero(d["members"] == shape)[0])
        k = int(np.flatnonzero(d["reps"] == pos)[0])
        arrays = {name[len("rep_rigid_"):]: d[name] for name in (*self.RIGID,
                  "rep_rigid_normals") if name in d}
        rigid = rigid_shape_from_arrays(arrays, k, mesh.vertices, shape_id=mesh.id)
        if not np.array_equal(rigid.sample_ids, samples):
            return None
        return MatchData(shape_id=mesh.id, matcher=matcher, samples=rigid.sample_ids,
                         rigid=rigid, spectral=None, n_vertices=mesh.n_vertices,
                         area=float(mesh.area))

    def representative(self, group: int, shape: int):
        """(mesh, stored basis, samples) of a representative shape of a level-1 group."""
        from ..geometry.mesh import shape_from_arrays

        d = self.node(group)
        pos = int(np.flatnonzero(d["members"] == shape)[0])
        k = int(np.flatnonzero(d["reps"] == pos)[0])
        (v0, f0), (v1, f1) = d["rep_offsets"][k], d["rep_offsets"][k + 1]
        mesh = shape_from_arrays(d["rep_vertices"][v0:v1], d["rep_faces"][f0:f1],
                                 shape_id=self.store.meta["shapes"]["ids"][shape])
        o0, o1 = int(d["offsets"][pos]), int(d["offsets"][pos + 1])
        basis = StoredBasis(evecs=np.asarray(d["evecs"][o0:o1], dtype=np.float64),
                            evals=np.asarray(d["evals"][pos]))
        return mesh, basis, np.asarray(d["samples"][pos])


# -- composition through the hierarchy ---------------------------------------------------
def _node_maps(store: RunStore, level: int, group: int):
    d = store.read(level_path(level, group), "members", "Y", "Y_pinv")
    return d["members"], d["Y"], d["Y_pinv"]


def composed_maps(
    store: RunStore, level: int, group: int, shapes: list[int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Latent maps of the shapes under a group into its latent space, by (10).

    Parameters
    ----------
    store : RunStore
    level, group : int
        A finished group node.
    shapes : list of int, optional
        Shape indices to return (default: all shapes under the group).

    Returns
    -------
    ids : ndarray of int64, shape (n,)
        Shape indices (those set aside at level 1 are absent).
    Y : ndarray, shape (n, L, K)
        ``Y_i = Ybar_G ... Y_{i,g}``: shape functions -> latent functions of the group.
    Y_pinv : ndarray, shape (n, K, L)
    """
    members, Y, Yp = _node_maps(store, level, group)
    if level == 1:
        ids = members
        if shapes is not None:
            pos = {int(s): p for p, s in enumerate(ids)}
            sel = [pos[s] for s in shapes if s in pos]
            return ids[sel], Y[sel], Yp[sel]
        return ids, Y, Yp
    out_ids, out_Y, out_Yp = [], [], []
    for p, sub in enumerate(members):
        sid, sY, sYp = composed_maps(store, level - 1, int(sub), shapes)
        if len(sid) == 0:
            continue
        La = sY.shape[1]
        out_ids.append(sid)
        out_Y.append(np.einsum("ab,nbk->nak", Y[p][:, :La], sY))
        out_Yp.append(np.einsum("nkb,ba->nka", sYp, Yp[p][:La, :]))
    if not out_ids:
        L, K = Y.shape[1], store.meta["config"]["basis_size"]
        return np.empty(0, np.int64), np.empty((0, L, K)), np.empty((0, K, L))
    return np.concatenate(out_ids), np.concatenate(out_Y), np.concatenate(out_Yp)


def _member_dims(store: RunStore, level: int, group: int) -> np.ndarray:
    """Latent dimensions of the members (level-1 groups' latent spaces) of a group."""
    subs = store.meta["hierarchy"]["levels"][level - 1][group]
    dims = []
    for g in subs:
        m = store.marker(level_path(level - 1, g))
        if m is None:
            raise FmapflowError(f"{level_path(level - 1, g)} is not finished")
        dims.append(int(m["summary"]["latent_dim"]))
    return np.asarray(dims, dtype=np.int64)


def _group_of_shape(store: RunStore) -> dict[int, int]:
    return {s: g for g, mem in enumerate(store.meta["hierarchy"]["levels"][0]) for s in mem}


# -- upper levels: (12) and the latent-space solve --------------------------------------
def init_tasks(edges) -> dict[int, list[int]]:
    """Inter-latent work of an upper-level group by task: member ``a`` -> the partners
    ``b > a`` of its edges.  Each unordered edge is one task's, which solves (12) in both
    directions from the same matched shape pairs."""
    out: dict[int, set[int]] = {}
    for a, b in edges:
        a, b = int(a), int(b)
        if a != b:
            out.setdefault(min(a, b), set()).add(max(a, b))
    return {a: sorted(bs) for a, bs in sorted(out.items())}


@worker_task
def interlatent_task(
    store_path: str, level: int, group: int, member: int, neighbors: list[int], config: dict,
    *deps: Any,
) -> dict[str, Any]:
    """Inter-latent initial maps (12) between member ``member`` of an upper-level group and
    each of its ``neighbors`` (positions in the group's member list, see :func:`init_tasks`),
    in both directions, from ``config.interlatent_pairs`` random shape pairs per edge
    matched once.  Writes ``levels/<level>/<group>/init/<member>``."""
    from ..maps.initial import prepare_matching
    from ..network.interlatent import interlatent_map

    store = RunStore(store_path, mode="r+")
    node = init_path(level, group, member)
    done = store.finished(node)
    if done is not None:
        return {"status": "skipped", "node": node, **done.get("summary", {})}
    t0 = time.perf_counter()
    cfg = Config(**config)
    h = store.meta["hierarchy"]
    sub_groups = h["levels"][level - 1][group]  # level-(level-1) group ids of the members
    rng = np.random.default_rng([cfg.seed, level, group, member])
    g_of = _group_of_shape(store)
    cache: dict[int, Any] = {}
    groups = _Level1Cache(store)

    def shape_data(s: int):
        """(basis, samples, matching data) of representative shape s."""
        if s not in cache:
            shape, b, smp = groups.representative(g_of[s], s)
            md = (groups.rigid_data(g_of[s], s, shape, smp, cfg.matcher)
                  if cfg.matcher in ("rigid", "upright") else None)
            if md is None:
                big = None
                if cfg.matcher == "spectral":
                    big = compute_basis(shape, k=max(SPECTRAL_BASIS, cfg.basis_size),
                                        seed=cfg.seed, knn=cfg.knn,
                                        max_points=cfg.basis_points)
                md = prepare_matching(shape, smp, matcher=cfg.matcher, basis=big,
                                      seed=cfg.seed)
            cache[s] = (b, smp, md)
        return cache[s]

    def side(pos: int):
        reps = _representatives(store, level - 1, int(sub_groups[pos]), cfg)
        return composed_maps(store, level - 1, int(sub_groups[pos]), reps)

    def solve(A, B, Dm):
        res = interlatent_map(np.stack(A), np.stack(B), np.stack(Dm), tol=INTERLATENT_TOL)
        X = np.zeros((Lmax, Lmax))
        X[: res.X.shape[0], : res.X.shape[1]] = _contract(res.X)
        return X, res

    src_ids, src_Y, src_Yp = side(member)
    Lmax = int(_member_dims(store, level, group).max())
    X_out, edges, stats = [], [], []
    for nb in neighbors:
        dst_ids, dst_Y, dst_Yp = side(nb)
        pp = [(a, b) for a in range(len(src_ids)) for b in range(len(dst_ids))]
        if len(pp) > cfg.interlatent_pairs:
            sel = rng.choice(len(pp), cfg.interlatent_pairs, replace=False)
            pp = [pp[k] for k in np.sort(sel)]
        # one match call over the sampled pairs (shapes indexed locally)
        local = sorted({int(src_ids[a]) for a, _ in pp} | {int(dst_ids[b]) for _, b in pp})
        loc = {s: k for k, s in enumerate(local)}
        data = [shape_data(s) for s in local]
        pairs = np.array([[loc[int(src_ids[a])], loc[int(dst_ids[b])]] for a, b in pp])
        t1 = time.perf_counter()
        matches = match_samples([d[2] for d in data], pairs)
        t_match = time.perf_counter() - t1
        fwd: tuple[list, list, list] = ([], [], [])
        bwd: tuple[list, list, list] = ([], [], [])
        for (a, b), (li, lj), img in zip(pp, pairs, matches, strict=True):
            bi, smp_i, _ = data[li]
            bj, _, _ = data[lj]
            img = np.asarray(img)
            keep = img >= 0  # unreliable matches are left out in both directions
            if not keep.any():
                continue
            src_pts, dst_pts = np.asarray(smp_i)[keep], img[keep]
            C, D = point_correspondences(bi, bj, src_pts, dst_pts)
            fwd[0].append(dst_Yp[b])       # (K, L_nb)
            fwd[1].append(src_Y[a] @ C)     # (L_member, m)
            fwd[2].append(D)
            C, D = point_correspondences(bj, bi, dst_pts, src_pts)
            bwd[0].append(src_Yp[a])
            bwd[1].append(dst_Y[b] @ C)
            bwd[2].append(D)
        for edge, (A, B, Dm) in (((member, nb), fwd), ((nb, member), bwd)):
            m_max = max(x.shape[1] for x in Dm)
            B = [np.pad(x, ((0, 0), (0, m_max - x.shape[1]))) for x in B]
            Dm = [np.pad(x, ((0, 0), (0, m_max - x.shape[1]))) for x in Dm]
            X, res = solve(A, B, Dm)
            X_out.append(X)
            edges.append(edge)
            stats.append({"edge": list(edge), "objective": res.objective,
                          "iterations": res.iterations, "match_seconds": t_match / 2,
                          "solve_seconds": res.seconds})
    summary = {"level": level, "group": group, "member": member, "edges": len(edges),
               "seconds": time.perf_counter() - t0, "worker": _worker_name(), "stats": stats}
    store.write_node(
        node,
        {"edges": np.asarray(edges, dtype=np.int64).reshape(-1, 2),
         "X": np.asarray(X_out).reshape(-1, Lmax, Lmax)},
        {"summary": summary},
    )
    return {"status": "computed", "node": node, **summary}


def keep_member_spaces(
    Y: np.ndarray, dims: np.ndarray, *, weak: float = KEEP_WEAK
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Make every member's latent space embed into the group's, keeping what (7) dropped.

    At an upper level the "shapes" are latent spaces of whole groups.  A latent function
    present in one group only has no off-diagonal data in (7), so the trace norm shrinks
    it and (9) drops it: the maps *within* that group would then lose it when composed
    through the top (measured: 0.83 -> 0.79 of points within 0.10 on generated chairs).
    Such a function is still a latent function of the collection, present on that group's
    shapes only (the partial-similarity case of the paper), so every direction of member
    k's space that ``Ybar_k`` maps with gain below ``weak`` gets a latent row of its own,
    zero on the other members.  Each ``Ybar_k`` then has full column rank and the maps
    within a group pass through the top unchanged.

    Parameters
    ----------
    Y : ndarray, shape (n, L, Kmax)
        ``Ybar_k`` from (8); member k uses the first ``dims[k]`` columns.
    dims : ndarray of int, shape (n,)

    Returns
    -------
    Y : ndarray, shape (n, L + R, Kmax)
    Y_pinv : ndarray, shape (n, Kmax, L + R)
        Pseudo-inverses of the members' blocks.
    added : list of int
        Rows added per member (R in total).
    """
    n, L, Kmax = Y.shape
    extra = []
    for k in range(n):
        d = int(dims[k])
        _, s, Vt = np.linalg.svd(Y[k][:, :d], full_matrices=True)
        gain = np.zeros(d)
        gain[: s.size] = s
        extra.append(Vt[gain < weak])
    R = sum(len(e) for e in extra)
    out = np.zeros((n, L + R, Kmax))
    out[:, :L] = Y
    row = L
    for k, e in enumerate(extra):
        out[k, row: row + len(e), : int(dims[k])] = e
        row += len(e)
    pinv = np.stack([np.linalg.pinv(y, rcond=PINV_RCOND) for y in out])
    return out, pinv, [len(e) for e in extra]


@worker_task
def solve_latent_group(
    store_path: str, level: int, group: int, config: dict, *deps: Any
) -> dict[str, Any]:
    """Single-level algorithm on the latent spaces of an upper-level group: (7) with the
    inter-latent maps as correspondences (C = I, D = Xbar_kl^init), then (8).
    Writes ``levels/<level>/<group>`` (``Y``: ``Ybar_{k,G}``)."""
    store = RunStore(store_path, mode="r+")
    node = level_path(level, group)
    done = store.finished(node)
    if done is not None:
        return {"status": "skipped", "node": node, **done.get("summary", {})}
    t0 = time.perf_counter()
    cfg = Config(**config)
    h = store.meta["hierarchy"]
    sub_groups = h["levels"][level - 1][group]
    n = len(sub_groups)
    dims = _member_dims(store, level, group)
    Lmax = int(dims.max())
    if n == 1:
        L = int(dims[0])
        Y = np.eye(L, Lmax)[None]
        Yp = np.eye(Lmax, L)[None]
        stats: dict[str, Any] = {"pairs": 0}
    else:
        pairs, Cs, Ds = [], [], []
        for k in init_tasks(h["edges"][level - 1][group]):
            d = store.read(init_path(level, group, k), "edges", "X")
            for (a, b), X in zip(d["edges"], d["X"], strict=True):
                pairs.append((int(a), int(b)))
                # the latent basis of member a itself (zero beyond its dimension)
                Cs.append(np.diag((np.arange(Lmax) < dims[a]).astype(float)))
                Ds.append(X)
        C = np.stack(Cs)
        D = np.stack(Ds)
        corr = PairCorrespondences.from_arrays(
            np.asarray(pairs), C, D, basis_sizes=dims, source=node
        )
        t1 = time.perf_counter()
        rec = recover_maps(corr, tol=UPPER_LEVEL_TOL)
        t2 = time.perf_counter()
        lat = extract_latent(rec.X, corr.basis_sizes, sigma_cut=cfg.sigma_cut, mu=cfg.mu,
                             tol=EXTRACTION_TOL)
        t3 = time.perf_counter()
        Y, Yp, added = keep_member_spaces(lat.Y, dims)
        stats = {"pairs": len(pairs), "recovery_seconds": t2 - t1,
                 "recovery_iterations": int(rec.iterations), "extraction_seconds": t3 - t2,
                 "shared_latent_dim": int(lat.Y.shape[1]), "kept_member_functions": added}
    summary = {"level": level, "group": group, "n": n, "latent_dim": int(Y.shape[1]),
               "seconds": time.perf_counter() - t0, "worker": _worker_name(), **stats}
    store.write_node(
        node,
        {"members": np.asarray(sub_groups, dtype=np.int64), "Y": Y, "Y_pinv": Yp},
        {"summary": summary},
    )
    return {"status": "computed", "node": node, **summary}


# -- the network: composition (10) ------------------------------------------------------
@worker_task
def compose_batch(store_path: str, batch: int, shapes: list[int], *deps: Any) -> dict[str, Any]:
    """Compose ``Y_i`` in the unified latent space for a batch of shapes (10).
    Writes ``network/<batch>``."""
    store = RunStore(store_path, mode="r+")
    node = network_path(batch)
    done = store.finished(node)
    if done is not None:
        return {"status": "skipped", "node": node, **done.get("summary", {})}
    t0 = time.perf_counter()
    top = len(store.meta["hierarchy"]["levels"])
    ids, Y, _ = composed_maps(store, top, 0, shapes)
    # Y_i^+ is the pseudo-inverse of the composed Y_i (as in (6)); the product of the
    # per-level pseudo-inverses is one only approximately, and the exact one makes the
    # composed network cycle-consistent.
    Yp = np.stack([np.linalg.pinv(y, rcond=PINV_RCOND) for y in Y]) if len(Y) else _
    order = np.argsort(ids, kind="stable")
    summary = {"batch": batch, "n": int(len(ids)), "latent_dim": int(Y.shape[1]),
               "seconds": time.perf_counter() - t0, "worker": _worker_name()}
    store.write_node(
        node, {"members": ids[order], "Y": Y[order], "Y_pinv": Yp[order]}, {"summary": summary}
    )
    return {"status": "computed", "node": node, **summary}
