"""The public read API of a run store: :func:`open_store` -> :class:`StoredNetwork`.

Everything a user (and the apps: transfer, co-segmentation, exploration, evaluation) reads
from a finished run goes through :class:`StoredNetwork`: shape ids, the unified map network,
each shape's reduced basis, functional maps ``X_st = Y_t^+ Y_s`` (eq. 4), vertex transfer
and dense point maps, latent coordinates.  Vertex ids are those of the input files
(0-based), as the CLI prints them.  Read-only: safe while nothing writes the store, and on
a copy of it.  Guided point maps (:mod:`fmapflow.workflow.conversion`) also read the input
meshes, checked against the store's vertex counts.

Example
-------
>>> import fmapflow
>>> run = fmapflow.open_store("out/demo/run.zarr")          # doctest: +SKIP
>>> run.transfer(run.ids[0], run.ids[1], [0, 10, 200])      # doctest: +SKIP
array([ 12,  40, 311])
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ..config import (
    keeps_solved_network,
    refined_orthogonal,
    stored_network_size,
    stored_refined,
)
from ..errors import FmapflowError, InputError
from ..geometry import Shape, load_shape
from ..geometry.mesh import read_trimesh
from ..locations import is_url
from ..maps.pairwise import align_shapes, match_shapes
from ..maps.registry import MATCHERS
from ..network.mapnet import MapNetwork
from .conversion import convert_rows, resolve_conversion
from .plainfiles import pair_stem, write_plain_npz, write_pointmap_csv
from .schema import APP_CACHE, level_path, network_path
from .store import RunStore

__all__ = ["COMPOSE_BATCH", "StoredBasis", "StoredNetwork", "open_store", "stored_basis"]

COMPOSE_BATCH = 512  # shapes per composition task (network/<b> holds shapes b*512...)


@dataclass(frozen=True)
class StoredBasis:
    """The part of a :class:`~fmapflow.geometry.Basis` kept in the store.

    Attributes
    ----------
    evecs : ndarray, shape (n_vertices, K)
        Eigenfunctions at the cleaned mesh's vertices (float32 in the store).
    evals : ndarray, shape (K,)
        Eigenvalues (unit area).
    mass : ndarray, shape (n_vertices,) or None
        Lumped vertex masses summing to 1: the basis's own where its points are the
        vertices (then ``evecs.T @ diag(mass) @ evecs = I``), else the lumped vertex areas
        (kNN bases on surface samples, orthonormal up to their extension's error).  None
        in stores of format version 1.
    """

    evecs: np.ndarray
    evals: np.ndarray
    mass: np.ndarray | None = None

    @property
    def K(self) -> int:
        return int(self.evecs.shape[1])

    @property
    def n_points(self) -> int:
        return int(self.evecs.shape[0])

    def truncated(self, k: int) -> StoredBasis:
        """The first k eigenpairs (e.g. the unrefined K of a refined run)."""
        return StoredBasis(evecs=self.evecs[:, :k], evals=self.evals[:k], mass=self.mass)

    @property
    def n_vertices(self) -> int:
        return int(self.evecs.shape[0])


def _id_text(ids, limit: int = 8) -> str:
    """``3, 5 and 9`` / ``3, 5, ... and 12 more``: ids for a message."""
    ids = [int(i) for i in ids]
    if len(ids) > limit:
        return ", ".join(map(str, ids[:limit])) + f" and {len(ids) - limit} more"
    if len(ids) < 2:
        return ", ".join(map(str, ids))
    return ", ".join(map(str, ids[:-1])) + f" and {ids[-1]}"


def _vertex_list(ids) -> str:
    return f"{'vertex' if len(ids) == 1 else 'vertices'} {_id_text(ids)}"


def stored_basis(store: RunStore, group: int, position: int) -> StoredBasis:
    """Basis of member ``position`` of level-1 group ``group``."""
    node = level_path(1, group)
    off = store.read(node, "offsets")["offsets"]
    rows = slice(int(off[position]), int(off[position + 1]))
    ev = store.root[f"{node}/evecs"][rows]
    evals = store.root[f"{node}/evals"][position]
    mass = (np.asarray(store.root[f"{node}/mass"][rows]) if store.has(f"{node}/mass")
            else None)
    return StoredBasis(evecs=np.asarray(ev, dtype=np.float64), evals=np.asarray(evals),
                       mass=mass)


def network_batches(st: RunStore) -> list[int]:
    """Indices of the composition batches of a planned run."""
    n = len(st.meta.get("shapes", {}).get("ids", []))
    return list(range((n + COMPOSE_BATCH - 1) // COMPOSE_BATCH))


def read_network(st: RunStore, *, verify: bool = True) -> MapNetwork:
    """The unified map network of a finished run (see :func:`open_network`)."""
    ids = st.meta.get("shapes", {}).get("ids")
    if ids is None or "hierarchy" not in st.meta:
        raise InputError(f"{st.path}: the run has not got past the scan; rerun it")
    members, Ys, Yps = [], [], []
    for b in network_batches(st):
        node = network_path(b)
        if st.finished(node, verify=verify) is None:
            raise InputError(f"{st.path}: {node} is not finished; rerun the same command")
        d = st.read(node, "members", "Y", "Y_pinv")
        members.append(d["members"])
        Ys.append(d["Y"])
        Yps.append(d["Y_pinv"])
    m = np.concatenate(members)
    K = stored_network_size(st.run_config)
    return MapNetwork(
        Y=np.concatenate(Ys), Y_pinv=np.concatenate(Yps), basis_sizes=np.full(len(m), K),
        shape_ids=[ids[int(i)] for i in m],
        meta={"store": str(st.path), "levels": len(st.meta["hierarchy"]["levels"])},
    )


#: Shapes whose matching data :meth:`StoredNetwork.match` and the guided point maps of
#: :meth:`StoredNetwork.transfer` keep, least recently used out first (tens of MB each
#: for the spectral matcher's 100-eigenpair bases on large meshes; eight times as many for
#: matchers without a basis, whose data are small).
MATCH_CACHE_SHAPES = 8

#: Checked, cleaned meshes :meth:`StoredNetwork.checked_mesh` keeps (the guided point
#: maps read both meshes of every pair).
MESH_CACHE_SHAPES = 16

#: Shapes whose stored basis and vertex ids :meth:`StoredNetwork.basis` keeps (read-only
#: arrays): the view and the export read each shape's many times (one per pair), and on an
#: object store every read is a round of HTTP requests.
BASIS_CACHE_SHAPES = 32


def match_cache_limit(matcher: str) -> int:
    """Shapes :meth:`StoredNetwork.match` keeps the data of for ``matcher``:
    :data:`MATCH_CACHE_SHAPES`, eight times that for matchers without an eigenbasis."""
    m = MATCHERS.get(str(matcher))
    return MATCH_CACHE_SHAPES * (8 if m is not None and m.basis_size is None else 1)


class StoredNetwork:
    """A run store opened for reading (use :func:`open_store`).

    Parameters
    ----------
    store : str, Path or RunStore
        A local path or an fsspec URL (``s3://bucket/run.zarr``).
    verify : bool
        Check the digest of every network block when the network is first read.
    storage_options : dict, optional
        fsspec options for a URL (:mod:`fmapflow.locations`); also used to read the input
        meshes when they are URLs.
    """

    def __init__(self, store: str | Path | RunStore, *, verify: bool = False,
                 storage_options: dict | None = None):
        self.store = (store if isinstance(store, RunStore)
                      else RunStore(store, storage_options=storage_options))
        self._verify = verify
        self._located: dict[str, tuple[int, int, int]] = {}
        self._file_vertices: dict[str, int] = {}
        # the matcher's per-shape data of the last shapes matched (see match)
        self._match_cache: OrderedDict = OrderedDict()
        self._basis_cache: OrderedDict = OrderedDict()  # shape id -> (basis, vertex ids)
        self._mesh_cache: OrderedDict = OrderedDict()  # shape id -> checked Shape
        #: Shapes whose meshes could not be read (id -> reason): their point maps use the
        #: network's embedding alone (:mod:`fmapflow.workflow.conversion`).
        self.unreadable: dict[str, str] = {}
        #: Pairs converted by the embedding alone because a mesh could not be read.
        self.conversion_fallbacks = 0

    def __repr__(self) -> str:
        return f"<StoredNetwork {self.path} ({len(self.ids)} shapes)>"

    # -- what the run holds ---------------------------------------------------------------
    @property
    def path(self) -> Path | str:
        """The store's local path, or its URL."""
        return self.store.path

    @property
    def storage_options(self) -> dict[str, Any]:
        """The fsspec options the store was opened with (also used for URL inputs)."""
        return dict(self.store.location.storage_options)

    @property
    def meta(self) -> dict[str, Any]:
        """The root metadata (config, versions, inputs, hierarchy, failures)."""
        return self.store.meta

    @property
    def config(self) -> dict[str, Any]:
        """The resolved configuration of the run (``matcher`` and ``levels`` chosen)."""
        return self.store.run_config

    @property
    def ids(self) -> list[str]:
        """Ids of the shapes of the network (those set aside at the scan are absent)."""
        return list(self.meta.get("shapes", {}).get("ids", []))

    @property
    def level1_groups(self) -> list[list[str]]:
        """Shape ids of every level-1 group (as planned; set-aside shapes included)."""
        ids = self.ids
        return [[ids[s] for s in mem] for mem in self.meta["hierarchy"]["levels"][0]]

    @cached_property
    def network(self) -> MapNetwork:
        """The unified map network, ``X_ij = Y_j^+ Y_i`` for every pair.

        Raises
        ------
        InputError
            If the run has not finished (``fmapflow status`` tells what is missing).
        """
        return read_network(self.store, verify=self._verify)

    def locate(self, shape_id: str) -> tuple[int, int, int]:
        """(shape index, level-1 group, position in it) of a shape id.

        Raises
        ------
        InputError
            No such shape, or the shape was set aside (with the reason).
        """
        sid = str(shape_id)
        if sid not in self._located:
            self._located[sid] = _locate(self.store, sid)
        return self._located[sid]

    def group_of(self, shape_id: str) -> int:
        """The level-1 group of a shape."""
        return self.locate(shape_id)[1]

    def shape_path(self, shape_id: str) -> Path | str:
        """The input file of a shape (a URL stays a string)."""
        s, _, _ = self.locate(shape_id)
        p = self.meta["shapes"]["paths"][s]
        return p if is_url(p) else Path(p)

    def mesh_file(self, shape_id: str):
        """The shape's input file as trimesh reads it (uncleaned; ShapeError if unreadable)."""
        return read_trimesh(self.shape_path(shape_id), storage_options=self.storage_options)

    def mesh(self, shape_id: str, *, check: bool = False) -> Shape:
        """The shape's mesh, loaded and cleaned from its input file as the run did.

        With ``check``, a mesh that cannot be read or whose cleaned vertex count differs
        from the stored basis (the file changed since the run) is an InputError naming it.
        """
        path = self.shape_path(shape_id)
        opts = self.storage_options
        if not check:
            return load_shape(path, shape_id=str(shape_id), storage_options=opts)
        try:
            shape = load_shape(path, shape_id=str(shape_id), storage_options=opts)
        except FmapflowError as exc:
            raise InputError(f"shape {shape_id!r}: cannot reload its mesh: {exc}") from None
        n = self.basis(shape_id).n_vertices
        if shape.n_vertices != n:
            raise InputError(
                f"shape {shape_id!r}: {path} has {shape.n_vertices} vertices after cleaning "
                f"but the store has {n}: the file changed since the run")
        return shape

    def checked_mesh(self, shape_id: str) -> Shape:
        """:meth:`mesh` with ``check``, kept for the last :data:`MESH_CACHE_SHAPES` shapes
        (shared: do not modify it)."""
        sid = str(shape_id)
        if sid in self._mesh_cache:
            self._mesh_cache.move_to_end(sid)
            return self._mesh_cache[sid]
        shape = self._mesh_cache[sid] = self.mesh(sid, check=True)
        while len(self._mesh_cache) > MESH_CACHE_SHAPES:
            self._mesh_cache.popitem(last=False)
        return shape

    @property
    def descriptors(self) -> np.ndarray:
        """D2 descriptors (N, 64) of the shapes, in :attr:`ids` order."""
        return np.asarray(self.store.root["shapes/d2"][:], dtype=float)

    # -- results of the apps kept in the store -----------------------------------------------
    def cached(self, name: str, *arrays: str) -> tuple[dict[str, np.ndarray], dict] | None:
        """Arrays and attributes of a finished ``apps/<name>`` node (None if absent)."""
        node = f"apps/{name}"
        done = self.store.finished(node)
        return None if done is None else (self.store.read(node, *arrays), done)

    def write_cached(self, name: str, arrays: dict[str, np.ndarray], attrs: dict) -> None:
        """Keep an app's derived arrays in the store at ``apps/<name>`` (with a marker)."""
        RunStore(self.path, mode="r+").write_node(f"apps/{name}", APP_CACHE, arrays, attrs)

    # -- per shape ------------------------------------------------------------------------
    def basis(self, shape_id: str) -> StoredBasis:
        """The shape's reduced functional space (evecs at the cleaned vertices, evals,
        mass); read-only arrays, kept for the last :data:`BASIS_CACHE_SHAPES` shapes."""
        return self._stored(shape_id)[0]

    def vertex_ids(self, shape_id: str) -> np.ndarray:
        """File vertex id of every row of :meth:`basis` ``.evecs`` (cleaning may drop
        vertices); read-only."""
        return self._stored(shape_id)[1]

    def _stored(self, shape_id: str) -> tuple[StoredBasis, np.ndarray]:
        sid = str(shape_id)
        if sid in self._basis_cache:
            self._basis_cache.move_to_end(sid)
            return self._basis_cache[sid]
        _, g, p = self.locate(sid)
        node = level_path(1, g)
        off = self.store.read(node, "offsets")["offsets"]
        ids = np.asarray(self.store.root[f"{node}/vertex_ids"][int(off[p]): int(off[p + 1])])
        basis = stored_basis(self.store, g, p)
        for a in (basis.evecs, basis.evals, basis.mass, ids):
            if a is not None:
                a.flags.writeable = False  # shared by every caller: nobody may change it
        self._basis_cache[sid] = (basis, ids)
        while len(self._basis_cache) > BASIS_CACHE_SHAPES:
            self._basis_cache.popitem(last=False)
        return basis, ids

    def samples(self, shape_id: str) -> np.ndarray:
        """The shape's farthest-point samples (cleaned-mesh vertex indices)."""
        _, g, p = self.locate(shape_id)
        return np.asarray(self.store.read_rows(level_path(1, g), "samples", p))

    def latent(self, shape_id: str) -> np.ndarray:
        """``Y_i`` (L, K): the shape's functions -> the unified latent space (eq. 10)."""
        net = self.network
        i = net.index(str(shape_id))
        return np.asarray(net.Y[i][:, : int(net.basis_sizes[i])])

    # -- maps -----------------------------------------------------------------------------
    def functional_map(self, source: str, target: str) -> np.ndarray:
        """``X_st = Y_t^+ Y_s`` (K, K): source coefficients -> target coefficients.

        A refined run whose latent bases were not made orthogonal (rigid and upright
        matchers, :func:`fmapflow.config.refined_orthogonal`) carries functions through
        :attr:`basis_network`: its refined bases are ill-conditioned (condition numbers
        in the thousands), and functions carried by their maps come out wrong (COSEG
        chairs, rigid: part labels transferred 0.676 through the refined maps, 0.781
        through the coarse latent functions, 0.771 unrefined).  The returned map is then
        that network's in its leading ``basis_size`` block, zero elsewhere, so that its
        shape stays (K, K).
        """
        source, target = str(source), str(target)
        cfg = self.config
        if not stored_refined(cfg) or refined_orthogonal(cfg):
            return self.network.map(source, target)
        Xc = self.basis_network.map(source, target)
        i, j = self.network.index(source), self.network.index(target)
        X = np.zeros((int(self.network.basis_sizes[j]), int(self.network.basis_sizes[i])))
        X[: Xc.shape[0], : Xc.shape[1]] = Xc
        return X

    @cached_property
    def basis_network(self) -> MapNetwork:
        """The network at the run's ``basis_size``, which co-segmentation, exploration and
        (for refined runs without orthogonal bases) function transfer read.

        * An unrefined run: :attr:`network`.
        * A refined single-level run whose refined bases are not orthogonal (rigid,
          upright: :func:`fmapflow.config.keeps_solved_network`): the group's own solution
          of (7)-(8) before the refinement (stored beside it, ``Y_solved``), with the same
          shapes in the same order as :attr:`network`.
        * Any other refined run (or a store written before ``Y_solved``): the refined
          network's coarse latent functions (:meth:`MapNetwork.coarse`).

        Measured, co-segmentation (``bench_coseg.py``) through the solution before the
        refinement / the coarse latent functions: 24 generated chairs (rigid) 0.801 /
        0.681, COSEG chairs (rigid, harmonized) 0.931 / 0.918; but with orthogonal bases
        (spectral) 0.698 / 0.718 on COSEG and a Rand index of 0.731 / 0.771 on SHREC'07
        humans, hence the rule.
        """
        cfg, net = self.config, self.network
        if not stored_refined(cfg):
            return net
        size = int(cfg["basis_size"])
        d = None
        if keeps_solved_network(cfg):
            try:
                d = self.store.read(level_path(1, 0), "members", "Y_solved", "Y_pinv_solved")
            except InputError:  # written before Y_solved was kept
                d = None
        if d is not None:
            ids = self.ids
            pos = {ids[int(k)]: p for p, k in enumerate(d["members"])}
            order = [pos[s] for s in net.shape_ids]
            return MapNetwork(Y=d["Y_solved"][order], Y_pinv=d["Y_pinv_solved"][order],
                              basis_sizes=np.full(len(order), size),
                              shape_ids=list(net.shape_ids),
                              meta={**net.meta, "solved": size})
        return net.coarse(size)

    def _rows(self, shape_id: str, vertices) -> np.ndarray:
        src_ids = self.vertex_ids(shape_id)
        v = np.asarray(vertices, dtype=np.int64).ravel()
        lookup = {int(x): k for k, x in enumerate(src_ids)}
        bad = [int(x) for x in v if int(x) not in lookup]
        if bad:
            raise InputError(self._unusable(shape_id, src_ids, bad))
        return np.array([lookup[int(x)] for x in v], dtype=np.int64)

    def _unusable(self, shape_id: str, src_ids: np.ndarray, bad: list[int]) -> str:
        """Why file vertex ids of a shape have no row: out of range of the file, or removed
        by cleaning (the reason read from the file, when it can still be read)."""
        top = int(src_ids.max())
        try:
            mesh = self.mesh_file(shape_id)
        except FmapflowError:  # the file moved since the run: the store alone tells less
            mesh = None
        n_file = referenced = None
        if mesh is not None and len(mesh.vertices) > top:
            n_file = len(mesh.vertices)
            referenced = np.zeros(n_file, dtype=bool)
            referenced[np.asarray(mesh.faces, dtype=np.int64).ravel()] = True
        n = n_file if n_file is not None else top + 1
        bad = sorted(set(bad))
        inside = [b for b in bad if 0 <= b < n]
        why = ({"unreferenced by any face or only in zero-area faces": inside}
               if referenced is None else
               {"unreferenced by any face": [b for b in inside if not referenced[b]],
                "only in degenerate (zero-area) faces, which were dropped":
                    [b for b in inside if referenced[b]]})
        parts = [f"{_vertex_list(ids)} {'was' if len(ids) == 1 else 'were'} removed by "
                 f"cleaning ({reason})" for reason, ids in why.items() if ids]
        outside = [b for b in bad if not 0 <= b < n]
        if outside:
            size = (f"the file has {n_file} vertices" if n_file is not None
                    else f"the largest stored id is {top}")
            parts.append(f"{_vertex_list(outside)} {'is' if len(outside) == 1 else 'are'} "
                         f"out of range ({size})")
        missing = np.setdiff1d(np.arange(n), src_ids)
        usable = f"vertices 0..{n - 1} are usable" + (
            f" except {_id_text(missing)}" if missing.size else "")
        return f"source {shape_id!r}: " + "; ".join(parts) + f"; {usable}"

    def transfer(self, source: str, target: str, vertices, *,
                 conversion: str = "auto") -> np.ndarray:
        """Image on ``target`` of source vertices through the network's map.

        ``conversion`` (:mod:`fmapflow.workflow.conversion`): ``"embedding"``, the target
        vertex nearest in the network's embedding (spectral coordinates carried by
        ``X_st``, or in a refined network the latent coordinates ``Phi Y^+``);
        ``"guided"``, of the 20 nearest in it the one nearest in space to where the run's
        matcher puts the vertex (needs the input meshes); ``"deformed"``, the same after
        bending the matcher's alignment onto the target; ``"parts"``, deformed and then,
        when both shapes are polygon soups, each part mapped box to box onto the part it
        mostly lands in (:func:`fmapflow.maps.components.fit_components`); ``"auto"``
        (default), parts for the runs of the rigid and upright matchers whose meshes can be
        read, else embedding.  Each vertex's image does not depend on the other vertices
        asked for.

        Parameters
        ----------
        source, target : str
            Shape ids.
        vertices : array_like of int
            Vertex ids of the source file (0-based, as in the file).
        conversion : {"auto", "embedding", "guided", "deformed", "parts"}

        Returns
        -------
        ndarray of int64
            Vertex ids of the target file, one per source vertex.
        """
        self.network  # noqa: B018 -- an unfinished run fails here, before any look-up
        self.locate(source), self.locate(target)
        rows = self._rows(source, vertices)
        return self.vertex_ids(target)[self.transfer_rows(source, target, rows,
                                                          conversion=conversion)]

    def point_conversion(self, conversion: str = "auto") -> str:
        """The conversion ``conversion`` resolves to in this run: "embedding", "guided",
        "deformed" or "parts" (:func:`fmapflow.workflow.conversion.resolve_conversion`)."""
        return resolve_conversion(self.config, conversion)

    def transfer_rows(self, source: str, target: str, rows, *,
                      conversion: str = "auto") -> np.ndarray:
        """:meth:`transfer` on stored-basis rows (cleaned-mesh vertex indices) -> rows."""
        return convert_rows(self, str(source), str(target), np.asarray(rows, dtype=np.int64),
                            conversion)

    def match(self, source: str, target: str, vertices=None) -> np.ndarray:
        """The run's pairwise matcher alone, no network (``fmapflow match --store``).

        The map the network started from: the run's matcher, configuration and samples
        on the two meshes (:func:`fmapflow.maps.pairwise.match_shapes`).

        Parameters
        ----------
        source, target : str
            Shape ids.
        vertices : array_like of int, optional
            File vertex ids of the source (default: every vertex of its file).

        Returns
        -------
        ndarray of int64
            Target file vertex id per source vertex (-1: no image).
        """
        return self._match_meshes(self.checked_mesh(source), self.checked_mesh(target),
                                  str(source), str(target), vertices)

    def _match_meshes(self, src: Shape, tgt: Shape, source: str, target: str, vertices, *,
                      positions: bool = False) -> np.ndarray:
        """:func:`match_shapes` of two loaded meshes with the run's options (or, with
        ``positions``, :func:`align_shapes`: where a spatial matcher puts the vertices)."""
        cfg = self.config
        opts = {"matcher": cfg["matcher"], "vertices": vertices, "samples": int(cfg["samples"]),
                "seed": int(cfg["seed"]), "source_samples": self.samples(source),
                "target_samples": self.samples(target), "cache": self._match_cache}
        out = align_shapes(src, tgt, **opts) if positions else match_shapes(src, tgt, **opts)[0]
        limit = match_cache_limit(cfg["matcher"])
        while len(self._match_cache) > limit:  # least recently used first
            self._match_cache.popitem(last=False)
        return out

    def pointwise_map(self, source: str, target: str, *,
                      conversion: str = "auto") -> np.ndarray:
        """The dense point map: target file vertex id of every source file vertex.

        ``conversion`` as for :meth:`transfer`.

        Returns
        -------
        ndarray of int64, shape (source file vertices,)
            Entry v is the image of source vertex v; -1 for vertices removed by cleaning.
        """
        src_ids = self.vertex_ids(source)
        # one entry per vertex of the file, also when its last vertices were cleaned away
        out = np.full(self.file_vertex_count(source), -1, dtype=np.int64)
        out[src_ids] = self.transfer(source, target, src_ids, conversion=conversion)
        return out

    # -- fields and plain files (fmapflow export) ------------------------------------------
    def file_vertex_count(self, shape_id: str) -> int:
        """Vertices of the shape's input file (those removed by cleaning included)."""
        sid = str(shape_id)
        if sid not in self._file_vertices:
            top = int(self.vertex_ids(sid).max()) + 1
            try:
                n = len(self.mesh_file(sid).vertices)
            except FmapflowError:  # the file moved since the run: the store tells its ids
                n = top
            self._file_vertices[sid] = max(n, top)
        return self._file_vertices[sid]

    def _mass(self, shape_id: str, basis: StoredBasis) -> np.ndarray:
        if basis.mass is not None:
            return np.asarray(basis.mass, dtype=np.float64)
        shape = self.mesh(shape_id, check=True)  # a version-1 store: lumped vertex areas
        a = shape.vertex_areas
        return a / a.sum()

    def transfer_field(self, source: str, target: str, values) -> np.ndarray:
        """A function on the source's vertices carried to the target through the network.

        ``f_t = Phi_t X_st Phi_s^+ f_s`` with ``Phi_s^+ = Phi_s^T diag(mass)``: the
        least-squares coefficients of ``f_s`` in the source's (mass-orthonormal) basis,
        mapped by the functional map, evaluated at the target's vertices.  What of ``f_s``
        lies outside the K-dimensional basis is lost: ``transfer_field(s, s, f)`` is the
        projection ``Phi_s Phi_s^+ f`` of f.

        Parameters
        ----------
        source, target : str
            Shape ids.
        values : array_like, shape (n,) or (n, C)
            One value (or row of C channels) per source file vertex, in file order (n the
            file's vertex count, ``len(pointwise_map(...))``); rows of vertices removed
            by cleaning are ignored.

        Returns
        -------
        ndarray of float64, shape (target file vertices,) or (target file vertices, C)
            NaN at target vertices removed by cleaning.
        """
        f = np.asarray(values, dtype=np.float64)
        if f.ndim not in (1, 2):
            raise InputError(f"values must be 1-D or 2-D (one row per vertex), got {f.shape}")
        X = self.functional_map(source, target)
        src, dst = self.vertex_ids(source), self.vertex_ids(target)
        n_src = self.file_vertex_count(source)
        if not int(src.max()) + 1 <= len(f) <= n_src:
            raise InputError(f"source {source!r}: {len(f)} values for its {n_src} file "
                             "vertices (one per file vertex, in file order)")
        rows = f[src].reshape(len(src), -1)
        if not np.all(np.isfinite(rows)):
            raise InputError(f"source {source!r}: the values hold NaN or inf")
        bs, bt = self.basis(source), self.basis(target)
        coef = bs.evecs.T @ (self._mass(source, bs)[:, None] * rows)  # Phi_s^+ f_s (K, C)
        out = np.full((self.file_vertex_count(target), rows.shape[1]), np.nan)
        out[dst] = bt.evecs @ (X @ coef)
        return out[:, 0] if f.ndim == 1 else out

    def colour_field(self, template: str) -> np.ndarray:
        """A smooth colour per file vertex of ``template``: its position normalized to the
        bounding box of the kept vertices, xyz -> RGB in [0, 1] (n file vertices, 3)."""
        V = np.asarray(self.mesh_file(template).vertices, dtype=np.float64)
        kept = V[self.vertex_ids(template)]
        lo, hi = kept.min(axis=0), kept.max(axis=0)
        rgb = (V - lo) / np.maximum(hi - lo, 1e-12)
        out = np.full((self.file_vertex_count(template), 3), np.nan)
        out[: len(V)] = np.clip(rgb, 0.0, 1.0)
        return out

    def export_pair(self, source: str, target: str, out: str | Path, *,
                    conversion: str = "auto") -> dict[str, Path]:
        """Write ``out/maps/<source>__<target>.npz`` and ``.csv``.

        The NPZ (plain arrays, ``numpy.load(..., allow_pickle=False)``): ``pointmap``
        (int64, target file vertex id per source file vertex, -1 for removed vertices:
        :meth:`pointwise_map`), ``fmap`` (K, K: :meth:`functional_map`), ``source`` /
        ``target`` (0-d str: the ids) and ``source_vertices`` / ``target_vertices`` (file
        vertex counts).  The CSV: ``source_vertex,target_vertex``, one row per source file
        vertex.  ``conversion`` as for :meth:`transfer`.  Returns ``{"npz": path, "csv":
        path}``.
        """
        source, target = str(source), str(target)
        n_src = self.file_vertex_count(source)
        pm = self.pointwise_map(source, target, conversion=conversion)  # per file vertex
        stem = Path(out) / "maps" / pair_stem(source, target)
        npz = write_plain_npz(stem.with_name(stem.name + ".npz"), {
            "pointmap": pm, "fmap": np.asarray(self.functional_map(source, target)),
            "source": np.array(source), "target": np.array(target),
            "source_vertices": np.int64(n_src),
            "target_vertices": np.int64(self.file_vertex_count(target))})
        return {"npz": npz, "csv": write_pointmap_csv(stem.with_name(stem.name + ".csv"), pm)}

    def export_shape(self, shape_id: str, out: str | Path) -> Path:
        """Write ``out/shapes/<id>.npz`` (plain arrays): ``evecs`` (float32, n x K, as
        stored), ``evals``, ``mass``, ``vertex_ids`` (file vertex id of every row),
        ``latent`` (``Y_i``, L x K), ``id`` (0-d str) and ``file_vertices``."""
        sid = str(shape_id)
        b = self.basis(sid)
        return write_plain_npz(Path(out) / "shapes" / f"{sid}.npz", {
            "evecs": b.evecs.astype(np.float32), "evals": np.asarray(b.evals),
            "mass": self._mass(sid, b), "vertex_ids": np.asarray(self.vertex_ids(sid)),
            "latent": self.latent(sid), "id": np.array(sid),
            "file_vertices": np.int64(self.file_vertex_count(sid))})


def open_store(path: str | Path, *, verify: bool = False,
               storage_options: dict | None = None) -> StoredNetwork:
    """Open a run store for reading (:class:`StoredNetwork`).

    Parameters
    ----------
    path : str or Path
        The run's Zarr store (``fmapflow run --store``): a local path or an fsspec URL.
    verify : bool
        Verify the digests of the network blocks when they are first read.
    storage_options : dict, optional
        fsspec options for URLs (:mod:`fmapflow.locations`).

    Raises
    ------
    InputError
        Not a fmapflow store, or an unsupported format version.
    """
    return StoredNetwork(path, verify=verify, storage_options=storage_options)


def _locate(st: RunStore, shape_id: str) -> tuple[int, int, int]:
    """(shape index, level-1 group, position in it) of a shape id."""
    ids = st.meta["shapes"]["ids"]
    try:
        s = ids.index(str(shape_id))
    except ValueError:
        failed = {f["id"]: f["reason"] for f in st.meta["shapes"]["failures"]}
        if str(shape_id) in failed:
            raise InputError(
                f"shape {shape_id!r} was set aside: {failed[str(shape_id)]}") from None
        hint = ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "")
        raise InputError(
            f"{st.path}: no shape {shape_id!r} in this run (its {len(ids)} ids: {hint})"
        ) from None
    for g, mem in enumerate(st.meta["hierarchy"]["levels"][0]):
        if s in mem:
            node = level_path(1, g)
            kept = st.read(node, "members")["members"]
            hit = np.flatnonzero(kept == s)
            if hit.size == 0:
                m = st.marker(node) or {}
                why = [f["reason"] for f in m.get("summary", {}).get("failed", [])
                       if f["id"] == str(shape_id)]
                raise InputError(f"shape {shape_id!r} was set aside: {why[0] if why else '?'}")
            return s, g, int(hit[0])
    raise InputError(f"{st.path}: shape {shape_id!r} is in no group")  # pragma: no cover
