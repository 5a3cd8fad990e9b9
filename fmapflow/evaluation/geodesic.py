"""Geodesic distances on triangle meshes, for the Kim et al. 2011 evaluation protocol.

Three methods, all returning distances from a few source vertices to every vertex:

``"edges"``
    Dijkstra on the mesh edge graph (:func:`mesh_graph_geodesics`).  Paths are restricted to
    edges, so distances overestimate the true geodesic (on a unit icosphere by ~7 % on
    average, up to ~23 %; 3-4 % in the median on the SHREC'07 meshes).
``"unfolded"`` (default)
    Dijkstra on the edge graph plus, for every interior edge, the "face-diagonal" edge
    joining the two opposite vertices, weighted by its length in the planar unfolding of
    the two triangles (when the quadrilateral is convex, so the straight segment stays on
    the surface).  Still an upper bound of the mesh's geodesic distance: ~1.5 % mean
    error on a unit icosphere (p95 2.8 %, max 5 %), more on meshes of long thin
    triangles.  Robust on any mesh, and well below the 0.01 threshold step of the Kim
    curves.
``"heat"``
    The heat method of Crane, Weischedel and Wardetzky 2013 (:func:`heat_geodesics`): one
    backward-Euler heat step, normalized gradient, Poisson solve, with the operators built
    on the *intrinsic Delaunay* triangulation (edge flips that keep the surface metric,
    Bobenko & Springborn 2007); without it, the plain cotan operators of the badly shaped
    SHREC'07 meshes give distances off by tens of percent.  Most accurate on well-shaped
    meshes (~1 % mean error on a unit icosphere, converging under refinement), but on the
    SHREC'07 meshes it deviates locally by up to 0.05-0.1 sqrt(area) (it even exceeds the
    "unfolded" upper bound by up to 0.056 sqrt(area)), so it is not the default.
    Computed by potpourri3d (geometry-central's solver: intrinsic Delaunay on a mollified
    intrinsic triangulation) when it is importable, else by the implementation here, kept
    as the fallback and reference.  Measured side by side (``benchmarks/bench_libraries.py``,
    exact MMP geodesics as reference): the same error on the icosphere and on SHREC'07
    meshes (potpourri3d 1-5 % lower), less than half on a lattice of ~160-degree triangles
    (0.010 against 0.023 mean relative error), and faster: 1.1-1.5x for all feature points
    of a SHREC'07 shape, 1.3-2.2x for one source (1.75x and 2.9x on a 2562-vertex sphere).

Accuracy on unit icospheres against great-circle distances is checked by the tests
(``tests/test_metrics.py``).  Vertices not connected to a source get ``inf``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from ..log import get_logger

__all__ = ["GEODESIC_METHODS", "geodesic_distances", "mesh_graph_geodesics", "heat_geodesics"]

log = get_logger(__name__)

GEODESIC_METHODS = ("unfolded", "heat", "edges")


def geodesic_distances(vertices, faces, sources, *, method: str = "unfolded") -> np.ndarray:
    """Geodesic distances from ``sources`` to all vertices with the chosen method.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like of int, shape (F, 3)
    sources : array_like of int, shape (s,)
        0-based source vertex indices.
    method : {"unfolded", "heat", "edges"}
        See the module docstring.  The default is the robust upper bound; its ~1-3 %
        error is far below the 0.01 threshold step of the Kim curves.

    Returns
    -------
    ndarray, shape (s, n)
        Row k holds the distances from ``sources[k]`` (0 at the source).
    """
    if method == "edges":
        return mesh_graph_geodesics(vertices, faces, sources)
    if method == "unfolded":
        return mesh_graph_geodesics(vertices, faces, sources, unfold=True)
    if method == "heat":
        return heat_geodesics(vertices, faces, sources)
    raise ValueError(f"unknown geodesic method {method!r}; choose one of {GEODESIC_METHODS}")


# --------------------------------------------------------------------------------------
# Mesh arrays and a halfedge structure (halfedge h = 3 f + k runs F[f, k] -> F[f, k+1])
# --------------------------------------------------------------------------------------


def _mesh_arrays(vertices, faces, sources):
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices must be (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and not np.issubdtype(F.dtype, np.integer)):
        raise ValueError(f"faces must be an integer (F, 3) array, got {F.shape} {F.dtype}")
    F = F.astype(np.int64)
    n = V.shape[0]
    if F.size and (F.min() < 0 or F.max() >= n):
        raise ValueError(f"faces index vertices outside 0..{n - 1}")
    if not np.isfinite(V).all():
        raise ValueError("vertices hold NaN or inf")
    src = np.atleast_1d(np.asarray(sources))
    if src.ndim != 1 or (src.size and not np.issubdtype(src.dtype, np.integer)):
        raise ValueError(f"sources must be a 1-D integer array, got {src.shape} {src.dtype}")
    src = src.astype(np.int64)
    if src.size and (src.min() < 0 or src.max() >= n):
        raise ValueError(f"sources must lie in 0..{n - 1}")
    # Faces repeating a vertex have no area and no interior: drop them.
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    return V, F, src


def _twins(F: np.ndarray, n: int) -> np.ndarray:
    """Twin of every halfedge, -1 on boundary, non-manifold or inconsistently oriented edges."""
    tail = F.ravel()
    head = F[:, [1, 2, 0]].ravel()
    fwd = tail * n + head
    rev = head * n + tail
    order = np.argsort(fwd, kind="stable")
    keys = fwd[order]
    uniq, counts = np.unique(keys, return_counts=True)
    dup = np.zeros(fwd.shape, dtype=bool)
    dup[order] = np.repeat(counts > 1, counts)
    pos = np.clip(np.searchsorted(keys, rev), 0, keys.size - 1)
    twin = np.where(keys[pos] == rev, order[pos], -1)
    # Only a unique opposite halfedge pair is an edge we can unfold across.
    bad = dup | (twin < 0)
    bad |= np.where(twin >= 0, dup[np.maximum(twin, 0)], True)
    twin[bad] = -1
    return twin


def _corner_geometry(L: np.ndarray):
    """Areas (F,) and corner cotangents (F, 3) from halfedge lengths ``L`` (F, 3).

    ``L[f, k]`` is the length of the edge from corner k to corner k+1; corner k is opposite
    the edge ``L[f, k+1]``.
    """
    a, b, c = L[:, 0], L[:, 1], L[:, 2]
    # Heron's formula in the numerically stable ordering (Kahan).
    s = np.sort(L, axis=1)[:, ::-1]
    x, y, z = s[:, 0], s[:, 1], s[:, 2]
    prod = (x + (y + z)) * (z - (x - y)) * (z + (x - y)) * (x + (y - z))
    area = 0.25 * np.sqrt(np.maximum(prod, 0.0))
    denom = 4.0 * np.maximum(area, 1e-300)
    cot = np.empty(L.shape)
    cot[:, 0] = (c * c + a * a - b * b) / denom  # corner 0: between edges 2 and 0
    cot[:, 1] = (a * a + b * b - c * c) / denom  # corner 1: between edges 0 and 1
    cot[:, 2] = (b * b + c * c - a * a) / denom  # corner 2: between edges 1 and 2
    # Degenerate triangles would give inf weights; cap them instead.
    return area, np.clip(cot, -1e8, 1e8)


def _halfedge_lengths(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)


# --------------------------------------------------------------------------------------
# Dijkstra
# --------------------------------------------------------------------------------------


def _unfolded_diagonals(F: np.ndarray, L: np.ndarray, twin: np.ndarray):
    """Opposite-vertex pairs across interior edges and their unfolded (planar) lengths."""
    h = np.flatnonzero((twin >= 0) & (np.arange(twin.size) < twin))
    t = twin[h]
    f1, k1 = np.divmod(h, 3)
    f2, k2 = np.divmod(t, 3)
    lab = L[f1, k1]
    lbc, lca = L[f1, (k1 + 1) % 3], L[f1, (k1 + 2) % 3]
    lad, ldb = L[f2, (k2 + 1) % 3], L[f2, (k2 + 2) % 3]
    c = F[f1, (k1 + 2) % 3]
    d = F[f2, (k2 + 2) % 3]
    ta = _angle(lab, lca, lbc) + _angle(lab, lad, ldb)  # total angle at a = tail of h
    tb = _angle(lab, lbc, lca) + _angle(lab, ldb, lad)  # total angle at b
    # Convex quadrilateral: the straight segment c-d crosses edge a-b inside the surface.
    ok = (ta < np.pi) & (tb < np.pi) & (c != d)
    lcd = np.sqrt(np.maximum(lca**2 + lad**2 - 2.0 * lca * lad * np.cos(ta), 0.0))
    return np.stack([c[ok], d[ok]], axis=1), lcd[ok]


def _angle(l1, l2, lopp):
    """Angle between sides l1 and l2 of a triangle whose third side is lopp."""
    cos = (l1 * l1 + l2 * l2 - lopp * lopp) / np.maximum(2.0 * l1 * l2, 1e-300)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def mesh_graph_geodesics(vertices, faces, sources, *, unfold: bool = False) -> np.ndarray:
    """Graph geodesics: Dijkstra from ``sources`` on the mesh edge graph.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like of int, shape (F, 3)
    sources : array_like of int, shape (s,)
        Only these rows are computed (cost O(s n log n)).
    unfold : bool
        Add the unfolded face-diagonal edges of adjacent triangle pairs (the
        ``"unfolded"`` method of the module docstring): more directions, smaller
        overestimate.

    Returns
    -------
    ndarray, shape (s, n)
        Upper bounds of the true geodesic distances; ``inf`` where unreachable.
    """
    V, F, src = _mesh_arrays(vertices, faces, sources)
    n = V.shape[0]
    if src.size == 0:
        return np.zeros((0, n))
    e = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), 1), axis=0)
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    if unfold and F.size:
        e2, w2 = _unfolded_diagonals(F, _halfedge_lengths(V, F), _twins(F, n))
        e, w = np.concatenate([e, e2]), np.concatenate([w, w2])
    # csgraph treats explicit zeros as missing edges: keep coincident vertices connected.
    w = np.maximum(w, np.finfo(float).tiny)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return np.atleast_2d(csgraph.dijkstra(G, directed=False, indices=src))


# --------------------------------------------------------------------------------------
# Intrinsic Delaunay triangulation and the heat method
# --------------------------------------------------------------------------------------


def _intrinsic_delaunay(F: np.ndarray, L: np.ndarray, twin: np.ndarray, *, max_flips: int):
    """Flip non-Delaunay interior edges intrinsically (edge lengths only).

    Returns new ``F`` (F, 3), ``L`` (F, 3) and the number of flips.  The vertex set and the
    surface metric are unchanged; only the triangulation (and hence the cotan operators)
    improves.  Edges whose flip would need a non-manifold configuration are left alone.
    """
    area, cot = _corner_geometry(L)
    h = np.flatnonzero((twin >= 0) & (np.arange(twin.size) < twin))
    t = twin[h]
    # cot of the corner opposite halfedge h = 3f + k is cot[f, (k + 2) % 3].
    w = cot[h // 3, (h % 3 + 2) % 3] + cot[t // 3, (t % 3 + 2) % 3]
    stack = h[w < -1e-12].tolist()
    if not stack:
        return F, L, 0

    Fl = F.tolist()
    Ll = L.tolist()
    tw = twin.tolist()
    flips = 0

    def cot_opp(hh):
        f, k = divmod(hh, 3)
        la, lb, lc = Ll[f][(k + 1) % 3], Ll[f][(k + 2) % 3], Ll[f][k]
        x, y, z = sorted((la, lb, lc), reverse=True)
        prod = (x + (y + z)) * (z - (x - y)) * (z + (x - y)) * (x + (y - z))
        ar = 0.25 * math.sqrt(prod) if prod > 0 else 0.0
        return (la * la + lb * lb - lc * lc) / (4.0 * ar) if ar > 0 else -1e8

    def angle(l1, l2, lopp):
        cos = (l1 * l1 + l2 * l2 - lopp * lopp) / max(2.0 * l1 * l2, 1e-300)
        return math.acos(min(1.0, max(-1.0, cos)))

    while stack and flips < max_flips:
        hh = stack.pop()
        tt = tw[hh]
        if tt < 0 or cot_opp(hh) + cot_opp(tt) >= -1e-12:
            continue
        f1, k1 = divmod(hh, 3)
        f2, k2 = divmod(tt, 3)
        h1, h2 = 3 * f1 + (k1 + 1) % 3, 3 * f1 + (k1 + 2) % 3
        t1, t2 = 3 * f2 + (k2 + 1) % 3, 3 * f2 + (k2 + 2) % 3
        outer = (tw[h1], tw[h2], tw[t1], tw[t2])
        inner = {hh, h1, h2, tt, t1, t2}
        if any(o in inner for o in outer):
            continue  # a degree-2 vertex or similar: leave this edge as it is
        a, b, c = Fl[f1][k1], Fl[f1][(k1 + 1) % 3], Fl[f1][(k1 + 2) % 3]
        d = Fl[f2][(k2 + 2) % 3]
        lab, lbc, lca = Ll[f1][k1], Ll[f1][(k1 + 1) % 3], Ll[f1][(k1 + 2) % 3]
        lad, ldb = Ll[f2][(k2 + 1) % 3], Ll[f2][(k2 + 2) % 3]
        theta = angle(lab, lca, lbc) + angle(lab, lad, ldb)
        lcd = math.sqrt(max(lca * lca + lad * lad - 2.0 * lca * lad * math.cos(theta), 0.0))
        # New faces (c, a, d) and (d, b, c); corner 0 of each starts the reused edges.
        Fl[f1] = [c, a, d]
        Fl[f2] = [d, b, c]
        Ll[f1] = [lca, lad, lcd]
        Ll[f2] = [ldb, lbc, lcd]
        new = (3 * f2 + 1, 3 * f1 + 0, 3 * f1 + 1, 3 * f2 + 0)  # b->c, c->a, a->d, d->b
        for nh, o in zip(new, outer, strict=True):
            tw[nh] = o
            if o >= 0:
                tw[o] = nh
        tw[3 * f1 + 2], tw[3 * f2 + 2] = 3 * f2 + 2, 3 * f1 + 2
        flips += 1
        stack.extend(o for o in outer if o >= 0)
    if stack and flips >= max_flips:
        log.warning("intrinsic Delaunay flips stopped at the cap of %d", max_flips)
    return np.array(Fl, dtype=np.int64), np.array(Ll, dtype=float), flips


def _spd_solver(A):
    """Sparse LU for a symmetric positive definite matrix (symmetric ordering, diagonal
    pivots: several times less fill and faster solves than SuperLU's defaults)."""
    lu = splu(
        sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}
    )
    return lu.solve


