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
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from ..errors import InputError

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

# The label table: the same integer means the same part on every shape of every family.
PART_LABELS: dict[int, str] = {
    0: "seat",
    1: "back",
    2: "leg",
    3: "arm",
    4: "base",
    5: "runner",
    6: "rail",
    7: "headrest",
    8: "tabletop",
    9: "shelf",
}
PART_DESCRIPTIONS: dict[int, str] = {
    0: "seat board or round seat, plus an optional cushion on it",
    1: "backrest: panel, curved shell, slats, spindles, ladder rails, posts and the "
    "spine of an office chair",
    2: "legs of chairs, stools and tables (3-5 per shape)",
    3: "armrests: pads, posts, side panels or bent tube loops",
    4: "swivel or pedestal base: column, hub, mechanism, spokes, casters, foot disc",
    5: "sled runners (bent tubes, one per side)",
    6: "rails: stretchers between legs, aprons under the seat or top, foot rings, "
    "runner cross bars",
    7: "headrest and its posts",
    8: "table top",
    9: "lower shelf of a table",
}
LABEL: dict[str, int] = {name: k for k, name in PART_LABELS.items()}
SEAT, BACK, LEG, ARM, BASE, RUNNER, RAIL, HEADREST, TABLETOP, SHELF = range(10)

# family -> (id prefix, rng code, target edge length of the surface sampling)
FAMILIES: dict[str, tuple[str, int, float]] = {
    "chairs": ("chair", 1, 0.03),
    "stools": ("stool", 2, 0.03),
    "tables": ("table", 3, 0.04),
}
STYLES: dict[str, tuple[str, ...]] = {
    "chairs": ("four_leg", "swivel", "sled"),
    "stools": ("stool", "bar_stool", "swivel_stool"),
    "tables": ("four_leg_table", "pedestal_table"),
}
_STYLE_WEIGHTS: dict[str, tuple[float, ...]] = {
    "chairs": (0.55, 0.3, 0.15),
    "stools": (0.45, 0.3, 0.25),
    "tables": (0.65, 0.35),
}
# "mixed" draws a family per index (with its own stream, code 0), then the shape of that
# family and index, so chair_000012 is the same in a mixed and in a chairs-only collection.
_MIXED_WEIGHTS: dict[str, float] = {"chairs": 0.5, "stools": 0.25, "tables": 0.25}
_ALIASES = {"chair": "chairs", "stool": "stools", "table": "tables", "mixed": "mixed"}
MAX_INDEX = 999_999  # ids are zero-padded to 6 digits so that sorting them is stable


# --------------------------------------------------------------------------------------
# Public data
# --------------------------------------------------------------------------------------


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
        return self.vertices @ _yaw(self.pose["yaw_deg"]) / self.pose["scale"]

    def true_map_to(self, other: GeneratedShape, *, refine: bool = True) -> np.ndarray:
        """Ground-truth vertex map to ``other`` (see :func:`true_correspondence`)."""
        return true_correspondence(self, other, refine=refine)


def _truth_arrays(t: GeneratedShape | Mapping[str, Any], refine: bool) -> tuple:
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
    from scipy.spatial import cKDTree

    sp, sl, _, sil = _truth_arrays(src, refine)
    dp, dl, di, dil = _truth_arrays(dst, refine)
    if vertices is not None:
        vertices = np.asarray(vertices, dtype=np.int64)
        sp, sl = sp[vertices], sl[vertices]
        sil = None if sil is None else sil[vertices]
    out = np.full(sp.shape[0], -1, dtype=np.int64)
    for label in np.unique(sp):
        d_idx = np.flatnonzero(dp == label)
        if d_idx.size == 0:
            continue
        s_idx = np.flatnonzero(sp == label)
        tree = cKDTree(dl[d_idx])
        if not refine:
            image = d_idx[tree.query(sl[s_idx])[1]]
        else:
            # coincident target vertices of two instances (a column standing on a hub) are
            # tied in `local`: break the tie by `instance_local`, so that identical shapes
            # map by the identity
            k = min(4, d_idx.size)
            dist, cand = tree.query(sl[s_idx], k=k)
            dist, cand = dist.reshape(-1, k), d_idx[cand.reshape(-1, k)]
            gap = np.linalg.norm(dil[cand] - sil[s_idx][:, None, :], axis=2)
            gap[dist > dist[:, :1] + 1e-12] = np.inf
            image = cand[np.arange(cand.shape[0]), np.argmin(gap, axis=1)]
            inst = di[image]
            for j in np.unique(inst):
                sel = inst == j
                dj = d_idx[di[d_idx] == j]
                _, nearest = cKDTree(dil[dj]).query(sil[s_idx[sel]])
                image[sel] = dj[nearest]
        out[s_idx] = image
    return out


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
    s = _Sampler(np.random.default_rng(structure_ss))
    s.p["family"] = fam
    style = s.choice("style", STYLES[fam], _STYLE_WEIGHTS[fam])
    _SAMPLERS[style](s)
    prng = np.random.default_rng(pose_ss)
    lo, hi = float(scale_range[0]), float(scale_range[1])
    if not (0 < lo <= hi):
        raise InputError(f"scale_range must satisfy 0 < low <= high, got {scale_range}")
    if yaw_jitter_deg < 0:
        raise InputError(f"yaw_jitter_deg must be >= 0, got {yaw_jitter_deg}")
    u_scale, u_yaw = prng.uniform(size=2)
    pose = {
        "scale": round(float(math.exp(math.log(lo) + u_scale * (math.log(hi) - math.log(lo)))), 6),
        "yaw_deg": round(float((2 * u_yaw - 1) * yaw_jitter_deg), 4),
    }
    return s.p, pose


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
    b = _Builder(h)
    _BUILDERS[style](b, params)
    V, F, flab, vpart, vinst, vloc, vinst_loc = b.finish()
    V = V * float(pose["scale"])
    if pose["yaw_deg"]:
        V = V @ _yaw(float(pose["yaw_deg"])).T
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


# --------------------------------------------------------------------------------------
# Unit primitives (cached topology; transformed per shape)
# --------------------------------------------------------------------------------------


