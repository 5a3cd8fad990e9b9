"""Per-shape data of the rigid matcher and its batched nearest-point look-ups.

:func:`rigid_shape` builds a :class:`RigidShape` once per shape: exact surface moments, an
area-weighted surface sample in the shape's normalized frame, its k-d tree, neighbour lists
and a nearest-point voxel grid (see "Speed" in :mod:`fmapflow.maps.rigid`).  :class:`_Stack`
stacks the shapes of one batch so that the ICP of :mod:`fmapflow.maps.rigid_icp` and
:mod:`fmapflow.maps.upright` look nearest points up for every pair in one array program.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..geometry.mesh import Shape
from ..geometry.sampling import sample_vertices, surface_sample

__all__ = ["RigidShape", "rigid_shape", "surface_moments"]

_GRID_DESCENT_STEPS = 2  # descent steps from the distance-transform point of every cell


@dataclass(frozen=True, eq=False)
class RigidShape:
    """Per-shape data for rigid alignment (see :func:`rigid_shape`).

    Point arrays are in the shape's *normalized frame*: ``x_n = (x - center) / radius``.

    Attributes
    ----------
    id : str
    n_vertices : int
    area : float
        Surface area (input units).
    center : ndarray, shape (3,)
        Area-weighted centroid of the surface.
    radius : float
        RMS distance of the surface from ``center`` (``sqrt(trace(covariance))``).
    axes : ndarray, shape (3, 3)
        Principal axes as columns, by decreasing variance, ``det == +1``.
    variances : ndarray, shape (3,)
        Surface variance along each axis in normalized units (they sum to 1).
    points : ndarray, shape (m, 3)
        Area-weighted random surface points (i.i.d., so any prefix is a random subsample).
    tree : scipy.spatial.cKDTree
        Over ``points``.
    neighbors : ndarray of int, shape (m, q)
        The ``q`` nearest other points of every point (descent after a grid look-up).
    grid : ndarray of int, shape (gx * gy * gz,)
        Index of the point nearest to every voxel centre (C order).
    grid_lo : ndarray, shape (3,)
        Lower corner of the voxel grid.
    grid_step : float
        Voxel edge length.
    grid_dims : ndarray of int64, shape (3,)
    sample_ids : ndarray of int64, shape (k,)
        The shape's sample vertices (default: 60 farthest-point samples).
    sample_points : ndarray, shape (k, 3)
        Their normalized coordinates.
    vertex_tree : scipy.spatial.cKDTree
        Over the normalized coordinates of all vertices.
    normals : ndarray, shape (m, 3), or None
        Unit normals of the faces the ``points`` lie on (their sign is arbitrary), for
        :mod:`fmapflow.maps.upright`; None in data stored by older versions.
    """

    id: str
    n_vertices: int
    area: float
    center: np.ndarray
    radius: float
    axes: np.ndarray
    variances: np.ndarray
    points: np.ndarray
    tree: cKDTree = field(repr=False)
    neighbors: np.ndarray = field(repr=False)
    grid: np.ndarray = field(repr=False)
    grid_lo: np.ndarray = field(repr=False)
    grid_step: float = field(repr=False)
    grid_dims: np.ndarray = field(repr=False)
    sample_ids: np.ndarray = field(repr=False)
    sample_points: np.ndarray = field(repr=False)
    vertex_tree: cKDTree = field(repr=False)
    normals: np.ndarray | None = field(default=None, repr=False)

    def normalize(self, points: np.ndarray) -> np.ndarray:
        """Input coordinates ``(..., 3)`` -> normalized frame."""
        return (np.asarray(points, dtype=float) - self.center) / self.radius

    def denormalize(self, points: np.ndarray) -> np.ndarray:
        """Normalized frame ``(..., 3)`` -> input coordinates."""
        return np.asarray(points, dtype=float) * self.radius + self.center


def surface_moments(
    vertices: np.ndarray, faces: np.ndarray, face_areas: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact area, centroid and covariance of a triangle surface (uniform density).

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (f, 3)
    face_areas : ndarray, shape (f,), optional
        Computed if not given.

    Returns
    -------
    area : float
    centroid : ndarray, shape (3,)
    covariance : ndarray, shape (3, 3)
        ``E[(x - c)(x - c)^T]`` for x uniform on the surface.
    """
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces)]
    if face_areas is None:
        face_areas = 0.5 * np.linalg.norm(
            np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1
        )
    w = np.asarray(face_areas, dtype=float)
    area = float(w.sum())
    s = tri.sum(axis=1)
    centroid = w @ s / (3.0 * area)
    # Uniform on a triangle: E[x x^T] = (sum_i v_i v_i^T + s s^T) / 12, with s = sum_i v_i.
    corners = tri.reshape(-1, 3)
    second = (corners * np.repeat(w, 3)[:, None]).T @ corners + (s * w[:, None]).T @ s
    covariance = second / (12.0 * area) - np.outer(centroid, centroid)
    return area, centroid, 0.5 * (covariance + covariance.T)


