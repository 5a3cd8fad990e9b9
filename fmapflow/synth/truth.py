"""Per-vertex ground truth of generated shapes and the true correspondence it defines.

:func:`part_truth` gives every vertex of a built shape its instance number and its
part-local and instance-local coordinates; :func:`match_vertices` turns two shapes' truth
arrays into a vertex map.  The conventions (part frames, instance order, the plain and the
refined protocol) are described in :mod:`fmapflow.synth.chairs`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["part_truth", "match_vertices"]


def part_truth(
    V: np.ndarray,
    offs: np.ndarray,
    nv: np.ndarray,
    labels: np.ndarray,
    keys: list[tuple],
    frames: Mapping[int, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Instance numbers and local coordinates of the vertices of a primitive soup.

    Parameters
    ----------
    V : ndarray, shape (n, 3)
        Canonical vertex positions, primitive after primitive.
    offs, nv : ndarray of int, shape (n_prims,)
        First vertex and vertex count of every primitive.
    labels : ndarray of int, shape (n_prims,)
        Part label of every primitive.
    keys : list of tuple
        Instance key of every primitive (primitives with the same key and label are one
        instance).
    frames : mapping
        ``frames[label]``: rotation whose columns are the axes of that part's frame
        (canonical frame when absent).

    Returns
    -------
    vinst : ndarray of int64, shape (n,)
        Canonical instance number of every vertex within its part.
    vloc, vinst_loc : ndarray, shape (n, 3)
        Coordinates in ``[0, 1]^3`` in the part's and in the instance's bounding box.
    """
    vloc = np.empty_like(V)
    vinst_loc = np.empty_like(V)
    prim_inst = np.zeros(len(keys), dtype=np.int64)
    pmin = np.minimum.reduceat(V, offs, axis=0)
    pmax = np.maximum.reduceat(V, offs, axis=0)
    ends = offs + nv
    for label in np.unique(labels):
        prims = np.flatnonzero(labels == label)
        R = frames.get(int(label))
        # part-frame coordinates of every primitive of the part
        Q = [V[offs[k]:ends[k]] if R is None else V[offs[k]:ends[k]] @ R for k in prims]
        qmin = np.array([q.min(0) for q in Q])
        qmax = np.array([q.max(0) for q in Q])
        inst = _instances(keys, labels, label, pmin, pmax)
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
    return np.repeat(prim_inst, nv), vloc, vinst_loc


def _instances(keys, labels, label, pmin, pmax) -> np.ndarray:
    """Canonical instance number of every primitive of part ``label``.

    Instances on the part's vertical axis first (by height), then by azimuth, distance from
    the axis and height; values are rounded so that float noise never reorders them.
    """
    prims = np.flatnonzero(labels == label)
    groups: dict[tuple, list[int]] = {}
    for p in prims:
        groups.setdefault(keys[p], []).append(int(p))
    glo, ghi = pmin[prims].min(0), pmax[prims].max(0)
    gc = (glo + ghi) / 2
    tol = 1e-3 + 0.02 * max(ghi[0] - glo[0], ghi[2] - glo[2])
    sort_keys = []
    for key, ps in groups.items():
        c = (pmin[ps].min(0) + pmax[ps].max(0)) / 2
        dx, dz = c[0] - gc[0], c[2] - gc[2]
        r = math.hypot(dx, dz)
        if r < tol:
            sort_keys.append(((0, 0.0, 0.0, round(c[1], 4)), key))
        else:
            az = round(math.degrees(math.atan2(dx, dz)), 2) % 360.0
            sort_keys.append(((1, az, round(r, 4), round(c[1], 4)), key))
    order = {key: i for i, (_, key) in enumerate(sorted(sort_keys, key=lambda t: t[0]))}
    return np.array([order[keys[p]] for p in prims], dtype=np.int64)


def match_vertices(
    sp: np.ndarray,
    sl: np.ndarray,
    sil: np.ndarray | None,
    dp: np.ndarray,
    dl: np.ndarray,
    di: np.ndarray | None,
    dil: np.ndarray | None,
    *,
    refine: bool,
) -> np.ndarray:
    """Image of every source vertex on the target, from the two shapes' truth arrays.

    Parameters
    ----------
    sp, sl, sil : ndarray
        Source ``part``, ``local`` and ``instance_local`` (``sil`` unused unless
        ``refine``).
    dp, dl, di, dil : ndarray
        Target ``part``, ``local``, ``instance`` and ``instance_local``.
    refine : bool
        Refined protocol (see :func:`fmapflow.synth.chairs.true_correspondence`).

    Returns
    -------
    ndarray of int64, shape (len(sp),)
        Target vertex index, or -1 where the part is absent on the target.
    """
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
            image = _refined_images(tree, d_idx, s_idx, sl, sil, di, dil)
        out[s_idx] = image
    return out


def _refined_images(tree, d_idx, s_idx, sl, sil, di, dil) -> np.ndarray:
    """Refined images of the source vertices ``s_idx`` among the target vertices ``d_idx``
    of one part (``tree`` holds their ``local`` coordinates)."""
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
    return image
