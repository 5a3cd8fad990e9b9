"""Functional correspondences (C_ij, D_ij) between two shapes (paper section 2.1).

A functional correspondence is a pair of functions, one on each shape, that should match
under the map: column k of ``C_ij`` (coefficients on F_i) corresponds to column k of
``D_ij`` (coefficients on F_j), so ideally ``X_ij C_ij = D_ij`` (paper eq. 1; conventions in
:mod:`fmapflow.conventions`).  This module builds them from matched functions (point or
part indicators), solves the plain least-squares map (1), stacks per-pair correspondences
for the network solvers, and reads/writes users' own point correspondences.

Point-correspondence files
--------------------------
CSV (``.csv``), UTF-8, optional ``#`` comment lines before the header, then exactly this
header and one correspondence per row::

    # any comment
    source_id,source_vertex,target_id,target_vertex
    1,1836,2,2270
    1,4365,2,4012

``source_id`` / ``target_id`` are shape ids (strings: file names without extension, see
:mod:`fmapflow.conventions`; CSV quoting allows commas); ``source_vertex`` /
``target_vertex`` are **0-based** vertex indices written as plain non-negative integers.
Each row says "vertex ``source_vertex`` of shape ``source_id`` corresponds to vertex
``target_vertex`` of shape ``target_id``" (direction source -> target).

NPZ (``.npz``, a plain ``numpy.savez`` file, pickles refused): the same four columns as
1-D arrays of equal length under the keys ``source_id``, ``target_id`` (unicode strings) and
``source_vertex``, ``target_vertex`` (integers).
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import read_npz, require_keys
from ..log import get_logger

__all__ = [
    "normalize_correspondences",
    "functional_correspondences",
    "least_squares_map",
    "PointCorrespondences",
    "POINT_CORR_COLUMNS",
    "read_point_correspondences",
    "write_point_correspondences",
]

log = get_logger(__name__)

_INT_RE = re.compile(r"-?[0-9]+")

#: Header of the CSV point-correspondence format (and the keys of the .npz format).
POINT_CORR_COLUMNS = ("source_id", "source_vertex", "target_id", "target_vertex")


def normalize_correspondences(
    C: np.ndarray, D: np.ndarray, *, eps: float = 1e-12
) -> tuple[np.ndarray, np.ndarray]:
    """Normalize functional correspondences as the paper prescribes (section 2.1).

    Corresponding columns of C and D are scaled together so that every nonzero column of C
    has the same magnitude, then both are divided by the largest singular value of C, which
    becomes 1.  Scaling a corresponding column pair leaves ``X C = D`` unchanged, so the
    underlying map is the same; only the weight of each correspondence in (7) changes.

    Parameters
    ----------
    C : ndarray, shape (K_i, m)
        Functions on the source shape (coefficient vectors, one per column).
    D : ndarray, shape (K_j, m)
        The corresponding functions on the target shape.
    eps : float
        Columns of C with norm below ``eps`` (times the largest column norm) are zeroed,
        with their D column: they carry no information about the map.

    Returns
    -------
    C, D : ndarray
        Normalized copies.
    """
    C = np.array(C, dtype=float)
    D = np.array(D, dtype=float)
    if C.ndim != 2 or D.ndim != 2 or C.shape[1] != D.shape[1]:
        raise ValueError(f"C {C.shape} and D {D.shape} must be 2-D with equal column counts")
    norms = np.linalg.norm(C, axis=0)
    big = norms.max(initial=0.0)
    keep = norms > eps * max(big, eps)
    scale = np.zeros_like(norms)
    scale[keep] = 1.0 / norms[keep]
    C *= scale
    D *= scale
    if keep.any():
        smax = np.linalg.norm(C, 2)
        C /= smax
        D /= smax
    return C, D


def functional_correspondences(
    F_src: np.ndarray, F_tgt: np.ndarray, *, normalize: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Functional correspondences (C_ij, D_ij) from matched functions (paper section 2.1).

    Parameters
    ----------
    F_src : array_like, shape (K_i, m)
        m functions on the source shape i as coefficient vectors in its reduced basis, e.g.
        heat-smoothed indicators of matched sample points
        (:func:`fmapflow.geometry.basis.vertex_functions`) or indicators of matched parts.
    F_tgt : array_like, shape (K_j, m)
        The matched functions on the target shape j, in the same column order.
    normalize : bool
        Apply the paper's normalization (:func:`normalize_correspondences`): equal column
        magnitudes in C and ``sigma_max(C) = 1``.  Columns with a zero source function are
        zeroed in both.

    Returns
    -------
    C : ndarray, shape (K_i, m)
    D : ndarray, shape (K_j, m)
        New float arrays; ideally ``X_ij @ C == D`` (eq. 1).

    Raises
    ------
    ValueError
        If the arrays are not 2-D with equal column counts or hold NaN/inf.
    """
    C = np.array(F_src, dtype=float)
    D = np.array(F_tgt, dtype=float)
    if C.ndim != 2 or D.ndim != 2:
        raise ValueError(f"F_src {C.shape} and F_tgt {D.shape} must be 2-D (K, m)")
    if C.shape[1] != D.shape[1]:
        raise ValueError(
            f"F_src has {C.shape[1]} functions but F_tgt has {D.shape[1]}: columns must match"
        )
    if not (np.isfinite(C).all() and np.isfinite(D).all()):
        raise ValueError("F_src or F_tgt holds NaN or inf")
    if normalize:
        C, D = normalize_correspondences(C, D)
    return C, D


