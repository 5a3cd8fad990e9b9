"""Merging co-segmentation parts: the instances of a part, and the variants of one part.

Spatial clustering of the latent face embedding (:mod:`fmapflow.apps.coseg_parts`)
separates the repeated instances of one part (left and right legs), which (14) and a user
count as one part.  Instances are intrinsically alike and congruent: clusters whose
heat-kernel-type face signatures (:func:`spectral_signature`) differ by a small effect size
and which cover equal areas on each shape are merged (:func:`merge_instances`).  Parts that
play one role on different shapes (legs on some chairs, a swivel base on others) are
almost never on one shape and touch the same other parts (:func:`merge_exclusive_parts`).
Both work on the labels of the MRF (15)-(17) of :func:`fmapflow.apps.coseg.cosegment`
(which re-exports these names); pure numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["spectral_signature", "merge_instances", "merge_exclusive_parts"]


# --------------------------------------------------------------------------------------------
# Merging the instances of a part, and the variants of one part
# --------------------------------------------------------------------------------------------


def spectral_signature(
    face_coeffs: np.ndarray, evals: np.ndarray, *, times: Sequence[float] = (1, 4, 16, 64)
) -> np.ndarray:
    """Intrinsic per-face signature: log fraction of the face's spectral energy kept by heat.

    Column t is ``log(sum_k exp(-t lambda_k / lambda_max) c_pk^2 / sum_k c_pk^2)`` for the
    face indicator coefficients ``c_p``: a normalized heat kernel signature (Sun, Ovsjanikov
    & Guibas 2009) of the face, invariant to isometries of the shape, hence equal on the
    mirror-symmetric instances of a part (left and right legs), and to the shape's scale.

    Parameters
    ----------
    face_coeffs : array (F, K)
        Face indicator coefficients ``c_p``.
    evals : array (>= K,)
        Laplacian eigenvalues of the basis (the first K used).
    times : sequence of float
        Diffusion times in units of ``1 / lambda_max``.

    Returns
    -------
    array (F, len(times)), values <= 0
    """
    c = np.asarray(face_coeffs, dtype=float)
    K = c.shape[1]
    lam = np.clip(np.asarray(evals, dtype=float)[:K], 0.0, None)
    top = float(lam.max()) if lam.size else 0.0
    lam = lam / top if top > 0 else lam
    e2 = c**2
    tot = np.maximum(e2.sum(axis=1), 1e-300)
    cols = [np.maximum((e2 * np.exp(-float(t) * lam)).sum(axis=1) / tot, 1e-300)
            for t in times]
    return np.log(np.stack(cols, axis=1))


def merge_instances(
    assignments: Sequence[np.ndarray],
    signatures: Sequence[np.ndarray],
    face_areas: Sequence[np.ndarray] | None,
    n_prototypes: int,
    *,
    max_effect: float = 0.3,
    max_area_ratio: float = 0.25,
) -> tuple[list[list[int]], np.ndarray, np.ndarray]:
    """Merge prototypes that are instances of one part (left and right legs).

    Spatial clustering in the latent space separates the repeated instances of a part,
    which sit in different places (the four legs of a chair), although they are the same
    part to a user and to the paper's criterion (14) (they always co-exist).  Instances are
    intrinsically alike: their faces have the same distribution of
    :func:`spectral_signature`.  Clusters are merged by average linkage on the effect size
    (Cohen's d) of the difference of their area-weighted mean signatures,

        d(a, b) = ||m_a - m_b|| / sqrt((s_a^2 + s_b^2) / 2),

    ``s`` the area-weighted root mean square spread of a cluster's signatures about ``m``,
    while the smallest linkage is below ``max_effect`` (default 0.3: between Cohen's
    "small" 0.2 and "medium" 0.5 effects; 0 disables merging).  Instances are also
    congruent, so they cover the same area on each shape: two clusters are merged only if
    the median over the shapes holding both (more than 1 % of the area each) of
    ``|log(area_a / area_b)|`` is below ``max_area_ratio`` (default 0.25: areas within
    about 28 %; average linkage too).  Intrinsic likeness alone would merge the seat and
    the back of a chair made of boards; equal areas alone would merge unrelated parts.

    Parameters
    ----------
    assignments : N int arrays (F_s,)
        Prototype (cluster) of every face; -1 = unassigned, ignored.
    signatures : N arrays (F_s, T)
    face_areas : N arrays (F_s,) or None
    n_prototypes : int

    Returns
    -------
    parts : list of lists of prototype indices (every prototype in exactly one)
    effect : array (P0, P0), the pairwise d
    area_ratio : array (P0, P0), the median absolute log area ratios (inf: never together)
    """
    k = int(n_prototypes)
    T = np.asarray(signatures[0]).shape[1]
    mass, s1, s2 = np.zeros(k), np.zeros((k, T)), np.zeros((k, T))
    per = np.zeros((len(assignments), k))
    for s, z in enumerate(assignments):
        z = np.asarray(z, dtype=np.int64)
        H = np.asarray(signatures[s], dtype=float)
        a = np.ones(len(z)) if face_areas is None else np.asarray(face_areas[s], dtype=float)
        ok = z >= 0
        z, H, a = z[ok], H[ok], a[ok]
        a = a / a.sum() if a.sum() > 0 else a
        np.add.at(mass, z, a)
        np.add.at(per[s], z, a)
        np.add.at(s1, z, a[:, None] * H)
        np.add.at(s2, z, a[:, None] * H**2)
    m = s1 / np.maximum(mass, 1e-300)[:, None]
    var = np.clip(s2 / np.maximum(mass, 1e-300)[:, None] - m**2, 0.0, None).sum(axis=1)
    pooled = np.sqrt((var[:, None] + var[None, :]) / 2.0)
    dist = np.linalg.norm(m[:, None] - m[None, :], axis=2)
    effect = np.where(pooled > 0, dist / np.where(pooled > 0, pooled, 1.0), np.inf)
    np.fill_diagonal(effect, 0.0)
    ratio = np.full((k, k), np.inf)
    for a_ in range(k):
        for b_ in range(k):
            both = (per[:, a_] > 0.01) & (per[:, b_] > 0.01)
            if both.any():
                ratio[a_, b_] = float(np.median(np.abs(np.log(per[both, a_] / per[both, b_]))))
    parts = [[j] for j in range(k)]
    while len(parts) > 1:
        best = None
        for x in range(len(parts)):
            for y in range(x + 1, len(parts)):
                blk = np.ix_(parts[x], parts[y])
                d, r = float(np.mean(effect[blk])), float(np.mean(ratio[blk]))
                if d < max_effect and r < max_area_ratio and (best is None or d < best[0]):
                    best = (d, x, y)
        if best is None:
            break
        _, x, y = best
        parts[x] = sorted(parts[x] + parts[y])
        del parts[y]
    return sorted(parts, key=lambda g: g[0]), effect, ratio


def merge_exclusive_parts(
    labels: Sequence[np.ndarray],
    adjacency: Sequence[np.ndarray],
    face_areas: Sequence[np.ndarray] | None = None,
    *,
    min_fraction: float = 0.02,
    max_overlap: float = 0.2,
    min_similarity: float = 0.5,
) -> list[list[int]]:
    """Parts that play one role on different shapes: groups of labels to merge.

    Two parts a and b are variants of one part (four legs on some chairs, a swivel base on
    others) when they are almost never on the same shape -- at most ``max_overlap`` of the
    shapes of the rarer one carry both (a part counts on a shape from ``min_fraction`` of
    its area) -- and they touch the same other parts: the cosine similarity of their
    neighbour profiles (for every other part, the fraction of the part's shapes on which
    they share a boundary) is at least ``min_similarity``.  Pairs are merged greedily,
    the most exclusive and most similar first, profiles recomputed after every merge.

    This is a convention of the labelling, not of the geometry: benchmarks that label
    legs and bases alike (COSEG) want it, ones that tell them apart do not, hence an
    option of :func:`~fmapflow.apps.coseg.cosegment` (``merge_exclusive``), off by default.

    Parameters
    ----------
    labels : sequence of N int arrays (F_s,)
        Face labels in ``range(P)`` (-1: unlabelled).
    adjacency : sequence of N int arrays (E_s, 2)
        Adjacent face pairs.
    face_areas : sequence of N arrays (F_s,), optional
        Default: every face counts 1.

    Returns
    -------
    list of lists of int
        A partition of ``range(P)`` (sorted groups, in order of their smallest label).
    """
    labs = [np.asarray(z, dtype=np.int64) for z in labels]
    P = int(max((z.max() for z in labs if z.size), default=-1)) + 1
    if P < 2:
        return [[p] for p in range(P)]
    N = len(labs)
    pres = np.zeros((N, P), dtype=bool)
    touch = np.zeros((N, P, P), dtype=bool)
    for s, z in enumerate(labs):
        a = (np.ones(z.size) if face_areas is None
             else np.asarray(face_areas[s], dtype=float))
        ok = z >= 0
        frac = np.bincount(z[ok], weights=a[ok], minlength=P) / max(a[ok].sum(), 1e-300)
        pres[s] = frac >= min_fraction
        e = np.asarray(adjacency[s], dtype=np.int64).reshape(-1, 2)
        if e.size:
            i, j = z[e[:, 0]], z[e[:, 1]]
            cut = (i != j) & (i >= 0) & (j >= 0)
            touch[s, i[cut], j[cut]] = True
            touch[s, j[cut], i[cut]] = True
    groups = [[p] for p in range(P)]
    while len(groups) > 1:
        G = len(groups)
        gp = np.stack([pres[:, g].any(axis=1) for g in groups], axis=1)  # (N, G)
        gt = np.zeros((N, G, G), dtype=bool)
        for x, gx in enumerate(groups):
            for y, gy in enumerate(groups):
                if x != y:
                    gt[:, x, y] = touch[:, gx][:, :, gy].any(axis=(1, 2))
        n = gp.sum(axis=0)
        prof = gt.sum(axis=0) / np.maximum(n, 1)[:, None]  # (G, G)
        best, pick = None, None
        for x in range(G):
            for y in range(x + 1, G):
                if min(n[x], n[y]) == 0:
                    continue
                both = int(np.sum(gp[:, x] & gp[:, y]))
                overlap = both / min(n[x], n[y])
                if overlap > max_overlap:
                    continue
                keep = np.ones(G, dtype=bool)
                keep[[x, y]] = False
                u, v = prof[x, keep], prof[y, keep]
                nu, nv = np.linalg.norm(u), np.linalg.norm(v)
                sim = float(u @ v / (nu * nv)) if nu > 0 and nv > 0 else 0.0
                if sim < min_similarity:
                    continue
                key = (overlap, -sim)
                if best is None or key < best:
                    best, pick = key, (x, y)
        if pick is None:
            break
        x, y = pick
        groups[x] = sorted(groups[x] + groups[y])
        del groups[y]
    return sorted(groups, key=min)
