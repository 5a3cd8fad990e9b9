"""Exploring a finished run with shape differences (paper section 5.2, Figures 10-12).

The I/O edge of :mod:`fmapflow.apps.differences`: it reads a run store
(:mod:`fmapflow.workflow.store`), turns a region of interest given as file face / vertex ids
(or a part label) into a coefficient vector, calls the numeric core and returns JSON-able
dicts.  Rendering lives in :mod:`fmapflow.apps.render`; the command line is
``fmapflow explore {retrieve,interpolate,classify}``.

Region functions.  The store keeps each shape's basis ``Phi`` (n_vertices, K) at the
vertices of the *cleaned* mesh (zero-area faces and unreferenced vertices removed; see
:mod:`fmapflow.geometry.mesh`), but not its mass matrix.  :func:`region_function` reloads and
re-cleans the input mesh (deterministic, so its vertices are the stored rows), builds the
lumped vertex areas ``a_v`` (a third of the area of the faces around v) and the region
indicator ``u`` at the vertices, and projects by area-weighted least squares

    g = argmin_c  sum_v a_v (Phi_v c - u_v)^2 = (Phi^T A Phi)^{-1} Phi^T A u.

For a mass-orthonormal mesh basis (``Phi^T A Phi = I``) this is the usual projection
``Phi^T A u``; for a point-cloud basis (polygon soups), whose vertex rows are not exactly
A-orthonormal, it is still the best fit in L2(area).  The indicator of a face region is the
fraction of the area around each vertex that lies in the region (so a single face gets a
third of each of its corners' area); a vertex region is 1 at the given vertices.  The vector
is then scaled to unit norm (``normalize=True``), so scores of different queries and regions
are comparable (rankings do not depend on the scale: every score is linear in g).

Refined runs.  The applications read a network refined beyond the run's ``basis_size``
(Consistent ZoomOut) at ``basis_size`` (:func:`application_network`): a single-level run
through its own solution before the refinement, a deeper one through the refined
network's coarse latent functions (:meth:`fmapflow.network.MapNetwork.coarse`); regions
and measures are projected on the first ``basis_size`` eigenfunctions to match.  With a
matcher for near-isometric shapes (spectral) the refined maps are orthogonal
(:mod:`fmapflow.network.refine`, step 4), so the area-based shape difference ``X^T X`` of
every pair is the identity there: nothing to explore; with the others the refined bases
are ill-conditioned (``|D - I| / sqrt(K)`` around 1e5-1e6 on SHREC'07 before step 4).
Through the coarse functions the differences are those of an unrefined network (median
``|D - I| / sqrt(K)`` 0.42-0.49 on SHREC'07 and COSEG, unrefined 0.42-0.46).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import stored_refined
from ..errors import FmapflowError, InputError
from ..evaluation.datasets import read_seg
from ..geometry import mean_curvature
from ..locations import is_url
from ..log import get_logger
from ..network import MapNetwork
from ..workflow.store import RunStore
from ..workflow.stored import StoredNetwork
from .differences import classify, difference_descriptors, interpolate, roi_retrieval
from .part_names import resolve_part
from .render import render_gallery, scatter_plot

__all__ = [
    "LATENT_CHOICES",
    "application_network",
    "Region",
    "region_function",
    "load_region",
    "retrieve",
    "interpolate_shapes",
    "classify_shapes",
    "transferred_faces",
]


class Region:
    """A region of interest on one shape of a run, resolved against its cleaned mesh.

    Attributes
    ----------
    shape_id : str
    g : ndarray, shape (K,)
        Coefficients (unit norm unless ``normalize=False``).
    g_raw : ndarray, shape (K,)
        Coefficients before normalization (the projected indicator itself).
    vertices, faces : ndarray
        The cleaned mesh (``faces`` index ``vertices``; the rows of the stored basis).
    face_mask : ndarray of bool, shape (n_faces,)
        Faces of the cleaned mesh in the region (all for the whole shape).
    area_fraction : float
        Region area / shape area.
    kind : str
        ``"faces"``, ``"vertices"``, ``"part"`` or ``"whole"``.
    part : dict or None
        For a part: ``{"labels": [int], "name": str or None}`` (the name when given by name).
    """

    def __init__(self, shape_id, g, g_raw, vertices, faces, face_mask, area_fraction, kind,
                 part=None):
        self.shape_id = shape_id
        self.g = g
        self.g_raw = g_raw
        self.vertices = vertices
        self.faces = faces
        self.face_mask = face_mask
        self.area_fraction = area_fraction
        self.kind = kind
        self.part = part

    def summary(self) -> dict[str, Any]:
        out = {
            "shape": self.shape_id, "kind": self.kind,
            "faces": int(self.face_mask.sum()), "area_fraction": float(self.area_fraction),
        }
        if self.part is not None:
            out["part"] = dict(self.part)
        return out


LATENT_CHOICES = ("coarse", "all")


def application_network(store, latent: str = "coarse") -> MapNetwork:
    """The network the applications read: the stored one, or for a refined run
    (``latent="coarse"``) the network at the run's ``basis_size``
    (:attr:`~fmapflow.workflow.stored.StoredNetwork.basis_network`: a single-level run's
    own solution before the refinement, else the coarse latent functions; module
    docstring).  ``latent="all"``: the refined network as stored."""
    if latent not in LATENT_CHOICES:
        raise InputError(f"latent must be one of {LATENT_CHOICES}, got {latent!r}")
    st = _store(store)
    return st.basis_network if latent == "coarse" else st.network


def _application_size(st: StoredNetwork) -> int | None:
    """Basis functions of :func:`application_network` (None: the whole stored basis)."""
    return int(st.config["basis_size"]) if stored_refined(st.config) else None


def _store(store) -> StoredNetwork:
    """A run opened for reading, from a path, a RunStore or a StoredNetwork."""
    if isinstance(store, StoredNetwork):
        return store
    if isinstance(store, RunStore):
        return StoredNetwork(store)
    if is_url(store):
        return StoredNetwork(store)
    p = Path(store)
    if not p.exists():
        raise InputError(f"{p}: no such run store")
    try:
        return StoredNetwork(p)
    except FmapflowError:
        raise
    except Exception as exc:  # not a zarr store at all
        raise InputError(f"{p}: not a run store ({type(exc).__name__}: {exc})") from None


def _ids(values, name: str) -> np.ndarray:
    try:
        a = np.asarray(values)
        if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
            a = a.astype(np.int64)
        if a.dtype.kind not in "iu":
            raise ValueError
    except (TypeError, ValueError):
        raise InputError(f"{name} must be integer ids") from None
    a = a.astype(np.int64).ravel()
    if a.size == 0:
        raise InputError(f"{name}: the region is empty (no ids given)")
    return a


def _part_faces(path: Path, shape_id: str, part: list[int], labels,
                name: str | None = None) -> np.ndarray:
    """File face ids with one of the part labels ``part`` (``name``: its name, if given)."""
    what = str(part[0]) if len(part) == 1 else str(part)
    if name is not None:
        what = f"{what} ({name!r})"
    if labels is None:
        cand = path.parent.parent / "labels" / f"{shape_id}.seg"
        if not cand.is_file():
            raise InputError(
                f"part={what}: no labels given and no {cand} (a generated collection's "
                "DIR/labels/<id>.seg)")
        labels = read_seg(cand)
    elif isinstance(labels, str | Path):
        labels = read_seg(labels)
    lab = np.asarray(labels).ravel()
    faces = np.flatnonzero(np.isin(lab, np.asarray(part, dtype=np.int64)))
    if faces.size == 0:
        have = sorted({int(x) for x in np.unique(lab)})
        raise InputError(f"shape {shape_id!r}: the region is empty: no face has part label "
                         f"{what} (labels present: {have})")
    return faces


def load_region(
    store, shape_id: str, *, faces=None, vertices=None, part=None, labels=None,
    part_names=None, normalize: bool = True,
) -> Region:
    """Resolve a region of interest and project its indicator (module docstring).

    Parameters
    ----------
    store : path, RunStore or StoredNetwork
        A finished run.
    shape_id : str
        The shape carrying the region.
    faces : array_like of int, optional
        Face ids of the input file (0-based, file order).
    vertices : array_like of int, optional
        Vertex ids of the input file (0-based).
    part : int or str, optional
        A part label: the faces with this label in ``labels`` (per-face labels of the file,
        an array or a ``.seg`` path; default ``DIR/labels/<id>.seg`` of a generated
        collection whose meshes are ``DIR/shapes/<id>.*``).  A name (``"leg"``) is looked
        up in the collection's label table (:mod:`fmapflow.apps.part_names`: ``part_names``,
        else ``labels.json`` beside the labels file or beside the shapes' folder); a string
        of digits is a label.
    part_names : path, dict or list, optional
        The label table for a named ``part`` (JSON ``{"name": label}`` or
        ``{"label": "name"}``).
    normalize : bool
        Scale g to unit norm.

    At most one of faces / vertices / part; none means the whole shape.

    Raises
    ------
    InputError
        Unknown shape, more than one region kind, empty region, ids out of range or
        removed by cleaning, a mesh that no longer matches the store, an unknown part name
        or a part name without a label table.
    """
    st = _store(store)
    given = [n for n, v in (("faces", faces), ("vertices", vertices), ("part", part))
             if v is not None]
    if len(given) > 1:
        raise InputError(f"give at most one of faces, vertices and part (got {given})")
    shape_id = str(shape_id)
    if "shapes" not in st.meta:
        raise InputError(f"{st.path}: the run has not got past the scan; rerun it")
    basis = st.basis(shape_id)
    path = st.shape_path(shape_id)
    shape = st.mesh(shape_id, check=True)
    V, F = np.asarray(shape.vertices), np.asarray(shape.faces)
    nv, nf = shape.n_vertices, shape.n_faces
    fa = np.asarray(shape.face_areas, dtype=float)
    a = shape.vertex_areas

    kind = given[0] if given else "whole"
    part_info = None
    if kind == "part":
        part_labels, part_name = resolve_part(part, shape_path=path, labels=labels,
                                              part_names=part_names)
        part_info = {"labels": part_labels, "name": part_name}
    if kind in ("faces", "part"):
        ids = (_ids(faces, "faces") if kind == "faces"
               else _part_faces(path, shape_id, part_labels, labels, part_name))
        n_file = nf if shape.source_face_ids is None else int(shape.source_face_ids.max()) + 1
        bad = ids[(ids < 0) | (ids >= n_file)]
        if bad.size:
            raise InputError(f"shape {shape_id!r}: face id(s) {bad[:5].tolist()} out of range "
                             f"(the file has faces 0..{n_file - 1})")
        if shape.source_face_ids is None:
            mask = np.zeros(nf, dtype=bool)
            mask[ids] = True
        else:
            mask = np.isin(shape.source_face_ids, ids)
        if not mask.any():
            raise InputError(f"shape {shape_id!r}: the region is empty (its faces were all "
                             "removed by cleaning: zero area)")
        roi = np.bincount(F[mask].ravel(), weights=np.repeat(fa[mask] / 3.0, 3), minlength=nv)
        u = np.divide(roi, a, out=np.zeros(nv), where=a > 0)
    elif kind == "vertices":
        ids = _ids(vertices, "vertices")
        n_file = nv if shape.source_vertex_ids is None else int(shape.source_vertex_ids.max()) + 1
        bad = ids[(ids < 0) | (ids >= n_file)]
        if bad.size:
            raise InputError(f"shape {shape_id!r}: vertex id(s) {bad[:5].tolist()} out of range "
                             f"(the file has vertices 0..{n_file - 1})")
        rows = shape.map_vertex_ids(ids)
        if np.any(rows < 0):
            raise InputError(f"shape {shape_id!r}: vertex id(s) {ids[rows < 0][:5].tolist()} "
                             "were removed by cleaning")
        u = np.zeros(nv)
        u[rows] = 1.0
        mask = np.all(u[F] > 0, axis=1) if nf else np.zeros(0, dtype=bool)
        if not mask.any():  # isolated vertices: show the faces touching them
            mask = np.any(u[F] > 0, axis=1)
    else:
        u = np.ones(nv)
        mask = np.ones(nf, dtype=bool)
    area_fraction = float((a * u).sum() / max(a.sum(), np.finfo(float).tiny))
    if kind == "vertices":
        area_fraction = float(fa[mask].sum() / max(fa.sum(), np.finfo(float).tiny))

    size = _application_size(st)  # a refined run: the basis of its coarse network
    Phi = basis.evecs if size is None else basis.evecs[:, :size]
    w = np.sqrt(np.maximum(a, 0.0))
    g_raw, *_ = np.linalg.lstsq(Phi * w[:, None], w * u, rcond=1e-10)
    nrm = float(np.linalg.norm(g_raw))
    if not np.isfinite(nrm) or nrm <= 1e-12:
        raise InputError(f"shape {shape_id!r}: the region's indicator projects to zero in the "
                         f"basis (region too small for K={Phi.shape[1]}?)")
    g = g_raw / nrm if normalize else g_raw.copy()
    return Region(shape_id, g, g_raw, V, F, mask, area_fraction, kind, part_info)


def region_function(store, shape_id: str, *, faces=None, vertices=None, part=None,
                    labels=None, part_names=None, normalize: bool = True) -> np.ndarray:
    """Coefficients g (K,) of the region-of-interest indicator on a shape of a run.

    See the module docstring for the projection (area-weighted least squares on the stored
    vertex basis, then unit norm) and :func:`load_region` for the parameters.
    """
    return load_region(store, shape_id, faces=faces, vertices=vertices, part=part,
                       labels=labels, part_names=part_names, normalize=normalize).g


def _as_region(store, shape_id, region) -> Region:
    """``region``: a Region, None (whole shape), or a dict of load_region keywords."""
    if isinstance(region, Region):
        if region.shape_id != str(shape_id):
            raise InputError(f"the region is on shape {region.shape_id!r}, not {shape_id!r}")
        return region
    if region is None:
        return load_region(store, shape_id)
    if isinstance(region, dict):
        extra = set(region) - {"faces", "vertices", "part", "labels", "part_names",
                               "normalize"}
        if extra:
            raise InputError(f"unknown region keys {sorted(extra)}")
        return load_region(store, shape_id, **region)
    raise InputError("region must be None, a Region or a dict with faces/vertices/part")


MEASURES = ("area", "curvature")
#: Curvature weights below this fraction of a shape's mean |H| are raised to it, so that the
#: inner product stays positive definite on flat parts (a chair seat has |H| = 0).
CURVATURE_FLOOR = 0.05


def _measures_node(measure: str) -> str:
    return f"measures/{measure}"  # kept at apps/measures/<measure>


def shape_measures(store, *, measure: str = "area", net=None) -> np.ndarray | None:
    """Per-shape inner products ``H_i`` of the shape differences (18)-(20), network order.

    Parameters
    ----------
    store : path, RunStore or StoredNetwork
    measure : {"area", "curvature"}
        ``"area"``: ``<f, g> = int f g dA``, the identity for the mass-orthonormal bases
        (returns None, the fast path).  ``"curvature"``: the paper's option (Figure 11),
        ``int f g w dA`` with ``w = max(|H|, CURVATURE_FLOOR * mean |H|)`` normalized to
        area-mean 1 (``|H|`` from :func:`fmapflow.geometry.mean_curvature`), evaluated at
        the vertices with their lumped areas, relative to the same quadrature of the area
        measure: ``H_i = G^-1/2 Phi_i^T diag(a w) Phi_i G^-1/2`` with ``G = Phi_i^T diag(a)
        Phi_i``.  ``G = I`` for a cotangent basis; for a kNN basis whose vertex values are
        extended from its graph nodes (``basis_points``) G differs from I by up to ~10% at
        the top of the spectrum, and the whitening keeps ``w = 1`` exactly the area measure.
    net : MapNetwork, optional
        The network the measures are for (default :func:`application_network`: its K).

    Returns
    -------
    None or ndarray, shape (N, K, K)
        Computed once per store (every mesh is read, about 50 ms per shape) and kept in the
        store at ``apps/measures/<measure>`` with a completion marker; later calls read it.
    """
    if measure not in MEASURES:
        raise InputError(f"unknown measure {measure!r}: use one of {', '.join(MEASURES)}")
    if measure == "area":
        return None
    st = _store(store)
    net = application_network(st) if net is None else net
    name = _measures_node(measure)
    kept = st.cached(name, "H")
    if kept is not None and kept[1].get("shape_ids") == list(net.shape_ids) \
            and kept[0]["H"].shape[1] == net.K:
        return kept[0]["H"]
    log = get_logger("apps.explore")
    N, K = net.n_shapes, net.K
    H = np.zeros((N, K, K))
    t0 = time.perf_counter()
    for n, sid in enumerate(net.shape_ids):
        Phi = np.asarray(st.basis(sid).evecs, dtype=float)[:, :K]
        shape = st.mesh(sid)
        V, F = np.asarray(shape.vertices, dtype=float), np.asarray(shape.faces)
        scale = 1.0 / np.sqrt(shape.area)
        corner = np.repeat(np.asarray(shape.face_areas) * scale**2 / 3.0, 3)
        a = np.bincount(F.ravel(), weights=corner, minlength=len(V))
        h = mean_curvature(V * scale, F)
        mean = float((a * h).sum() / max(a.sum(), np.finfo(float).tiny))
        w = np.maximum(h, CURVATURE_FLOOR * mean) if mean > 0 else np.ones_like(h)
        w /= float((a * w).sum() / a.sum())
        k = Phi.shape[1]
        G = Phi.T @ (a[:, None] * Phi)
        lam, Q = np.linalg.eigh(0.5 * (G + G.T))
        root = (Q / np.sqrt(np.maximum(lam, 1e-12 * max(float(lam.max()), 1e-300)))) @ Q.T
        H[n, :k, :k] = root @ (Phi.T @ ((a * w)[:, None] * Phi)) @ root
        if (n + 1) % 500 == 0:
            log.info("curvature measures: %d/%d shapes (%.0f s)", n + 1, N,
                     time.perf_counter() - t0)
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    st.write_cached(name, {"H": H}, {"measure": measure, "shape_ids": list(net.shape_ids),
                                     "floor": CURVATURE_FLOOR,
                                     "seconds": time.perf_counter() - t0})
    return H


def transferred_faces(store, net, region: Region, target: str, *, threshold: float = 0.5):
    """The region carried to ``target`` by the network map, for display.

    ``f = Phi_t X_st g_raw`` evaluated at the target's vertices; faces whose corner mean
    exceeds ``threshold`` (the indicator's mid value).  Returns (vertices, faces, mask) of
    the target's cleaned mesh.
    """
    st = _store(store)
    basis = st.basis(target)
    shape = st.mesh(target)
    X = net.map(region.shape_id, str(target))  # (K_t, K_s): the first K_t eigenfunctions
    f = basis.evecs[:, : X.shape[0]] @ (X @ region.g_raw[: X.shape[1]])
    F = np.asarray(shape.faces)
    mask = f[F].mean(axis=1) > threshold if f.shape[0] == shape.n_vertices else None
    return np.asarray(shape.vertices), F, mask


def retrieve(store, query: str, region=None, *, top: int | None = 10,
             measure: str = "area") -> dict[str, Any]:
    """ROI-driven retrieval (Figure 10): shapes ranked by ``||D_qj g - g||``, ascending.

    Parameters
    ----------
    store : path, RunStore or StoredNetwork
    query : str
        Query shape id.
    region : None, Region or dict
        The region of interest on the query (None: the whole shape; a dict holds
        :func:`load_region` keywords, e.g. ``{"faces": [0, 1, 2]}``).
    top : int or None
        Number of shapes returned (None: every other shape).
    measure : {"area", "curvature"}
        Inner product of the shape differences (:func:`shape_measures`).

    Returns
    -------
    dict
        ``{"query", "region", "measure", "results": [{"rank", "id", "score"}], "n_shapes",
        "seconds": {"open", "region", "rank"}}``.
    """
    t0 = time.perf_counter()
    st = _store(store)
    net = application_network(st)
    H = shape_measures(st, measure=measure, net=net)
    t1 = time.perf_counter()
    reg = _as_region(st, query, region)
    t2 = time.perf_counter()
    r = roi_retrieval(net, H, str(query), reg.g, top=top)
    t3 = time.perf_counter()
    return {
        "query": str(query), "region": reg.summary(), "measure": measure,
        "n_shapes": int(net.n_shapes),
        "results": [
            {"rank": k + 1, "id": net.shape_ids[int(i)], "score": float(s)}
            for k, (i, s) in enumerate(zip(r.order, r.scores, strict=True))
        ],
        "seconds": {"open": t1 - t0, "region": t2 - t1, "rank": t3 - t2},
    }


def interpolate_shapes(store, a: str, b: str, region=None, *, t: float = 0.5,
                       top: int | None = 10, measure: str = "area") -> dict[str, Any]:
    """Shapes nearest to ``(1 - t) g + t D_ab g`` (Figure 11; t = 0.5 interpolates).

    ``measure`` as in :func:`retrieve` (the paper's Figure 11 uses ``"curvature"``).

    Returns
    -------
    dict
        ``{"a", "b", "t", "region", "results": [{"rank", "id", "distance",
        "line_position", "line_distance"}], "all": {"ids", "line_position",
        "line_distance"}, "seconds"}``; ``all`` covers every shape but a and b (the
        coordinates of a Figure 11 scatter plot: a at (0, 0), b at (1, 0)).
    """
    t0 = time.perf_counter()
    st = _store(store)
    net = application_network(st)
    H = shape_measures(st, measure=measure, net=net)
    reg = _as_region(st, a, region)
    t1 = time.perf_counter()
    every = interpolate(net, H, str(a), str(b), reg.g, t=t, top=None)
    t2 = time.perf_counter()
    if top is not None and (isinstance(top, bool) or not isinstance(top, int | np.integer)
                            or int(top) < 1):
        raise InputError(f"top must be a positive integer or None, got {top!r}")
    keep = len(every.order) if top is None else min(int(top), len(every.order))
    return {
        "a": str(a), "b": str(b), "t": float(t), "region": reg.summary(), "measure": measure,
        "results": [
            {"rank": k + 1, "id": net.shape_ids[int(every.order[k])],
             "distance": float(every.distances[k]),
             "line_position": float(every.line_position[k]),
             "line_distance": float(every.line_distance[k])}
            for k in range(keep)
        ],
        "all": {
            "ids": [net.shape_ids[int(i)] for i in every.order],
            "line_position": every.line_position.tolist(),
            "line_distance": every.line_distance.tolist(),
        },
        "seconds": {"open_region": t1 - t0, "rank": t2 - t1},
    }


def _landmarks(st: StoredNetwork, net, m: int, seed: int) -> list[str]:
    """m landmark shapes spread over the collection: farthest-point sampling in D2,
    starting from a seeded random shape."""
    ids = list(net.shape_ids)
    all_ids = st.ids
    d2 = st.descriptors
    X = d2[[all_ids.index(s) for s in ids]]
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(ids)))]
    dist = np.linalg.norm(X - X[chosen[0]], axis=1)
    while len(chosen) < m:
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0:
            rest = [k for k in range(len(ids)) if k not in chosen]
            nxt = rest[0]
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(X - X[nxt], axis=1))
    return [ids[k] for k in chosen]


def classify_shapes(store, *, landmarks=3, k: int = 3, seed: int = 0,
                    regions=None, measure: str = "area") -> dict[str, Any]:
    """Unsupervised classes from shape-difference descriptors (Figure 12).

    Descriptor of shape j: ``(D_{l_1 j} g_1, ..., D_{l_m j} g_m)`` for landmark shapes l and
    region functions g on them (default: the whole landmark), clustered by k-means.

    Parameters
    ----------
    store : path, RunStore or StoredNetwork
    landmarks : int or sequence of str
        Number of landmarks (chosen by farthest-point sampling of the D2 descriptors) or
        their ids.
    k : int
        Number of classes.
    seed : int
        Seed of the landmark choice and of k-means.
    regions : sequence, optional
        One region per landmark (None / Region / dict as in :func:`retrieve`).
    measure : {"area", "curvature"}
        As in :func:`retrieve`.

    Returns
    -------
    dict
        ``{"labels": {id: class}, "classes": [[ids]], "landmarks", "k", "embedding":
        {"ids", "points"}}``, the embedding being the first two principal components of the
        descriptors (for the scatter plot).
    """
    t0 = time.perf_counter()
    st = _store(store)
    net = application_network(st)
    N = int(net.n_shapes)
    if isinstance(landmarks, bool):
        raise InputError(f"landmarks must be a count or a list of ids, got {landmarks!r}")
    if isinstance(landmarks, int | np.integer):
        if not 1 <= int(landmarks) <= N:
            raise InputError(f"landmarks must be in 1..{N}, got {landmarks}")
        lms = _landmarks(st, net, int(landmarks), int(seed))
    else:
        lms = [str(x) for x in landmarks]
        if not lms:
            raise InputError("landmarks is empty")
    if regions is None:
        regions = [None] * len(lms)
    if len(regions) != len(lms):
        raise InputError(f"{len(regions)} regions for {len(lms)} landmarks")
    gs = [_as_region(st, lm, r).g for lm, r in zip(lms, regions, strict=True)]
    desc = difference_descriptors(net, shape_measures(st, measure=measure, net=net), lms, gs)
    labels, _ = classify(desc, k, seed)
    Xc = desc - desc.mean(axis=0)
    U, S, _ = np.linalg.svd(Xc, full_matrices=False)
    pts = U[:, :2] * S[:2]
    if pts.shape[1] < 2:
        pts = np.pad(pts, ((0, 0), (0, 2 - pts.shape[1])))
    ids = list(net.shape_ids)
    return {
        "k": int(k), "seed": int(seed), "landmarks": lms, "measure": measure,
        "labels": {s: int(c) for s, c in zip(ids, labels, strict=True)},
        "classes": [[s for s, c in zip(ids, labels, strict=True) if c == q]
                    for q in range(int(k))],
        "embedding": {"ids": ids, "points": pts.tolist()},
        "seconds": time.perf_counter() - t0,
    }


# ------------------------------------------------------------------------------------------
# Writing results (the `fmapflow explore` commands)

GALLERY_RESULTS = 9  # ranked shapes shown next to the query


def _mesh(st: StoredNetwork, shape_id: str):
    s = st.mesh(shape_id)
    return np.asarray(s.vertices), np.asarray(s.faces)


def _gallery_of(st, net, reg: Region, ids, titles, path, *, first_titles, suptitle):
    meshes, hl = [(reg.vertices, reg.faces)], [reg.face_mask if reg.kind != "whole" else None]
    for extra in first_titles[1:]:  # further fixed shapes (interpolation end b)
        meshes.append(_mesh(st, extra[0]))
        hl.append(None)
    for sid in ids:
        if reg.kind == "whole":
            meshes.append(_mesh(st, sid))
            hl.append(None)
        else:
            V, F, m = transferred_faces(st, net, reg, sid)
            meshes.append((V, F))
            hl.append(m)
    return render_gallery(meshes, [t for _, t in first_titles] + list(titles), path,
                          highlight=hl, suptitle=suptitle)


def _ranked_gallery(st, reg: Region, res, key: str, path, *, first_titles, suptitle):
    """The gallery of the best :data:`GALLERY_RESULTS` shapes of a ranking, titled by
    rank, id and ``key``."""
    shown = res["results"][:GALLERY_RESULTS]
    return _gallery_of(st, application_network(st), reg, [r["id"] for r in shown],
                       [f"{r['rank']}. {r['id']}  {r[key]:.3f}" for r in shown], path,
                       first_titles=first_titles, suptitle=suptitle)


def _write_json(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))
    return path


def write_retrieval(store, query: str, region=None, *, top: int | None = 10, out,
                    plot: bool = True, measure: str = "area") -> dict[str, Any]:
    """:func:`retrieve`, then ``out/retrieval.json`` and ``out/retrieval.png`` (the query
    with its ROI, then the best shapes with the ROI carried over by the network map)."""
    st = _store(store)
    reg = _as_region(st, query, region)
    res = retrieve(st, query, reg, top=top, measure=measure)
    out = Path(out)
    if plot:
        t0 = time.perf_counter()
        _ranked_gallery(
            st, reg, res, "score", out / "retrieval.png",
            first_titles=[(str(query), f"query {query}")],
            suptitle=f"ROI retrieval: query {query} ({reg.kind}, "
                     f"{100 * reg.area_fraction:.1f}% of its area)",
        )
        res["seconds"]["render"] = time.perf_counter() - t0
        res["figure"] = str(out / "retrieval.png")
    _write_json(out / "retrieval.json", res)
    return res


def write_interpolation(store, a: str, b: str, region=None, *, t: float = 0.5,
                        top: int | None = 10, out, plot: bool = True,
                        measure: str = "area") -> dict[str, Any]:
    """:func:`interpolate_shapes`, then ``out/interpolation.json``, ``interpolation.png``
    (a, b and the nearest shapes) and ``interpolation_plot.png`` (Figure 11-style: every
    shape's position along the a-b line against its distance from it)."""
    st = _store(store)
    reg = _as_region(st, a, region)
    res = interpolate_shapes(st, a, b, reg, t=t, top=top, measure=measure)
    out = Path(out)
    if plot:
        t0 = time.perf_counter()
        _ranked_gallery(
            st, reg, res, "distance", out / "interpolation.png",
            first_titles=[(str(a), f"a = {a}"), (str(b), f"b = {b}")],
            suptitle=f"interpolation t = {t:g} between {a} and {b}",
        )
        al = res["all"]
        near = {r["id"] for r in res["results"]}
        scatter_plot(
            np.column_stack([al["line_position"], al["line_distance"]]).reshape(-1, 2),
            ["nearest" if s in near else "other" for s in al["ids"]],
            out / "interpolation_plot.png", names=al["ids"],
            marks={f"a={a}": (0.0, 0.0), f"b={b}": (1.0, 0.0), f"t={t:g}": (float(t), 0.0)},
            xlabel="position along D_ab g - g (t)", ylabel="distance from the line",
            title="shape differences relative to the a-b line",
        )
        res["seconds"]["render"] = time.perf_counter() - t0
        res["figures"] = [str(out / "interpolation.png"), str(out / "interpolation_plot.png")]
    _write_json(out / "interpolation.json", res)
    return res


def write_classes(store, *, landmarks=3, k: int = 3, seed: int = 0, out,
                  plot: bool = True, measure: str = "area") -> dict[str, Any]:
    """:func:`classify_shapes`, then ``out/classes.json`` and ``out/classes.png`` (the
    descriptors' first two principal components, coloured by class)."""
    res = classify_shapes(store, landmarks=landmarks, k=k, seed=seed, measure=measure)
    out = Path(out)
    if plot:
        emb = res["embedding"]
        scatter_plot(
            np.asarray(emb["points"], dtype=float).reshape(-1, 2),
            [f"class {res['labels'][s]}" for s in emb["ids"]], out / "classes.png",
            names=emb["ids"], xlabel="PC 1", ylabel="PC 2",
            title=f"shape-difference classes (k={k}, landmarks {', '.join(res['landmarks'])})",
        )
        res["figure"] = str(out / "classes.png")
    _write_json(out / "classes.json", res)
    return res
