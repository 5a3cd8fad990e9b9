"""Initial point correspondences for man-made shapes: similarity alignment + nearest neighbours.

Man-made shapes of one class (chairs, tables, ...) are, up to a similarity transform, close
to each other part by part, so a good initial map for the network is: align the source
onto the target with a rotation, a translation and a uniform scale, then send each source
sample to the nearest target vertex.  The functional-map network then repairs the pairs
this gets wrong.

Pipeline
--------
1. :func:`rigid_shape` precomputes, once per shape, a :class:`RigidShape`: the exact
   area-weighted centroid, covariance and principal axes of the surface, an area-weighted
   random surface sample in a *normalized frame* (centred at the centroid and divided by the
   RMS radius of the surface), a k-d tree and a nearest-point voxel grid over that sample,
   and the 60 farthest-point sample vertices (:func:`fmapflow.geometry.sample_vertices`).
2. :func:`align_pairs` (many pairs, vectorized; the fast path) and :func:`align_pair` /
   :func:`align_pair_candidates` (one pair) search over initial poses.  The identity
   rotation comes first (repository shapes are usually upright and facing one way), from
   14 translation / scale starts (:data:`START_LABELS`: centroids or bounding-box sides
   aligned, RMS-normalized or input units), which matter under partial similarity.  Then,
   for the pairs the identity fits badly (``candidates="auto"``) or for all, the 24 proper
   rotations mapping the principal axes of the source onto those of the target in any
   order and with any signs (the rotation group of the cube; reflections are excluded),
   each optionally also tilted by 45 degrees about each axis (96).  Every start runs a
   short *coarse* ICP, the best distinct ones the *fine* ICP, and the preferred distinct
   results (lowest residual, the identity first among near-ties) are polished and
   returned, best first.
3. :func:`pair_correspondences` / :func:`rigid_correspondences` map the source samples
   through the alignment and take the nearest target vertex, optionally marking samples
   far from the target surface as ``-1`` ("no counterpart", a zero function downstream).

ICP
---
Point-to-point, symmetric and trimmed, in the normalized frames (``y_n = s R x_n + t``): in
every iteration the source points are matched to their nearest target points *and* the
target points to their nearest source points; in each direction the worst ``trim`` fraction
of the pairs is dropped, since under partial similarity (a stool against a chair) some
parts have no counterpart; then the similarity is refitted to both pair sets in closed form
(weighted Kabsch, reflections excluded; the same fit as ``trimesh.registration.procrustes``,
batched).  The scale is the symmetric estimate ``sqrt(var(b) / var(a))`` of the matched
sets: swapping the shapes inverts it exactly, whereas the least-squares (Umeyama) scale
shrinks with noisy matches (regression dilution).  The *residual* of an alignment is
the trimmed RMS nearest-point distance, averaged over the two directions, in units of the
target's RMS radius.

Speed
-----
A k-d tree query costs ~1 us per point and cannot be batched across shapes, so the ICP looks
nearest points up in a voxel grid per shape instead (~20 ns per point): every cell stores
the sample point nearest to its centre, found by a Euclidean distance transform of the
occupied cells and two steps of descent over the points' precomputed neighbours.  Distances
are computed exactly to the point found.  The coarse and fine stages use the grid alone
(error up to about one voxel); the polish adds one descent step per look-up (nearly exact)
or uses the tree.  All starts of a batch of pairs run as one array program, so the cost per
pair is a few ms (see ``benchmarks/bench_rigid.py``).  The exact vertex tree gives the
correspondences.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..geometry.mesh import Shape
from ..geometry.sampling import sample_vertices, surface_sample
from ..log import get_logger

__all__ = [
    "RigidShape",
    "Alignment",
    "PairAlignments",
    "START_LABELS",
    "rigid_shape",
    "rigid_shapes_to_arrays",
    "RIGID_ARRAY_NAMES",
    "rigid_shape_from_arrays",
    "surface_moments",
    "axis_rotations",
    "align_pairs",
    "align_pair",
    "align_pair_candidates",
    "pair_correspondences",
    "rigid_correspondences",
    "nearest_vertices",
]

log = get_logger(__name__)

_GRID_DESCENT_STEPS = 2  # descent steps from the distance-transform point of every cell


# --------------------------------------------------------------------------------------
# Per-shape data
# --------------------------------------------------------------------------------------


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
    V, F = np.asarray(shape.vertices), np.asarray(shape.faces)[face_ids]
    normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    # sampled faces have positive area (the sample follows the area CDF)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    tree = cKDTree(points)
    index_type = np.int16 if len(points) <= np.iinfo(np.int16).max else np.int32
    q = min(int(n_neighbors), len(points) - 1)
    if q > 0:
        neighbors = tree.query(points, k=q + 1)[1][:, 1:].astype(index_type)
    else:
        neighbors = np.empty((len(points), 0), dtype=index_type)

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
    if q > 0:
        # ... then descends to (nearly always) the point nearest to the cell centre
        centres = np.stack(
            np.meshgrid(*[lo[d] + (np.arange(dims[d]) + 0.5) * step for d in range(3)],
                        indexing="ij"),
            axis=-1,
        ).reshape(-1, 3)
        for _ in range(_GRID_DESCENT_STEPS):
            grid = _descend(points, neighbors, grid, centres)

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
        grid=grid.astype(index_type),
        grid_lo=lo,
        grid_step=step,
        grid_dims=dims,
        sample_ids=sample_ids,
        sample_points=vnorm[sample_ids],
        vertex_tree=cKDTree(vnorm),
        normals=normals,
    )


# Names of the arrays of :func:`rigid_shapes_to_arrays` (readers select them by these).
RIGID_ARRAY_NAMES = ("frame", "grid_dims", "point_offsets", "points", "neighbors",
                     "grid_offsets", "grid", "sample_offsets", "sample_ids")


def rigid_shapes_to_arrays(data: Sequence[RigidShape]) -> dict[str, np.ndarray]:
    """Plain numeric arrays holding several :class:`RigidShape` (for a store).

    The k-d trees are not stored: :func:`rigid_shape_from_arrays` rebuilds them (about a
    millisecond each), which is much cheaper than :func:`rigid_shape`'s surface sample and
    distance transform.  The surface normals are in ``"normals"`` when every shape has
    them (not among :data:`RIGID_ARRAY_NAMES`: stores of older versions lack them).
    """
    data = list(data)
    frame = np.array([np.concatenate([[d.area, d.radius, d.grid_step, d.n_vertices],
                                      d.center, d.axes.ravel(), d.variances, d.grid_lo])
                      for d in data], dtype=np.float64).reshape(len(data), 22)
    cum = lambda sizes: np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)  # noqa: E731
    extra = {}
    if data and all(d.normals is not None for d in data):
        extra["normals"] = np.concatenate([d.normals for d in data]).astype(np.float32)
    return {
        **extra,
        "frame": frame,
        "grid_dims": np.array([d.grid_dims for d in data], dtype=np.int64).reshape(-1, 3),
        "point_offsets": cum([len(d.points) for d in data]),
        "points": np.concatenate([d.points for d in data]).reshape(-1, 3),
        "neighbors": np.concatenate([d.neighbors.astype(np.int32) for d in data]),
        "grid_offsets": cum([d.grid.size for d in data]),
        "grid": np.concatenate([d.grid.astype(np.int32) for d in data]),
        "sample_offsets": cum([d.sample_ids.size for d in data]),
        "sample_ids": np.concatenate([d.sample_ids for d in data]).astype(np.int64),
    }


def rigid_shape_from_arrays(
    arrays: dict[str, np.ndarray], k: int, vertices: np.ndarray, *, shape_id: str = ""
) -> RigidShape:
    """Shape ``k`` of :func:`rigid_shapes_to_arrays` output, with its mesh ``vertices``.

    Raises
    ------
    ValueError
        If the arrays do not describe a shape with ``len(vertices)`` vertices.
    """
    f = np.asarray(arrays["frame"][k], dtype=np.float64)
    area, radius, step, nv = float(f[0]), float(f[1]), float(f[2]), int(f[3])
    center, axes, variances, lo = f[4:7], f[7:16].reshape(3, 3), f[16:19], f[19:22]
    V = np.asarray(vertices, dtype=np.float64)
    if nv != len(V):
        raise ValueError(f"stored rigid data of {shape_id!r} is for {nv} vertices, the mesh "
                         f"has {len(V)}")
    p0, p1 = arrays["point_offsets"][k : k + 2]
    g0, g1 = arrays["grid_offsets"][k : k + 2]
    s0, s1 = arrays["sample_offsets"][k : k + 2]
    points = np.asarray(arrays["points"][p0:p1], dtype=np.float64)
    index_type = np.int16 if len(points) <= np.iinfo(np.int16).max else np.int32
    sample_ids = np.asarray(arrays["sample_ids"][s0:s1], dtype=np.int64)
    vnorm = (V - center) / radius
    return RigidShape(
        id=shape_id, n_vertices=nv, area=area, center=center, radius=radius, axes=axes,
        variances=variances, points=points, tree=cKDTree(points),
        neighbors=np.asarray(arrays["neighbors"][p0:p1]).astype(index_type),
        grid=np.asarray(arrays["grid"][g0:g1]).astype(index_type), grid_lo=lo,
        grid_step=step, grid_dims=np.asarray(arrays["grid_dims"][k], dtype=np.int64),
        sample_ids=sample_ids, sample_points=vnorm[sample_ids], vertex_tree=cKDTree(vnorm),
        normals=(np.asarray(arrays["normals"][p0:p1], dtype=np.float64)
                 if "normals" in arrays else None),
    )


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Alignment:
    """A similarity transform ``x -> scale * rotation @ x + translation`` (input units).

    Attributes
    ----------
    rotation : ndarray, shape (3, 3)
        Proper rotation (``det == +1``).
    translation : ndarray, shape (3,)
    scale : float
    residual : float
        Symmetric trimmed RMS nearest-point distance after alignment, in units of the
        target's RMS radius (lower is better; ~0.02 for a resampled copy of the same shape,
        ~0.05-0.1 for two different chairs).
    init : str
        Initial rotation it came from: ``"identity"``, ``"axes:<c>"`` (the c-th of
        ``axis_rotations(tilted=True)`` between the principal frames; c < 24 without
        tilt) or ``"given:<c>"``.
    start : str
        Initial translation / scale (:data:`START_LABELS`).
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    residual: float
    init: str = "identity"
    start: str = "centroid/rms"

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform source points ``(..., 3)`` into the target's frame."""
        p = np.asarray(points, dtype=float)
        return self.scale * p @ self.rotation.T + self.translation

    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m


