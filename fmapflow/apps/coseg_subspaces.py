"""Consistent functional subspaces of a map network and their unaries (paper eqs. 14, 16).

A group I of latent functions is *contained* in shape s if every function of I is present
on s (``support[s, l]``, see :meth:`fmapflow.network.MapNetwork.support`); ``n(I)`` counts
those shapes.  Starting from single latent functions, the two groups with the largest

    score(I, J) = n(I u J) / max(n(I), n(J))                                        (14)

are merged until the best score is below 0.9 (:func:`merge_latent_functions`).  On shape i
group G spans ``F_{i,G} = span Y_i^+[:, G]`` (:func:`shape_subspaces`), and the unary (16)
of a face is the distance of its normalized indicator to each group's subspace
(:func:`unary_potentials`).  Used by :func:`fmapflow.apps.coseg.cosegment` (which
re-exports these names); pure numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "group_presence",
    "merging_score",
    "merge_latent_functions",
    "shape_subspaces",
    "unary_potentials",
]


# --------------------------------------------------------------------------------------------
# Merging score (14) and greedy grouping
# --------------------------------------------------------------------------------------------


def group_presence(support: np.ndarray, groups: Sequence[Sequence[int]]) -> np.ndarray:
    """``P[s, g]``: shape s contains group g (every latent function of g present on s).

    Parameters
    ----------
    support : bool array (N, L)
    groups : sequence of G index lists

    Returns
    -------
    bool array (N, G)
    """
    support = np.asarray(support, dtype=bool)
    if support.ndim != 2:
        raise ValueError(f"support must be (N, L), got {support.shape}")
    out = np.ones((support.shape[0], len(groups)), dtype=bool)
    for g, idx in enumerate(groups):
        idx = np.asarray(list(idx), dtype=np.int64)
        if idx.size == 0:
            raise ValueError("empty group")
        out[:, g] = support[:, idx].all(axis=1)
    return out


def merging_score(support: np.ndarray, I: Sequence[int], J: Sequence[int]) -> float:
    """Eq. (14): ``n(I u J) / max(n(I), n(J))`` (0 when neither group is on any shape).

    Parameters
    ----------
    support : bool array (N, L)
    I, J : sequences of latent indices

    Returns
    -------
    float in [0, 1]
    """
    P = group_presence(support, [I, J])
    nI, nJ = int(P[:, 0].sum()), int(P[:, 1].sum())
    top = max(nI, nJ)
    return float((P[:, 0] & P[:, 1]).sum()) / top if top else 0.0


def merge_latent_functions(
    support: np.ndarray, *, threshold: float = 0.9
) -> list[list[int]]:
    """Consistent functional subspaces: greedy merging by (14) while the best score >= threshold.

    Parameters
    ----------
    support : bool array (N, L)
        ``support[s, l]``: latent function l is present on shape s.
    threshold : float
        The paper's 0.9.

    Returns
    -------
    list of lists of int
        Groups of latent indices, each sorted, ordered by their smallest index.  Latent
        functions present on no shape are left out.  Ties between equal scores are broken
        towards the pair of groups with the smallest indices (deterministic).
    """
    S = np.asarray(support, dtype=bool)
    if S.ndim != 2:
        raise ValueError(f"support must be (N, L), got {S.shape}")
    groups = [[int(l)] for l in np.flatnonzero(S.any(axis=0))]
    if not groups:
        return []
    P = S[:, [g[0] for g in groups]].astype(np.int64)  # (N, G) presence of every group
    alive = np.ones(len(groups), dtype=bool)
    while alive.sum() > 1:
        n = P.sum(axis=0).astype(float)
        both = (P.T @ P).astype(float)
        den = np.maximum(n[:, None], n[None, :])
        with np.errstate(invalid="ignore", divide="ignore"):
            score = np.where(den > 0, both / den, 0.0)
        ok = alive[:, None] & alive[None, :] & np.triu(np.ones_like(score, dtype=bool), 1)
        score = np.where(ok, score, -np.inf)
        a, b = np.unravel_index(int(np.argmax(score)), score.shape)
        if not score[a, b] >= threshold:
            break
        groups[a] = sorted(groups[a] + groups[b])
        P[:, a] = P[:, a] & P[:, b]
        P[:, b] = 0
        alive[b] = False
    out = [groups[g] for g in np.flatnonzero(alive) if P[:, g].any()]
    return sorted(out, key=lambda g: g[0])


# --------------------------------------------------------------------------------------------
# The subspaces of the groups on one shape, unary potentials (16)
# --------------------------------------------------------------------------------------------


def shape_subspaces(
    Y_pinv_i: np.ndarray, groups: Sequence[Sequence[int]], *, rank_tol: float = 1e-2
) -> list[np.ndarray]:
    """Orthonormal bases of the subspaces ``F_{i,G} = span Y_i^+[:, G]`` in F_i.

    Parameters
    ----------
    Y_pinv_i : array (K_i, L)
        The pseudo-inverse of shape i's latent map (rows beyond K_i cut off).
    groups : sequence of index lists
    rank_tol : float
        Singular values of ``Y_i^+[:, G]`` below ``rank_tol * sigma_max(Y_i^+)`` are dropped.

    Returns
    -------
    list of arrays (K_i, r_G)
        One orthonormal basis per group (``r_G`` may be 0).
    """
    Yp = np.asarray(Y_pinv_i, dtype=float)
    smax = np.linalg.norm(Yp, 2) if Yp.size else 0.0
    out = []
    for g in groups:
        A = Yp[:, list(g)]
        U, s, _ = np.linalg.svd(A, full_matrices=False)
        out.append(U[:, s > rank_tol * smax] if smax > 0 else U[:, :0])
    return out


def unary_potentials(face_coeffs: np.ndarray, subspaces: Sequence[np.ndarray]) -> np.ndarray:
    """Eq. (16): distance of every normalized face indicator to every subspace.

    Parameters
    ----------
    face_coeffs : array (F, K_i)
        Row p: coefficients of face p's indicator (e.g.
        :func:`fmapflow.geometry.basis.face_integrals`); normalized here to unit length.
    subspaces : sequence of orthonormal bases (K_i, r)

    Returns
    -------
    array (F, len(subspaces)), values in [0, 1]
    """
    f = np.asarray(face_coeffs, dtype=float)
    nrm = np.linalg.norm(f, axis=1, keepdims=True)
    f = f / np.where(nrm > 0, nrm, 1.0)
    U = np.empty((f.shape[0], len(subspaces)))
    for l, Q in enumerate(subspaces):
        if Q.shape[0] != f.shape[1]:
            raise ValueError(f"subspace of dimension {Q.shape[0]} for {f.shape[1]} coefficients")
        U[:, l] = np.linalg.norm(f - (f @ Q) @ Q.T, axis=1)
    return U