def have_potpourri3d() -> bool:
    """Whether potpourri3d (geometry-central's heat method) is importable."""
    try:  # imported only to probe for it
        import potpourri3d  # noqa: F401
    except ImportError:
        return False
    return True


def heat_geodesics(
    vertices,
    faces,
    sources,
    *,
    t_factor: float = 1.0,
    intrinsic_delaunay: bool = True,
    backend: str = "auto",
) -> np.ndarray:
    """Geodesic distances by the heat method (Crane, Weischedel, Wardetzky 2013).

    For each source s: solve ``(M + t S) u = e_s`` (one implicit heat step, S the cotan
    stiffness matrix, M the lumped mass), take the per-face gradient of u, normalize it to
    ``X = -grad u / |grad u|``, and solve the Poisson equation ``S phi = -div X``; phi is
    shifted so that ``phi(s) = 0``.  Both matrices are factorized once and all sources are
    solved together.  Everything is computed from edge lengths, on the intrinsic Delaunay
    triangulation by default.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like of int, shape (F, 3)
    sources : array_like of int, shape (s,)
    t_factor : float
        Diffusion time ``t = t_factor * h**2``, h the mean edge length (Crane et al.'s
        default is 1).
    intrinsic_delaunay : bool
        Flip to the intrinsic Delaunay triangulation first (recommended: on meshes with
        obtuse triangles the plain cotan operators are not monotone and the result can be
        off by tens of percent).  Boundary and non-manifold edges are never flipped.
    backend : {"fmapflow", "potpourri3d", "auto"}
        ``"fmapflow"``: the implementation in this module (the reference).
        ``"potpourri3d"``: geometry-central's ``MeshHeatMethodDistanceSolver`` (its
        ``use_robust`` intrinsic triangulation for ``intrinsic_delaunay``, ``t_coef`` for
        ``t_factor``: the same method, one solve per source; component handling as here).
        ``"auto"`` (default): potpourri3d if importable, else fmapflow.

    Returns
    -------
    ndarray, shape (s, n)
        Distances (>= 0, exactly 0 at the source); ``inf`` on mesh components that do not
        contain the source.
    """
    V, F, src = _mesh_arrays(vertices, faces, sources)
    n = V.shape[0]
    if backend == "auto":
        backend = "potpourri3d" if have_potpourri3d() else "fmapflow"
    if backend not in ("fmapflow", "potpourri3d"):
        raise ValueError(f"unknown heat-method backend {backend!r}")
    if src.size == 0:
        return np.zeros((0, n))
    if F.shape[0] == 0:
        out = np.full((src.size, n), np.inf)
        out[np.arange(src.size), src] = 0.0
        return out
    if backend == "potpourri3d":
        return _pp3d_heat(V, F, src, t_factor=t_factor, robust=intrinsic_delaunay)
    return _heat_fmapflow(V, F, src, t_factor=t_factor, intrinsic_delaunay=intrinsic_delaunay)


