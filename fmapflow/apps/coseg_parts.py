"""Consistent parts: latent face embeddings and their shared prototypes (our addition to 5.1).

(14) sees only *which shapes* hold a latent function, never *where* on the shape it lives.
The latent space does know where: with ``X_ij = Y_j^+ Y_i`` a function f on shape i has the
latent coordinates ``Y_i f``, and its image on shape j the same ones.  So the heat-smoothed
face indicators of all shapes, carried to the latent space (:func:`latent_face_embedding`),
are clustered jointly by spherical k-means (:func:`consistent_parts`): every centre is a
unit latent direction, one prototype serving all shapes, and the (16)-type unary of a face
is its cosine distance to each prototype (:func:`prototype_unaries`).  Used by
:func:`fmapflow.apps.coseg.cosegment` (which re-exports these names); pure numpy.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .clustering import cosine_silhouette, spherical_kmeans

__all__ = ["latent_face_embedding", "consistent_parts", "prototype_unaries"]


# --------------------------------------------------------------------------------------------
# Splitting the consistent subspaces by spatial coherence (our addition to 5.1)
# --------------------------------------------------------------------------------------------


def latent_face_embedding(
    Y_i: np.ndarray,
    face_coeffs: np.ndarray,
    *,
    evals: np.ndarray | None = None,
    heat: float = 8.0,
) -> np.ndarray:
    """Unit latent coordinates of every (heat-smoothed) face indicator of one shape.

    Row p is ``x_p / ||x_p||`` with ``x_p = Y_i exp(-heat Lambda_i / lambda_max) f_p``: the
    face indicator ``f_p`` of (16), low-pass filtered by the heat operator of shape i
    (eigenvalues relative to the largest one, so the filter is scale-free), carried to
    the latent space by ``Y_i``.  Because ``X_ij = Y_j^+ Y_i``, a function of shape i and
    its image on shape j have the same latent coordinates wherever the network is
    consistent: faces of corresponding parts on different shapes get nearby rows, so the
    rows of all shapes can be clustered together (:func:`consistent_parts`).

    Parameters
    ----------
    Y_i : array (L, K)
        The latent map of shape i (padded columns beyond the K_i of ``face_coeffs`` ignored).
    face_coeffs : array (F, K_i)
        Face indicator coefficients (any per-face scale).
    evals : array (K_i,), optional
        Laplacian eigenvalues of shape i's basis; without them no smoothing.
    heat : float
        Diffusion time in units of ``1 / lambda_max`` (0: no smoothing).

    Returns
    -------
    array (F, L), rows of unit length (zero rows stay zero)
    """
    f = np.asarray(face_coeffs, dtype=float)
    K = f.shape[1]
    if evals is not None and heat > 0:
        lam = np.asarray(evals, dtype=float)[:K]
        top = float(lam.max()) if lam.size else 0.0
        if top > 0:
            f = f * np.exp(-heat * np.clip(lam, 0.0, None) / top)
    x = f @ np.asarray(Y_i, dtype=float)[:, :K].T
    nrm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.where(nrm > 0, nrm, 1.0)


def consistent_parts(
    embeddings: Sequence[np.ndarray],
    face_areas: Sequence[np.ndarray] | None = None,
    *,
    max_parts: int = 8,
    n_parts: int | None = None,
    samples_per_shape: int = 300,
    max_samples: int = 20000,
    min_silhouette: float = 0.25,
    silhouette_samples: int = 4000,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Consistent part prototypes: clusters of the latent face coordinates of all shapes.

    Faces are drawn per shape with probability proportional to area (every shape gets the
    same number, so each counts equally), their rows of :func:`latent_face_embedding` are
    pooled and clustered by :func:`spherical_kmeans` for ``k = 2 .. max_parts``; the ``k``
    with the largest :func:`cosine_silhouette` wins, or a single part when no ``k`` reaches
    ``min_silhouette``.  The number of parts is thus read off the collection.  Each centre
    ``mu_k`` is a unit latent vector: the part's prototype, the same on every shape, so a
    face labelled k on shape i and one labelled k on shape j lie in the same part.

    Parameters
    ----------
    embeddings : sequence of N arrays (F_s, L)
        :func:`latent_face_embedding` of every shape.
    face_areas : sequence of N arrays (F_s,), optional
        Sampling weights (default uniform over faces).
    max_parts : int
        Largest number of clusters tried.
    n_parts : int, optional
        Force this number of clusters (no silhouette).
    samples_per_shape, max_samples : int
        Faces drawn per shape, at most ``max_samples`` in total (at least 8 per shape).
    min_silhouette : float
        Below it for every k: a single part.
    silhouette_samples : int
        Pooled rows on which the silhouette is evaluated.
    seed : int
        Seed of the sampling and of k-means.

    Returns
    -------
    centres : array (P, L)
    info : dict
        ``silhouette`` ({k: value}), ``objective`` ({k: mean cosine}), ``n_samples``.
    """
    N = len(embeddings)
    if N == 0:
        raise ValueError("no shapes")
    rng = np.random.default_rng(seed)
    per = max(8, min(int(samples_per_shape), int(max_samples) // N))
    rows = []
    for s, E in enumerate(embeddings):
        E = np.asarray(E, dtype=float)
        if len(E) == 0:
            continue
        a = None if face_areas is None else np.asarray(face_areas[s], dtype=float)
        p = None if a is None or a.sum() <= 0 else a / a.sum()
        rows.append(E[rng.choice(len(E), per, replace=True, p=p)])
    X = np.concatenate(rows)
    X = X[np.linalg.norm(X, axis=1) > 0]
    sil_idx = rng.choice(len(X), min(len(X), int(silhouette_samples)), replace=False)
    info: dict = {"silhouette": {}, "objective": {}, "n_samples": int(len(X))}
    if n_parts is not None:
        C, _, obj = spherical_kmeans(X, int(n_parts), seed=seed)
        info["objective"][int(n_parts)] = obj
        return C, info
    best_s, best_C = -np.inf, None
    for k in range(2, max(2, int(max_parts)) + 1):
        if k > len(X):
            break
        C, _, obj = spherical_kmeans(X, k, seed=seed)
        sil = cosine_silhouette(X[sil_idx], np.argmax(X[sil_idx] @ C.T, axis=1))
        info["silhouette"][k], info["objective"][k] = sil, obj
        if sil > best_s:
            best_s, best_C = sil, C
    if best_C is None or best_s < min_silhouette:
        C, _, obj = spherical_kmeans(X, 1, seed=seed)
        info["objective"][1] = obj
        return C, info
    return best_C, info


def prototype_unaries(embedding: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``phi_p(k) = 1 - cos(x_p, mu_k)``: the (16)-type distance of face p to part k.

    ``1 - cos = ||x_p - mu_k||^2 / 2`` for unit vectors: the squared distance of the face's
    latent coordinates to the part's prototype direction, the quantity the clustering of
    :func:`consistent_parts` minimizes.

    Parameters
    ----------
    embedding : array (F, L)
        Unit rows ``x_p`` (:func:`latent_face_embedding`).
    centres : array (P, L)
        Unit prototypes ``mu_k``.

    Returns
    -------
    array (F, P), values in [0, 2]
    """
    return 1.0 - np.asarray(embedding, dtype=float) @ np.asarray(centres, dtype=float).T