def least_squares_map(C: np.ndarray, D: np.ndarray, *, reg: float = 0.0) -> np.ndarray:
    """The least-squares functional map of eq. (1), optionally Tikhonov-regularized.

    Solves ``min_X ||X C - D||_F^2 + reg ||X||_F^2`` by a least-squares solve of the
    transposed system ``C^T X^T = D^T`` (stacked with ``sqrt(reg) I`` when ``reg > 0``), never
    by forming an inverse.  With ``reg = 0`` and fewer independent correspondences than
    ``K_i`` the minimum-norm solution is returned.

    This is the pairwise baseline the paper improves on: a single outlier column pulls the
    solution away from the true map, which is what the L2,1 term of (7) avoids.

    Parameters
    ----------
    C : ndarray, shape (K_i, m)
    D : ndarray, shape (K_j, m)
    reg : float
        Tikhonov weight (>= 0).

    Returns
    -------
    X : ndarray, shape (K_j, K_i)
        The map F_i -> F_j.
    """
    C = np.asarray(C, dtype=float)
    D = np.asarray(D, dtype=float)
    if C.ndim != 2 or D.ndim != 2 or C.shape[1] != D.shape[1]:
        raise ValueError(f"C {C.shape} and D {D.shape} must be 2-D with equal column counts")
    if reg < 0:
        raise ValueError(f"reg must be >= 0, got {reg}")
    Ki = C.shape[0]
    A, B = C.T, D.T
    if reg > 0:
        # Augmented system [C^T; sqrt(reg) I] X^T = [D^T; 0] has the normal equations
        # (C C^T + reg I) X^T = C D^T without squaring the condition number.
        A = np.vstack([A, np.sqrt(reg) * np.eye(Ki)])
        B = np.vstack([B, np.zeros((Ki, D.shape[0]))])
    Xt, *_ = np.linalg.lstsq(A, B, rcond=None)
    return Xt.T


# --------------------------------------------------------------------------------------
# Point correspondences supplied by users
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointCorrespondences:
    """Vertex-to-vertex correspondences between named shapes (one row per correspondence).

    Attributes
    ----------
    source_id, target_id : ndarray of str, shape (n,)
        Shape ids.
    source_vertex, target_vertex : ndarray of int64, shape (n,)
        0-based vertex indices on the source / target shape.
    """

    source_id: np.ndarray
    source_vertex: np.ndarray
    target_id: np.ndarray
    target_vertex: np.ndarray

    def __len__(self) -> int:
        return int(self.source_vertex.shape[0])

    def shape_ids(self) -> list[str]:
        """All shape ids mentioned, sorted."""
        return sorted(set(self.source_id.tolist()) | set(self.target_id.tolist()))

    def by_pair(self) -> dict[tuple[str, str], np.ndarray]:
        """Group by ordered shape pair.

        Returns
        -------
        dict
            ``(source_id, target_id) -> ndarray (m, 2)`` of ``(source_vertex,
            target_vertex)`` rows, in file order; pairs in order of first appearance.
        """
        out: dict[tuple[str, str], list[int]] = {}
        for r, key in enumerate(zip(self.source_id.tolist(), self.target_id.tolist(), strict=True)):
            out.setdefault(key, []).append(r)
        both = np.stack([self.source_vertex, self.target_vertex], axis=1)
        return {k: both[np.asarray(rows)] for k, rows in out.items()}

    @classmethod
    def from_pairs(cls, mapping: Mapping[tuple[str, str], np.ndarray]) -> PointCorrespondences:
        """Build from ``{(source_id, target_id): array (m, 2) of vertex pairs}``."""
        sid, tid, sv, tv = [], [], [], []
        for (s, t), arr in mapping.items():
            a = np.asarray(arr)
            if a.ndim != 2 or a.shape[1] != 2:
                raise ValueError(f"pair ({s!r}, {t!r}): expected an (m, 2) array, got {a.shape}")
            sid += [str(s)] * a.shape[0]
            tid += [str(t)] * a.shape[0]
            sv.append(a[:, 0])
            tv.append(a[:, 1])
        empty = np.zeros(0, dtype=np.int64)
        return cls(
            np.array(sid, dtype=str),
            np.concatenate(sv) if sv else empty,
            np.array(tid, dtype=str),
            np.concatenate(tv) if tv else empty,
        )