def _principal_axes(covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    evals, evecs = np.linalg.eigh(covariance)
    order = np.argsort(evals)[::-1]
    evals, evecs = evals[order], evecs[:, order]
    if np.linalg.det(evecs) < 0:
        evecs[:, 2] *= -1.0  # a proper frame, so that axis-to-axis maps are rotations
    return evecs, np.maximum(evals, 0.0)


def _descend(points: np.ndarray, neighbors: np.ndarray, j: np.ndarray, z: np.ndarray):
    """One greedy step: the nearest to ``z`` of point ``j`` and its neighbours.

    ``j`` and ``neighbors`` index ``points (M, 3)``; ``z`` has shape ``j.shape + (3,)``.
    """
    cand = np.concatenate([j[..., None], neighbors.take(j, axis=0)], axis=-1)
    diff = points.take(cand, axis=0) - z[..., None, :]
    d2 = np.einsum("...i,...i->...", diff, diff)
    return np.take_along_axis(cand, d2.argmin(axis=-1)[..., None], axis=-1)[..., 0]


def _face_normals(shape: Shape, face_ids: np.ndarray) -> np.ndarray:
    """Unit normals of the faces ``face_ids`` (sign arbitrary)."""
    V, F = np.asarray(shape.vertices), np.asarray(shape.faces)[face_ids]
    normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    # sampled faces have positive area (the sample follows the area CDF)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    return normals


def _index_type(n_points: int) -> type:
    """Smallest integer type of the point indices of the neighbour lists and grid."""
    return np.int16 if n_points <= np.iinfo(np.int16).max else np.int32


def _point_neighbors(points: np.ndarray, tree: cKDTree, n_neighbors: int) -> np.ndarray:
    """The ``min(n_neighbors, m - 1)`` nearest other points of every point, ``(m, q)``."""
    index_type = _index_type(len(points))
    q = min(int(n_neighbors), len(points) - 1)
    if q > 0:
        return tree.query(points, k=q + 1)[1][:, 1:].astype(index_type)
    return np.empty((len(points), 0), dtype=index_type)


def _nearest_point_grid(
    points: np.ndarray, neighbors: np.ndarray, grid_cells: int
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Voxel grid over ``points`` holding, per cell, the point nearest to its centre.

    Returns
    -------
    grid : ndarray of int64, shape (gx * gy * gz,)
        Point index per cell (C order).
    lo : ndarray, shape (3,)
        Lower corner.
    step : float
        Voxel edge length.
    dims : ndarray of int64, shape (3,)
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    step = float((hi - lo).max()) / max(int(grid_cells), 1)
    lo = lo - 2.0 * step
    dims = np.maximum(np.ceil((hi + 2.0 * step - lo) / step).astype(np.int64), 1)
    cell = np.minimum(np.floor((points - lo) / step).astype(np.int64), dims - 1)
    rep = np.full(int(np.prod(dims)), -1, dtype=np.int64)
    rep[np.ravel_multi_index(cell.T, dims)] = np.arange(len(points))
    # every cell takes the point of its nearest occupied cell ...
    near = ndimage.distance_transform_edt(
        (rep < 0).reshape(dims), return_distances=False, return_indices=True
    )
    grid = rep[np.ravel_multi_index(near.reshape(3, -1), dims)]
    if neighbors.shape[1] > 0:
        # ... then descends to (nearly always) the point nearest to the cell centre
        centres = np.stack(
            np.meshgrid(*[lo[d] + (np.arange(dims[d]) + 0.5) * step for d in range(3)],
                        indexing="ij"),
            axis=-1,
        ).reshape(-1, 3)
        for _ in range(_GRID_DESCENT_STEPS):
            grid = _descend(points, neighbors, grid, centres)
    return grid, lo, step, dims


def rigid_shape(
    shape: Shape,
    *,
    n_points: int = 1024,
    n_samples: int = 60,
    sample_ids: np.ndarray | None = None,
    grid_cells: int = 32,
    n_neighbors: int = 6,
    seed: int = 0,
) -> RigidShape:
    """Precompute the per-shape data of rigid alignment.

    Parameters
    ----------
    shape : Shape
    n_points : int
        Area-weighted random surface points; the ICP stages use prefixes of them.  Shapes
        aligned together must have the same ``n_points``.
    n_samples : int
        Farthest-point sample vertices (ignored when ``sample_ids`` is given).
    sample_ids : array of int, shape (k,), optional
        The shape's sample vertices, e.g. the ones the functional correspondences use.
    grid_cells : int
        Voxels along the longest side of the sample's bounding box (a two-voxel margin is
        added).  Memory ``<= 2 * (grid_cells + 4)**3`` bytes.
    n_neighbors : int
        Neighbours per point for the descent steps (0: none, plain grid look-ups).
    seed : int
        Seed of the surface sample and of the farthest-point sampling.

    Returns
    -------
    RigidShape
    """
    area, center, cov = surface_moments(shape.vertices, shape.faces, shape.face_areas)
    radius = float(np.sqrt(np.trace(cov)))
    if not radius > 0.0:
        raise ValueError(f"shape {shape.id}: surface has zero extent")
    axes, variances = _principal_axes(cov / radius**2)
    raw, face_ids, _ = surface_sample(shape, int(n_points), seed=seed)
    points = (raw - center) / radius
    normals = _face_normals(shape, face_ids)
    tree = cKDTree(points)
    neighbors = _point_neighbors(points, tree, n_neighbors)
    grid, lo, step, dims = _nearest_point_grid(points, neighbors, grid_cells)
    if sample_ids is None:
        sample_ids = sample_vertices(shape, n_samples, seed=seed)
    sample_ids = np.asarray(sample_ids, dtype=np.int64)
    vnorm = (np.asarray(shape.vertices) - center) / radius
    return RigidShape(
        id=shape.id,
        n_vertices=shape.n_vertices,
        area=area,
        center=center,
        radius=radius,
        axes=axes,
        variances=variances,
        points=points,
        tree=tree,
        neighbors=neighbors,
        grid=grid.astype(_index_type(len(points))),
        grid_lo=lo,
        grid_step=step,
        grid_dims=dims,
        sample_ids=sample_ids,
        sample_points=vnorm[sample_ids],
        vertex_tree=cKDTree(vnorm),
        normals=normals,
    )


class _Stack:
    """The shapes of one batch, stacked so that one array program serves every pair."""

    def __init__(self, shapes: Sequence[RigidShape]):
        m = {len(s.points) for s in shapes}
        if len(m) != 1:
            raise ValueError(f"shapes have different numbers of surface points {sorted(m)}; "
                             "build them with the same rigid_shape(n_points=...)")
        self.shapes = list(shapes)
        self.m = m.pop()
        off = np.arange(len(shapes), dtype=np.int64)[:, None] * self.m
        self.points3 = np.stack([s.points for s in shapes])  # (U, m, 3)
        self.points = self.points3.reshape(-1, 3)
        self.sqnorm3 = np.einsum("umi,umi->um", self.points3, self.points3)
        self.sqnorm = self.sqnorm3.reshape(-1)
        q = min(s.neighbors.shape[1] for s in shapes)
        self.neighbors = (
            np.stack([s.neighbors[:, :q] for s in shapes]).astype(np.int64) + off[:, :, None]
        ).reshape(-1, q) if q else None
        sizes = np.array([s.grid.size for s in shapes])
        self.grid_off = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        self.grid = np.concatenate(
            [s.grid.astype(np.int64) + o for s, o in zip(shapes, off[:, 0], strict=True)]
        )
        self.lo = np.stack([s.grid_lo for s in shapes])
        self.step = np.array([s.grid_step for s in shapes])
        self.dims = np.stack([s.grid_dims for s in shapes])
        self.pmin, self.pmax = self.points3.min(axis=1), self.points3.max(axis=1)
        self.radius = np.array([s.radius for s in shapes])
        # surface normals, for the upright matcher (absent in data of older versions)
        self.normals3 = self.normals = None
        if all(s.normals is not None for s in shapes):
            self.normals3 = np.stack([s.normals for s in shapes])
            self.normals = self.normals3.reshape(-1, 3)

    def nearest(self, d: np.ndarray, z: np.ndarray, mode: str) -> np.ndarray:
        """Global index of the (approximately) nearest point of shape ``d[b]`` to ``z[b]``.

        Parameters
        ----------
        d : ndarray of int, shape (B,)
            Stack index of the shape searched by every problem.
        z : ndarray, shape (B, n, 3)
        mode : {"descent", "grid", "exact"}
        """
        if mode == "exact":
            out = np.empty(z.shape[:2], dtype=np.int64)
            for b, u in enumerate(d):
                out[b] = self.shapes[u].tree.query(z[b])[1] + u * self.m
            return out
        ijk = ((z - self.lo[d][:, None, :]) / self.step[d][:, None, None]).astype(np.intp)
        dims = self.dims[d]
        # truncation toward zero then clamping equals floor then clamping; a point outside
        # the grid gets the cell of the nearest boundary point
        np.clip(ijk, 0, dims[:, None, :] - 1, out=ijk)
        flat = (ijk[..., 0] * dims[:, 1, None] + ijk[..., 1]) * dims[:, 2, None] + ijk[..., 2]
        j = self.grid.take(flat + self.grid_off[d][:, None])
        if mode == "descent" and self.neighbors is not None:
            j = _descend(self.points, self.neighbors, j, z)
        return j

