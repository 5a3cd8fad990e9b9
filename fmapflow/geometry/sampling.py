"""Surface sampling and farthest-point sampling."""

from __future__ import annotations

import logging

import numpy as np

from .mesh import Shape

__all__ = ["surface_sample", "sample_in_faces", "farthest_point_sample", "sample_vertices"]

logger = logging.getLogger("fmapflow.geometry")


def sample_in_faces(
    vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One uniform random point in each listed face.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (f, 3)
    face_ids : ndarray of int, shape (m,)
        Face of every sample (repeats allowed).
    rng : numpy.random.Generator

    Returns
    -------
    points : ndarray, shape (m, 3)
    barycentric : ndarray, shape (m, 3)
        Weights of the face's three vertices (non-negative, rows sum to 1).
    """
    r1 = np.sqrt(rng.random(len(face_ids)))
    r2 = rng.random(len(face_ids))
    # sqrt on the first variate makes the density uniform over the triangle.
    bary = np.column_stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2])
    tri = vertices[faces[face_ids]]
    return np.einsum("mi,mij->mj", bary, tri), bary


def surface_sample(
    shape: Shape, n: int, *, seed: int | np.random.Generator = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform (area-weighted) random points on the surface.

    Parameters
    ----------
    shape : Shape
    n : int
        Number of points.
    seed : int or numpy.random.Generator

    Returns
    -------
    points : ndarray, shape (n, 3)
    face_ids : ndarray of int64, shape (n,)
    barycentric : ndarray, shape (n, 3)
        ``points == (barycentric[:, :, None] * shape.vertices[shape.faces[face_ids]]).sum(1)``.
    """
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(shape.face_areas)
    # searchsorted on the area CDF: O(n log f), and exact zero-area faces are never chosen.
    face_ids = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    face_ids = np.minimum(face_ids, shape.n_faces - 1).astype(np.int64)
    points, bary = sample_in_faces(shape.vertices, shape.faces, face_ids, rng)
    return points, face_ids, bary


def farthest_point_sample(
    points: np.ndarray, n: int, *, seed: int = 0, start: int | None = None
) -> np.ndarray:
    """Greedy farthest-point sampling (Euclidean), O(n * len(points)).

    Parameters
    ----------
    points : ndarray, shape (N, d)
    n : int
        Number of samples, at most N.
    seed : int
        Chooses the first point when ``start`` is None.
    start : int, optional
        Index of the first sample.

    Returns
    -------
    ndarray of int64, shape (n,)
        Indices into ``points``; each is the point farthest from all the previous ones.
    """
    P = np.asarray(points, dtype=np.float64)
    N = len(P)
    if not 0 <= n <= N:
        raise ValueError(f"cannot take {n} farthest-point samples of {N} points")
    out = np.empty(n, dtype=np.int64)
    if n == 0:
        return out
    first = int(np.random.default_rng(seed).integers(N)) if start is None else int(start)
    out[0] = first
    d2 = np.sum((P - P[first]) ** 2, axis=1)
    for t in range(1, n):
        nxt = int(np.argmax(d2))
        out[t] = nxt
        np.minimum(d2, np.sum((P - P[nxt]) ** 2, axis=1), out=d2)
    return out


def sample_vertices(shape: Shape, n: int = 60, *, seed: int = 0) -> np.ndarray:
    """``n`` well-spread mesh vertices: farthest-point samples over the vertices.

    Euclidean distances are used, which is what polygon soups allow; on manifold meshes
    geodesic farthest-point sampling would spread points more evenly along thin parts.

    Parameters
    ----------
    shape : Shape
    n : int
        Number of samples (the paper uses 60); clipped to the vertex count.
    seed : int
        Chooses the first vertex.

    Returns
    -------
    ndarray of int64, shape (min(n, n_vertices),)
        Vertex indices.
    """
    if n > shape.n_vertices:
        logger.warning("shape %s: only %d vertices for %d samples", shape.id, shape.n_vertices, n)
        n = shape.n_vertices
    return farthest_point_sample(shape.vertices, n, seed=seed)