def _pp3d_heat(V, F, src, *, t_factor: float, robust: bool) -> np.ndarray:
    """:func:`heat_geodesics` by potpourri3d on checked arrays (:func:`_mesh_arrays`)."""
    import potpourri3d as pp3d  # optional back-end: only this path needs it

    n = V.shape[0]
    # potpourri3d wants every vertex in a face: solve on the referenced ones only.
    used = np.unique(F)
    local = np.full(n, -1, dtype=np.int64)
    local[used] = np.arange(used.size)
    solver = pp3d.MeshHeatMethodDistanceSolver(
        np.ascontiguousarray(V[used], dtype=np.float64), np.ascontiguousarray(local[F]),
        t_coef=float(t_factor), use_robust=bool(robust),
    )
    # potpourri3d gives finite values on components without the source: mark them inf.
    comp_graph = sp.coo_matrix(
        (np.ones(F.size), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n)
    )
    _, comp = csgraph.connected_components(comp_graph, directed=False)
    out = np.full((src.size, n), np.inf)
    for c, s in enumerate(src):
        if local[s] >= 0:
            d = np.asarray(solver.compute_distance(int(local[s])), dtype=float)
            out[c, used] = np.maximum(d, 0.0)
            out[c, comp != comp[s]] = np.inf
        out[c, s] = 0.0
    return out