@dataclass(frozen=True)
class PairAlignments:
    """Up to ``k`` alignments for each of P pairs, best first (input units).

    Attributes
    ----------
    pairs : ndarray of int64, shape (P, 2)
        Rows ``(i, j)``: shape i aligned onto shape j.
    rotation : ndarray, shape (P, k, 3, 3)
    translation : ndarray, shape (P, k, 3)
    scale : ndarray, shape (P, k)
    residual : ndarray, shape (P, k)
        ``inf`` where a pair has fewer than k distinct alignments.
    init : ndarray of int64, shape (P, k)
        Index into ``init_labels`` of the initial rotation (-1 where invalid).
    init_labels : tuple of str
        See :attr:`Alignment.init`.
    start : ndarray of int64, shape (P, k)
        Index into ``start_labels`` of the initial translation / scale (-1 where invalid).
    start_labels : tuple of str
        :data:`START_LABELS`.
    """

    pairs: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    scale: np.ndarray
    residual: np.ndarray
    init: np.ndarray
    init_labels: tuple[str, ...]
    start: np.ndarray
    start_labels: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def valid(self) -> np.ndarray:
        """``(P, k)`` bool: the alignment exists."""
        return np.isfinite(self.residual)

    def alignment(self, p: int, c: int = 0) -> Alignment:
        """Alignment ``c`` (0 = best) of pair ``p``."""
        if not self.valid[p, c]:
            raise IndexError(f"pair {p} has no alignment {c}")
        return Alignment(
            rotation=self.rotation[p, c], translation=self.translation[p, c],
            scale=float(self.scale[p, c]), residual=float(self.residual[p, c]),
            init=self.init_labels[self.init[p, c]],
            start=self.start_labels[self.start[p, c]],
        )


