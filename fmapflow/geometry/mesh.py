"""Shapes: loading, validation and topology checks of triangle meshes.

A :class:`Shape` is an immutable triangle mesh with an id.  :func:`load_shape` reads one file
through trimesh and validates it; :func:`load_collection` finds and loads a whole collection
(a folder or a manifest), setting bad shapes aside in ``Collection.failures``.

Cleaning.  Zero-area faces are dropped and vertices no face references are removed; both are
logged.  When that happens the indices of the file no longer equal the indices of the shape, so
:class:`Shape` keeps ``source_face_ids`` / ``source_vertex_ids`` (None when nothing was removed,
the common case) and the helpers :meth:`Shape.map_face_values` and
:meth:`Shape.map_vertex_ids` translate per-file data (segmentation labels, feature-point vertex
ids) to the shape.  Note that trimesh triangulates polygon faces (quads first listed after the
triangles), so per-face labels in file order only line up for triangle-only files.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path, PurePosixPath

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components

from ..conventions import sort_shape_ids
from ..errors import InputError, ShapeError
from ..locations import Location, as_location, is_url
from .adjacency import vertex_components

__all__ = ["SUPPORTED_EXTENSIONS", "Shape", "Collection", "shape_from_arrays", "load_shape",
           "shape_id_from_path", "sort_shape_ids", "find_shape_files", "load_collection",
           "read_trimesh"]

logger = logging.getLogger("fmapflow.geometry")

#: File extensions :func:`load_collection` looks for (lower case, with the dot).
SUPPORTED_EXTENSIONS: tuple[str, ...] = (".off", ".obj", ".ply", ".stl", ".glb", ".gltf")

# A face whose area is below DEGENERATE_AREA * diag**2 (diag = bounding-box diagonal) counts as
# degenerate: about the area of a triangle with sides 1e-7 * diag, far below any modelled detail
# but well above the rounding noise of the cross product (~1e-16 * diag**2).
DEGENERATE_AREA = 1e-14
# More than this fraction of degenerate faces means the file is broken, not merely untidy.
MAX_DEGENERATE_FRACTION = 0.5
MIN_VERTICES = 4


def _face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def _readonly(a: np.ndarray) -> np.ndarray:
    # A read-only view: the caller's array keeps its own flags.
    a = np.ascontiguousarray(a).view()
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Shape:
    """An immutable, validated triangle mesh.

    Attributes
    ----------
    id : str
        Stable shape id (see :mod:`fmapflow.conventions`).
    vertices : ndarray of float64, shape (n, 3)
    faces : ndarray of int64, shape (f, 3)
        Vertex indices of each triangle.
    face_areas : ndarray of float64, shape (f,)
    path : str or None
        File the shape was loaded from.
    source_vertex_ids : ndarray of int64, shape (n,), or None
        Index in the file of every vertex, when cleaning removed unreferenced vertices.
    source_face_ids : ndarray of int64, shape (f,), or None
        Index (in the loaded triangle list) of every face, when degenerate faces were dropped.

    Notes
    -----
    Topology properties are computed on first use and cached.  ``is_manifold_mesh`` is the
    strict test: every edge lies in one or two faces and the faces around every vertex form a
    single fan.  Orientation is not required (the cotangent Laplacian does not depend on it;
    see ``is_oriented``), and neither is a single component (see ``n_components``); the
    automatic choice of basis in :func:`fmapflow.geometry.choose_method` combines them.
    """

    id: str
    vertices: np.ndarray
    faces: np.ndarray
    face_areas: np.ndarray
    path: str | None = None
    source_vertex_ids: np.ndarray | None = field(default=None, repr=False)
    source_face_ids: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("vertices", "faces", "face_areas", "source_vertex_ids", "source_face_ids"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _readonly(value))

    def __repr__(self) -> str:
        return (
            f"Shape(id={self.id!r}, n_vertices={self.n_vertices}, n_faces={self.n_faces}, "
            f"path={self.path!r})"
        )

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def area(self) -> float:
        """Total surface area."""
        return float(self.face_areas.sum())

    @cached_property
    def vertex_areas(self) -> np.ndarray:
        """Lumped (barycentric) vertex areas: a third of every incident face's area.

        Returns
        -------
        ndarray, shape (n_vertices,)
            Sums to :attr:`area`; 0 for a vertex in no face.
        """
        a = np.bincount(np.asarray(self.faces).ravel(), minlength=self.n_vertices,
                        weights=np.repeat(np.asarray(self.face_areas, dtype=float) / 3.0, 3))
        a.setflags(write=False)
        return a

    @cached_property
    def bbox_diagonal(self) -> float:
        """Length of the diagonal of the axis-aligned bounding box."""
        return float(np.linalg.norm(np.ptp(self.vertices, axis=0)))

    @cached_property
    def _edge_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # Undirected edge keys of the 3f half-edges, with the sort order and run counts.
        f = self.faces
        a = f.ravel()
        b = f[:, [1, 2, 0]].ravel()
        keys = np.minimum(a, b) * self.n_vertices + np.maximum(a, b)
        order = np.argsort(keys, kind="stable")
        _, counts = np.unique(keys[order], return_counts=True)
        return keys, order, counts

    @cached_property
    def n_edges(self) -> int:
        """Number of distinct undirected edges."""
        return int(self._edge_data[2].size)

    @cached_property
    def n_nonmanifold_edges(self) -> int:
        """Edges shared by more than two faces."""
        return int((self._edge_data[2] > 2).sum())

    @cached_property
    def n_boundary_edges(self) -> int:
        """Edges of exactly one face."""
        return int((self._edge_data[2] == 1).sum())

    @cached_property
    def n_nonmanifold_vertices(self) -> int:
        """Vertices whose incident faces do not form one edge-connected fan."""
        keys, order, counts = self._edge_data
        nf = self.n_faces
        # Corner c = 3*face + local index; the half-edge 3*face + i runs corner i -> i+1.
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pair = starts[counts == 2]
        h1, h2 = order[pair], order[pair + 1]
        # Two faces sharing edge {u, w}: join their corners at u, and their corners at w.
        f1, i1 = np.divmod(h1, 3)
        f2, i2 = np.divmod(h2, 3)
        u1, w1 = 3 * f1 + i1, 3 * f1 + (i1 + 1) % 3
        u2, w2 = 3 * f2 + i2, 3 * f2 + (i2 + 1) % 3
        vid = self.faces.ravel()
        same = vid[u1] == vid[u2]  # same direction (inconsistent orientation) or opposite
        rows = np.concatenate([u1, w1])
        cols = np.concatenate([np.where(same, u2, w2), np.where(same, w2, u2)])
        g = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(3 * nf, 3 * nf))
        _, label = connected_components(g, directed=False)
        fans = np.unique(vid.astype(np.int64) * (3 * nf) + label)
        per_vertex = np.bincount(fans // (3 * nf), minlength=self.n_vertices)
        return int((per_vertex > 1).sum())

    @cached_property
    def is_manifold_mesh(self) -> bool:
        """True if every edge is in 1 or 2 faces and every vertex has a single face fan."""
        if (np.diff(np.sort(self.faces, axis=1), axis=1) == 0).any():
            return False
        return self.n_nonmanifold_edges == 0 and self.n_nonmanifold_vertices == 0

    @cached_property
    def is_oriented(self) -> bool:
        """True if no directed edge occurs twice (adjacent faces are consistently oriented)."""
        f = self.faces
        a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
        return bool(np.unique(a * self.n_vertices + b).size == a.size)

    @cached_property
    def n_components(self) -> int:
        """Number of connected components, faces being connected through shared vertices."""
        return int(self.component_labels.max()) + 1 if self.n_vertices else 0

    @cached_property
    def component_labels(self) -> np.ndarray:
        """Connected component of every vertex, read-only int64 (n_vertices,), from 0
        (:func:`fmapflow.geometry.adjacency.vertex_components`)."""
        return vertex_components(self.vertices, self.faces)

    @cached_property
    def part_labels(self) -> np.ndarray:
        """The parts of a polygon soup: :attr:`component_labels`, unless the file is in
        pieces of under 4 faces on average (STL, separate triangles): then faces whose
        edges coincide (within 1e-9 of the bounding-box diagonal) are welded first."""
        if self.n_components * 4 <= self.n_faces:
            return self.component_labels
        diag = float(np.linalg.norm(np.ptp(self.vertices, axis=0))) if self.n_vertices else 0
        return vertex_components(self.vertices, self.faces, weld=1e-9 * diag)

    @property
    def n_parts(self) -> int:
        """Number of distinct :attr:`part_labels`."""
        return int(self.part_labels.max()) + 1 if self.n_vertices else 0

    def map_face_values(self, values: np.ndarray) -> np.ndarray:
        """Per-face values given in file order -> values for ``self.faces``.

        Parameters
        ----------
        values : ndarray, shape (f_file, ...)
            One row per face of the loaded file (e.g. segmentation labels).

        Returns
        -------
        ndarray, shape (n_faces, ...)
        """
        values = np.asarray(values)
        if self.source_face_ids is None:
            if values.shape[0] != self.n_faces:
                raise ValueError(f"{values.shape[0]} values for {self.n_faces} faces")
            return values
        if values.shape[0] <= int(self.source_face_ids.max()):
            raise ValueError(f"{values.shape[0]} values: fewer than the faces of the file")
        return values[self.source_face_ids]

    def map_vertex_ids(self, ids: np.ndarray) -> np.ndarray:
        """Vertex indices of the file -> indices into ``self.vertices`` (-1 where removed)."""
        ids = np.asarray(ids, dtype=np.int64)
        if self.source_vertex_ids is None:
            return ids
        lookup = np.full(int(self.source_vertex_ids.max()) + 1, -1, dtype=np.int64)
        lookup[self.source_vertex_ids] = np.arange(self.n_vertices)
        out = np.full(ids.shape, -1, dtype=np.int64)
        ok = (ids >= 0) & (ids < lookup.size)
        out[ok] = lookup[ids[ok]]
        return out

    def to_trimesh(self):
        """The shape as a ``trimesh.Trimesh`` (no processing, same vertex and face order)."""
        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces, process=False)


def shape_from_arrays(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    shape_id: str,
    path: str | Path | None = None,
) -> Shape:
    """Validate and clean raw mesh arrays into a :class:`Shape`.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like of int, shape (f, 3)
    shape_id : str
    path : str or Path, optional
        Source file, used in error messages.

    Returns
    -------
    Shape

    Raises
    ------
    ShapeError
        No faces, non-finite coordinates, face indices out of range, fewer than 4 referenced
        vertices, all (or more than half of the) faces degenerate.  Degenerate faces (area
        below ``1e-14 * diag**2``, or a repeated vertex index) are otherwise dropped with a
        logged warning, and unreferenced vertices removed.
    """
    where = None if path is None else str(path)
    try:
        v = np.array(vertices, dtype=np.float64)  # a copy: the shape must not alias input
        f = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise ShapeError(where, f"vertices/faces are not numeric arrays ({exc})") from exc
    if f.size == 0:
        raise ShapeError(where, "mesh has no faces")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError(where, f"vertices have shape {v.shape}, expected (n, 3)")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ShapeError(where, f"faces have shape {f.shape}, expected (f, 3) triangles")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
            raise ShapeError(where, "face indices are not integers")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        bad = int(f.max()) if f.max() >= len(v) else int(f.min())
        raise ShapeError(where, f"face index {bad} out of range for {len(v)} vertices")
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    finite = np.isfinite(v).all(axis=1)
    if not finite[used].all():
        first = int(np.flatnonzero(used & ~finite)[0])
        raise ShapeError(where, f"vertex {first} has a non-finite (NaN/inf) coordinate")
    if used.sum() < MIN_VERTICES:
        raise ShapeError(
            where, f"only {int(used.sum())} referenced vertices (at least {MIN_VERTICES} needed)"
        )

    diag = float(np.linalg.norm(np.ptp(v[used], axis=0)))
    areas = _face_areas(v, f)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    degenerate = repeated | (areas <= DEGENERATE_AREA * diag**2)
    n_bad = int(degenerate.sum())
    source_faces = None
    if n_bad:
        if n_bad == len(f):
            raise ShapeError(where, f"all {len(f)} faces are degenerate (zero area)")
        if n_bad > MAX_DEGENERATE_FRACTION * len(f):
            raise ShapeError(
                where, f"{n_bad} of {len(f)} faces are degenerate (zero area): mesh is broken"
            )
        logger.warning("%s: dropped %d degenerate (zero-area) faces of %d", where, n_bad, len(f))
        keep = np.flatnonzero(~degenerate)
        f, areas, source_faces = f[keep], areas[keep], keep

    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    source_vertices = None
    if not used.all():
        if used.sum() < MIN_VERTICES:
            raise ShapeError(
                where,
                f"only {int(used.sum())} vertices left after dropping degenerate faces",
            )
        logger.warning("%s: removed %d unreferenced vertices", where, int((~used).sum()))
        source_vertices = np.flatnonzero(used)
        remap = np.full(len(v), -1, dtype=np.int64)
        remap[source_vertices] = np.arange(source_vertices.size)
        v, f = v[source_vertices], remap[f]
    return Shape(
        id=str(shape_id),
        vertices=v,
        faces=f,
        face_areas=areas,
        path=where,
        source_vertex_ids=source_vertices,
        source_face_ids=source_faces,
    )


def shape_id_from_path(path: str | Path) -> str:
    """Shape id of a file (or URL): its stem, or the parent folder's name for
    ``<id>/mesh.<ext>``."""
    p = PurePosixPath(str(path).split("://", 1)[1]) if is_url(path) else Path(path)
    if p.stem.lower() == "mesh" and p.parent.name:
        return p.parent.name
    return p.stem


def read_trimesh(path: Path | str, *, storage_options: Mapping | None = None):
    """The triangle mesh of a file (or fsspec URL) as trimesh loads it (unprocessed:
    vertex and face order kept); ShapeError naming the file if it holds none."""
    try:
        if is_url(path):
            loc = as_location(path, storage_options)
            data = loc.read_bytes()
            if data is None:
                raise ShapeError(path, "file not found")
            loaded = trimesh.load(io.BytesIO(data), file_type=loc.suffix.lstrip(".").lower(),
                                  force="mesh", process=False)
        else:
            loaded = trimesh.load(str(path), force="mesh", process=False)
    except ShapeError:
        raise
    except Exception as exc:  # trimesh raises many types for a bad file
        raise ShapeError(path, f"cannot read mesh file ({type(exc).__name__}: {exc})") from exc
    if isinstance(loaded, trimesh.Scene):  # a scene with no geometry
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise ShapeError(path, "file contains no triangle mesh")
        loaded = trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise ShapeError(path, f"file contains no triangle mesh (got {type(loaded).__name__})")
    return loaded


def load_shape(path: str | Path, *, shape_id: str | None = None,
               storage_options: Mapping | None = None) -> Shape:
    """Load and validate one mesh file.

    Parameters
    ----------
    path : str or Path
        OFF (incl. ``NOFF``/``COFF`` headers and nonzero edge counts), OBJ, PLY, STL, GLB/GLTF.
        Scenes are flattened into one mesh (transforms applied).  An fsspec URL
        (``s3://bucket/shapes/a.off``) is read through fsspec.
    shape_id : str, optional
        Defaults to :func:`shape_id_from_path`.
    storage_options : mapping, optional
        fsspec options for a URL (:mod:`fmapflow.locations`).

    Returns
    -------
    Shape

    Raises
    ------
    ShapeError
        Missing or unreadable file, or any check of :func:`shape_from_arrays`.
    """
    if is_url(path):
        p: Path | str = str(path)
        mesh = read_trimesh(p, storage_options=storage_options)
    else:
        p = Path(path)
        if not p.is_file():
            raise ShapeError(p, "file not found" if not p.exists() else "not a regular file")
        mesh = read_trimesh(p)
    return shape_from_arrays(
        np.asarray(mesh.vertices),
        np.asarray(mesh.faces),
        shape_id=shape_id if shape_id is not None else shape_id_from_path(p),
        path=p,
    )


def _add_unique(found: dict[str, Path | str], sid: str, path: Path | str) -> None:
    if sid in found:
        raise InputError(f"duplicate shape id {sid!r}: {found[sid]} and {path}")
    found[sid] = path


def _read_manifest(path: Path | Location) -> dict[str, Path | str]:
    remote = isinstance(path, Location) and not path.local

    def base(value: str) -> Path | str:
        """An entry's file: a URL as it is, else relative to the manifest's folder."""
        if is_url(value):
            return value
        return path.parent.child(value).url if remote else path.parent / value

    if remote:
        raw = path.read_bytes()
        if raw is None:
            raise InputError(f"{path}: collection source not found")
        text = raw.decode("utf-8-sig")
    else:
        text = path.read_text(encoding="utf-8-sig")
    found: dict[str, Path | str] = {}
    if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):

        def no_duplicates(pairs):
            out: dict = {}
            for key, value in pairs:
                if key in out:
                    raise InputError(
                        f"{path}: duplicate shape id {key!r}: {out[key]!r} and {value!r}"
                    )
                out[key] = value
            return out

        try:
            data = json.loads(text, object_pairs_hook=no_duplicates)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: invalid JSON manifest ({exc})") from exc
        if not isinstance(data, dict):
            raise InputError(f"{path}: JSON manifest must be an object {{id: path}}")
        # A fmapflow synthetic-collection manifest keeps {id: {"shape": path, ...}} in "shapes".
        entries = data["shapes"] if isinstance(data.get("shapes"), dict) else data
        for sid, value in entries.items():
            if isinstance(value, dict):
                value = value.get("shape", value.get("path"))
            if not isinstance(value, str):
                raise InputError(f"{path}: manifest entry {sid!r} has no path string")
            found[str(sid)] = base(value)
        return found
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    delimiter = "," if any("," in ln for ln in lines) else ("\t" if "\t" in text else None)
    rows = (
        csv.reader(lines, delimiter=delimiter) if delimiter else (ln.split(None, 1) for ln in lines)
    )
    for lineno, row in enumerate(rows, start=1):
        row = [c.strip() for c in row]
        if len(row) != 2 or not row[0] or not row[1]:
            raise InputError(f"{path}: line {lineno}: expected 'id,path', got {row!r}")
        if lineno == 1 and [c.lower() for c in row] == ["id", "path"]:
            continue
        _add_unique(found, row[0], base(row[1]))
    return found




def _walk_shape_files(root: Path) -> tuple[list[Path], int, int]:
    """Shape files under a folder, following symbolic links to folders and files.

    A real folder is entered once, so a link loop (a link to an ancestor) or two links to
    one folder add nothing twice.  Paths are kept as found (through the links: the id of
    ``DIR/<link>/mesh.off`` is ``<link>``).  Returns the sorted paths, the number of linked
    folders entered and the number of linked shape files.
    """
    files: list[Path] = []
    seen: set[str] = set()
    linked_dirs = linked_files = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []  # visited already: do not descend again
            continue
        seen.add(real)
        linked_dirs += dirpath != str(root) and os.path.islink(dirpath)
        for name in filenames:
            p = Path(dirpath, name)
            if p.suffix.lower() not in SUPPORTED_EXTENSIONS:
                continue
            if p.is_file():
                files.append(p)
                linked_files += p.is_symlink()
            elif p.is_symlink():
                logger.warning("%s: broken symbolic link (to %s), skipped", p, os.readlink(p))
    return sorted(files), linked_dirs, linked_files


def find_shape_files(
    source: str | Path | Mapping[str, str | Path] | Sequence[str | Path], *,
    storage_options: Mapping | None = None,
) -> dict[str, Path | str]:
    """Find the shape files of a collection, without loading them.

    Parameters
    ----------
    source : str, Path, mapping or sequence
        A folder (searched recursively for :data:`SUPPORTED_EXTENSIONS`, following symbolic
        links to folders and files, each real folder once; ``<class>/<id>/mesh.off``
        gives id ``<id>``), a manifest file (JSON object ``{id: path}``, or a fmapflow
        synthetic-collection ``manifest.json`` with ``{"shapes": {id: {"shape": path}}}``, or a
        two-column
        ``id,path`` CSV / tab / whitespace text file, optional ``id,path`` header, ``#``
        comments; relative paths are relative to the manifest's folder), a mapping
        ``{id: path}`` or a sequence of paths.  The folder or manifest may be an fsspec
        URL (``s3://bucket/shapes/``), and entries may be URLs.
    storage_options : mapping, optional
        fsspec options for a URL source (:mod:`fmapflow.locations`).

    Returns
    -------
    dict
        ``{id: path}`` in :func:`sort_shape_ids` order (URLs stay strings).

    Raises
    ------
    InputError
        Missing source, bad manifest, or two files with the same id (both are named).
    """
    found: dict[str, Path | str] = {}

    def file_of(p):
        return str(p) if is_url(p) else Path(p)

    if isinstance(source, Mapping):
        for sid, p in source.items():
            _add_unique(found, str(sid), file_of(p))
    elif isinstance(source, (list, tuple)):
        for p in source:
            _add_unique(found, shape_id_from_path(p), file_of(p))
    elif is_url(source):
        found = _find_remote(as_location(source, storage_options))
    else:
        src = Path(source)
        if src.is_dir():
            files, linked_dirs, linked_files = _walk_shape_files(src)
            for p in files:
                _add_unique(found, shape_id_from_path(p), p)
            links = [f"{n} linked {what}{'s' if n != 1 else ''}"
                     for n, what in ((linked_dirs, "folder"), (linked_files, "file")) if n]
            logger.info("found %d shape files in %s%s", len(files), src,
                        f" ({', '.join(links)})" if links else "")
        elif src.is_file():
            if src.suffix.lower() in SUPPORTED_EXTENSIONS:
                _add_unique(found, shape_id_from_path(src), src)
            else:
                found = _read_manifest(src)
        else:
            raise InputError(f"{src}: collection source not found")
    return {sid: found[sid] for sid in sort_shape_ids(found)}


def _find_remote(src: Location) -> dict[str, Path | str]:
    """The shape files under a folder URL, or those of a manifest URL."""
    found: dict[str, Path | str] = {}
    try:
        if src.is_dir():
            files = src.find(tuple(SUPPORTED_EXTENSIONS))
            for loc in files:
                _add_unique(found, shape_id_from_path(loc.url), loc.url)
            logger.info("found %d shape files in %s", len(files), src)
        elif src.is_file():
            if src.suffix.lower() in SUPPORTED_EXTENSIONS:
                _add_unique(found, shape_id_from_path(src.url), src.url)
            else:
                found = _read_manifest(src)
        else:
            raise InputError(f"{src}: collection source not found")
    except (OSError, PermissionError) as exc:  # no bucket, no credentials, no network
        raise InputError(f"{src}: cannot list the collection ({type(exc).__name__}: {exc})"
                         ) from None
    return found


@dataclass
class Collection:
    """A shape collection: discovered files, loaded shapes and the shapes set aside.

    Attributes
    ----------
    paths : dict
        ``{id: path}`` of every discovered shape (loaded or not), in :func:`sort_shape_ids`
        order: numeric when all ids are integers, else string order.
    shapes : list of Shape
        Loaded shapes in the same order (empty for a lazy collection until :meth:`load_all`).
    failures : list of (id, path, reason)
        Shapes that could not be used, with the reason.
    """

    paths: dict[str, str]
    shapes: list[Shape] = field(default_factory=list)
    failures: list[tuple[str, str, str]] = field(default_factory=list)

    @property
    def ids(self) -> list[str]:
        """Ids of the loaded shapes (the positions are the shape indices)."""
        return [s.id for s in self.shapes]

    def __len__(self) -> int:
        return len(self.shapes)

    def load(self, shape_id: str) -> Shape:
        """Load one shape by id (raises :class:`ShapeError` if it is bad)."""
        if shape_id not in self.paths:
            raise KeyError(shape_id)
        return load_shape(self.paths[shape_id], shape_id=shape_id)

    def iter_load(self) -> Iterator[Shape]:
        """Load the shapes one at a time, in id order, skipping (and recording) bad ones."""
        failed = {fid for fid, _, _ in self.failures}
        for sid, path in self.paths.items():
            if sid in failed:
                continue
            try:
                shape = load_shape(path, shape_id=sid)
            except ShapeError as exc:
                logger.warning("set aside shape %s: %s", sid, exc)
                self.failures.append((sid, str(path), exc.reason))
                failed.add(sid)
                continue
            yield shape

    def load_all(self) -> Collection:
        """Load every shape into :attr:`shapes` (in place) and return self."""
        self.shapes = list(self.iter_load())
        return self


def load_collection(
    source: str | Path | Mapping[str, str | Path] | Sequence[str | Path],
    *,
    lazy: bool = False,
) -> Collection:
    """Find and load a shape collection.

    Parameters
    ----------
    source : folder, manifest file, mapping or sequence
        See :func:`find_shape_files`.
    lazy : bool
        If True only discover the files: ``shapes`` stays empty and shapes are loaded with
        :meth:`Collection.iter_load` / :meth:`Collection.load`.

    Returns
    -------
    Collection
        Good shapes in ``shapes`` (in id order); bad ones in ``failures`` with the reason.
    """
    paths = find_shape_files(source)
    coll = Collection(paths={k: str(v) for k, v in paths.items()})
    if not lazy:
        coll.load_all()
        logger.info(
            "loaded %d shapes (%d set aside) from %s", len(coll.shapes), len(coll.failures), source
        )
    return coll
