"""Loaders for the shared benchmark data (SHREC'07 + BIM ground truth, COSEG chairs, camel).

The data are read in place from a folder outside the repository (their terms forbid
redistribution; see ``../shared/data/README.md``): :func:`data_root` finds it.  Loaders
return file paths plus parsed ground-truth arrays; meshes are not loaded here (use the
geometry layer), but face/vertex counts are read cheaply from the OFF headers to validate
the ground truth.  Every parse error raises :class:`~fmapflow.errors.InputError` naming
the file (and line).

Shape ids follow :mod:`fmapflow.conventions` (``shrec07/human/12/mesh.off`` -> ``"12"``,
``coseg_chairs/shapes/101.off`` -> ``"101"``, ``camel-gallop-03.off`` ->
``"camel-gallop-03"``).  Collections list their ids in numeric order when all ids are
integers (``1, 2, ..., 20``), otherwise in string order.
"""

from __future__ import annotations

import difflib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..conventions import sort_shape_ids
from ..errors import InputError
from ..log import get_logger

__all__ = [
    "ENV_VAR",
    "SHREC07_CLASSES",
    "data_root",
    "off_counts",
    "read_seg",
    "read_vts",
    "read_sym",
    "symmetry_from_names",
    "Shrec07Shape",
    "Shrec07Class",
    "shrec07_class",
    "CosegCollection",
    "coseg_chairs",
    "CamelGallop",
    "camel_gallop",
]

log = get_logger(__name__)

#: Environment variable overriding the data folder.
ENV_VAR = "FMAPFLOW_DATA"
#: SHREC'07 classes present in the shared data, with their points per shape.
SHREC07_CLASSES = {"human": 36, "fourleg": 21, "armadillo": 28, "airplane": 11}