def write_point_correspondences(
    path: str | Path, corr: PointCorrespondences | Mapping[tuple[str, str], np.ndarray]
) -> None:
    """Write point correspondences in the documented CSV or NPZ format (by file suffix).

    Parameters
    ----------
    path : str or Path
        Ends in ``.csv`` or ``.npz``.
    corr : PointCorrespondences or mapping
        Or ``{(source_id, target_id): array (m, 2) of (source_vertex, target_vertex)}``.

    Raises
    ------
    InputError
        Unknown suffix, or data that could not be read back (empty, negative or
        non-integer vertices, empty ids, a shape paired with itself).
    """
    path = Path(path)
    if not isinstance(corr, PointCorrespondences):
        try:
            corr = PointCorrespondences.from_pairs(corr)
        except (ValueError, TypeError) as exc:
            raise InputError(f"{path}: cannot write point correspondences: {exc}") from None
    # Validate exactly as the reader does, so every written file reads back.
    corr = _validated(
        corr.source_id, corr.source_vertex, corr.target_id, corr.target_vertex, path, None
    )
    suffix = path.suffix.lower()
    if suffix == ".npz":
        np.savez(
            path,
            source_id=corr.source_id.astype(str),
            source_vertex=corr.source_vertex,
            target_id=corr.target_id.astype(str),
            target_vertex=corr.target_vertex,
        )
    elif suffix == ".csv":
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(POINT_CORR_COLUMNS)
            w.writerows(
                zip(
                    corr.source_id.tolist(),
                    corr.source_vertex.tolist(),
                    corr.target_id.tolist(),
                    corr.target_vertex.tolist(),
                    strict=True,
                )
            )
    else:
        raise InputError(f"{path}: unknown point-correspondence format; use .csv or .npz")


