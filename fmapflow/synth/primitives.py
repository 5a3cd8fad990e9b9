"""Mesh primitives of the generator and the builder that assembles a shape from them.

Unit primitives (subdivided box, capped cylinder, tube cross-sections and faces) are cached
by resolution and only transformed per shape; :class:`Builder` places them in canonical
coordinates, one semantic part and instance each, and :meth:`Builder.finish` joins them
into a polygon soup with its per-vertex ground truth (:func:`~.truth.part_truth`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from .truth import part_truth

__all__ = ["Builder", "rot_x", "yaw"]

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


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def yaw(deg: float) -> np.ndarray:
    """Rotation about +Y (x toward -z for positive angles, right-handed)."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _axis_frame(p0: np.ndarray, p1: np.ndarray, side) -> tuple[float, np.ndarray, np.ndarray]:
    """Length, unit axis ``a`` of p0 -> p1, and the unit direction ``e1`` of ``side``
    orthogonalised against ``a``."""
    d = p1 - p0
    length = float(np.linalg.norm(d))
    a = d / length
    e1 = np.asarray(side, float) - np.dot(side, a) * a
    if np.linalg.norm(e1) < 1e-8:  # side parallel to the axis: pick another one
        e1 = np.array([0.0, 0.0, 1.0]) - a[2] * a
    return length, a, _unit(e1)


# --------------------------------------------------------------------------------------
# Shape builder
# --------------------------------------------------------------------------------------


class Builder:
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

    def segments(self, length: float, lo: int = 1, hi: int = 200) -> int:
        """Segments of about the target edge length ``h`` along ``length``, in [lo, hi]."""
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
        U, F = _unit_box(self.segments(size[0]), self.segments(size[1]), self.segments(size[2]))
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
        length, a, e1 = _axis_frame(p0, p1, side)
        R = np.stack([e1, a, np.cross(e1, a)], axis=1)
        self.box(label, key, (p0 + p1) / 2, (width, length, thick), R=R, taper=taper)

    def cylinder(self, label: int, key: tuple, p0, p1, r0: float, r1: float | None = None,
                 *, side=(1.0, 0.0, 0.0)) -> None:
        """Closed (tapered) cylinder from p0 (radius r0) to p1 (radius r1)."""
        r1 = r0 if r1 is None else r1
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        length, a, e1 = _axis_frame(p0, p1, side)
        e2 = np.cross(e1, a)  # (e1, a, e2) right-handed: keeps faces outward
        rmax = max(r0, r1)
        na = self.segments(2 * math.pi * rmax, lo=8, hi=96)
        U, F = _unit_cylinder(na, self.segments(length), self.segments(rmax))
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
            cs = _round_section(self.segments(2 * math.pi * radius, lo=6, hi=32)) * radius
        else:
            t, w = rect
            cs = _rect_section(self.segments(t), self.segments(w)) * (t / 2, w / 2)
        V = (P[:, None, :] + cs[None, :, 0:1] * N[:, None, :]
             + cs[None, :, 1:2] * B[None, None, :]).reshape(-1, 3)
        if not closed:
            V = np.concatenate([V, P[:1], P[-1:]])
        self.add(label, key, V, _tube_faces(len(P), len(cs), closed))

    # -- assembly --------------------------------------------------------------------

    def finish(self):
        """Concatenate; centre x/z; compute labels, part-local coords and instances.

        Returns
        -------
        tuple of ndarray
            ``(V, F, face_labels, vertex_part, vertex_instance, vertex_local,
            vertex_instance_local)``.
        """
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
        keys = [m[1] for m in self.meta]
        vinst, vloc, vinst_loc = part_truth(V, offs, nv, labels, keys, self.frames)
        return V, F, flab, vpart, vinst, vloc, vinst_loc