def data_root(path: str | os.PathLike | None = None) -> Path | None:
    """Locate the shared benchmark data folder.

    Order: the explicit ``path``; else ``$FMAPFLOW_DATA``; else ``../shared/data`` beside the
    checkout that holds this package (``<checkout>/fmapflow/evaluation/datasets.py``); else
    ``../shared/data`` relative to the working directory.

    Returns
    -------
    Path or None
        The folder, or None when no default location exists (callers such as tests then
        skip).

    Raises
    ------
    InputError
        If ``path`` or ``$FMAPFLOW_DATA`` is given but is not a directory: an explicit
        setting that is wrong should not silently fall back to another folder.
    """
    if path is not None:
        p = Path(path).expanduser()
        if not p.is_dir():
            raise InputError(f"{p}: benchmark data folder does not exist")
        return p
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env).expanduser()
        if not p.is_dir():
            raise InputError(f"{p}: ${ENV_VAR} does not name an existing directory")
        return p
    checkout = Path(__file__).resolve().parents[2]
    for cand in (checkout.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"):
        if cand.is_dir():
            return cand
    return None


def _root(root) -> Path:
    r = data_root(root)
    if r is None:
        raise InputError(
            f"benchmark data not found: set ${ENV_VAR} or place it at ../shared/data beside "
            "the checkout"
        )
    return r


# --------------------------------------------------------------------------------------
# Small file formats
# --------------------------------------------------------------------------------------


def off_counts(path: str | os.PathLike) -> tuple[int, int]:
    """Vertex and face counts from an OFF header, without reading the mesh.

    Accepts ``OFF``/``COFF``/``NOFF``/``CNOFF`` headers, the counts on the keyword line or
    the next one, ``#`` comments, and any edge count (often nonzero).

    Returns
    -------
    (n_vertices, n_faces)
    """
    path = Path(path)
    try:
        fh = open(path, encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot open ({exc.strerror})") from None
    with fh:
        tokens: list[str] = []
        keyword_seen = False
        for line_no, line in enumerate(fh, start=1):
            body = line.split("#", 1)[0].split()
            if not body:
                continue
            if not keyword_seen:
                kw = body[0]
                if not re.fullmatch(r"(ST)?C?N?4?OFF", kw):
                    raise InputError(f"{path}:{line_no}: not an OFF file (header {kw!r})")
                keyword_seen = True
                body = body[1:]
            tokens += body
            if len(tokens) >= 2:
                try:
                    nv, nf = int(tokens[0]), int(tokens[1])
                except ValueError:
                    raise InputError(
                        f"{path}:{line_no}: bad OFF counts {' '.join(tokens[:3])!r}"
                    ) from None
                if nv < 0 or nf < 0:
                    raise InputError(f"{path}:{line_no}: negative OFF counts")
                return nv, nf
            if line_no > 1000:
                break
    raise InputError(f"{path}: OFF header has no vertex/face counts")


def _read_text(path: Path) -> str:
    """A text file's contents, with missing/unreadable files reported as InputError."""
    try:
        return path.read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None


def _int_lines(path: Path, what: str) -> np.ndarray:
    """Parse a file of one integer per line (blank lines ignored) with line-exact errors."""
    text = _read_text(path)
    lines = text.splitlines()
    tokens = text.split()
    n_nonblank = sum(1 for ln in lines if ln.strip())
    if len(tokens) == n_nonblank:
        try:
            return np.array(tokens, dtype=np.int64)
        except ValueError:
            pass
    # Slow path only to report the first bad line precisely.
    for k, ln in enumerate(lines, start=1):
        f = ln.split()
        if not f:
            continue
        if len(f) != 1:
            raise InputError(f"{path}:{k}: expected one {what} per line, got {ln.strip()!r}")
        try:
            int(f[0])
        except ValueError:
            raise InputError(f"{path}:{k}: {what} {f[0]!r} is not an integer") from None
    raise InputError(f"{path}: cannot parse")  # pragma: no cover - unreachable


def read_seg(path: str | os.PathLike, *, n_faces: int | None = None) -> np.ndarray:
    """Read a per-face segmentation: one integer label per line, in mesh face order.

    Parameters
    ----------
    path : str or Path
    n_faces : int, optional
        Face count of the mesh; the label count must match it.

    Returns
    -------
    ndarray of int64, shape (F,)
    """
    path = Path(path)
    labels = _int_lines(path, "segment label")
    if labels.size == 0:
        raise InputError(f"{path}: empty segmentation file")
    if n_faces is not None and labels.size != n_faces:
        raise InputError(f"{path}: {labels.size} labels but the mesh has {n_faces} faces")
    return labels


def read_vts(path: str | os.PathLike, *, n_vertices: int | None = None):
    """Read BIM feature points: one ``vertex_id x y z`` per line, 0-based vertex ids.

    Returns
    -------
    vertices : ndarray of int64, shape (P,)
    xyz : ndarray of float, shape (P, 3)
    """
    path = Path(path)
    lines = _read_text(path).splitlines()
    ids, xyz = [], []
    for k, ln in enumerate(lines, start=1):
        f = ln.split()
        if not f:
            continue
        if len(f) != 4:
            raise InputError(f"{path}:{k}: expected 'vertex_id x y z', got {ln.strip()!r}")
        try:
            v = int(f[0])
            p = [float(x) for x in f[1:]]
        except ValueError:
            raise InputError(
                f"{path}:{k}: expected 'vertex_id x y z', got {ln.strip()!r}"
            ) from None
        if v < 0:
            raise InputError(f"{path}:{k}: negative vertex id {v} (ids are 0-based)")
        if n_vertices is not None and v >= n_vertices:
            raise InputError(f"{path}:{k}: vertex id {v} out of range ({n_vertices} vertices)")
        ids.append(v)
        xyz.append(p)
    if not ids:
        raise InputError(f"{path}: no feature points")
    return np.array(ids, dtype=np.int64), np.array(xyz, dtype=float).reshape(-1, 3)


def read_sym(path: str | os.PathLike, *, n_points: int | None = None) -> np.ndarray:
    """Read a symmetry file: lines ``p q`` (mirror pair) or ``p`` (self-symmetric point).

    Parameters
    ----------
    path : str or Path
    n_points : int, optional
        When given, the file must describe exactly the points 0..n_points-1, each once.

    Returns
    -------
    ndarray of int64, shape (q, 2)
        The mirror pairs (self-symmetric points are not listed).
    """
    path = Path(path)
    lines = _read_text(path).splitlines()
    pairs, seen = [], []
    for k, ln in enumerate(lines, start=1):
        f = ln.split()
        if not f:
            continue
        if len(f) > 2 or not all(x.isdigit() for x in f):
            raise InputError(f"{path}:{k}: expected 'p q' or 'p' (point rows), got {ln.strip()!r}")
        idx = [int(x) for x in f]
        if len(idx) == 2:
            if idx[0] == idx[1]:
                raise InputError(f"{path}:{k}: point {idx[0]} paired with itself")
            pairs.append(idx)
        seen += idx
    if n_points is not None:
        if sorted(seen) != list(range(n_points)):
            raise InputError(
                f"{path}: does not list each of the {n_points} points exactly once "
                f"(found {len(seen)} entries, max {max(seen, default=-1)})"
            )
    elif len(set(seen)) != len(seen):
        raise InputError(f"{path}: a point appears more than once")
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


_SIDES = ("left", "right")


def symmetry_from_names(names) -> np.ndarray:
    """Left/right mirror pairs derived from point names (e.g. "left eye" <-> "right eye").

    Names mentioning exactly one of "left"/"right" are matched across sides by string
    similarity of the name with the side word removed (optimal one-to-one assignment), which
    tolerates the typos of the benchmark's name files.

    Returns
    -------
    ndarray of int64, shape (q, 2)
        Pairs ``(p, p')`` with p < p', sorted.
    """
    toks = [re.findall(r"[a-z]+", str(n).lower()) for n in names]
    side = [
        ("L" if "left" in t else "R") if (("left" in t) != ("right" in t)) else None for t in toks
    ]
    stripped = [" ".join(w for w in t if w not in _SIDES) for t in toks]
    L = [i for i, s in enumerate(side) if s == "L"]
    R = [i for i, s in enumerate(side) if s == "R"]
    if not L or not R:
        return np.zeros((0, 2), dtype=np.int64)
    cost = np.array(
        [[1.0 - difflib.SequenceMatcher(None, stripped[a], stripped[b]).ratio() for b in R]
         for a in L]
    )
    r, c = linear_sum_assignment(cost)
    pairs = sorted((min(L[a], R[b]), max(L[a], R[b])) for a, b in zip(r, c, strict=True))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


# --------------------------------------------------------------------------------------
# SHREC'07
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shrec07Shape:
    """One SHREC'07 shape: paths and feature-point ground truth.

    Attributes
    ----------
    id : str
    mesh_path : Path
        ``<class>/<id>/mesh.off``.
    n_vertices, n_faces : int
        From the OFF header.
    points : ndarray of int64, shape (P,)
        0-based vertex id of each feature point (row k = point name k, on every shape).
    point_xyz : ndarray of float, shape (P, 3)
        Coordinates stored with the points (equal to the mesh vertices).
    seg_paths : tuple of Path
        Human segmentations ``seg/<id>_<k>.seg`` in order of k; read with :func:`read_seg`.
    sym_path : Path or None
        The shape's ``points.sym`` if present (see :attr:`Shrec07Class.sym_pairs`).
    """

    id: str
    mesh_path: Path
    n_vertices: int
    n_faces: int
    points: np.ndarray
    point_xyz: np.ndarray
    seg_paths: tuple[Path, ...]
    sym_path: Path | None

    def read_segs(self) -> list[np.ndarray]:
        """All human segmentations of this shape, validated against the face count."""
        return [read_seg(p, n_faces=self.n_faces) for p in self.seg_paths]


@dataclass(frozen=True)
class Shrec07Class:
    """A SHREC'07 class with the BIM feature-point ground truth.

    Attributes
    ----------
    name : str
    root : Path
        The class folder.
    shapes : tuple of Shrec07Shape
        In id order.
    point_names : tuple of str
        Name of feature point k (``point_names.txt``).
    sym_pairs : ndarray of int64, shape (q, 2)
        Left/right mirror pairs of point rows, class-wide (row k is the same point on every
        shape).  Taken from a ``points.sym`` file that lists every point of the class
        exactly once; in the shared data only ``human/1`` has such a file (the other
        ``points.sym`` files describe other point sets, and fourleg/armadillo/airplane
        have none), so otherwise the pairs are derived from the point names
        (:func:`symmetry_from_names`).
    sym_source : str
        Where ``sym_pairs`` came from (a file path or ``"point names"``).
    """

    name: str
    root: Path
    shapes: tuple[Shrec07Shape, ...]
    point_names: tuple[str, ...]
    sym_pairs: np.ndarray
    sym_source: str
    _by_id: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "_by_id", {s.id: s for s in self.shapes})

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.shapes]

    @property
    def n_points(self) -> int:
        return len(self.point_names)

    def shape(self, shape_id: str) -> Shrec07Shape:
        """The shape with this id."""
        try:
            return self._by_id[str(shape_id)]
        except KeyError:
            raise InputError(f"{self.root}: no shape {shape_id!r} (have {self.ids})") from None

    def points(self) -> np.ndarray:
        """Feature-point vertex ids of all shapes, shape (N, P)."""
        return np.stack([s.points for s in self.shapes])