def read_point_correspondences(
    path: str | Path, *, n_vertices: Mapping[str, int] | None = None
) -> PointCorrespondences:
    """Read a point-correspondence file (CSV or NPZ, see the module docstring).

    Parameters
    ----------
    path : str or Path
        A ``.csv`` or ``.npz`` file.
    n_vertices : mapping of str to int, optional
        Vertex count of every shape of the collection; when given, ids must be in it and
        vertex indices in range.

    Returns
    -------
    PointCorrespondences

    Raises
    ------
    InputError
        Naming the file (and the line, for CSV) and the problem: missing file, unknown
        suffix, wrong header, wrong field count, empty id, non-integer or negative vertex,
        a shape paired with itself, no rows, unknown shape id or vertex out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _read_csv(path, n_vertices)
    if suffix == ".npz":
        return _read_npz(path, n_vertices)
    raise InputError(f"{path}: unknown point-correspondence format; use .csv or .npz")


def _read_csv(path: Path, n_vertices) -> PointCorrespondences:
    try:
        text = path.read_text(encoding="utf-8-sig")  # tolerate a BOM from spreadsheet tools
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a UTF-8 text file ({exc})") from None
    reader = csv.reader(io.StringIO(text))
    header = None
    sid, sv, tid, tv, lines = [], [], [], [], []
    for row in reader:
        line = reader.line_num
        if not row or all(not f.strip() for f in row):
            continue
        if header is None:
            if row[0].lstrip().startswith("#"):
                continue
            header = tuple(f.strip() for f in row)
            if header != POINT_CORR_COLUMNS:
                raise InputError(
                    f"{path}:{line}: bad header {','.join(header)!r}; expected "
                    f"{','.join(POINT_CORR_COLUMNS)!r}"
                )
            continue
        if len(row) != 4:
            raise InputError(f"{path}:{line}: expected 4 comma-separated fields, got {len(row)}")
        s, a, t, b = (f.strip() for f in row)
        for name, value in (("source_id", s), ("target_id", t)):
            if not value:
                raise InputError(f"{path}:{line}: empty {name}")
        sid.append(s)
        tid.append(t)
        sv.append(_parse_vertex(a, path, line, "source_vertex"))
        tv.append(_parse_vertex(b, path, line, "target_vertex"))
        lines.append(line)
    if header is None:
        raise InputError(
            f"{path}: empty file; expected the header {','.join(POINT_CORR_COLUMNS)!r} and rows"
        )
    return _validated(
        np.array(sid, dtype=str),
        np.array(sv, dtype=np.int64),
        np.array(tid, dtype=str),
        np.array(tv, dtype=np.int64),
        path,
        n_vertices,
        lines=np.array(lines, dtype=np.int64),
    )


def _parse_vertex(s: str, path: Path, line: int, name: str) -> int:
    # int() would accept "+3", "1_000" and "٣"; a vertex index is plain ASCII digits.
    if _INT_RE.fullmatch(s) is None:
        raise InputError(f"{path}:{line}: {name} {s!r} is not an integer vertex index")
    v = int(s)
    if v < 0:
        raise InputError(f"{path}:{line}: {name} {v} is negative (indices are 0-based)")
    return v


def _read_npz(path: Path, n_vertices) -> PointCorrespondences:
    data = read_npz(path)
    require_keys(data, POINT_CORR_COLUMNS, path)
    cols = {k: data[k] for k in POINT_CORR_COLUMNS}
    for k, a in cols.items():
        if a.ndim != 1:
            raise InputError(f"{path}: '{k}' must be 1-D, got shape {a.shape}")
    lengths = {k: a.shape[0] for k, a in cols.items()}
    if len(set(lengths.values())) != 1:
        raise InputError(f"{path}: columns have different lengths {lengths}")
    for k in ("source_vertex", "target_vertex"):
        a = cols[k]
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"{path}: '{k}' must hold integers, got dtype {a.dtype}")
    for k in ("source_id", "target_id"):
        if cols[k].size and cols[k].dtype.kind not in "US":
            raise InputError(f"{path}: '{k}' must hold strings, got dtype {cols[k].dtype}")
    return _validated(
        cols["source_id"].astype(str),
        cols["source_vertex"].astype(np.int64),
        cols["target_id"].astype(str),
        cols["target_vertex"].astype(np.int64),
        path,
        n_vertices,
    )


def _validated(sid, sv, tid, tv, path, n_vertices, *, lines=None) -> PointCorrespondences:
    sid = np.asarray(sid).astype(str)
    tid = np.asarray(tid).astype(str)
    sv = np.asarray(sv)
    tv = np.asarray(tv)

    def where(r: int) -> str:
        return f"{path}:{lines[r]}" if lines is not None else f"{path}: row {r}"

    if sid.shape[0] == 0:
        raise InputError(f"{path}: no correspondences (only a header)")
    for name, a in (("source_vertex", sv), ("target_vertex", tv)):
        if not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"{path}: {name} must hold integers, got dtype {a.dtype}")
        neg = np.flatnonzero(a < 0)
        if neg.size:
            r = int(neg[0])
            raise InputError(f"{where(r)}: {name} {a[r]} is negative (indices are 0-based)")
    for name, a in (("source_id", sid), ("target_id", tid)):
        empty = np.flatnonzero(np.char.str_len(np.char.strip(a)) == 0)
        if empty.size:
            raise InputError(f"{where(int(empty[0]))}: empty {name}")
    same = np.flatnonzero(sid == tid)
    if same.size:
        r = int(same[0])
        raise InputError(f"{where(r)}: shape {sid[r]!r} is paired with itself")
    if n_vertices is not None:
        for name_id, name_v, ids, vs in (
            ("source_id", "source_vertex", sid, sv),
            ("target_id", "target_vertex", tid, tv),
        ):
            for r, (s, v) in enumerate(zip(ids.tolist(), vs.tolist(), strict=True)):
                if s not in n_vertices:
                    raise InputError(
                        f"{where(r)}: {name_id} {s!r} is not a shape of the collection"
                    )
                if v >= n_vertices[s]:
                    raise InputError(
                        f"{where(r)}: {name_v} {v} out of range for shape {s!r} "
                        f"({n_vertices[s]} vertices)"
                    )
    rows = zip(sid.tolist(), sv.tolist(), tid.tolist(), tv.tolist(), strict=True)
    n_dup = sid.shape[0] - len(set(rows))
    if n_dup:
        # Duplicates are legal but weigh a correspondence twice in (7): worth a warning.
        log.warning("%s: %d duplicated correspondence row(s)", path, n_dup)
    return PointCorrespondences(sid, sv.astype(np.int64), tid, tv.astype(np.int64))
