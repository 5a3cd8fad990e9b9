"""Procedural man-made shapes (chairs, stools, tables) with part-level ground truth.

Every shape is a *polygon soup*: a union of closed primitives (subdivided boxes, tapered
cylinders, tubes swept along bent planar paths) that intersect each other without being
welded, as in online model repositories.  Each primitive belongs to one semantic part
(:data:`PART_LABELS`) and one *instance* of that part (e.g. one of four legs).

Canonical frame
    ``+Y`` is up and the floor is ``y = 0``; ``+Z`` is the front (where a sitter's knees
    point; for tables the long side faces ``+Z``); ``+X`` is the sitter's left.  Before the
    pose is applied the bounding box is centred at ``x = z = 0``; seat heights are ~0.45
    units (real metres).  The *pose* then scales the shape uniformly about the origin
    (floor stays at ``y = 0``) and rotates it by a small yaw about ``+Y`` (default at most
    3 degrees), so shapes stay canonical-ish for rigid alignment.

Ground truth (per vertex, computed before the pose, so it is invariant to it)
    ``vertex_part``
        The semantic label of the vertex's primitive (same table as the face labels).
    ``vertex_local``
        Coordinates in ``[0, 1]^3`` of the vertex in the bounding box of *all* vertices of
        its part, taken in the part frame (the canonical frame, except for the back and the
        headrest whose frame is reclined with the back).  Because the box spans every
        instance of the part, the local coordinates tell instances apart: the front-left
        leg has a different ``local`` than the back-right one, and the ``+X`` arm has
        ``local_x`` near 1 and the ``-X`` arm near 0, so a symmetric flip is never a
        nearest neighbour.  The true image of a vertex on another shape is the vertex of
        the same part nearest in ``local`` (none if the part is absent); see
        :func:`true_correspondence`.  A part with a different number of instances (3 legs
        vs 4) still maps by position in the part box (a back centre leg maps onto both back
        legs, each half to the nearer one).
    ``vertex_instance_local``
        Coordinates in ``[0, 1]^3`` in the bounding box of the vertex's own instance (part
        frame).  The *refined* protocol (the default of :func:`true_correspondence`) uses
        ``local`` only to pick the target instance and then the nearest vertex of that
        instance in ``instance_local``: with ``local`` alone, the inner faces of a leg that
        is thicker than the source's would never be hit.
    ``vertex_instance``
        Canonical instance number within the part, for diagnostics.  An instance is one
        logical component: a leg, one arm with its pad and posts, one back post, slat or
        rail, one spoke with its caster, one stretcher.  Instances whose
        centre lies on the part's vertical axis come first (by height), then the others by
        azimuth ``atan2(x, z)`` about that axis in ``[0, 360)`` degrees (from the front
        ``+Z`` toward ``+X``), then by distance from the axis and height.  For four legs:
        0 front ``+X``, 1 back ``+X``, 2 back ``-X``, 3 front ``-X``; for arms: 0 ``+X``,
        1 ``-X``.  Instance numbers of two shapes agree when their part layouts agree.

Determinism
    A shape is a pure function of its parameters (:func:`sample_params` draws them from
    ``np.random.default_rng`` seeded by ``(seed, family code, index)``), so shape *k* of a
    seed never depends on which other shapes are generated.

Layout
    This module is the public entry point.  :mod:`.catalog` holds the label table and the
    families, :mod:`.params` the parameter sampling, :mod:`.primitives` the mesh primitives
    and the builder, :mod:`.parts` the part builders and :mod:`.truth` the per-vertex ground
    truth and the matching behind :func:`true_correspondence`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError

# The part-label constants and the primitive cache are re-exported (not used here): callers
# name parts, and inspect the cache, through this module.
from .catalog import (  # noqa: F401
    ARM,
    BACK,
    BASE,
    FAMILIES,
    HEADREST,
    LABEL,
    LEG,
    PART_DESCRIPTIONS,
    PART_LABELS,
    RAIL,
    RUNNER,
    SEAT,
    SHELF,
    STYLES,
    TABLETOP,
)
from .params import sample_pose, sample_structure
from .parts import BUILDERS
from .primitives import Builder, _unit_box, yaw  # noqa: F401
from .truth import match_vertices

__all__ = [
    "PART_LABELS",
    "PART_DESCRIPTIONS",
    "LABEL",
    "FAMILIES",
    "STYLES",
    "GENERATOR_VERSION",
    "GeneratedShape",
    "canonical_family",
    "family_of",
    "shape_id",
    "sample_params",
    "shape_from_params",
    "generate_shape",
    "true_correspondence",
]

GENERATOR_VERSION = 1
"""Bumped whenever the same (seed, index) would give a different shape."""

# "mixed" draws a family per index (with its own stream, code 0), then the shape of that
# family and index, so chair_000012 is the same in a mixed and in a chairs-only collection.
_MIXED_WEIGHTS: dict[str, float] = {"chairs": 0.5, "stools": 0.25, "tables": 0.25}
_ALIASES = {"chair": "chairs", "stool": "stools", "table": "tables", "mixed": "mixed"}
MAX_INDEX = 999_999  # ids are zero-padded to 6 digits so that sorting them is stable


@dataclass(frozen=True, eq=False)
class GeneratedShape:
    """A generated shape and its ground truth.

    Attributes
    ----------
    id : str
        Stable id, e.g. ``"chair_000123"``.
    family : str
        ``"chairs"``, ``"stools"`` or ``"tables"``.
    style : str
        Sub-family (one of :data:`STYLES`), the "known family" for retrieval tests.
    index : int
        Index of the shape in its seed's sequence (-1 when built from explicit params).
    seed : int or None
        Seed of the sequence (None when built from explicit params).
    vertices : ndarray of float64, shape (n, 3)
        Posed vertex positions.
    faces : ndarray of int64, shape (m, 3)
        Triangles, counter-clockwise seen from outside (every primitive is closed).
    face_labels : ndarray of int64, shape (m,)
        Part label of every face (keys of :data:`PART_LABELS`).
    vertex_part : ndarray of int64, shape (n,)
        Part label of every vertex.
    vertex_local : ndarray of float64, shape (n, 3)
        Part-local coordinates in ``[0, 1]^3`` (see the module docstring).
    vertex_instance : ndarray of int64, shape (n,)
        Canonical instance number of the vertex within its part.
    vertex_instance_local : ndarray of float64, shape (n, 3)
        Coordinates in ``[0, 1]^3`` in the bounding box of the vertex's instance (part
        frame), for the refined protocol of :func:`true_correspondence`.
    params : dict
        JSON-serializable structural parameters (``family``, ``style`` and the rest);
        :func:`shape_from_params` rebuilds the shape from them.
    pose : dict
        ``{"scale": s, "yaw_deg": a}``: posed = R_y(a) (s * canonical).
    """

    id: str
    family: str
    style: str
    index: int
    seed: int | None
    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    vertex_part: np.ndarray
    vertex_local: np.ndarray
    vertex_instance: np.ndarray
    vertex_instance_local: np.ndarray
    params: dict[str, Any] = field(repr=False)
    pose: dict[str, float] = field(repr=False)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def parts(self) -> list[int]:
        """Labels of the parts present on the shape, sorted."""
        return [int(k) for k in np.unique(self.face_labels)]

    def canonical_vertices(self) -> np.ndarray:
        """Vertices with the pose undone (canonical frame, unit scale)."""
        return self.vertices @ yaw(self.pose["yaw_deg"]) / self.pose["scale"]

    def true_map_to(self, other: GeneratedShape, *, refine: bool = True) -> np.ndarray:
        """Ground-truth vertex map to ``other`` (see :func:`true_correspondence`)."""
        return true_correspondence(self, other, refine=refine)


def _truth_arrays(t: GeneratedShape | Mapping[str, Any], refine: bool) -> tuple:
    """``(part, local, instance, instance_local)`` of a shape or truth dict (the last two
    None for a dict when not ``refine``)."""
    if isinstance(t, GeneratedShape):
        arrays = (t.vertex_part, t.vertex_local, t.vertex_instance, t.vertex_instance_local)
    else:
        keys = ("part", "local", "instance", "instance_local") if refine else ("part", "local")
        missing = [k for k in keys if k not in t]
        if missing:
            raise InputError(f"ground truth lacks {missing} (refine={refine})")
        arrays = tuple(t[k] for k in keys) + ((None, None) if not refine else ())
    return tuple(None if a is None else np.asarray(a) for a in arrays)


def true_correspondence(
    src: GeneratedShape | Mapping[str, Any],
    dst: GeneratedShape | Mapping[str, Any],
    *,
    refine: bool = True,
    vertices: np.ndarray | None = None,
) -> np.ndarray:
    """Ground-truth image of every source vertex on the target shape.

    Plain protocol (``refine=False``): the image of a vertex is the target vertex of the
    same part nearest in part-local coordinates (``local``).  Refined protocol (default):
    that nearest vertex only picks the target *instance* (which leg, which arm); the image
    is then the vertex of that instance nearest in instance-local coordinates
    (``instance_local``), so that a thin leg maps onto all faces of a thicker one.  Both
    agree on the part and the instance; neither ever swaps left and right.

    Parameters
    ----------
    src, dst : GeneratedShape or mapping
        Shapes, or truth dicts as returned by
        :func:`fmapflow.synth.collection.load_truth` (keys ``part``, ``local`` and, for
        the refined protocol, ``instance`` and ``instance_local``).
    refine : bool
        Use the refined protocol.
    vertices : array of int, optional
        Map only these source vertices (e.g. the samples); default all.

    Returns
    -------
    ndarray of int64, shape (n,) or (len(vertices),)
        Target vertex index, or -1 where the source vertex's part is absent on the target.
    """
    sp, sl, _, sil = _truth_arrays(src, refine)
    dp, dl, di, dil = _truth_arrays(dst, refine)
    if vertices is not None:
        vertices = np.asarray(vertices, dtype=np.int64)
        sp, sl = sp[vertices], sl[vertices]
        sil = None if sil is None else sil[vertices]
    return match_vertices(sp, sl, sil, dp, dl, di, dil, refine=refine)


def canonical_family(family: str) -> str:
    """``"chair"``/``"chairs"`` -> ``"chairs"`` etc.; ``"mixed"`` stays; else InputError."""
    key = _ALIASES.get(str(family).lower(), str(family).lower())
    if key not in FAMILIES and key != "mixed":
        known = ", ".join([*FAMILIES, "mixed"])
        raise InputError(f"unknown shape family {family!r} (known: {known})")
    return key


def family_of(family: str, index: int, *, seed: int) -> str:
    """The concrete family of shape ``index``: ``family`` itself unless it is ``"mixed"``."""
    family = canonical_family(family)
    if family != "mixed":
        return family
    rng = np.random.default_rng([int(seed), 0, int(index)])
    names = list(_MIXED_WEIGHTS)
    w = np.array([_MIXED_WEIGHTS[n] for n in names])
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def shape_id(family: str, index: int, *, seed: int = 0) -> str:
    """Stable id ``<prefix>_<index:06d>`` (``seed`` matters only for ``"mixed"``)."""
    _check_index(index)
    return f"{FAMILIES[family_of(family, index, seed=seed)][0]}_{int(index):06d}"


def sample_params(
    family: str,
    index: int,
    *,
    seed: int,
    yaw_jitter_deg: float = 3.0,
    scale_range: tuple[float, float] = (0.8, 1.25),
) -> tuple[dict[str, Any], dict[str, float]]:
    """Draw the parameters of shape ``index`` of ``seed`` (cheap: no geometry).

    Parameters
    ----------
    family : str
        ``"chairs"``, ``"stools"``, ``"tables"`` or ``"mixed"``.
    index : int
        Index of the shape, 0..999999.
    seed : int
        Seed of the collection.
    yaw_jitter_deg : float
        Largest yaw of the pose, degrees (0: exactly canonical orientation).
    scale_range : (float, float)
        Range of the uniform scale of the pose (log-uniform; ``(1, 1)``: no scaling).

    Returns
    -------
    params : dict
        Structural parameters (JSON-serializable).
    pose : dict
        ``{"scale", "yaw_deg"}``.
    """
    _check_index(index)
    fam = family_of(family, index, seed=seed)
    code = FAMILIES[fam][1]
    # Structure and pose come from independent child streams: changing the pose options
    # never changes the structure of shape k.
    structure_ss, pose_ss = np.random.SeedSequence([int(seed), code, int(index)]).spawn(2)
    params = sample_structure(fam, np.random.default_rng(structure_ss))
    pose = sample_pose(np.random.default_rng(pose_ss), yaw_jitter_deg, scale_range)
    return params, pose


def shape_from_params(
    params: dict[str, Any],
    *,
    pose: dict[str, float] | None = None,
    edge_length: float | None = None,
    name: str = "custom",
    index: int = -1,
    seed: int | None = None,
) -> GeneratedShape:
    """Build a shape from explicit parameters (as found in a manifest).

    Parameters
    ----------
    params : dict
        Structural parameters from :func:`sample_params` (or a manifest).
    pose : dict, optional
        ``{"scale", "yaw_deg"}``; default identity.
    edge_length : float, optional
        Target edge length of the surface sampling in canonical units (default: the
        family's, 0.03 for chairs and stools, 0.04 for tables).
    name, index, seed : optional
        Recorded on the result.

    Returns
    -------
    GeneratedShape
    """
    family = canonical_family(params["family"])
    style = params["style"]
    if style not in STYLES.get(family, ()):
        raise InputError(f"unknown style {style!r} for family {family!r}")
    pose = {"scale": 1.0, "yaw_deg": 0.0} if pose is None else dict(pose)
    h = FAMILIES[family][2] if edge_length is None else float(edge_length)
    if not h > 0:
        raise InputError(f"edge_length must be positive, got {edge_length}")
    b = Builder(h)
    BUILDERS[style](b, params)
    V, F, flab, vpart, vinst, vloc, vinst_loc = b.finish()
    V = V * float(pose["scale"])
    if pose["yaw_deg"]:
        V = V @ yaw(float(pose["yaw_deg"])).T
    return GeneratedShape(
        id=name, family=family, style=style, index=int(index), seed=seed,
        vertices=V, faces=F, face_labels=flab, vertex_part=vpart, vertex_local=vloc,
        vertex_instance=vinst, vertex_instance_local=vinst_loc, params=params, pose=pose,
    )


def generate_shape(
    family: str,
    index: int,
    *,
    seed: int,
    yaw_jitter_deg: float = 3.0,
    scale_range: tuple[float, float] = (0.8, 1.25),
    edge_length: float | None = None,
) -> GeneratedShape:
    """Generate shape ``index`` of the sequence of ``seed`` in memory.

    Parameters
    ----------
    family : str
        ``"chairs"``, ``"stools"``, ``"tables"`` or ``"mixed"`` (family drawn per index).
    index : int
        Index, 0..999999; the shape does not depend on any other index.
    seed : int
        Seed of the sequence.
    yaw_jitter_deg, scale_range
        Pose options, see :func:`sample_params`.
    edge_length : float, optional
        Surface sampling, see :func:`shape_from_params`.

    Returns
    -------
    GeneratedShape
    """
    params, pose = sample_params(
        family, index, seed=seed, yaw_jitter_deg=yaw_jitter_deg, scale_range=scale_range
    )
    return shape_from_params(
        params, pose=pose, edge_length=edge_length,
        name=shape_id(params["family"], index), index=index, seed=int(seed),
    )


def _check_index(index: int) -> None:
    if int(index) != index or not 0 <= index <= MAX_INDEX:
        raise InputError(f"shape index must be an integer in 0..{MAX_INDEX}, got {index!r}")