def _read_point_names(path: Path) -> tuple[str, ...]:
    lines = _read_text(path).splitlines()
    names = []
    for k, ln in enumerate(lines, start=1):
        if not ln.strip():
            continue
        m = re.fullmatch(r"\s*(\d+)\s*:\s*(.*?)\s*", ln)
        if m is None:
            raise InputError(f"{path}:{k}: expected '<index>: <name>', got {ln.strip()!r}")
        if int(m.group(1)) != len(names):
            raise InputError(
                f"{path}:{k}: point index {m.group(1)} out of order (expected {len(names)})"
            )
        names.append(m.group(2))
    if not names:
        raise InputError(f"{path}: no point names")
    return tuple(names)


def _seg_key(path: Path):
    m = re.search(r"_(\d+)$", path.stem)
    return (0, int(m.group(1)), path.name) if m else (1, 0, path.name)


def shrec07_class(name: str, root: str | os.PathLike | None = None) -> Shrec07Class:
    """Load a SHREC'07 class of the shared data (``shrec07/<name>/``).

    Parameters
    ----------
    name : str
        One of ``human``, ``fourleg``, ``armadillo``, ``airplane`` (any class folder with
        the same layout works).
    root : str or Path, optional
        The data folder (default :func:`data_root`).

    Returns
    -------
    Shrec07Class

    Raises
    ------
    InputError
        Missing folder or files, malformed files, vertex ids out of range, shapes with a
        different number of feature points than the class's point names.
    """
    base = _root(root) / "shrec07"
    cdir = base / name
    if not cdir.is_dir():
        have = sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []
        raise InputError(f"{cdir}: no such SHREC'07 class (available: {have})")
    names = _read_point_names(cdir / "point_names.txt")
    ids = sort_shape_ids(p.name for p in cdir.iterdir() if p.is_dir())
    if not ids:
        raise InputError(f"{cdir}: no shape folders")
    shapes = []
    for sid in ids:
        sdir = cdir / sid
        mesh = sdir / "mesh.off"
        if not mesh.is_file():
            raise InputError(f"{mesh}: no such file")
        nv, nf = off_counts(mesh)
        pts, xyz = read_vts(sdir / "points.vts", n_vertices=nv)
        if pts.shape[0] != len(names):
            raise InputError(
                f"{sdir / 'points.vts'}: {pts.shape[0]} points but {cdir / 'point_names.txt'} "
                f"names {len(names)}"
            )
        segs = tuple(sorted((sdir / "seg").glob("*.seg"), key=_seg_key))
        sym = sdir / "points.sym"
        shapes.append(
            Shrec07Shape(sid, mesh, nv, nf, pts, xyz, segs, sym if sym.is_file() else None)
        )

    derived = symmetry_from_names(names)
    sym_pairs, sym_source = derived, "point names"
    for s in shapes:
        if s.sym_path is None:
            continue
        try:
            from_file = read_sym(s.sym_path, n_points=len(names))
        except InputError as exc:
            # Most shipped points.sym files describe other point sets: not an error here.
            log.debug("ignoring %s: %s", s.sym_path, exc)
            continue
        canon = np.array(sorted(map(tuple, np.sort(from_file, axis=1).tolist())), dtype=np.int64)
        if canon.reshape(-1, 2).tolist() != derived.tolist():
            log.warning(
                "%s disagrees with the symmetry derived from point names; using the file",
                s.sym_path,
            )
        sym_pairs, sym_source = canon.reshape(-1, 2), str(s.sym_path)
        break
    return Shrec07Class(name, cdir, tuple(shapes), names, sym_pairs, sym_source)