def _heat_fmapflow(V, F, src, *, t_factor: float, intrinsic_delaunay: bool) -> np.ndarray:
    """:func:`heat_geodesics` implemented here, on checked non-empty arrays."""
    n = V.shape[0]
    L = _halfedge_lengths(V, F)
    h = float(L.mean())
    comp_graph = sp.coo_matrix(
        (np.ones(F.size), (F.ravel(), F[:, [1, 2, 0]].ravel())), shape=(n, n)
    )
    if intrinsic_delaunay:
        F, L, flips = _intrinsic_delaunay(F, L, _twins(F, n), max_flips=50 * F.shape[0])
        log.debug("heat geodesics: %d intrinsic edge flips", flips)
    area, cot = _corner_geometry(L)

    # Cotan stiffness S (PSD, rows sum to 0); corner k weighs the edge opposite it.
    i = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    j = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    wts = 0.5 * np.concatenate([cot[:, 0], cot[:, 1], cot[:, 2]])
    W = sp.coo_matrix((np.concatenate([wts, wts]), (np.concatenate([i, j]),
                                                   np.concatenate([j, i]))), shape=(n, n)).tocsr()
    S = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsc()
    m = np.bincount(F.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
    m = np.maximum(m, 1e-12 * max(m.max(), 1e-300))  # vertices in no face have no area

    t = t_factor * h * h
    rhs = np.zeros((n, src.size))
    rhs[src, np.arange(src.size)] = 1.0
    u = _spd_solver(sp.diags(m) + t * S)(rhs)

    # Lay every triangle out in the plane from its lengths: p0 = 0, p1 = (l0, 0), p2 above.
    l0, l1, l2 = L[:, 0], L[:, 1], L[:, 2]
    x2 = (l0 * l0 + l2 * l2 - l1 * l1) / np.maximum(2.0 * l0, 1e-300)
    y2 = np.sqrt(np.maximum(l2 * l2 - x2 * x2, 0.0))
    P = np.zeros((F.shape[0], 3, 2))
    P[:, 1, 0] = l0
    P[:, 2, 0] = x2
    P[:, 2, 1] = y2
    good = area > 0
    inv2a = np.where(good, 1.0 / np.maximum(2.0 * area, 1e-300), 0.0)
    # grad of barycentric coordinate k = rot90(edge opposite k) / (2A), edges CCW.
    grad_bary = np.empty((F.shape[0], 3, 2))
    for k in range(3):
        e = P[:, (k + 2) % 3] - P[:, (k + 1) % 3]
        grad_bary[:, k, 0] = -e[:, 1] * inv2a
        grad_bary[:, k, 1] = e[:, 0] * inv2a
    # Divergence weights: corner k gets 1/2 (cot_{k+2} e_{k,k+1} + cot_{k+1} e_{k,k+2}) . X
    div_vec = np.empty((F.shape[0], 3, 2))
    for k in range(3):
        e1 = P[:, (k + 1) % 3] - P[:, k]
        e2 = P[:, (k + 2) % 3] - P[:, k]
        div_vec[:, k] = 0.5 * (cot[:, (k + 2) % 3, None] * e1 + cot[:, (k + 1) % 3, None] * e2)

    div = np.empty((n, src.size))
    for c in range(src.size):
        g = np.einsum("fk,fkd->fd", u[F, c], grad_bary)
        gn = np.linalg.norm(g, axis=1)
        # Where the heat is numerically flat the direction is meaningless: no contribution.
        ok = good & (gn > 0)
        X = np.zeros_like(g)
        X[ok] = -g[ok] / gn[ok, None]
        contrib = np.einsum("fkd,fd->fk", div_vec, X)
        div[:, c] = np.bincount(F.ravel(), weights=contrib.ravel(), minlength=n)

    # S is singular (constants on each component); a tiny mass shift makes it definite and
    # barely changes phi, since div sums to zero on every closed component.
    eps = 1e-10 * float(np.abs(S.diagonal()).mean() or 1.0) / float(m.mean())
    phi = _spd_solver(S + eps * sp.diags(m))(-div)

    _, comp = csgraph.connected_components(comp_graph, directed=False)
    out = np.empty((src.size, n))
    for c, s in enumerate(src):
        d = np.maximum(phi[:, c] - phi[s, c], 0.0)
        d[comp != comp[s]] = np.inf
        out[c] = d
    return out
