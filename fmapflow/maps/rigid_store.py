"""Plain numeric arrays of :class:`~fmapflow.maps.rigid.RigidShape` data, for a store.

The layout is what existing Zarr stores hold: change nothing here without a migration.
Every shape is one row of the float64 ``"frame"`` array, its columns named by
:data:`FRAME_FIELDS`; the variable-length per-shape arrays are concatenated, with offsets.
"""

from __future__ import annotations

from collections.abc import Sequence
from math import prod

import numpy as np
from scipy.spatial import cKDTree

from .rigid_data import RigidShape, _index_type

__all__ = [
    "FRAME_FIELDS",
    "FRAME_SHAPES",
    "FRAME_WIDTH",
    "RIGID_ARRAY_NAMES",
    "rigid_shapes_to_arrays",
    "rigid_shape_from_arrays",
]

# Names of the arrays of :func:`rigid_shapes_to_arrays` (readers select them by these).
RIGID_ARRAY_NAMES = ("frame", "grid_dims", "point_offsets", "points", "neighbors",
                     "grid_offsets", "grid", "sample_offsets", "sample_ids")

#: The :class:`RigidShape` attributes in a ``"frame"`` row, in column order, with their
#: shapes (``()``: a scalar; ``n_vertices`` is stored as a float64, exact below 2**53).
FRAME_SHAPES: dict[str, tuple[int, ...]] = {
    "area": (),
    "radius": (),
    "grid_step": (),
    "n_vertices": (),
    "center": (3,),
    "axes": (3, 3),
    "variances": (3,),
    "grid_lo": (3,),
}


def _frame_columns() -> dict[str, slice]:
    out, start = {}, 0
    for name, shape in FRAME_SHAPES.items():
        out[name] = slice(start, start + prod(shape))
        start += prod(shape)
    return out


#: Columns of every field of a ``"frame"`` row.
FRAME_FIELDS: dict[str, slice] = _frame_columns()
#: Columns of a ``"frame"`` row (22).
FRAME_WIDTH: int = max(cols.stop for cols in FRAME_FIELDS.values())


def _pack_frame(data: Sequence[RigidShape]) -> np.ndarray:
    """``(len(data), FRAME_WIDTH)`` float64: the :data:`FRAME_FIELDS` of every shape."""
    frame = np.zeros((len(data), FRAME_WIDTH), dtype=np.float64)
    for row, d in zip(frame, data, strict=True):
        for name, cols in FRAME_FIELDS.items():
            row[cols] = np.ravel(getattr(d, name))
    return frame


def _unpack_frame(row: np.ndarray) -> dict[str, np.ndarray]:
    """The fields of one ``"frame"`` row: views of it, shaped by :data:`FRAME_SHAPES`."""
    return {name: row[cols].reshape(FRAME_SHAPES[name]) for name, cols in FRAME_FIELDS.items()}


def _offsets(sizes) -> np.ndarray:
    """``[0, cumsum(sizes)]`` as int64: start and end of every shape's block."""
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def rigid_shapes_to_arrays(data: Sequence[RigidShape]) -> dict[str, np.ndarray]:
    """Plain numeric arrays holding several :class:`RigidShape` (for a store).

    The k-d trees are not stored: :func:`rigid_shape_from_arrays` rebuilds them (about a
    millisecond each), which is much cheaper than the surface sample and distance
    transform of :func:`~fmapflow.maps.rigid.rigid_shape`.  The surface normals are in
    ``"normals"`` when every shape has them (not among :data:`RIGID_ARRAY_NAMES`: stores
    of older versions lack them).
    """
    data = list(data)
    extra = {}
    if data and all(d.normals is not None for d in data):
        extra["normals"] = np.concatenate([d.normals for d in data]).astype(np.float32)
    return {
        **extra,
        "frame": _pack_frame(data),
        "grid_dims": np.array([d.grid_dims for d in data], dtype=np.int64).reshape(-1, 3),
        "point_offsets": _offsets([len(d.points) for d in data]),
        "points": np.concatenate([d.points for d in data]).reshape(-1, 3),
        "neighbors": np.concatenate([d.neighbors.astype(np.int32) for d in data]),
        "grid_offsets": _offsets([d.grid.size for d in data]),
        "grid": np.concatenate([d.grid.astype(np.int32) for d in data]),
        "sample_offsets": _offsets([d.sample_ids.size for d in data]),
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
    f = _unpack_frame(np.asarray(arrays["frame"][k], dtype=np.float64))
    nv = int(f["n_vertices"])
    center = f["center"]
    radius = float(f["radius"])
    V = np.asarray(vertices, dtype=np.float64)
    if nv != len(V):
        raise ValueError(f"stored rigid data of {shape_id!r} is for {nv} vertices, the mesh "
                         f"has {len(V)}")
    p0, p1 = arrays["point_offsets"][k : k + 2]
    g0, g1 = arrays["grid_offsets"][k : k + 2]
    s0, s1 = arrays["sample_offsets"][k : k + 2]
    points = np.asarray(arrays["points"][p0:p1], dtype=np.float64)
    index_type = _index_type(len(points))
    sample_ids = np.asarray(arrays["sample_ids"][s0:s1], dtype=np.int64)
    vnorm = (V - center) / radius
    return RigidShape(
        id=shape_id, n_vertices=nv, area=float(f["area"]), center=center, radius=radius,
        axes=f["axes"], variances=f["variances"], points=points, tree=cKDTree(points),
        neighbors=np.asarray(arrays["neighbors"][p0:p1]).astype(index_type),
        grid=np.asarray(arrays["grid"][g0:g1]).astype(index_type), grid_lo=f["grid_lo"],
        grid_step=float(f["grid_step"]),
        grid_dims=np.asarray(arrays["grid_dims"][k], dtype=np.int64),
        sample_ids=sample_ids, sample_points=vnorm[sample_ids], vertex_tree=cKDTree(vnorm),
        normals=(np.asarray(arrays["normals"][p0:p1], dtype=np.float64)
                 if "normals" in arrays else None),
    )