# --------------------------------------------------------------------------------------
# COSEG chairs
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CosegCollection:
    """COSEG chairs: meshes and consistent per-face ground-truth labels.

    Attributes
    ----------
    root : Path
    ids : tuple of str
        In id order.
    mesh_paths : tuple of Path
        ``shapes/<id>.off``.
    gt_paths : tuple of Path
        ``gt/<id>.seg``.
    n_vertices, n_faces : ndarray of int64, shape (N,)
        From the OFF headers.
    labels : tuple of ndarray of int64, each (F_s,)
        Ground-truth label of every face (1-3, consistent across shapes).
    """

    root: Path
    ids: tuple[str, ...]
    mesh_paths: tuple[Path, ...]
    gt_paths: tuple[Path, ...]
    n_vertices: np.ndarray
    n_faces: np.ndarray
    labels: tuple[np.ndarray, ...]

    def __len__(self) -> int:
        return len(self.ids)


def coseg_chairs(root: str | os.PathLike | None = None) -> CosegCollection:
    """Load the COSEG chairs subset (``coseg_chairs/shapes/*.off``, ``gt/*.seg``)."""
    cdir = _root(root) / "coseg_chairs"
    sdir, gdir = cdir / "shapes", cdir / "gt"
    if not sdir.is_dir():
        raise InputError(f"{sdir}: no such folder")
    ids = sort_shape_ids(p.stem for p in sdir.glob("*.off"))
    if not ids:
        raise InputError(f"{sdir}: no .off meshes")
    meshes = tuple(sdir / f"{i}.off" for i in ids)
    gts = tuple(gdir / f"{i}.seg" for i in ids)
    counts = [off_counts(p) for p in meshes]
    labels = []
    for g, (_, nf) in zip(gts, counts, strict=True):
        lab = read_seg(g, n_faces=nf)
        if lab.min() < 1:
            raise InputError(f"{g}: labels must be positive (COSEG labels start at 1)")
        labels.append(lab)
    return CosegCollection(
        root=cdir,
        ids=tuple(ids),
        mesh_paths=meshes,
        gt_paths=gts,
        n_vertices=np.array([c[0] for c in counts], dtype=np.int64),
        n_faces=np.array([c[1] for c in counts], dtype=np.int64),
        labels=tuple(labels),
    )