# --------------------------------------------------------------------------------------
# Batched ICP
# --------------------------------------------------------------------------------------


def axis_rotations(*, tilted: bool = False) -> np.ndarray:
    """The 24 proper rotations that map coordinate axes to coordinate axes (and tilts).

    Parameters
    ----------
    tilted : bool
        Also return each of them preceded by a 45 degree turn about each coordinate axis
        (``T_k @ M``), 96 rotations in all: the principal axes of two different shapes
        can disagree by up to 45 degrees when two variances are close (a chair whose
        height and depth are similar), and ICP does not recover from that.

    Returns
    -------
    ndarray, shape (24, 3, 3) or (96, 3, 3)
        Signed permutation matrices with determinant +1, the identity first; then the
        tilted ones, by tilt axis x, y, z.
    """
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    base = np.array(mats)
    if not tilted:
        return base
    c = s = np.sqrt(0.5)
    tilts = [
        np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    ]
    return np.concatenate([base] + [tilt @ base for tilt in tilts])


_AXIS_ROTATIONS = axis_rotations()
_DENSE_ROTATIONS = axis_rotations(tilted=True)
_CANDIDATE_SETS = ("auto", "all", "dense", "identity", "axes")
# two results are "the same alignment" within these (normalized frames), see _near
_SAME_LOG_SCALE = float(np.log(1.15))
_SAME_SHIFT = 0.15
# subtracted from the scores of preferred (identity) results: larger than any residual
_PREFERENCE_OFFSET = 1e6
_START_BOX_POINTS = 256  # source points that estimate its extent for the box starts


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


