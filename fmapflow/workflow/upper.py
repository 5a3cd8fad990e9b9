"""Upper levels of the hierarchy: inter-latent maps (12) and latent-space solves (7)+(8).

At level l > 1 the "shapes" are the latent spaces of the groups of level l - 1.
``interlatent_task`` solves (12) for the edges of one member of an upper-level group from
matched representative shape pairs; ``solve_latent_group`` runs the single-level algorithm
(:func:`fmapflow.network.solve.solve_single_level`) on the member spaces with the
inter-latent maps as correspondences (C = I, D = Xbar_kl^init).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..config import Config
from ..errors import FmapflowError
from ..geometry.mesh import shape_from_arrays
from ..maps.functional import point_correspondences
from ..maps.initial import match_samples, prepare_matching
from ..maps.matcher import MatchData
from ..maps.registry import get_matcher
from ..network.data import PairCorrespondences
from ..network.interlatent import interlatent_map
from ..network.refine import refine_members
from ..network.solve import solve_single_level
from .allocator import worker_task
from .compose import PINV_RCOND, composed_maps
from .level1 import (
    EXTRACTION_TOL,
    choose,
    network_basis,
    pad_columns,
    refinement_points,
    reps_count,
    worker_name,
)
from .schema import INIT, UPPER, init_path, level_path
from .store import RunStore, open_task
from .stored import StoredBasis

__all__ = ["init_tasks", "interlatent_task", "keep_member_spaces", "solve_latent_group"]

# Accuracy of the inter-latent problems (12): an initialization, but still certified to
# be within this relative gap of the optimum (the CVXPY check of the tests is 1e-4).
INTERLATENT_TOL = 1e-4

# Stopping tolerance of (7) on latent spaces.  The upper-level solve is one serial task
# (the speed-up's bound); 1e-3 about halves its ADMM iterations against the default 1e-4
# and moves X by under 1 %.
UPPER_LEVEL_TOL = 1e-3

# Directions of a member's latent space that the upper level maps with less gain than
# this get a latent function of their own (see keep_member_spaces).
KEEP_WEAK = 0.5


def _contract(X: np.ndarray) -> np.ndarray:
    """Clip the singular values of an inter-latent map at 1.

    Latent bases are (softly) orthonormal, so a map between latent spaces is at most an
    isometry.  Directions of a source latent space that none of the sampled shape pairs
    excites are undetermined in (12) (the latent dimension exceeds K, so each shape sees
    only a K-dimensional slice) and come out with arbitrary gains (well above 1), which
    then dominate sigma_max in (9) at the next level and cut real latent functions.
    """
    U, s, Vt = np.linalg.svd(X, full_matrices=False)
    return (U * np.minimum(s, 1.0)) @ Vt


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


def _representatives(store: RunStore, level: int, group: int, cfg: Config) -> list[int]:
    """Shape indices a group's side of (12) samples from: the level-1 representatives, or
    a seeded choice among those of its sub-groups."""
    h = store.meta["hierarchy"]
    if level == 1:
        d = store.read(level_path(1, group), "members", "reps")
        return [int(d["members"][p]) for p in d["reps"]]
    pool = [s for g in h["levels"][level - 1][group]
            for s in _representatives(store, level - 1, g, cfg)]
    return [pool[k] for k in choose(len(pool), reps_count(cfg), [cfg.seed, level, group])]


class _Level1Cache:
    """Level-1 node arrays read once per task (each group's representatives are used by
    many edges of an inter-latent task; reading them per shape re-decompressed whole
    chunks)."""

    NAMES = ("members", "reps", "rep_offsets", "rep_vertices", "rep_faces", "offsets",
             "evecs", "evals", "samples")

    def __init__(self, store: RunStore, matcher, cfg: Config):
        self.store = store
        self.matcher = matcher
        self.cfg = cfg
        self.group_of = _group_of_shape(store)
        self.shapes: dict[int, tuple] = {}
        # the matcher's stored per-shape data of the representatives (absent in stores
        # of older versions, or for matchers that keep none)
        self.prefix = (None if matcher.stored_prefix is None
                       else f"rep_{matcher.stored_prefix}")
        self.nodes: dict[int, dict[str, np.ndarray]] = {}

    def node(self, group: int) -> dict[str, np.ndarray]:
        if group not in self.nodes:
            path = level_path(1, group)
            d = self.store.read(path, *self.NAMES)
            if self.prefix is not None:
                names = [n for n in self.store.array_names(path) if n.startswith(self.prefix)]
                d.update(self.store.read(path, *names))
            self.nodes[group] = d
        return self.nodes[group]

    def _position(self, d, shape: int) -> tuple[int, int]:
        pos = int(np.flatnonzero(d["members"] == shape)[0])
        return pos, int(np.flatnonzero(d["reps"] == pos)[0])

    def match_data(self, group: int, shape: int, mesh, samples) -> MatchData | None:
        """Stored matching data of a representative, or None if not stored (or stored
        without what the matcher needs)."""
        if self.prefix is None:
            return None
        d = self.node(group)
        arrays = {n[len(self.prefix):]: v for n, v in d.items() if n.startswith(self.prefix)}
        if not arrays:
            return None
        _, k = self._position(d, shape)
        payload = self.matcher.from_arrays(arrays, k, mesh, samples)
        if payload is None:
            return None
        return MatchData(shape_id=mesh.id, matcher=self.matcher.name,
                         samples=np.asarray(samples, dtype=np.int64), payload=payload,
                         n_vertices=mesh.n_vertices, area=float(mesh.area))

    def shape_data(self, s: int):
        """(stored basis, samples, matching data) of representative shape s (cached)."""
        if s not in self.shapes:
            g = self.group_of[s]
            shape, b, smp = self.representative(g, s)
            md = self.match_data(g, s, shape, smp)
            if md is None:
                big = (network_basis(shape, self.cfg, self.matcher)[1]
                       if self.matcher.basis_size is not None else None)
                md = prepare_matching(shape, smp, matcher=self.matcher.name, basis=big,
                                      seed=self.cfg.seed)
            self.shapes[s] = (b, smp, md)
        return self.shapes[s]

    def representative(self, group: int, shape: int):
        """(mesh, stored basis, samples) of a representative shape of a level-1 group."""
        d = self.node(group)
        pos, k = self._position(d, shape)
        (v0, f0), (v1, f1) = d["rep_offsets"][k], d["rep_offsets"][k + 1]
        mesh = shape_from_arrays(d["rep_vertices"][v0:v1], d["rep_faces"][f0:f1],
                                 shape_id=self.store.meta["shapes"]["ids"][shape])
        o0, o1 = int(d["offsets"][pos]), int(d["offsets"][pos + 1])
        basis = StoredBasis(evecs=np.asarray(d["evecs"][o0:o1], dtype=np.float64),
                            evals=np.asarray(d["evals"][pos]))
        return mesh, basis, np.asarray(d["samples"][pos])


# -- upper levels: (12) and the latent-space solve --------------------------------------
def _edge_problems(groups: _Level1Cache, pp, src, dst):
    """The data of (12) in both directions of one edge, from the matched shape pairs.

    ``pp`` lists (a, b) positions into ``src`` and ``dst``, each ``(ids, Y, Y_pinv)`` of a
    side's representatives (composed maps (10) into its latent space).  Returns ``fwd``,
    ``bwd``: lists (A, B, D) with A = Y_b^+ (K, L_to), B = Y_a C (L_from, m), D (K, m).
    """
    src_ids, src_Y, src_Yp = src
    dst_ids, dst_Y, dst_Yp = dst
    # one match call over the sampled pairs (shapes indexed locally)
    local = sorted({int(src_ids[a]) for a, _ in pp} | {int(dst_ids[b]) for _, b in pp})
    loc = {s: k for k, s in enumerate(local)}
    data = [groups.shape_data(s) for s in local]
    pairs = np.array([[loc[int(src_ids[a])], loc[int(dst_ids[b])]] for a, b in pp])
    matches = match_samples([d[2] for d in data], pairs)
    fwd: tuple[list, list, list] = ([], [], [])
    bwd: tuple[list, list, list] = ([], [], [])
    # the sample correspondences determine K = basis_size functions (60 samples cannot
    # fit a refined network's 60): (12) is posed on the first K of them, where the
    # relation A X B = D holds as well (the refinement of the upper level does the rest)
    k = groups.cfg.basis_size
    for (a, b), (li, lj), img in zip(pp, pairs, matches, strict=True):
        bi, smp_i, _ = data[li]
        bj, _, _ = data[lj]
        bi, bj = bi.truncated(k), bj.truncated(k)
        img = np.asarray(img)
        keep = img >= 0  # unreliable matches are left out in both directions
        if not keep.any():
            continue
        src_pts, dst_pts = np.asarray(smp_i)[keep], img[keep]
        C, D = point_correspondences(bi, bj, src_pts, dst_pts)
        fwd[0].append(dst_Yp[b][:k])       # (K, L_nb)
        fwd[1].append(src_Y[a][:, :k] @ C)  # (L_member, m)
        fwd[2].append(D)
        C, D = point_correspondences(bj, bi, dst_pts, src_pts)
        bwd[0].append(src_Yp[a][:k])
        bwd[1].append(dst_Y[b][:, :k] @ C)
        bwd[2].append(D)
    return fwd, bwd


def _solve_edge(A, B, Dm, Lmax: int):
    """(12) for one direction of an edge: the contracted map, zero-padded to Lmax."""
    B, Dm = pad_columns(B), pad_columns(Dm)
    res = interlatent_map(np.stack(A), np.stack(B), np.stack(Dm), tol=INTERLATENT_TOL)
    X = np.zeros((Lmax, Lmax))
    X[: res.X.shape[0], : res.X.shape[1]] = _contract(res.X)
    return X, res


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
    node = init_path(level, group, member)
    store, skipped = open_task(store_path, node)
    if skipped is not None:
        return skipped
    t0 = time.perf_counter()
    cfg = Config(**config)
    h = store.meta["hierarchy"]
    sub_groups = h["levels"][level - 1][group]  # level-(level-1) group ids of the members
    rng = np.random.default_rng([cfg.seed, level, group, member])
    groups = _Level1Cache(store, get_matcher(cfg.matcher), cfg)

    def side(pos: int):
        reps = _representatives(store, level - 1, int(sub_groups[pos]), cfg)
        return composed_maps(store, level - 1, int(sub_groups[pos]), reps)

    src = side(member)
    Lmax = int(_member_dims(store, level, group).max())
    X_out, edges, stats = [], [], []
    for nb in neighbors:
        dst = side(nb)
        pp = [(a, b) for a in range(len(src[0])) for b in range(len(dst[0]))]
        if len(pp) > cfg.interlatent_pairs:
            sel = rng.choice(len(pp), cfg.interlatent_pairs, replace=False)
            pp = [pp[k] for k in np.sort(sel)]
        t1 = time.perf_counter()
        fwd, bwd = _edge_problems(groups, pp, src, dst)
        t_match = time.perf_counter() - t1
        for edge, (A, B, Dm) in (((member, nb), fwd), ((nb, member), bwd)):
            X, res = _solve_edge(A, B, Dm, Lmax)
            X_out.append(X)
            edges.append(edge)
            stats.append({"edge": list(edge), "objective": res.objective,
                          "iterations": res.iterations, "match_seconds": t_match / 2,
                          "solve_seconds": res.seconds})
    summary = {"level": level, "group": group, "member": member, "edges": len(edges),
               "seconds": time.perf_counter() - t0, "worker": worker_name(), "stats": stats}
    store.write_node(
        node, INIT,
        {"edges": np.asarray(edges, dtype=np.int64).reshape(-1, 2),
         "X": np.asarray(X_out).reshape(-1, Lmax, Lmax)},
        {"summary": summary},
    )
    return {"status": "computed", "node": node, "redone": store.redo_reason, **summary}


def keep_member_spaces(
    Y: np.ndarray, dims: np.ndarray, *, weak: float = KEEP_WEAK
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Make every member's latent space embed into the group's, keeping what (7) dropped.

    At an upper level the "shapes" are latent spaces of whole groups.  A latent function
    present in one group only has no off-diagonal data in (7), so the trace norm shrinks
    it and (9) drops it: the maps *within* that group would then lose it when composed
    through the top, and their accuracy would drop.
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


def refine_upper(store: RunStore, level: int, group: int, Yp: np.ndarray, cfg: Config):
    """Consistent refinement across the members of an upper-level group
    (:func:`fmapflow.network.refine.refine_members`): point maps between representatives
    of different members, ``cfg.refine_knn`` partners each (both directions)."""
    t0 = time.perf_counter()
    sub_groups = store.meta["hierarchy"]["levels"][level - 1][group]
    cache = _Level1Cache(store, get_matcher(cfg.matcher), cfg)
    evecs, pinvs, owner = [], [], []
    for k, sub in enumerate(sub_groups):
        reps = _representatives(store, level - 1, int(sub), cfg)
        ids, _, rYp = composed_maps(store, level - 1, int(sub), reps)
        for s, yp in zip(ids, rYp, strict=True):
            mesh, basis, _ = cache.representative(cache.group_of[int(s)], int(s))
            evecs.append(basis.evecs[refinement_points(mesh, cfg)])
            pinvs.append(yp)
            owner.append(k)
    owner = np.asarray(owner)
    rng = np.random.default_rng([cfg.seed, level, group, 7])
    pairs = set()
    for a in range(len(owner)):
        others = np.flatnonzero(owner != owner[a])
        for b in rng.choice(others, min(max(cfg.refine_knn, 1), len(others)), replace=False):
            pairs |= {(a, int(b)), (int(b), a)}
    pairs = np.array(sorted(pairs), dtype=np.int64)
    Ybar, Ybar_pinv, residuals = refine_members(
        evecs, pinvs, owner, Yp, pairs, latent_dim=cfg.network_size)
    return Ybar, Ybar_pinv, {"representatives": len(owner), "pairs": int(len(pairs)),
                             "disagreement": residuals,
                             "seconds": time.perf_counter() - t0}


@worker_task
def solve_latent_group(
    store_path: str, level: int, group: int, config: dict, *deps: Any
) -> dict[str, Any]:
    """Single-level algorithm on the latent spaces of an upper-level group: (7) with the
    inter-latent maps as correspondences (C = I, D = Xbar_kl^init), then (8).
    Writes ``levels/<level>/<group>`` (``Y``: ``Ybar_{k,G}``)."""
    node = level_path(level, group)
    store, skipped = open_task(store_path, node)
    if skipped is not None:
        return skipped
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
        res = solve_single_level(corr, tol=UPPER_LEVEL_TOL, sigma_cut=cfg.sigma_cut,
                                 mu=cfg.mu, extraction_tol=EXTRACTION_TOL)
        Y, Yp, added = keep_member_spaces(res.Y, dims)
        r = res.report
        stats = {"pairs": len(pairs), "recovery_seconds": r["recovery_seconds"],
                 "recovery_iterations": r["recovery_iterations"],
                 "extraction_seconds": r["extraction_seconds"],
                 "shared_latent_dim": int(res.Y.shape[1]), "kept_member_functions": added}
        if cfg.refining:
            Y, Yp, stats["refine"] = refine_upper(store, level, group, Yp, cfg)
    summary = {"level": level, "group": group, "n": n, "latent_dim": int(Y.shape[1]),
               "seconds": time.perf_counter() - t0, "worker": worker_name(), **stats}
    store.write_node(
        node, UPPER,
        {"members": np.asarray(sub_groups, dtype=np.int64), "Y": Y, "Y_pinv": Yp},
        {"summary": summary},
    )
    return {"status": "computed", "node": node, "redone": store.redo_reason, **summary}