# --------------------------------------------------------------------------------------
# Camel gallop
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CamelGallop:
    """The camel-gallop frames and their noisy pointwise maps (pyFM example data).

    Attributes
    ----------
    root : Path
    ids : tuple of str
        ``camel-gallop-01`` ... in frame order.
    mesh_paths : tuple of Path
    n_vertices : ndarray of int64, shape (N,)
    maps : dict
        ``(source_id, target_id) -> ndarray of int64 (n_source,)``: for every vertex of the
        source mesh, the 0-based index of its image vertex on the target mesh.  No exact
        ground truth exists (see the data README): compare methods on the same maps.
    """

    root: Path
    ids: tuple[str, ...]
    mesh_paths: tuple[Path, ...]
    n_vertices: np.ndarray
    maps: dict[tuple[str, str], np.ndarray]

    def pairs(self) -> np.ndarray:
        """The mapped pairs as shape indices (positions in :attr:`ids`), shape (P, 2)."""
        pos = {s: k for k, s in enumerate(self.ids)}
        return np.array([(pos[a], pos[b]) for a, b in self.maps], dtype=np.int64).reshape(-1, 2)


def camel_gallop(root: str | os.PathLike | None = None) -> CamelGallop:
    """Load ``camel_gallop/``: ``camel-gallop-XX.off`` and ``maps/<a>_to_<b>``.

    Map files name frames by number (``3_to_5``: frame 3 -> frame 5); each must have one
    line per vertex of the source frame with a target vertex index in range.
    """
    cdir = _root(root) / "camel_gallop"
    if not cdir.is_dir():
        raise InputError(f"{cdir}: no such folder")
    frames: dict[int, Path] = {}
    for p in cdir.glob("*.off"):
        m = re.fullmatch(r"camel-gallop-(\d+)", p.stem)
        if m is None:
            raise InputError(f"{p}: unexpected mesh name (expected camel-gallop-<frame>.off)")
        frames[int(m.group(1))] = p
    if not frames:
        raise InputError(f"{cdir}: no camel-gallop-*.off meshes")
    order = sorted(frames)
    ids = tuple(frames[f].stem for f in order)
    paths = tuple(frames[f] for f in order)
    nv = {f: off_counts(frames[f])[0] for f in order}
    maps: dict[tuple[str, str], np.ndarray] = {}
    mdir = cdir / "maps"
    map_files = sorted(mdir.iterdir()) if mdir.is_dir() else []
    keyed = []
    for p in map_files:
        m = re.fullmatch(r"(\d+)_to_(\d+)", p.name)
        if m is None:
            raise InputError(f"{p}: unexpected map file name (expected <a>_to_<b>)")
        a, b = int(m.group(1)), int(m.group(2))
        for f in (a, b):
            if f not in frames:
                raise InputError(f"{p}: frame {f} has no mesh camel-gallop-{f:02d}.off")
        keyed.append((a, b, p))
    for a, b, p in sorted(keyed):
        idx = _int_lines(p, "vertex index")
        if idx.size != nv[a]:
            raise InputError(f"{p}: {idx.size} lines but the source mesh has {nv[a]} vertices")
        if idx.size and (idx.min() < 0 or idx.max() >= nv[b]):
            bad = int(np.flatnonzero((idx < 0) | (idx >= nv[b]))[0])
            raise InputError(
                f"{p}:{bad + 1}: vertex index {idx[bad]} out of range for the target "
                f"({nv[b]} vertices)"
            )
        maps[(frames[a].stem, frames[b].stem)] = idx
    return CamelGallop(
        root=cdir,
        ids=ids,
        mesh_paths=paths,
        n_vertices=np.array([nv[f] for f in order], dtype=np.int64),
        maps=maps,
    )
