"""Functional correspondences from point and part correspondences on real bases.

The array-level construction lives in :mod:`fmapflow.maps.correspondence`; this module turns
matched points or matched parts of two shapes into coefficient vectors on their reduced
functional spaces (:class:`fmapflow.geometry.Basis`), then normalizes them (paper 2.1).
"""

from __future__ import annotations

import numpy as np

from ..geometry.basis import Basis, face_indicators, vertex_functions
from .correspondence import normalize_correspondences

__all__ = ["point_correspondences", "part_correspondences"]


def point_correspondences(
    basis_src: Basis,
    basis_dst: Basis,
    src_vertices: np.ndarray,
    dst_vertices: np.ndarray,
    *,
    smoothing: float = 1.0,
    normalize: bool = True,
    missing: str = "zero",
) -> tuple[np.ndarray, np.ndarray]:
    """(C, D) from matched vertices: heat-smoothed point indicators on both shapes.

    Parameters
    ----------
    basis_src, basis_dst : Basis
        Reduced functional spaces of the source (i) and target (j) shapes.
    src_vertices : array of int, shape (m,)
        Source vertex ids.
    dst_vertices : array of int, shape (m,)
        Their images on the target; ``-1`` means "no counterpart" (the point lies on a part
        absent from the target) and maps to the zero function, which is what a partial
        functional map does to it.
    smoothing : float
        Heat-kernel smoothing of the point indicators, see
        :func:`fmapflow.geometry.basis.vertex_functions`.
    normalize : bool
        Apply the paper's normalization (equal column norms of C, sigma_max(C) = 1).
    missing : {"zero", "drop"}
        What ``dst_vertices == -1`` means: ``"zero"`` (default), the point has no
        counterpart and maps to the zero function (D column zero); ``"drop"``, the match is
        unreliable and left out (zero columns in C and D, an exact no-op of (7)).

    Returns
    -------
    C : ndarray, shape (K_i, m)
    D : ndarray, shape (K_j, m)
    """
    src_vertices = np.asarray(src_vertices, dtype=np.int64)
    dst_vertices = np.asarray(dst_vertices, dtype=np.int64)
    if src_vertices.shape != dst_vertices.shape or src_vertices.ndim != 1:
        raise ValueError(
            f"src_vertices {src_vertices.shape} and dst_vertices {dst_vertices.shape} must be "
            "1-D of equal length"
        )
    if missing not in ("zero", "drop"):
        raise ValueError(f"missing must be 'zero' or 'drop', got {missing!r}")
    C = vertex_functions(basis_src, src_vertices, smoothing=smoothing)
    D = np.zeros((basis_dst.K, src_vertices.size))
    ok = dst_vertices >= 0
    D[:, ok] = vertex_functions(basis_dst, dst_vertices[ok], smoothing=smoothing)
    if missing == "drop":
        C[:, ~ok] = 0.0
    return normalize_correspondences(C, D) if normalize else (C, D)


def part_correspondences(
    basis_src: Basis,
    basis_dst: Basis,
    labels_src: np.ndarray,
    labels_dst: np.ndarray,
    *,
    parts: np.ndarray | None = None,
    normalize: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """(C, D) from part correspondences: indicators of same-label face sets.

    Parameters
    ----------
    basis_src, basis_dst : Basis
    labels_src : array of int, shape (F_i,)
        Per-face part label of the source; labels mean the same part on both shapes.
    labels_dst : array of int, shape (F_j,)
    parts : array of int, optional
        Which labels to use (default: those present on the source).  A source part absent
        from the target maps to the zero function.
    normalize : bool
        Apply the paper's normalization.

    Returns
    -------
    C : ndarray, shape (K_i, n_parts)
    D : ndarray, shape (K_j, n_parts)
    """
    labels_src = np.asarray(labels_src)
    labels_dst = np.asarray(labels_dst)
    values = np.unique(labels_src) if parts is None else np.asarray(parts)
    C = face_indicators(basis_src, None, labels_src, label_values=values)
    D = face_indicators(basis_dst, None, labels_dst, label_values=values)
    return normalize_correspondences(C, D) if normalize else (C, D)