def _readonly(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    for a in arrays:
        a.setflags(write=False)
    return arrays


def _orient_convex(V: np.ndarray, F: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Flip the faces of a convex surface whose normal points inward."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    inward = np.einsum("ij,ij->i", n, V[F].mean(axis=1) - centre) < 0
    F = F.copy()
    F[inward] = F[inward][:, ::-1]
    return F


def _grid_quads(G: np.ndarray) -> np.ndarray:
    """Two triangles per cell of a 2-D grid of vertex ids."""
    a, b, c, d = G[:-1, :-1], G[1:, :-1], G[1:, 1:], G[:-1, 1:]
    return np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )


@lru_cache(maxsize=4096)
def _unit_box(nx: int, ny: int, nz: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface of [0,1]^3 sampled on an (nx, ny, nz) lattice: shared vertices, closed."""
    n = (nx, ny, nz)
    idx = np.full((nx + 1, ny + 1, nz + 1), -1, dtype=np.int64)
    grid = np.meshgrid(*(np.arange(k + 1) for k in n), indexing="ij")
    surf = np.zeros(idx.shape, dtype=bool)
    for g, k in zip(grid, n, strict=True):
        surf |= (g == 0) | (g == k)
    idx[surf] = np.arange(int(surf.sum()))
    V = np.stack([g[surf] / k for g, k in zip(grid, n, strict=True)], axis=1)
    faces = []
    for axis in range(3):
        for side in (0, n[axis]):
            G = np.take(idx, side, axis=axis)
            faces.append(_grid_quads(G))
    F = _orient_convex(V, np.concatenate(faces), np.full(3, 0.5))
    return _readonly(V, F)


@lru_cache(maxsize=4096)
def _unit_cylinder(na: int, nl: int, nr: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder of radius 0.5 about the axis x = z = 0.5, y in [0, 1].

    A surface of revolution of the profile: bottom cap (``nr`` rings), side (``nl``
    segments), top cap; caps are sampled by concentric rings so large discs (table tops,
    round seats) carry interior vertices.
    """
    r = np.concatenate(
        [np.arange(nr + 1) / nr * 0.5, np.full(nl - 1, 0.5), np.arange(nr, -1, -1) / nr * 0.5]
    )
    y = np.concatenate([np.zeros(nr + 1), np.arange(1, nl) / nl, np.ones(nr + 1)])
    phi = 2 * np.pi * np.arange(na) / na
    # profile point 0 and the last one are on the axis: one vertex each
    n_rings = len(r) - 2
    ring_r = r[1:-1, None]
    ring = np.stack(
        [
            0.5 + ring_r * np.cos(phi)[None, :],
            np.broadcast_to(y[1:-1, None], (n_rings, na)),
            0.5 + ring_r * np.sin(phi)[None, :],
        ],
        axis=-1,
    ).reshape(-1, 3)
    V = np.concatenate([[[0.5, 0.0, 0.5]], ring, [[0.5, 1.0, 0.5]]])
    ids = 1 + np.arange(n_rings * na).reshape(n_rings, na)
    wrap = np.concatenate([ids, ids[:, :1]], axis=1)
    F = [_grid_quads(wrap)]
    j = np.arange(na)
    F.append(np.stack([np.zeros(na, np.int64), ids[0, (j + 1) % na], ids[0, j]], 1))
    top = len(V) - 1
    F.append(np.stack([np.full(na, top), ids[-1, j], ids[-1, (j + 1) % na]], 1))
    F = _orient_convex(V, np.concatenate(F).astype(np.int64), np.full(3, 0.5))
    return _readonly(V, F)


@lru_cache(maxsize=1024)
def _round_section(k: int) -> np.ndarray:
    """Unit circle, counter-clockwise in the (normal, binormal) plane."""
    phi = 2 * np.pi * np.arange(k) / k
    return _readonly(np.stack([np.cos(phi), np.sin(phi)], 1))[0]


@lru_cache(maxsize=1024)
def _rect_section(n_n: int, n_b: int) -> np.ndarray:
    """Perimeter of [-1,1]^2, counter-clockwise, n_n / n_b segments per side."""
    sn = np.linspace(-1, 1, n_n + 1)[:-1]
    sb = np.linspace(-1, 1, n_b + 1)[:-1]
    pts = np.concatenate(
        [
            np.stack([np.ones(n_b), sb], 1),  # n = +1, b rising
            np.stack([-sn, np.ones(n_n)], 1),  # b = +1, n falling
            np.stack([-np.ones(n_b), -sb], 1),
            np.stack([sn, -np.ones(n_n)], 1),
        ]
    )
    return _readonly(pts)[0]


@lru_cache(maxsize=4096)
def _tube_faces(m: int, k: int, closed: bool) -> np.ndarray:
    """Faces of a tube of m rings of k vertices (+2 cap centres when open).

    With frame (N, B, T) right-handed and sections counter-clockwise in (N, B), these
    triangles face outward.
    """
    ids = np.arange(m * k).reshape(m, k)
    rows = np.concatenate([ids, ids[:1]], 0) if closed else ids
    wrap = np.concatenate([rows, rows[:, :1]], 1)
    G = wrap.T  # (k+1, rows): _grid_quads goes (j,i),(j+1,i),(j+1,i+1): ring first
    F = [_grid_quads(G)]
    if not closed:
        j = np.arange(k)
        c0, c1 = m * k, m * k + 1
        F.append(np.stack([np.full(k, c0), ids[0, (j + 1) % k], ids[0, j]], 1))
        F.append(np.stack([np.full(k, c1), ids[-1, j], ids[-1, (j + 1) % k]], 1))
    return _readonly(np.concatenate(F).astype(np.int64))[0]


def _rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _yaw(deg: float) -> np.ndarray:
    """Rotation about +Y (x toward -z for positive angles, right-handed)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------------------
# Shape builder
# --------------------------------------------------------------------------------------


class _Builder:
    """Collects primitives (label, instance key, vertices, faces) in canonical coordinates.

    ``transform`` (rotation, pivot) is applied to every primitive added while it is set
    (used to recline the back with everything on it); ``frames[label]`` is the rotation
    whose columns are the axes of that part's local frame.
    """

    def __init__(self, h: float):
        self.h = h
        self.V: list[np.ndarray] = []
        self.F: list[np.ndarray] = []
        self.meta: list[tuple[int, tuple]] = []
        self.transform: tuple[np.ndarray, np.ndarray] | None = None
        self.frames: dict[int, np.ndarray] = {}

    def _n(self, length: float, lo: int = 1, hi: int = 200) -> int:
        return int(min(hi, max(lo, math.ceil(length / self.h - 1e-9))))

    def add(self, label: int, key: tuple, V: np.ndarray, F: np.ndarray) -> None:
        if self.transform is not None:
            R, pivot = self.transform
            V = (V - pivot) @ R.T + pivot
        self.V.append(V)
        self.F.append(F)
        self.meta.append((label, key))

    # -- primitives ------------------------------------------------------------------

    def box(self, label: int, key: tuple, center, size, *, R=None, taper: float = 1.0) -> None:
        """Box of ``size`` (along R's columns) centred at ``center``; ``taper`` scales
        the x/z cross-section at the bottom (local -y end) relative to the top."""
        size = np.asarray(size, dtype=float)
        U, F = _unit_box(self._n(size[0]), self._n(size[1]), self._n(size[2]))
        L = U - 0.5
        if taper != 1.0:
            f = taper + (1.0 - taper) * U[:, 1:2]
            L = L * np.concatenate([f, np.ones_like(f), f], axis=1)
        L = L * size
        if R is not None:
            L = L @ np.asarray(R).T
        self.add(label, key, L + np.asarray(center, dtype=float), F)

    def beam(self, label: int, key: tuple, p0, p1, width: float, thick: float, *,
             side=(1.0, 0.0, 0.0), taper: float = 1.0) -> None:
        """Box from p0 to p1; its ``width`` lies along ``side`` (orthogonalised)."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        a = d / length
        e1 = np.asarray(side, float) - np.dot(side, a) * a
        if np.linalg.norm(e1) < 1e-8:  # side parallel to the beam: pick another one
            e1 = np.array([0.0, 0.0, 1.0]) - a[2] * a
        e1 = _unit(e1)
        R = np.stack([e1, a, np.cross(e1, a)], axis=1)
        self.box(label, key, (p0 + p1) / 2, (width, length, thick), R=R, taper=taper)

    def cylinder(self, label: int, key: tuple, p0, p1, r0: float, r1: float | None = None,
                 *, side=(1.0, 0.0, 0.0)) -> None:
        """Closed (tapered) cylinder from p0 (radius r0) to p1 (radius r1)."""
        r1 = r0 if r1 is None else r1
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        a = d / length
        e1 = np.asarray(side, float) - np.dot(side, a) * a
        if np.linalg.norm(e1) < 1e-8:
            e1 = np.array([0.0, 0.0, 1.0]) - a[2] * a
        e1 = _unit(e1)
        e2 = np.cross(e1, a)  # (e1, a, e2) right-handed: keeps faces outward
        rmax = max(r0, r1)
        na = self._n(2 * math.pi * rmax, lo=8, hi=96)
        U, F = _unit_cylinder(na, self._n(length), self._n(rmax))
        rad = (r0 + (r1 - r0) * U[:, 1:2]) * 2.0
        V = (p0 + U[:, 1:2] * length * a + (U[:, 0:1] - 0.5) * rad * e1
             + (U[:, 2:3] - 0.5) * rad * e2)
        self.add(label, key, V, F)

    def sweep(self, label: int, key: tuple, path: np.ndarray, binormal, *,
              radius: float | None = None, rect: tuple[float, float] | None = None,
              closed: bool = False) -> None:
        """Tube along a planar ``path`` (m, 3) whose plane is normal to ``binormal``.

        ``radius`` gives a round section; ``rect=(thick, width)`` a rectangle with
        ``thick`` in the path's plane and ``width`` along ``binormal``.
        """
        P = np.asarray(path, float)
        B = _unit(np.asarray(binormal, float))
        T = np.gradient(P, axis=0) if not closed else (np.roll(P, -1, 0) - np.roll(P, 1, 0))
        T = T / np.linalg.norm(T, axis=1, keepdims=True)
        N = np.cross(B, T)  # (N, B, T) right-handed
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        if rect is None:
            cs = _round_section(self._n(2 * math.pi * radius, lo=6, hi=32)) * radius
        else:
            t, w = rect
            cs = _rect_section(self._n(t), self._n(w)) * (t / 2, w / 2)
        V = (P[:, None, :] + cs[None, :, 0:1] * N[:, None, :]
             + cs[None, :, 1:2] * B[None, None, :]).reshape(-1, 3)
        if not closed:
            V = np.concatenate([V, P[:1], P[-1:]])
        self.add(label, key, V, _tube_faces(len(P), len(cs), closed))

    # -- assembly --------------------------------------------------------------------

    def finish(self):
        """Concatenate; centre x/z; compute labels, part-local coords and instances."""
        nv = np.array([len(v) for v in self.V])
        nf = np.array([len(f) for f in self.F])
        offs = np.concatenate([[0], np.cumsum(nv)[:-1]])
        V = np.concatenate(self.V)
        F = np.concatenate([f + o for f, o in zip(self.F, offs, strict=True)])
        labels = np.array([m[0] for m in self.meta], dtype=np.int64)
        lo, hi = V.min(0), V.max(0)
        V = V - np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])
        vpart = np.repeat(labels, nv)
        flab = np.repeat(labels, nf)
        vloc = np.empty_like(V)
        vinst_loc = np.empty_like(V)
        prim_inst = np.zeros(len(self.meta), dtype=np.int64)
        pmin = np.minimum.reduceat(V, offs, axis=0)
        pmax = np.maximum.reduceat(V, offs, axis=0)
        ends = offs + nv
        for label in np.unique(labels):
            prims = np.flatnonzero(labels == label)
            R = self.frames.get(int(label))
            # part-frame coordinates of every primitive of the part
            Q = [V[offs[k]:ends[k]] if R is None else V[offs[k]:ends[k]] @ R for k in prims]
            qmin = np.array([q.min(0) for q in Q])
            qmax = np.array([q.max(0) for q in Q])
            inst = self._instances(labels, label, pmin, pmax)
            prim_inst[prims] = inst
            glo, gext = qmin.min(0), np.maximum(qmax.max(0) - qmin.min(0), 1e-12)
            for i in np.unique(inst):
                ilo = qmin[inst == i].min(0)
                iext = np.maximum(qmax[inst == i].max(0) - ilo, 1e-12)
                for k, q in zip(prims[inst == i], [Q[j] for j in np.flatnonzero(inst == i)],
                                strict=True):
                    sl = slice(offs[k], ends[k])
                    vloc[sl] = (q - glo) / gext
                    vinst_loc[sl] = (q - ilo) / iext
        np.clip(vloc, 0.0, 1.0, out=vloc)
        np.clip(vinst_loc, 0.0, 1.0, out=vinst_loc)
        vinst = np.repeat(prim_inst, nv)
        return V, F, flab, vpart, vinst, vloc, vinst_loc

    def _instances(self, labels, label, pmin, pmax) -> np.ndarray:
        prims = np.flatnonzero(labels == label)
        keys: dict[tuple, list[int]] = {}
        for p in prims:
            keys.setdefault(self.meta[p][1], []).append(int(p))
        glo, ghi = pmin[prims].min(0), pmax[prims].max(0)
        gc = (glo + ghi) / 2
        tol = 1e-3 + 0.02 * max(ghi[0] - glo[0], ghi[2] - glo[2])
        sort_keys = []
        for key, ps in keys.items():
            c = (pmin[ps].min(0) + pmax[ps].max(0)) / 2
            dx, dz = c[0] - gc[0], c[2] - gc[2]
            r = math.hypot(dx, dz)
            if r < tol:
                sort_keys.append(((0, 0.0, 0.0, round(c[1], 4)), key))
            else:
                az = round(math.degrees(math.atan2(dx, dz)), 2) % 360.0
                sort_keys.append(((1, az, round(r, 4), round(c[1], 4)), key))
        order = {key: i for i, (_, key) in enumerate(sorted(sort_keys, key=lambda t: t[0]))}
        return np.array([order[self.meta[p][1]] for p in prims], dtype=np.int64)


# --------------------------------------------------------------------------------------
# Parameter sampling
# --------------------------------------------------------------------------------------


class _Sampler:
    """Draws named parameters into ``p`` (rounded so manifests are compact and exact)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.p: dict[str, Any] = {}

    def u(self, name: str, lo: float, hi: float) -> float:
        v = round(float(self.rng.uniform(lo, hi)), 4)
        self.p[name] = v
        return v

    def choice(self, name: str, options, probs=None):
        probs = None if probs is None else np.asarray(probs, float) / np.sum(probs)
        v = options[int(self.rng.choice(len(options), p=probs))]
        v = v.item() if isinstance(v, np.generic) else v
        self.p[name] = v
        return v

    def flag(self, name: str, prob: float) -> bool:
        v = bool(self.rng.uniform() < prob)
        self.p[name] = v
        return v

    def set(self, name: str, value):
        self.p[name] = value
        return value


def _sample_seat(s: _Sampler, *, round_prob: float, w=(0.4, 0.56), d=(0.38, 0.54),
                 height=(0.4, 0.5), thick=(0.025, 0.07), cushion_prob: float = 0.2) -> None:
    shape = s.choice("seat_shape", ["box", "round"], [1 - round_prob, round_prob])
    s.u("seat_width", *w)
    if shape == "box":
        s.u("seat_depth", *d)
    else:
        s.set("seat_depth", s.p["seat_width"])
    s.u("seat_height", *height)
    s.u("seat_thickness", *thick)
    if s.flag("cushion", cushion_prob):
        s.u("cushion_thickness", 0.03, 0.07)
        s.u("cushion_inset", 0.0, 0.03)


def _sample_legs(s: _Sampler, *, counts, probs, splay=(0.0, 6.0), thick=(0.025, 0.055),
                 inset=(0.0, 0.05)) -> None:
    s.choice("leg_count", counts, probs)
    s.choice("leg_profile", ["box", "round"], [0.55, 0.45])
    s.u("leg_thickness", *thick)
    if s.flag("leg_tapered", 0.4):
        s.u("leg_taper", 0.55, 1.0)
    else:
        s.set("leg_taper", 1.0)
    if s.flag("leg_splayed", 0.35):
        s.u("leg_splay_deg", *splay)
    else:
        s.set("leg_splay_deg", 0.0)
    s.u("leg_inset", *inset)


def _sample_back(s: _Sampler, *, styles, probs, height=(0.3, 0.55), recline=(0.0, 18.0)) -> None:
    style = s.choice("back_style", styles, probs)
    s.u("back_height", *height)
    s.u("back_width_ratio", 0.8, 1.0)
    s.u("back_thickness", 0.02, 0.06 if style in ("solid", "curved") else 0.035)
    s.u("back_recline_deg", *recline)
    if style in ("slats", "spindles", "ladder"):
        s.choice("back_members", [2, 3, 4, 5, 6], [0.15, 0.3, 0.25, 0.2, 0.1])
        s.u("back_post_width", 0.025, 0.045)
    if style == "curved":
        s.u("back_curvature", 0.02, 0.09)


def _sample_arms(s: _Sampler, *, prob: float, styles, probs) -> None:
    if not s.flag("arms", prob):
        return
    style = s.choice("arm_style", styles, probs)
    s.u("arm_height", 0.16, 0.26)
    s.u("arm_width", 0.035, 0.08)
    s.u("arm_length_ratio", 0.6, 0.95)
    s.u("arm_outset", 0.0, 0.04)
    if style == "post":
        s.flag("arm_rear_post", 0.4)


def _sample_headrest(s: _Sampler, prob: float) -> None:
    if s.flag("headrest", prob):
        s.u("headrest_width_ratio", 0.45, 0.75)
        s.u("headrest_height", 0.09, 0.16)
        s.u("headrest_thickness", 0.04, 0.08)
        s.u("headrest_gap", 0.02, 0.07)
        s.choice("headrest_posts", [1, 2], [0.4, 0.6])


def _sample_four_leg(s: _Sampler) -> None:
    _sample_seat(s, round_prob=0.12)
    if s.p["seat_shape"] == "round":
        _sample_legs(s, counts=[3, 4, 5], probs=[0.35, 0.45, 0.2])
    else:
        _sample_legs(s, counts=[4, 3], probs=[0.92, 0.08])
    _sample_back(s, styles=["solid", "slats", "ladder", "spindles", "curved"],
                 probs=[0.3, 0.2, 0.2, 0.15, 0.15])
    _sample_arms(s, prob=0.3, styles=["post", "panel"], probs=[0.65, 0.35])
    _sample_headrest(s, 0.08)
    s.choice("stretchers", ["none", "box", "h", "side"], [0.45, 0.25, 0.15, 0.15])
    if s.p["stretchers"] != "none":
        s.u("stretcher_height", 0.08, 0.22)
        s.u("stretcher_thickness", 0.012, 0.025)
    if s.flag("aprons", 0.45):
        s.u("apron_height", 0.03, 0.09)


def _sample_swivel(s: _Sampler) -> None:
    _sample_seat(s, round_prob=0.05, height=(0.42, 0.55), thick=(0.04, 0.09), cushion_prob=0.3)
    _sample_back(s, styles=["solid", "curved"], probs=[0.55, 0.45], height=(0.35, 0.6),
                 recline=(3.0, 20.0))
    s.u("back_gap", 0.03, 0.1)
    s.u("spine_width", 0.04, 0.08)
    _sample_arms(s, prob=0.6, styles=["post"], probs=[1.0])
    _sample_headrest(s, 0.35)
    s.choice("spokes", [5, 4], [0.8, 0.2])
    s.u("spoke_length", 0.24, 0.34)
    s.u("column_radius", 0.02, 0.04)
    s.flag("casters", 0.85)
    s.flag("mechanism", 0.7)


def _sample_sled(s: _Sampler) -> None:
    _sample_seat(s, round_prob=0.0, thick=(0.02, 0.05))
    _sample_back(s, styles=["solid", "curved", "slats", "ladder"], probs=[0.35, 0.35, 0.15, 0.15])
    _sample_arms(s, prob=0.3, styles=["loop", "post"], probs=[0.7, 0.3])
    s.u("runner_radius", 0.008, 0.018)
    s.u("runner_inset", 0.0, 0.05)
    s.u("runner_overhang", -0.04, 0.05)
    s.u("runner_bend", 0.03, 0.08)
    s.flag("runner_bars", 0.5)


def _sample_stool(s: _Sampler) -> None:
    _sample_seat(s, round_prob=0.6, w=(0.3, 0.45), d=(0.3, 0.42), thick=(0.025, 0.06),
                 cushion_prob=0.15)
    if s.p["seat_shape"] == "round":
        _sample_legs(s, counts=[3, 4, 5], probs=[0.4, 0.45, 0.15], splay=(2.0, 12.0))
    else:
        _sample_legs(s, counts=[4], probs=[1.0], splay=(2.0, 10.0))
    s.choice("stretchers", ["none", "box"], [0.55, 0.45])
    if s.p["stretchers"] != "none":
        s.u("stretcher_height", 0.1, 0.22)
        s.u("stretcher_thickness", 0.012, 0.025)
    if s.flag("aprons", 0.25):
        s.u("apron_height", 0.03, 0.07)


def _sample_bar_stool(s: _Sampler) -> None:
    _sample_seat(s, round_prob=0.7, w=(0.3, 0.42), d=(0.3, 0.4), height=(0.62, 0.82),
                 thick=(0.025, 0.06), cushion_prob=0.2)
    if s.p["seat_shape"] == "round":
        _sample_legs(s, counts=[3, 4], probs=[0.4, 0.6], splay=(3.0, 10.0))
    else:
        _sample_legs(s, counts=[4], probs=[1.0], splay=(2.0, 8.0))
    s.set("stretchers", "ring" if s.p["seat_shape"] == "round" else "box")
    s.u("stretcher_height", 0.2, 0.34)
    s.u("stretcher_thickness", 0.01, 0.02)
    s.set("aprons", False)


def _sample_swivel_stool(s: _Sampler) -> None:
    _sample_seat(s, round_prob=0.85, w=(0.32, 0.45), d=(0.32, 0.42), height=(0.45, 0.8),
                 thick=(0.04, 0.09), cushion_prob=0.3)
    s.u("column_radius", 0.02, 0.045)
    s.choice("foot", ["disc", "spokes"], [0.55, 0.45])
    if s.p["foot"] == "disc":
        s.u("foot_radius", 0.16, 0.24)
        s.u("foot_thickness", 0.02, 0.05)
    else:
        s.choice("spokes", [4, 5], [0.5, 0.5])
        s.u("spoke_length", 0.18, 0.28)
    if s.flag("foot_ring", 0.4 if s.p["seat_height"] > 0.6 else 0.0):
        s.u("stretcher_height", 0.22, 0.34)
        s.u("stretcher_thickness", 0.01, 0.018)
        s.u("foot_ring_radius", 0.14, 0.2)


def _sample_four_leg_table(s: _Sampler) -> None:
    shape = s.choice("top_shape", ["box", "round"], [0.8, 0.2])
    if shape == "box":
        s.u("top_width", 0.8, 1.6)
        s.u("top_depth", 0.6, 1.0)
    else:
        s.u("top_width", 0.7, 1.1)
        s.set("top_depth", s.p["top_width"])
    s.u("top_height", 0.68, 0.78)
    s.u("top_thickness", 0.025, 0.06)
    s.u("top_overhang", 0.0, 0.08)
    counts, probs = ([4], [1.0]) if shape == "box" else ([3, 4], [0.4, 0.6])
    _sample_legs(s, counts=counts, probs=probs, splay=(0.0, 5.0), thick=(0.04, 0.08),
                 inset=(0.0, 0.04))
    if s.flag("aprons", 0.7):
        s.u("apron_height", 0.05, 0.12)
    s.choice("stretchers", ["none", "box", "h"], [0.7, 0.15, 0.15])
    if s.p["stretchers"] != "none":
        s.u("stretcher_height", 0.08, 0.2)
        s.u("stretcher_thickness", 0.015, 0.03)
    if s.flag("shelf", 0.2 if s.p["stretchers"] == "none" and shape == "box" else 0.0):
        s.u("shelf_height", 0.1, 0.25)
        s.u("shelf_thickness", 0.015, 0.03)


def _sample_pedestal_table(s: _Sampler) -> None:
    shape = s.choice("top_shape", ["round", "box"], [0.7, 0.3])
    s.u("top_width", 0.6, 1.1)
    if shape == "box":
        s.u("top_depth", 0.6, 0.9)
    else:
        s.set("top_depth", s.p["top_width"])
    s.u("top_height", 0.68, 0.78)
    s.u("top_thickness", 0.025, 0.06)
    s.u("column_radius", 0.04, 0.09)
    s.choice("foot", ["disc", "spokes"], [0.45, 0.55])
    if s.p["foot"] == "disc":
        s.u("foot_radius", 0.2, 0.34)
        s.u("foot_thickness", 0.025, 0.06)
    else:
        s.choice("spokes", [3, 4], [0.4, 0.6])
        s.u("spoke_length", 0.25, 0.4)


_SAMPLERS = {
    "four_leg": _sample_four_leg,
    "swivel": _sample_swivel,
    "sled": _sample_sled,
    "stool": _sample_stool,
    "bar_stool": _sample_bar_stool,
    "swivel_stool": _sample_swivel_stool,
    "four_leg_table": _sample_four_leg_table,
    "pedestal_table": _sample_pedestal_table,
}


# --------------------------------------------------------------------------------------
# Part builders (all dimensions in canonical units, seat/top centred at x = z = 0)
# --------------------------------------------------------------------------------------


def _seat(b: _Builder, p: dict) -> None:
    W, D = p["seat_width"], p["seat_depth"]
    top, t = p["seat_height"], p["seat_thickness"]
    round_seat = p["seat_shape"] == "round"
    if round_seat:
        b.cylinder(SEAT, (0,), (0, top - t, 0), (0, top, 0), W / 2)
    else:
        b.box(SEAT, (0,), (0, top - t / 2, 0), (W, t, D))
    if p.get("cushion"):
        # the cushion sinks 5 mm into the board: intersecting, not welded
        ct, ci = p["cushion_thickness"], p["cushion_inset"]
        if round_seat:
            b.cylinder(SEAT, (1,), (0, top - 0.005, 0), (0, top + ct, 0), W / 2 - ci)
        else:
            b.box(SEAT, (1,), (0, top + ct / 2 - 0.0025, 0), (W - 2 * ci, ct + 0.005, D - 2 * ci))


def _leg_positions(p: dict, half_w: float, half_d: float, round_layout: bool) -> np.ndarray:
    """Top centres (x, z) of the legs; layouts are mirror-symmetric about x = 0."""
    n = int(p["leg_count"])
    t, inset = p["leg_thickness"], p["leg_inset"]
    theta = np.pi / n + 2 * np.pi * np.arange(n) / n  # from +Z toward +X
    if round_layout:
        rad = min(half_w, half_d) - inset - t / 2
        return np.stack([rad * np.sin(theta), rad * np.cos(theta)], 1)
    ax, az = half_w - inset - t / 2, half_d - inset - t / 2
    if n == 4:
        return np.array([[ax, az], [ax, -az], [-ax, -az], [-ax, az]])
    if n == 3:  # two front corners, one back centre
        return np.array([[ax, az], [0.0, -az], [-ax, az]])
    # otherwise: directions pushed onto the rectangle
    d = np.stack([np.sin(theta), np.cos(theta)], 1)
    k = np.maximum(np.abs(d[:, 0]) / ax, np.abs(d[:, 1]) / az)
    return d / k[:, None]


def _legs(b: _Builder, p: dict, top_y: float, half_w: float, half_d: float,
          round_layout: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    """Add the legs; return each leg's axis (bottom, top) for rails."""
    xz = _leg_positions(p, half_w, half_d, round_layout)
    t, taper = p["leg_thickness"], p["leg_taper"]
    splay = math.radians(p["leg_splay_deg"])
    axes = []
    for k, (x, z) in enumerate(xz):
        out = np.array([x, 0.0, z])
        out = out / (np.linalg.norm(out) + 1e-12)
        top = np.array([x, top_y, z])
        # splayed legs lean outward; their length is chosen so the foot rests on y = 0
        bottom = top + top_y * np.array([0, -1.0, 0]) + top_y * math.tan(splay) * out
        if p["leg_profile"] == "round":
            b.cylinder(LEG, (k,), bottom, top, t / 2 * taper, t / 2)
        else:
            b.beam(LEG, (k,), bottom, top, t, t, side=(1, 0, 0), taper=taper)
        axes.append((bottom, top))
    return axes


def _at_height(axis: tuple[np.ndarray, np.ndarray], y: float) -> np.ndarray:
    bottom, top = axis
    return bottom + (top - bottom) * ((y - bottom[1]) / (top[1] - bottom[1]))


def _rails_between(b: _Builder, p: dict, axes, y: float, *, key: str) -> None:
    """Stretchers at height y between the legs (style p['stretchers'])."""
    style = p["stretchers"]
    rt = p["stretcher_thickness"]
    pts = [_at_height(a, y) for a in axes]
    n = len(pts)
    round_rails = p.get("leg_profile") == "round"

    def rail(i, a, c):
        if round_rails:
            b.cylinder(RAIL, (key, i), a, c, rt / 2)
        else:
            b.beam(RAIL, (key, i), a, c, rt, rt, side=(0, 1, 0))

    if style == "ring":
        rad = float(np.mean([math.hypot(q[0], q[2]) for q in pts]))
        phi = 2 * np.pi * np.arange(b._n(2 * np.pi * rad, lo=24, hi=128)) / b._n(
            2 * np.pi * rad, lo=24, hi=128)
        ring = np.stack([rad * np.sin(phi), np.full_like(phi, y), rad * np.cos(phi)], 1)
        b.sweep(RAIL, (key, 0), ring, (0, 1, 0), radius=rt / 2, closed=True)
    elif style == "box" or n != 4:
        for i in range(n):
            rail(i, pts[i], pts[(i + 1) % n])
    elif style in ("h", "side"):
        # legs are ordered front+X, back+X, back-X, front-X: side rails join 0-1 and 3-2
        rail(0, pts[0], pts[1])
        rail(1, pts[3], pts[2])
        if style == "h":
            rail(2, (pts[0] + pts[1]) / 2, (pts[3] + pts[2]) / 2)


def _aprons(b: _Builder, p: dict, axes, top_y: float) -> None:
    """Vertical boards just under the seat/top joining consecutive legs."""
    ah = p["apron_height"]
    y = top_y - ah / 2
    pts = [_at_height(a, y) for a in axes]
    n = len(pts)
    for i in range(n):
        a, c = pts[i], pts[(i + 1) % n]
        b.beam(RAIL, ("apron", i), a, c, ah, 0.02, side=(0, 1, 0))


def _back(b: _Builder, p: dict) -> tuple[float, float, float]:
    """Add the backrest (reclined about the seat's rear edge).

    Returns (width, top y, z) of the back's top edge in the upright back frame; the
    builder's transform is left set so the headrest follows the recline.
    """
    W, D, Hs = p["seat_width"], p["seat_depth"], p["seat_height"]
    style = p["back_style"]
    Wb, Hb, tb = W * p["back_width_ratio"], p["back_height"], p["back_thickness"]
    gap = p.get("back_gap", 0.0)
    y0 = Hs + gap
    z_edge = -D / 2
    if p["seat_shape"] == "round":
        # a narrower back standing on the rim, so its corners do not hang in the air
        Wb *= 0.8
        z_edge = -math.sqrt(max((W / 2) ** 2 - (Wb / 2) ** 2, 0.0))
    zc = z_edge + tb / 2
    R = _rot_x(-p["back_recline_deg"])  # negative: the top leans backward (-Z)
    pivot = np.array([0.0, Hs, z_edge])
    b.frames[BACK] = R
    b.frames[HEADREST] = R
    if p["style"] == "swivel":
        # the spine: a bar under the seat rear rising behind the back (not reclined)
        sw = p["spine_width"]
        ys = Hs - p["seat_thickness"]
        b.box(BACK, ("spine", 0), (0, ys - 0.015, z_edge + 0.06), (sw, 0.03, 0.16))
        b.transform = (R, pivot)
        b.box(BACK, ("spine", 1), (0, (ys + y0 + 0.12) / 2 - 0.015, zc - tb / 2 - 0.012),
              (sw, y0 + 0.12 - ys + 0.03, 0.024))
    b.transform = (R, pivot)
    if style == "solid":
        b.box(BACK, ("panel",), (0, y0 + Hb / 2, zc), (Wb, Hb, tb))
    elif style == "curved":
        c = p["back_curvature"]
        s = np.linspace(-1, 1, b._n(Wb, lo=8) + 1)
        path = np.stack([s * Wb / 2, np.full_like(s, y0 + Hb / 2), zc + c * (s**2 - 0.5)], 1)
        b.sweep(BACK, ("panel",), path, (0, 1, 0), rect=(tb, Hb))
    else:
        n = int(p["back_members"])
        pw = p["back_post_width"]
        for sgn, k in ((1, 0), (-1, 1)):
            x = sgn * (Wb / 2 - pw / 2)
            if style == "spindles":
                b.cylinder(BACK, ("post", k), (x, y0, zc), (x, y0 + Hb, zc), pw / 2)
            else:
                b.box(BACK, ("post", k), (x, y0 + Hb / 2, zc), (pw, Hb, tb))
        rail_h = min(0.12, 0.3 * Hb)
        inner = Wb - 2 * pw
        if style == "ladder":
            ys = y0 + Hb * np.linspace(0.35, 1.0, n) - rail_h / 2 * np.linspace(0.3, 1.0, n)
            for i, yy in enumerate(ys):
                b.box(BACK, ("rail", i), (0, yy, zc), (inner + 0.01, rail_h * 0.6, tb * 0.8))
        else:
            b.box(BACK, ("top",), (0, y0 + Hb - rail_h / 2, zc), (inner + 0.01, rail_h, tb))
            b.box(BACK, ("bottom",), (0, y0 + 0.02, zc), (inner + 0.01, 0.04, tb * 0.9))
            xs = (np.arange(n) + 1) / (n + 1) * inner - inner / 2
            sw = min(0.06, inner / (2 * n))
            for i, x in enumerate(xs):
                lo, hi = y0 + 0.03, y0 + Hb - rail_h + 0.01
                if style == "spindles":
                    b.cylinder(BACK, ("member", i), (x, lo, zc), (x, hi, zc), min(sw, tb) / 2)
                else:
                    b.box(BACK, ("member", i), (x, (lo + hi) / 2, zc), (sw, hi - lo, tb * 0.6))
    return Wb, y0 + Hb, zc


def _headrest(b: _Builder, p: dict, back_w: float, back_top: float, zc: float) -> None:
    """Headrest above the back (inside the back's recline transform)."""
    if not p.get("headrest"):
        return
    w = back_w * p["headrest_width_ratio"]
    hh, th, g = p["headrest_height"], p["headrest_thickness"], p["headrest_gap"]
    y = back_top + g + hh / 2
    b.box(HEADREST, ("pad",), (0, y, zc), (w, hh, th))
    n = int(p["headrest_posts"])
    xs = [0.0] if n == 1 else [w / 4, -w / 4]
    for i, x in enumerate(xs):
        b.cylinder(HEADREST, ("post", i), (x, back_top - 0.03, zc), (x, y, zc), 0.008)


def _arms(b: _Builder, p: dict) -> None:
    """Two arms, one per side (+X is instance key 0)."""
    if not p.get("arms"):
        return
    W, D, Hs, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    style, ha, aw = p["arm_style"], p["arm_height"], p["arm_width"]
    al = D * p["arm_length_ratio"]
    pad_t = 0.03
    z_back = -D / 2 + p.get("back_thickness", 0.03)
    z_front = z_back + al
    ytop = Hs + ha
    post = min(aw * 0.7, 0.035)
    for sgn, k in ((1, 0), (-1, 1)):
        x = sgn * (W / 2 + p["arm_outset"] - aw / 2)
        if style == "loop":
            r = min(0.015, aw / 3)
            path = _fillet_path(
                [(x, ytop, z_back - 0.01), (x, ytop, z_front), (x, Hs - st / 2, z_front)],
                radius=0.06, h=b.h,
            )
            b.sweep(ARM, (k,), path, (1, 0, 0), radius=r)
            continue
        y_lo = Hs - st - 0.02
        zs = [z_front - 0.04] + ([z_back + 0.04] if p.get("arm_rear_post") else [])
        if p["style"] == "swivel":
            # office-chair arms: a bracket under the seat side carries one post just
            # outside the seat, with the pad centred on it
            x = sgn * (W / 2 + p["arm_outset"] + post / 2)
            zm = (z_back + z_front) / 2 - 0.03
            inner = W / 2 - 0.08
            outer = abs(x) + post / 2
            b.box(ARM, (k,), (sgn * (inner + outer) / 2, Hs - st - 0.012, zm),
                  (outer - inner, 0.024, 0.07))
            zs = [zm]
            y_lo = Hs - st - 0.024
        b.box(ARM, (k,), (x, ytop - pad_t / 2, (z_back + z_front) / 2), (aw, pad_t, al))
        if style == "panel":
            hgt = ytop - pad_t - (Hs - st)
            b.box(ARM, (k,), (x, Hs - st + hgt / 2, (z_back + z_front) / 2),
                  (aw * 0.8, hgt, al * 0.95))
            continue
        for z in zs:
            b.box(ARM, (k,), (x, (y_lo + ytop - pad_t) / 2, z),
                  (post, ytop - pad_t - y_lo, post))


def _fillet_path(corners, *, radius: float, h: float) -> np.ndarray:
    """Polyline with rounded corners (quadratic Bezier fillets), sampled every ~h."""
    C = np.asarray(corners, float)
    pts = [C[0]]
    for i in range(1, len(C) - 1):
        d_in, d_out = C[i] - C[i - 1], C[i + 1] - C[i]
        l_in, l_out = np.linalg.norm(d_in), np.linalg.norm(d_out)
        t = min(radius, 0.45 * l_in, 0.45 * l_out)
        a, c = C[i] - d_in / l_in * t, C[i] + d_out / l_out * t
        seg = _line(pts[-1], a, h)
        pts.extend(seg[1:])
        s = np.linspace(0, 1, 7)[1:, None]
        pts.extend((1 - s) ** 2 * a + 2 * s * (1 - s) * C[i] + s**2 * c)
    pts.extend(_line(pts[-1], C[-1], h)[1:])
    return np.asarray(pts)


def _line(a, c, h: float) -> np.ndarray:
    n = max(1, math.ceil(np.linalg.norm(np.asarray(c) - a) / h))
    s = np.linspace(0, 1, n + 1)[:, None]
    return (1 - s) * np.asarray(a) + s * np.asarray(c)


def _spoke_base(b: _Builder, p: dict, column_top: float, *, casters: bool,
                glide: float = 0.015) -> None:
    """Column, hub and radial spokes (+ casters) of a swivel base (label BASE)."""
    n, L, rc = int(p["spokes"]), p["spoke_length"], p["column_radius"]
    cr = 0.03  # caster wheel radius
    end_y = 2 * cr + 0.01 if casters else glide
    hub_y = end_y + 0.04
    b.cylinder(BASE, ("hub",), (0, hub_y - 0.03, 0), (0, hub_y + 0.03, 0), rc * 1.8)
    b.cylinder(BASE, ("column",), (0, hub_y, 0), (0, column_top, 0), rc)  # into the hub
    phase = 0.0 if n % 2 else np.pi / n  # mirror-symmetric about x = 0
    for k in range(n):
        th = phase + 2 * np.pi * k / n
        d = np.array([np.sin(th), 0.0, np.cos(th)])
        end = d * L + np.array([0, end_y + 0.012, 0])
        b.beam(BASE, ("spoke", k), np.array([0, hub_y, 0]) + d * rc, end, 0.045, 0.03,
               side=np.cross(d, (0, 1, 0)), taper=1.0)
        if casters:
            c = d * (L - 0.01)
            b.cylinder(BASE, ("spoke", k), c + (0, end_y - 0.01, 0), c + (0, end_y + 0.01, 0),
                       0.01)
            axis = np.cross(d, (0, 1, 0)) * 0.0125
            wc = d * (L - 0.035) + np.array([0, cr, 0])
            b.cylinder(BASE, ("spoke", k), wc - axis, wc + axis, cr, side=(0, 1, 0))
        else:
            f = d * (L - 0.015)
            b.cylinder(BASE, ("spoke", k), f, f + (0, end_y + 0.012, 0), 0.018)


def _build_four_leg(b: _Builder, p: dict) -> None:
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    top_y = Hs - st + min(0.01, st / 2)  # legs run a little into the seat
    axes = _legs(b, p, top_y, p["seat_width"] / 2, p["seat_depth"] / 2,
                 p["seat_shape"] == "round")
    if p["stretchers"] != "none":
        _rails_between(b, p, axes, p["stretcher_height"], key="stretcher")
    if p.get("aprons"):
        _aprons(b, p, axes, Hs - st)
    _arms(b, p)
    _headrest(b, p, *_back(b, p))
    b.transform = None


def _build_swivel(b: _Builder, p: dict) -> None:
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    under = Hs - st
    if p.get("mechanism"):
        b.box(BASE, ("mechanism",), (0, under - 0.025, 0), (0.18, 0.05, 0.2))
        under -= 0.05
    _spoke_base(b, p, under + 0.005, casters=p["casters"])
    _arms(b, p)
    _headrest(b, p, *_back(b, p))
    b.transform = None


def _build_sled(b: _Builder, p: dict) -> None:
    _seat(b, p)
    W, D, Hs, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    r = p["runner_radius"]
    x = W / 2 - p["runner_inset"] - r
    zf, zb = D / 2 - 0.03, -D / 2 + 0.03
    y_top = Hs - st - r + 0.002
    for sgn, k in ((1, 0), (-1, 1)):
        xx = sgn * x
        path = _fillet_path(
            [(xx, y_top, zf - 0.06), (xx, y_top, zf), (xx, r, zf + p["runner_overhang"]),
             (xx, r, zb - 0.02), (xx, y_top, zb), (xx, y_top, zb + 0.06)],
            radius=p["runner_bend"], h=b.h,
        )
        b.sweep(RUNNER, (k,), path, (1, 0, 0), radius=r)
    if p.get("runner_bars"):
        for i, z in enumerate((zf + p["runner_overhang"] * 0.5 - 0.04, zb + 0.04)):
            b.cylinder(RAIL, ("bar", i), (-x, r, z), (x, r, z), r * 0.8, side=(0, 1, 0))
    _arms(b, p)
    _headrest(b, p, *_back(b, p))
    b.transform = None


def _build_stool(b: _Builder, p: dict) -> None:
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    top_y = Hs - st + min(0.01, st / 2)
    axes = _legs(b, p, top_y, p["seat_width"] / 2, p["seat_depth"] / 2,
                 p["seat_shape"] == "round")
    if p["stretchers"] != "none":
        _rails_between(b, p, axes, p["stretcher_height"], key="stretcher")
    if p.get("aprons"):
        _aprons(b, p, axes, Hs - st)


def _build_swivel_stool(b: _Builder, p: dict) -> None:
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    rc = p["column_radius"]
    if p["foot"] == "disc":
        ft = p["foot_thickness"]
        b.cylinder(BASE, ("foot",), (0, 0, 0), (0, ft, 0), p["foot_radius"])
        b.cylinder(BASE, ("column",), (0, ft - 0.005, 0), (0, Hs - st + 0.005, 0), rc)
    else:
        _spoke_base(b, p, Hs - st + 0.005, casters=False)
    if p.get("foot_ring"):
        rad, y = p["foot_ring_radius"], p["stretcher_height"]
        m = b._n(2 * np.pi * rad, lo=24, hi=128)
        phi = 2 * np.pi * np.arange(m) / m
        ring = np.stack([rad * np.sin(phi), np.full_like(phi, y), rad * np.cos(phi)], 1)
        b.sweep(RAIL, ("ring",), ring, (0, 1, 0), radius=p["stretcher_thickness"] / 2,
                closed=True)
        # two struts hold the ring on the column (+X and -X)
        for sgn, k in ((1, 0), (-1, 1)):
            b.cylinder(RAIL, ("strut", k), (0, y, 0), (sgn * rad, y, 0),
                       p["stretcher_thickness"] / 2, side=(0, 1, 0))


def _table_top(b: _Builder, p: dict) -> None:
    W, D, H, t = p["top_width"], p["top_depth"], p["top_height"], p["top_thickness"]
    if p["top_shape"] == "round":
        b.cylinder(TABLETOP, (0,), (0, H - t, 0), (0, H, 0), W / 2)
    else:
        b.box(TABLETOP, (0,), (0, H - t / 2, 0), (W, t, D))


def _build_four_leg_table(b: _Builder, p: dict) -> None:
    _table_top(b, p)
    W, D, H, t, ov = (p["top_width"], p["top_depth"], p["top_height"], p["top_thickness"],
                      p["top_overhang"])
    top_y = H - t + 0.005
    axes = _legs(b, p, top_y, W / 2 - ov, D / 2 - ov, p["top_shape"] == "round")
    if p.get("aprons"):
        _aprons(b, p, axes, H - t)
    if p["stretchers"] != "none":
        _rails_between(b, p, axes, p["stretcher_height"], key="stretcher")
    if p.get("shelf"):
        pts = np.array([_at_height(a, p["shelf_height"]) for a in axes])
        lo, hi = pts.min(0), pts.max(0)
        st = p["shelf_thickness"]
        b.box(SHELF, (0,), ((lo + hi) / 2 * (1, 0, 1) + (0, p["shelf_height"], 0)),
              (hi[0] - lo[0], st, hi[2] - lo[2]))


def _build_pedestal_table(b: _Builder, p: dict) -> None:
    _table_top(b, p)
    H, t, rc = p["top_height"], p["top_thickness"], p["column_radius"]
    if p["foot"] == "disc":
        ft = p["foot_thickness"]
        b.cylinder(BASE, ("foot",), (0, 0, 0), (0, ft, 0), p["foot_radius"])
        b.cylinder(BASE, ("column",), (0, ft - 0.005, 0), (0, H - t + 0.005, 0), rc)
    else:
        n, L = int(p["spokes"]), p["spoke_length"]
        b.cylinder(BASE, ("column",), (0, 0.02, 0), (0, H - t + 0.005, 0), rc)
        phase = 0.0 if n % 2 else np.pi / n
        for k in range(n):
            th = phase + 2 * np.pi * k / n
            d = np.array([np.sin(th), 0.0, np.cos(th)])
            # feet slope from the column down to the floor
            b.beam(BASE, ("foot", k), d * rc * 0.5 + (0, 0.09, 0), d * L + (0, 0.012, 0),
                   0.05, 0.024, side=np.cross(d, (0, 1, 0)))


_BUILDERS = {
    "four_leg": _build_four_leg,
    "swivel": _build_swivel,
    "sled": _build_sled,
    "stool": _build_stool,
    "bar_stool": _build_stool,
    "swivel_stool": _build_swivel_stool,
    "four_leg_table": _build_four_leg_table,
    "pedestal_table": _build_pedestal_table,
}