def _trimmed(d: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``d (B, n)``: mask of the ``keep`` smallest entries and their RMS."""
    part = np.partition(d, keep - 1, axis=1)
    rms = np.sqrt(np.mean(part[:, :keep] ** 2, axis=1))
    return d <= part[:, keep - 1 : keep], rms


def _fit_similarity(
    a: np.ndarray,
    b: np.ndarray,
    w: np.ndarray,
    scale: np.ndarray | None,
    a_sq: np.ndarray,
    b_sq: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched weighted similarity fit ``b ~ s R a + t`` without reflection.

    Parameters
    ----------
    a, b : ndarray, shape (B, n, 3)
    w : ndarray, shape (B, n)
        Non-negative weights, at least one positive per row.
    scale : ndarray, shape (B,), or None
        Fixed scales, or None to estimate them (symmetric estimate, see the module
        docstring).
    a_sq, b_sq : ndarray, shape (B, n)
        Squared norms of the points (looked up from precomputed ones: cheaper).

    Returns
    -------
    R : (B, 3, 3), s : (B,), t : (B, 3)
    """
    # weighted sums by matrix products: reductions over the middle axis of (B, n, 3) arrays
    # are several times slower in numpy
    wsum = w.sum(axis=1)
    ma = np.matmul(w[:, None, :], a)[:, 0] / wsum[:, None]
    mb = np.matmul(w[:, None, :], b)[:, 0] / wsum[:, None]
    wa = a * w[:, :, None]
    # sum_k w_k (b_k - mb)(a_k - ma)^T
    H = np.matmul(b.transpose(0, 2, 1), wa) - wsum[:, None, None] * mb[:, :, None] * ma[:, None]
    U, _, Vt = np.linalg.svd(H)
    d = np.where(np.linalg.det(np.matmul(U, Vt)) < 0, -1.0, 1.0)
    U[:, :, 2] *= d[:, None]  # U diag(1, 1, d) Vt: the nearest proper rotation
    R = np.matmul(U, Vt)
    if scale is None:
        va = np.einsum("bn,bn->b", w, a_sq) - wsum * np.einsum("bi,bi->b", ma, ma)
        vb = np.einsum("bn,bn->b", w, b_sq) - wsum * np.einsum("bi,bi->b", mb, mb)
        s = np.sqrt(np.maximum(vb, 0.0) / np.maximum(va, 1e-300))
    else:
        s = scale
    t = mb - s[:, None] * np.matmul(R, ma[:, :, None])[:, :, 0]
    return R, s, t


def _icp(
    st: _Stack,
    si: np.ndarray,
    di: np.ndarray,
    R: np.ndarray,
    s: np.ndarray,
    t: np.ndarray,
    *,
    iterations: int,
    n_points: int,
    trim: float,
    scale: np.ndarray | None,
    mode: str,
    tol: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched symmetric trimmed ICP of B problems in normalized frames.

    Parameters
    ----------
    st : _Stack
    si, di : ndarray of int, shape (B,)
        Stack index of the source / target of every problem.
    R, s, t : ndarray, shapes (B, 3, 3), (B,), (B, 3)
        Initial transforms ``y_n = s R x_n + t``.
    iterations, n_points : int
        Refits, and points per direction (prefixes of the surface samples).
    trim : float or (float, float)
        Fraction of worst pairs dropped, for both directions or (source -> target,
        target -> source).
    scale : ndarray, shape (B,), or None
        Fixed scales (then ``s`` must equal them), or None to estimate.
    mode : {"grid", "descent", "exact"}
        Nearest-point look-up, see :meth:`_Stack.nearest`.
    tol : float
        A problem stops once its transform moves less than this.

    Returns
    -------
    R, s, t, residual : shapes (B, 3, 3), (B,), (B, 3), (B,)
        ``residual`` is that of the returned transforms.
    """
    n = min(int(n_points), st.m)
    X, Y = st.points3[si, :n], st.points3[di, :n]
    nX, nY = st.sqnorm3[si, :n], st.sqnorm3[di, :n]
    tf_, tb_ = (trim, trim) if np.isscalar(trim) else trim
    keep_f = max(1, int(round((1.0 - tf_) * n)))
    keep_b = max(1, int(round((1.0 - tb_) * n)))
    R, s, t = R.copy(), s.copy(), t.copy()
    residual = np.empty(len(R))
    act = np.arange(len(R))  # problems still iterating
    for it in range(iterations + 1):
        if act.size < len(R):
            Xa, Ya, nXa, nYa = X[act], Y[act], nX[act], nY[act]
            sia, dia = si[act], di[act]
        else:
            Xa, Ya, nXa, nYa, sia, dia = X, Y, nX, nY, si, di
        Ra, sa, ta = R[act], s[act], t[act]
        Z = np.matmul(Xa, (sa[:, None, None] * Ra).transpose(0, 2, 1)) + ta[:, None, :]
        jq = st.nearest(dia, Z, mode)
        Q = st.points.take(jq, axis=0)
        df = Z - Q
        df = np.sqrt(np.einsum("bni,bni->bn", df, df))
        # target points pulled back into the source frame; distances scaled back by s
        W = np.matmul(Ya - ta[:, None, :], Ra / sa[:, None, None])
        jp = st.nearest(sia, W, mode)
        P = st.points.take(jp, axis=0)
        db = W - P
        db = sa[:, None] * np.sqrt(np.einsum("bni,bni->bn", db, db))
        wf, rf = _trimmed(df, keep_f)
        wb, rb = _trimmed(db, keep_b)
        residual[act] = 0.5 * (rf + rb)
        if it == iterations:
            break
        R1, s1, t1 = _fit_similarity(
            np.concatenate([Xa, P], axis=1),
            np.concatenate([Q, Ya], axis=1),
            np.concatenate([wf, wb], axis=1).astype(float),
            None if scale is None else scale[act],
            np.concatenate([nXa, st.sqnorm.take(jp)], axis=1),
            np.concatenate([st.sqnorm.take(jq), nYa], axis=1),
        )
        change = np.abs(R1 - Ra).max(axis=(1, 2)) + np.abs(s1 / sa - 1.0)
        change += np.abs(t1 - ta).max(axis=1)
        R[act], s[act], t[act] = R1, s1, t1
        # a problem that moved less than tol keeps the residual just measured: the change
        # of the residual is of the order of tol, and the final look-up pass is saved
        act = act[change >= tol]
        if act.size == 0:
            break
    return R, s, t, residual


def _initial_rotations(
    src_axes: np.ndarray, dst_axes: np.ndarray, candidates: str | np.ndarray
) -> tuple[np.ndarray, list[str]]:
    """Candidate rotations ``(P, c, 3, 3)`` (normalized frames) and their labels."""
    P = len(src_axes)
    if isinstance(candidates, str):
        if candidates not in _CANDIDATE_SETS:
            raise ValueError(f"candidates must be one of {sorted(_CANDIDATE_SETS)} or an "
                             f"array of rotations, got {candidates!r}")
        rots, labels = [], []
        if candidates != "axes":
            rots.append(np.broadcast_to(np.eye(3), (P, 1, 3, 3)))
            labels.append("identity")
        if candidates != "identity":
            M = _AXIS_ROTATIONS if candidates in ("axes", "all") else _DENSE_ROTATIONS
            # x -> A_d M A_s^T x: source principal axes onto (signed, permuted) target axes
            rots.append(np.einsum("pij,cjk,plk->pcil", dst_axes, M, src_axes))
            labels += [f"axes:{c}" for c in range(len(M))]
        return np.concatenate(rots, axis=1), labels
    R = np.asarray(candidates, dtype=float).reshape(-1, 3, 3)
    if R.shape[0] == 0 or not (
        np.allclose(np.linalg.det(R), 1.0, atol=1e-6)
        and np.allclose(np.einsum("cji,cjk->cik", R, R), np.eye(3), atol=1e-6)
    ):
        raise ValueError("candidate rotations must be a non-empty (c, 3, 3) array of rotations")
    return np.broadcast_to(R, (P, *R.shape)), [f"given:{c}" for c in range(len(R))]


def _trace_limit(min_angle_deg: float) -> float:
    # trace(R1^T R2) = 1 + 2 cos(angle): rotations closer than min_angle have a larger trace
    return 1.0 + 2.0 * float(np.cos(np.radians(min_angle_deg)))


def _near(R: np.ndarray, s: np.ndarray, t: np.ndarray, min_angle_deg: float) -> np.ndarray:
    """``(P, c, c)`` bool: the transforms (normalized frames) count as the same alignment.

    Same = rotations within ``min_angle_deg``, scales within 15 % and translations within
    0.15 target RMS radii.
    """
    same = np.einsum("pcij,pdij->pcd", R, R) > _trace_limit(min_angle_deg)
    same &= np.abs(np.log(s[:, :, None] / s[:, None, :])) < _SAME_LOG_SCALE
    dt = t[:, :, None, :] - t[:, None, :, :]
    same &= np.einsum("pcdi,pcdi->pcd", dt, dt) < _SAME_SHIFT**2
    return same


def _pick_distinct(score: np.ndarray, near: np.ndarray, count: int) -> np.ndarray:
    """Greedy per-row choice of the ``count`` best candidates that are pairwise not near.

    Parameters
    ----------
    score : ndarray, shape (P, c)
        Lower is better; ``inf`` entries are never picked.
    near : ndarray of bool, shape (P, c, c)
    count : int

    Returns
    -------
    ndarray of int64, shape (P, count)
        Candidate indices, -1 where fewer distinct candidates exist.
    """
    P = score.shape[0]
    avail = np.isfinite(score)
    out = np.full((P, count), -1, dtype=np.int64)
    rows = np.arange(P)
    for slot in range(count):
        masked = np.where(avail, score, np.inf)
        pick = masked.argmin(axis=1)
        ok = np.isfinite(masked[rows, pick])
        out[ok, slot] = pick[ok]
        avail &= ~(near[rows, pick] & ok[:, None])
        avail[rows[ok], pick[ok]] = False
    return out


#: Initial (translation, scale) starts of ``starts="multi"``, in this order.  Translation:
#: centroid onto centroid, or (centroids otherwise) the lowest / highest points along one
#: axis of the target frame onto each other (``min-y`` is the floor of a +Y-up repository).
#: Scale: RMS radius onto RMS radius (``rms``), or 1 in input units (``unit``, right for
#: a collection in a common unit, where the RMS normalization would shrink a chair to a
#: stool's size).
START_LABELS: tuple[str, ...] = tuple(
    f"{where}/{scale}"
    for scale in ("rms", "unit")
    for where in ("centroid", "min-x", "max-x", "min-y", "max-y", "min-z", "max-z")
)


def _start_transforms(
    st: _Stack, si: np.ndarray, di: np.ndarray, R: np.ndarray, starts: str,
    fixed: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial scales ``(B, n_s)`` and translations ``(B, n_s, 3)`` for rotations ``R``."""
    B = len(si)
    unit = st.radius[si] / st.radius[di]
    if starts == "centroid":
        s0 = (np.ones(B) if fixed is None else fixed)[:, None]
        return s0, np.zeros((B, 1, 3))
    scales = np.stack([np.ones(B), unit], axis=1) if fixed is None else np.stack(
        [fixed, fixed], axis=1)
    # extent of the rotated source from a subsample (the points are i.i.d.)
    Xr = np.matmul(st.points3[si, :_START_BOX_POINTS], R.transpose(0, 2, 1))
    lo_a, hi_a = Xr.min(axis=1), Xr.max(axis=1)
    lo_b, hi_b = st.pmin[di], st.pmax[di]
    S = np.repeat(scales, 7, axis=1)  # (B, 14)
    T = np.zeros((B, 2, 7, 3))
    for m in range(2):
        sc = scales[:, m, None]
        for ax in range(3):
            T[:, m, 1 + 2 * ax, ax] = lo_b[:, ax] - sc[:, 0] * lo_a[:, ax]
            T[:, m, 2 + 2 * ax, ax] = hi_b[:, ax] - sc[:, 0] * hi_a[:, ax]
    return S, T.reshape(B, 14, 3)


@dataclass(frozen=True)
class _Options:
    k: int
    accept_residual: float
    starts: str
    n_start_refine: int
    coarse_iterations: int
    coarse_points: int
    icp_iterations: int
    icp_points: int
    polish_iterations: int
    polish_lookup: str
    screen: int
    n_refine: int
    trim: float
    allow_scale: bool
    identity_margin: float
    min_angle_deg: float
    lookup: str


def align_pairs(
    shapes: Sequence[RigidShape],
    pairs: np.ndarray,
    *,
    k: int = 1,
    candidates: str | np.ndarray = "auto",
    accept_residual: float = 0.0,
    starts: str = "multi",
    n_start_refine: int = 2,
    coarse_iterations: int = 2,
    coarse_points: int = 32,
    icp_iterations: int = 8,
    icp_points: int = 256,
    polish_iterations: int = 2,
    polish_lookup: str = "descent",
    screen: int = 24,
    n_refine: int = 3,
    trim: float = 0.3,
    allow_scale: bool = True,
    identity_margin: float = 0.2,
    min_angle_deg: float = 20.0,
    lookup: str = "grid",
    batch_size: int = 64,
) -> PairAlignments:
    """Similarity alignments of many pairs of shapes (vectorized over pairs).

    Parameters
    ----------
    shapes : sequence of RigidShape
        All built with the same ``n_points``.
    pairs : array of int, shape (P, 2)
        Rows ``(i, j)``: align ``shapes[i]`` onto ``shapes[j]``.
    k : int
        Alignments per pair (distinct ones, best first; missing ones are invalid).
    candidates : {"auto", "dense", "all", "identity", "axes"} or ndarray, shape (c, 3, 3)
        Initial rotations.  ``"all"``: the identity and the 24 principal-axes alignments
        (:func:`axis_rotations` between the principal frames).  ``"dense"``: the identity
        and the 96 principal-axes alignments with tilts (``axis_rotations(tilted=True)``),
        which also catch pairs whose principal axes disagree (two close variances).
        ``"auto"``: the identity first; the pairs whose best identity residual exceeds
        ``accept_residual`` (by default all) get the ``"dense"`` search, where only
        rotations whose coarse fit beats the identity's are refined (for consistently
        oriented shapes rarely any: cheaper than ``"dense"``, which refines the
        ``n_refine`` best rotations of every pair).  Accepted pairs have identity
        alignments only.
        ``"identity"``: only the identity (consistently oriented collections).
        ``"axes"``: the 24 without the identity.  An array: these rotations (they act on
        centred shapes, so input and normalized frames agree).
    accept_residual : float
        See ``candidates="auto"``, in target RMS radii; 0 = always search.  With the
        default point counts two different upright chairs align with residuals of
        0.06-0.13 (median ~0.08), a wrong rotation gives 0.09-0.25 (median 0.17), a copy of
        the same shape ~0.05 (the floor set by the two independent surface samples).  The
        ranges overlap: only for collections known to be upright does e.g. 0.1 save the
        search (~2x faster); for arbitrarily rotated shapes it accepts wrong identities.
    starts : {"multi", "centroid"}
        Initial translation and scale of the identity rotation: ``"centroid"`` = centroid
        onto centroid, RMS radius onto RMS radius (also used for every other rotation);
        ``"multi"`` = the 14 starts of :data:`START_LABELS`, ranked by a coarse ICP, the
        best ``n_start_refine`` distinct ones refined.  Under partial similarity (a chair
        against a stool) the centroid start puts the chair's seat below the stool's;
        aligning the floors (``min-y``) or the input units lets ICP find the seat.
    n_start_refine : int
        Identity starts taken to the fine stage.
    coarse_iterations, coarse_points : int
        ICP iterations and points per direction of the coarse stages that rank the starts
        and the rotations (grid look-ups without descent).
    icp_iterations, icp_points : int
        The same for the fine stage, which continues from the coarse results of the best
        distinct starts / rotations.
    polish_iterations, polish_lookup : int, {"descent", "grid", "exact"}
        Final ICP iterations on the returned alignments only, with more precise nearest
        points (see ``lookup``; ``"exact"`` loops over the pairs).
    screen : int
        With more rotation candidates than this, only the ``screen`` ones with the lowest
        residual at the initial pose (no ICP) go on to the coarse stage (0: all).  24
        makes the rotated search ~25 % faster for ~0.5 % of part accuracy.
    n_refine : int
        Rotations (other than the identity) taken to the fine stage.
    trim : float
        Fraction of the worst pairs dropped per direction in every ICP iteration and in the
        residual, in ``[0, 1)``.  It should exceed the fraction of surface without a
        counterpart (a chair's back against a stool: ~0.3 in one direction).
    allow_scale : bool
        Estimate a uniform scale.  If False the transform is rigid in input units (for
        collections in a common unit, e.g. metres).
    identity_margin : float
        Identity results win when their residual is at most ``1 + identity_margin`` times
        the best one: among near-ties (a table turned by 180 degrees fits about as well)
        the repository's own orientation is the better guess.
    min_angle_deg : float
        Alignments whose rotations differ by less than this (and whose scales and
        translations differ by less than 15 % and 0.15 RMS radii) are the same.
    lookup : {"grid", "descent", "exact"}
        Nearest points in the fine stage: the voxel grid alone (error up to about one voxel,
        ~0.1 RMS radii), the grid plus one descent step over the point neighbours (nearly
        exact, ~3x slower), or the k-d tree (a per-problem loop, slow).
    batch_size : int
        Pairs per array program (memory ~ ``batch_size * 1`` MB with the defaults).

    Returns
    -------
    PairAlignments
    """
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    for name, value in (("lookup", lookup), ("polish_lookup", polish_lookup)):
        if value not in ("descent", "grid", "exact"):
            raise ValueError(f"{name} must be 'descent', 'grid' or 'exact', got {value!r}")
    if starts not in ("multi", "centroid"):
        raise ValueError(f"starts must be 'multi' or 'centroid', got {starts!r}")
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if pairs.size and (pairs.min() < 0 or pairs.max() >= len(shapes)):
        raise IndexError(f"pair indices out of range for {len(shapes)} shapes")
    k = max(int(k), 1)
    opts = _Options(
        k=k, accept_residual=float(accept_residual), starts=starts,
        n_start_refine=max(int(n_start_refine), 1),
        coarse_iterations=int(coarse_iterations), coarse_points=int(coarse_points),
        icp_iterations=int(icp_iterations), icp_points=int(icp_points),
        polish_iterations=int(polish_iterations), polish_lookup=polish_lookup,
        screen=int(screen), n_refine=max(int(n_refine), k), trim=float(trim),
        allow_scale=bool(allow_scale),
        identity_margin=float(identity_margin), min_angle_deg=float(min_angle_deg),
        lookup=lookup,
    )
    _, labels = _initial_rotations(np.eye(3)[None], np.eye(3)[None], candidates)
    step = max(int(batch_size), 1)
    parts = []
    for start in range(0, len(pairs), step):
        chunk = pairs[start : start + step]
        used, inv = np.unique(chunk, return_inverse=True)
        st = _Stack([shapes[u] for u in used])
        parts.append(_align_batch(st, inv.reshape(-1, 2), candidates, opts))
    if not parts:
        z = np.zeros((0, k))
        zi = np.zeros((0, k), dtype=np.int64)
        return PairAlignments(pairs, np.zeros((0, k, 3, 3)), np.zeros((0, k, 3)), z, z, zi,
                              tuple(labels), zi, START_LABELS)
    R, s, t, r, init, start_ids = (np.concatenate(x) for x in zip(*parts, strict=True))
    # back to input units: y = r_d (s R (x - c_s) / r_s + t) + c_d
    rs = np.array([sh.radius for sh in shapes])
    cs = np.stack([sh.center for sh in shapes])
    ratio = (rs[pairs[:, 1]] / rs[pairs[:, 0]])[:, None]
    scale = s * ratio
    trans = (rs[pairs[:, 1]][:, None, None] * t + cs[pairs[:, 1]][:, None, :]
             - scale[:, :, None] * np.einsum("pkij,pj->pki", R, cs[pairs[:, 0]]))
    return PairAlignments(pairs, R, trans, scale, r, init, tuple(labels), start_ids,
                          START_LABELS)


def _align_batch(st: _Stack, pairs: np.ndarray, candidates, o: _Options):
    """One batch of :func:`align_pairs` (stack indices); results in normalized frames."""
    si, di = pairs[:, 0], pairs[:, 1]
    P = len(pairs)
    fixed = None if o.allow_scale else st.radius[si] / st.radius[di]
    axes = np.stack([sh.axes for sh in st.shapes])
    R0, labels = _initial_rotations(axes[si], axes[di], candidates)
    c = R0.shape[1]
    has_id = labels[0] == "identity"
    auto = isinstance(candidates, str) and candidates == "auto"

    def icp(p, R, s, t, iterations, n_points, mode):
        # ICP of the problems of pairs p (flat) from the transforms (R, s, t)
        sc = None if fixed is None else fixed[p]
        return _icp(st, si[p], di[p], np.ascontiguousarray(R), s if sc is None else sc.copy(),
                    t, iterations=iterations, n_points=n_points, trim=o.trim, scale=sc,
                    mode=mode)

    def coarse_then_pick(p_rows, R, s, t, n_cand, count, bar=None, identity=None):
        # coarse ICP of n_cand candidates per pair, then the best `count` distinct ones;
        # the identity candidate (handled separately) is never picked but, with a bar,
        # its coarse residual lowers the bar
        n_p = len(p_rows)
        pp = np.repeat(p_rows, n_cand)
        if o.coarse_iterations > 0:
            R, s, t, rc = icp(pp, R, s, t, o.coarse_iterations, o.coarse_points, "grid")
        else:
            rc = np.zeros(len(pp))
        rc = rc.reshape(n_p, n_cand)
        score = rc.copy()
        if identity is not None:
            if bar is not None:
                bar = np.minimum(bar, rc[:, identity])
            score[:, identity] = np.inf
        if bar is not None:
            score[score >= bar[:, None]] = np.inf
        near = _near(R.reshape(n_p, n_cand, 3, 3), s.reshape(n_p, n_cand),
                     t.reshape(n_p, n_cand, 3), o.min_angle_deg)
        pick = _pick_distinct(score, near, count)
        rows, cols = np.nonzero(pick >= 0)
        flat = rows * n_cand + pick[rows, cols]
        return rows, cols, pick[rows, cols], R[flat], s[flat], t[flat], rc

    n_id = o.n_start_refine if has_id else 0
    n_slots = n_id + (o.n_refine if c > 1 or not has_id else 0)
    Rf = np.broadcast_to(np.eye(3), (P, n_slots, 3, 3)).copy()
    sf, tf = np.ones((P, n_slots)), np.zeros((P, n_slots, 3))
    rf = np.full((P, n_slots), np.inf)
    cf = np.full((P, n_slots), -1, dtype=np.int64)
    zf = np.full((P, n_slots), -1, dtype=np.int64)

    def store(p, slot, R, s, t, r, cand, start):
        Rf[p, slot], sf[p, slot], tf[p, slot], rf[p, slot] = R, s, t, r
        cf[p, slot], zf[p, slot] = cand, start

    # 1. the identity, from one or several translation / scale starts
    id_coarse = np.full(P, np.inf)
    if has_id:
        eye = np.broadcast_to(np.eye(3), (P, 3, 3))
        S0, T0 = _start_transforms(st, si, di, eye, o.starts, fixed)
        n_s = S0.shape[1]
        if n_s > 1:
            rows, cols, chosen, R1, s1, t1, rc = coarse_then_pick(
                np.arange(P), np.repeat(eye, n_s, axis=0), S0.ravel(), T0.reshape(-1, 3),
                n_s, n_id,
            )
            id_coarse = rc.min(axis=1)
        else:
            rows = np.arange(P)
            cols = chosen = np.zeros(P, dtype=np.int64)
            R1, s1, t1 = eye, S0[:, 0], T0[:, 0]
        R1, s1, t1, r1 = icp(rows, R1, s1, t1, o.icp_iterations, o.icp_points, o.lookup)
        store(rows, cols, R1, s1, t1, r1, 0, chosen)

    # 2. the other rotations (centroid start), for the pairs that need them
    if n_slots > n_id:
        todo = np.arange(P)
        if auto:
            todo = np.flatnonzero(rf[:, :n_id].min(axis=1) > o.accept_residual)
        if todo.size:
            n_t = todo.size
            Rc = R0[todo]
            cand = np.broadcast_to(np.arange(c), (n_t, c))
            n_c = c
            if 0 < o.screen < c:
                # screen: residual at the initial pose, without ICP; keep the best
                # `screen` (and the identity, whose coarse residual sets the bar)
                pp = np.repeat(todo, c)
                s0 = np.ones(n_t * c) if fixed is None else fixed[pp]
                r0 = icp(pp, Rc.reshape(-1, 3, 3), s0, np.zeros((n_t * c, 3)), 0,
                         o.coarse_points, "grid")[3].reshape(n_t, c)
                if has_id:
                    r0[:, 0] = -np.inf
                cand = np.argpartition(r0, o.screen - 1, axis=1)[:, : o.screen]
                cand = np.take_along_axis(cand, np.argsort(
                    np.take_along_axis(r0, cand, axis=1), axis=1), axis=1)
                Rc = np.take_along_axis(Rc, cand[:, :, None, None], axis=1)
                n_c = o.screen
            pp = np.repeat(todo, n_c)
            s0 = np.ones(n_t * n_c) if fixed is None else fixed[pp]
            rows, cols, chosen, R1, s1, t1, _ = coarse_then_pick(
                todo, Rc.reshape(-1, 3, 3), s0, np.zeros((n_t * n_c, 3)), n_c, o.n_refine,
                # economical search: only rotations whose coarse fit beats the identity's
                bar=id_coarse[todo] if auto else None, identity=0 if has_id else None,
            )
            chosen = cand[rows, chosen]
            if rows.size:
                R1, s1, t1, r1 = icp(todo[rows], R1, s1, t1, o.icp_iterations, o.icp_points,
                                     o.lookup)
                store(todo[rows], n_id + cols, R1, s1, t1, r1, chosen, 0)

    # 3. the preferred distinct results; identity results first among near-ties
    score = rf.copy()
    if has_id:
        best = rf.min(axis=1, keepdims=True)
        pref = (cf == 0) & (rf <= (1.0 + o.identity_margin) * best)
        score[pref] -= _PREFERENCE_OFFSET  # keeps their order by residual
    order = _pick_distinct(score, _near(Rf, sf, tf, o.min_angle_deg), o.k)
    ok = order >= 0
    o_ = np.where(ok, order, 0)
    rows = np.arange(P)[:, None]
    R, s, t = Rf[rows, o_], sf[rows, o_], tf[rows, o_]
    r = np.where(ok, rf[rows, o_], np.inf)
    init = np.where(ok, cf[rows, o_], -1)
    start = np.where(ok, zf[rows, o_], -1)
    if o.polish_iterations > 0:
        pr, kr = np.nonzero(ok)
        Re, se, te, re = icp(pr, R[pr, kr], s[pr, kr], t[pr, kr], o.polish_iterations,
                             o.icp_points, o.polish_lookup)
        R[pr, kr], s[pr, kr], t[pr, kr], r[pr, kr] = Re, se, te, re
    return R, s, t, r, init, start


def align_pair_candidates(
    src: RigidShape, dst: RigidShape, *, k: int = 2, **options
) -> list[Alignment]:
    """Up to ``k`` distinct similarity alignments of ``src`` onto ``dst``, best first.

    Parameters
    ----------
    src, dst : RigidShape
    k : int
    **options
        Keyword options of :func:`align_pairs`.

    Returns
    -------
    list of Alignment
        At least one.
    """
    res = align_pairs([src, dst], np.array([[0, 1]]), k=k, **options)
    return [res.alignment(0, c) for c in range(k) if res.valid[0, c]]


def align_pair(src: RigidShape, dst: RigidShape, **options) -> Alignment:
    """The best similarity alignment of ``src`` onto ``dst``.

    Parameters
    ----------
    src, dst : RigidShape
    **options
        Keyword options of :func:`align_pairs` (``k`` is ignored).

    Returns
    -------
    Alignment
    """
    options.pop("k", None)
    return align_pair_candidates(src, dst, k=1, **options)[0]


# --------------------------------------------------------------------------------------
# Correspondences
# --------------------------------------------------------------------------------------


def nearest_vertices(
    dst: RigidShape, points: np.ndarray, *, max_distance: float | None = None,
    return_distance: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Nearest vertex of ``dst`` to every point (``dst``'s normalized frame).

    Parameters
    ----------
    dst : RigidShape
    points : ndarray, shape (n, 3)
        Mapped source samples, in ``dst``'s normalized frame.
    max_distance : float, optional
        Points farther than this from the surface (target RMS radii) get ``-1``.
    return_distance : bool
        Also return the distances to the surface (to the nearer of the vertices and the
        surface sample).

    Returns
    -------
    ids : ndarray of int64, shape (n,)
    distance : ndarray, shape (n,)
        Only with ``return_distance``.
    """
    dist, ids = dst.vertex_tree.query(points)
    ids = ids.astype(np.int64)
    if max_distance is not None or return_distance:
        # vertices are sparse on large flat faces: the surface sample fills them in
        dist = np.minimum(dist, dst.tree.query(points)[0])
    if max_distance is not None:
        ids[dist > max_distance] = -1
    return (ids, dist) if return_distance else ids


def rigid_correspondences(
    src: RigidShape,
    dst: RigidShape,
    alignment: Alignment | None = None,
    *,
    max_distance: float | None = None,
    return_distance: bool = False,
    **options,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Target vertex of every source sample: the nearest target vertex after alignment.

    Parameters
    ----------
    src, dst : RigidShape
    alignment : Alignment, optional
        Default: :func:`align_pair` with ``options``.
    max_distance : float, optional
        Samples whose aligned position is farther than this from the target surface (in
        target RMS radii) get ``-1``, "no counterpart".  Default: off.
    return_distance : bool
        Also return the distances to the target surface.
    **options
        Keyword options of :func:`align_pairs` (only used when ``alignment`` is None).

    Returns
    -------
    ids : ndarray of int64, shape (k,)
        Target vertex for each of ``src.sample_ids`` (or -1).
    distance : ndarray, shape (k,)
        Only if ``return_distance``: distance of each aligned sample to the target surface
        (to the nearer of the target's vertices and surface points), target RMS radii.
    """
    if alignment is None:
        alignment = align_pair(src, dst, **options)
    y = dst.normalize(alignment.apply(src.denormalize(src.sample_points)))
    return nearest_vertices(dst, y, max_distance=max_distance,
                            return_distance=return_distance)


def pair_correspondences(
    shapes: Sequence[RigidShape],
    pairs: np.ndarray,
    alignments: PairAlignments | None = None,
    *,
    candidate: int = 0,
    max_distance: float | None = None,
    **options,
) -> list[np.ndarray]:
    """Sample correspondences of many pairs (see :func:`rigid_correspondences`).

    Parameters
    ----------
    shapes : sequence of RigidShape
    pairs : array of int, shape (P, 2)
    alignments : PairAlignments, optional
        Default: :func:`align_pairs` of ``shapes, pairs`` with ``options``.
    candidate : int
        Which alignment of each pair to use (0 = best); pairs without it get all ``-1``.
    max_distance : float, optional
        See :func:`rigid_correspondences`.

    Returns
    -------
    list of ndarray of int64
        Per pair, the target vertex of every sample of the source (``shapes[i].sample_ids``
        order), or -1.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if alignments is None:
        alignments = align_pairs(shapes, pairs, k=candidate + 1, **options)
    elif not np.array_equal(alignments.pairs, pairs):
        raise ValueError("alignments were computed for other pairs")
    out: list[np.ndarray] = [np.empty(0, dtype=np.int64)] * len(pairs)
    valid = alignments.valid[:, candidate]
    # one vertex-tree query per target shape over all the pairs that map into it
    for j in np.unique(pairs[:, 1]):
        rows = np.flatnonzero(pairs[:, 1] == j)
        dst = shapes[j]
        ys = []
        for p in rows:
            src = shapes[pairs[p, 0]]
            if valid[p]:
                x = src.denormalize(src.sample_points)
                ys.append(dst.normalize(alignments.alignment(p, candidate).apply(x)))
            else:
                ys.append(np.full((len(src.sample_ids), 3), np.nan))
        y = np.concatenate(ys)
        good = np.isfinite(y[:, 0])
        ids = np.full(len(y), -1, dtype=np.int64)
        if good.any():
            ids[good] = nearest_vertices(dst, y[good], max_distance=max_distance)
        for p, chunk in zip(rows, np.split(ids, np.cumsum([len(v) for v in ys])[:-1]),
                            strict=True):
            out[p] = chunk
    return out
