"""Co-segmentation from consistent latent basis functions (paper section 5.1, eqs. 14-17).

Pure numpy/scipy on arrays (plus the PyMaxflow graph-cut library).  Three steps:

1. **Consistent functional subspaces** (eq. 14).  A group I of latent functions is
   *contained* in shape s if every function of I is present on s (``support[s, l]``, see
   :meth:`fmapflow.network.MapNetwork.support`); ``n(I)`` counts those shapes.  Starting
   from single latent functions, the two groups with the largest

       score(I, J) = n(I u J) / max(n(I), n(J))

   (``n(I u J)``: shapes containing both) are merged until the best score is below 0.9
   (:func:`merge_latent_functions`).  Groups contained in no shape are dropped.  The number
   of groups is decided by the collection: parts that are always present together (seat
   and back on a set of chairs) end in one group, as the paper says ("our approach would
   return each shape as a single segment if all input shapes were the same").

1b. **Splitting by spatial coherence** (our addition, ``method="refined"``, the default).
   (14) sees only *which shapes* hold a latent function, never *where* on the shape it
   lives, so it cannot separate parts that always co-exist; on real networks, whose
   supports are noisy, it also leaves many single-function fragments.  The latent space
   does know where: with ``X_ij = Y_j^+ Y_i`` a function f on shape i has the latent
   coordinates ``Y_i f``, and its image on shape j has the same ones.  So the face
   indicators of *all* shapes, low-pass filtered by each shape's heat operator and carried
   to the latent space (:func:`latent_face_embedding`), are clustered jointly by spherical
   k-means (:func:`consistent_parts`): a cluster centre is a latent direction, i.e. a
   consistent function, the same on every shape, concentrated where its faces are.  The
   number of clusters is the one with the best silhouette (Rousseeuw 1987), at most
   ``max_parts``: read off the collection, not fixed.  Spatial clustering separates the
   repeated instances of one part (left and right legs), which (14) and a user count as
   one part; instances are intrinsically alike and congruent, so clusters whose
   heat-kernel-type face signatures (:func:`spectral_signature`) differ by a small effect
   size and which cover equal areas on each shape are merged (:func:`merge_instances`).
   Those statistics are taken on the MRF segmentation with one label per cluster (the
   clusters' faces after (15)-(17), boundaries on sharp edges), not on each face's nearest
   prototype: a nearest-prototype cluster of a rear leg also holds the foot of the back
   post it continues into, which makes it look neither alike nor congruent.
   The unary of part k (16) is then the distance of the face's latent coordinates to the
   nearest prototype of part k (:func:`prototype_unaries`).
   Labels are consistent across shapes by construction: one set of prototypes serves all.

2. **Per-shape MRF** (eqs. 15-17).  The subspace of group G on shape i.  With
   ``X_ij = Y_j^+ Y_i`` (see :mod:`fmapflow.conventions`), ``Y_i`` maps F_i to the latent
   space and ``Y_i^+`` maps latent coefficient vectors back to F_i: latent function l *is*
   the function ``Y_i^+ e_l`` (column l of ``Y_i^+``, a K_i vector) on shape i, the function
   every ``X_ji`` sends latent function l's image to.  So ``F_{i,G} = span of the columns
   Y_i^+[:, G]``.  (For rows of Y_i orthogonal, as (8) enforces, column l of ``Y_i^+`` is
   ``y_il / ||y_il||^2``: the same span as the rows ``Y_i[G]``.)  The span's orthonormal
   basis comes from an SVD cut at ``rank_tol`` times the largest singular value of
   ``Y_i^+`` (so that the columns of absent latent functions, near zero, add nothing).
   Coefficient vectors live in a mass-orthonormal basis, so Euclidean norms of coefficients
   are L2 norms of functions.

   Unary (16) (``method="subspaces"``): ``phi_p(l) = ||f_p - P_l f_p||`` with ``f_p``
   the face indicator's coefficient vector normalized to unit length and ``P_l`` the
   orthogonal projector on ``F_{i,l}``; only groups contained in shape i are labels of
   shape i.

   Pairwise (17): Potts ``w_pq [z_p != z_q]`` on adjacent faces with
   ``w_pq = -log(theta_pq / pi)``, ``theta_pq`` the angle between the two face normals
   (0 for coplanar faces, pi/2 across a box edge), clipped to ``[theta_min, pi]`` so that
   coplanar faces cost ``-log(theta_min / pi)`` (default 5 degrees -> 3.58) instead of
   infinity: cutting along sharp edges is cheap, cutting across flat regions expensive
   (the dihedral term of Sidi et al. 2011).  Faces are adjacent when they share an edge
   (vertices welded by position first).  A polygon soup whose faces share no edges gets a
   kNN adjacency instead: each face is joined to its ``knn`` nearest faces by centroid
   distance, all with one constant weight (``knn_weight``): without shared edges there is
   no dihedral angle.  (:func:`~fmapflow.geometry.adjacency.face_adjacency`,
   ``mode="auto"``.)  A global ``smoothness``
   factor multiplies the pairwise term (1 = the paper's unweighted sum).  Given face areas
   and edge lengths, (15) is made resolution-independent: the unary of face p is
   multiplied by ``area_p / mean area`` and the pairwise weight by ``length / mean
   length`` (COSEG meshes put a few huge triangles on a flat seat and thousands of small
   ones on a curved back; an unweighted sum would let the seat be mislabelled for free).

3. **The MRF solver** (:mod:`fmapflow.apps.mrf`).  Alpha-expansion (Boykov, Veksler,
   Zabih 2001), each move an exact s-t minimum cut (PyMaxflow, a dependency; scipy's
   max-flow where it cannot be imported); the paper uses TRW-S.  For Potts pairwise terms
   alpha-expansion stops at a labelling within a factor 2 of the global minimum
   (unaries >= 0, as (16) are).

Module layout: (14) and the unaries (16) of its subspaces are in
:mod:`fmapflow.apps.coseg_subspaces`, the latent face embedding and the part prototypes in
:mod:`fmapflow.apps.coseg_parts`, the merging of instances and variants in
:mod:`fmapflow.apps.coseg_merge`; the face graph and its weights (17) come from
:mod:`fmapflow.geometry.adjacency`, spherical k-means and the silhouette from
:mod:`fmapflow.apps.clustering`, the Potts solver from :mod:`fmapflow.apps.mrf`.  Their
public names are re-exported here.  This module holds the MRF (15) of every shape and the
pipeline (:func:`cosegment`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..geometry.adjacency import face_adjacency
from .clustering import cosine_silhouette, spherical_kmeans
from .coseg_merge import merge_exclusive_parts, merge_instances, spectral_signature
from .coseg_parts import consistent_parts, latent_face_embedding, prototype_unaries
from .coseg_subspaces import (
    group_presence,
    merge_latent_functions,
    merging_score,
    shape_subspaces,
    unary_potentials,
)
from .mrf import alpha_expansion, brute_force_potts, have_pymaxflow, potts_energy

# Everything but CosegResult and cosegment is re-exported from the modules above: callers
# (tests, fmapflow.apps, coseg_io) import these names from here.  The pipeline stages below
# look them up in this module's namespace, so patching e.g. coseg.merge_exclusive_parts
# still reaches them.
__all__ = [
    "CosegResult",
    "group_presence",
    "merging_score",
    "merge_latent_functions",
    "shape_subspaces",
    "unary_potentials",
    "latent_face_embedding",
    "spherical_kmeans",
    "cosine_silhouette",
    "consistent_parts",
    "prototype_unaries",
    "spectral_signature",
    "merge_instances",
    "merge_exclusive_parts",
    "face_adjacency",
    "potts_energy",
    "alpha_expansion",
    "brute_force_potts",
    "have_pymaxflow",
    "cosegment",
]


# --------------------------------------------------------------------------------------------
# The pipeline: MRF (15)-(17) per shape, the stages of cosegment
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CosegResult:
    """Output of :func:`cosegment`.

    Attributes
    ----------
    labels : list of N int64 arrays (F_s,)
        Face labels in ``range(n_parts)``: the same label is the same part on every shape.
        -1 on shapes left out of the MRF (``mrf_shapes``) or containing no part.
    groups : list of lists of int
        The consistent functional subspaces of (14) (latent indices).
    presence : bool array (N, P)
        Part k is a label of shape s (method ``"subspaces"``: the shape contains the group;
        ``"refined"``: the MRF gave it some face).
    energies : float array (N,)
        The MRF energy (15) reached on every shape (with the weights actually used).
    parts : list of lists of int
        Label k's definition: for ``"subspaces"`` ``[k]`` (group k); for ``"refined"`` the
        prototypes (rows of ``prototypes``) merged into part k.
    prototypes : array (P0, L) or None
        Unit latent prototypes of :func:`consistent_parts` (``"refined"`` only).
    info : dict
        Diagnostics: the method, the silhouettes per k, the instance-merging effects.
    """

    labels: list
    groups: list
    presence: np.ndarray
    energies: np.ndarray
    parts: list = None  # type: ignore[assignment]
    prototypes: np.ndarray | None = None
    info: dict = None  # type: ignore[assignment]

    @property
    def n_parts(self) -> int:
        """Number of labels (parts)."""
        return len(self.parts) if self.parts is not None else len(self.groups)


def _mrf_weights(unary, weights, areas, lengths):
    """Resolution-independent (15): area-weighted unaries, length-weighted pairwise terms.

    Parameters
    ----------
    unary : array (F, P)
    weights : array (E,)
    areas : array (F,) or None
        The unary of face p is multiplied by ``area_p / mean area``.
    lengths : array (E,) or None
        The weight of pair e is multiplied by ``length_e / mean positive length``.

    Returns
    -------
    unary : array (F, P)
    weights : array (E,)
    """
    U = np.asarray(unary, dtype=float)
    w = np.asarray(weights, dtype=float).ravel()
    if areas is not None:
        a = np.asarray(areas, dtype=float)
        if a.shape != (U.shape[0],):
            raise ValueError(f"{a.size} face areas for {U.shape[0]} faces")
        mean = a.mean() if a.size and a.mean() > 0 else 1.0
        U = U * (a / mean)[:, None]
    if lengths is not None:
        ln = np.asarray(lengths, dtype=float).ravel()
        if ln.shape != w.shape:
            raise ValueError(f"{ln.size} edge lengths for {w.size} edges")
        pos = ln[ln > 0]
        w = w * (ln / pos.mean() if pos.size else 1.0)
    return U, w


@dataclass(frozen=True, eq=False)
class _ShapeMRF:
    """The MRF (15)-(17) of every shape: face graphs, their weights, the solver's options.

    Sequences hold one entry per shape (see :func:`cosegment` for their shapes).
    """

    adjacency: Sequence[np.ndarray]
    weights: Sequence[np.ndarray]
    face_areas: Sequence[np.ndarray] | None
    edge_lengths: Sequence[np.ndarray] | None
    smoothness: float
    backend: str
    max_sweeps: int

    def solve(self, s: int, unary: np.ndarray) -> tuple[np.ndarray, float]:
        """Labels (F_s,) minimizing (15) on shape s for unaries (F_s, P), and the energy."""
        area = None if self.face_areas is None else self.face_areas[s]
        length = None if self.edge_lengths is None else self.edge_lengths[s]
        U, w = _mrf_weights(unary, self.weights[s], area, length)
        e = np.asarray(self.adjacency[s], dtype=np.int64).reshape(-1, 2)
        z = alpha_expansion(U, e, self.smoothness * w, backend=self.backend,
                            max_sweeps=self.max_sweeps)
        return z, potts_energy(U, e, self.smoothness * w, z)


def cosegment(
    net,
    face_indicator_coeffs: Sequence[np.ndarray],
    adjacency: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    *,
    method: str = "refined",
    support: np.ndarray | None = None,
    support_tol: float = 0.1,
    threshold: float = 0.9,
    smoothness: float = 1.0,
    rank_tol: float = 1e-2,
    backend: str = "auto",
    max_sweeps: int = 20,
    evals: Sequence[np.ndarray] | None = None,
    face_areas: Sequence[np.ndarray] | None = None,
    edge_lengths: Sequence[np.ndarray] | None = None,
    heat: float = 8.0,
    max_parts: int = 8,
    n_parts: int | None = None,
    min_silhouette: float = 0.25,
    merge_effect: float = 0.4,
    merge_area_ratio: float = 0.35,
    merge_exclusive: bool = False,
    merge_on: str = "mrf",
    samples_per_shape: int = 300,
    mrf_shapes: Sequence[int] | None = None,
    seed: int = 0,
) -> CosegResult:
    """Consistent co-segmentation of the shapes of a map network (paper section 5.1).

    Parameters
    ----------
    net : MapNetwork (or anything with ``Y`` (N, L, K), ``Y_pinv`` (N, K, L),
        ``basis_sizes`` (N,))
    face_indicator_coeffs : sequence of N arrays (F_s, K_s)
        Row p: coefficients of the indicator of face p on shape s in that shape's basis
        (:func:`fmapflow.geometry.basis.face_integrals`); normalized here.
    adjacency : sequence of N int arrays (E_s, 2)
        Adjacent face pairs (:func:`face_adjacency`).
    weights : sequence of N arrays (E_s,)
        Pairwise weights of (17) (:func:`face_adjacency`).
    method : {"refined", "subspaces"}
        ``"subspaces"``: the paper's 5.1 as written: labels are the groups of (14), unary
        (16) the distance of the face indicator to each group's subspace.  ``"refined"``
        (default): the groups of (14) are computed and reported, then the span of the
        consistent latent functions is split by spatial coherence: the heat-smoothed face
        indicators of every shape, carried to the latent space
        (:func:`latent_face_embedding`), are clustered jointly
        (:func:`consistent_parts`, the number of clusters by the silhouette), clusters
        that are instances of one part are merged (:func:`merge_instances`), and the MRF
        (15) takes as unary the (16)-type distance of each face to its nearest prototype
        of each part (:func:`prototype_unaries`).  (14) alone cannot separate parts that
        are present on the same shapes (seat and back of every chair): the paper notes
        that it then returns one segment; the refinement gives them separate labels while
        keeping one label space for the whole collection.
    support : bool array (N, L), optional
        Latent functions present on each shape; default row norms of Y above
        ``support_tol`` times the largest (as :meth:`MapNetwork.support`).
    threshold : float
        Merging threshold of (14) (paper: 0.9).
    smoothness : float
        Factor on the pairwise term (1: the paper's energy).
    rank_tol : float
        See :func:`shape_subspaces` (``"subspaces"``).
    backend, max_sweeps
        See :func:`alpha_expansion`.
    evals : sequence of N arrays (K_s,), optional
        Laplacian eigenvalues of every basis: heat smoothing of the embedding and the
        signatures of :func:`merge_instances` (``"refined"``; without them neither).
    face_areas : sequence of N arrays (F_s,), optional
        Face areas: area-proportional face sampling for the clustering, and the unary of
        face p multiplied by ``area_p / mean area`` so that (15) measures area, not face
        counts (meshes with a few large faces on flat parts and many small ones elsewhere).
    edge_lengths : sequence of N arrays (E_s,), optional
        Shared edge lengths (:func:`face_adjacency` ``return_lengths``): the pairwise term
        multiplied by ``length / mean length``, so (17) integrates along the cut.
    heat, max_parts, n_parts, min_silhouette, samples_per_shape
        See :func:`latent_face_embedding` and :func:`consistent_parts` (``n_parts`` forces
        the number of clusters; below ``min_silhouette`` for every number of clusters the
        collection is one part: 0.25 is Kaufman and Rousseeuw's "no substantial structure"
        bound).
    merge_effect, merge_area_ratio : float
        ``max_effect`` and ``max_area_ratio`` of :func:`merge_instances` (0: no merging).
        Defaults 0.4 and 0.35 for statistics on MRF segments (``merge_on="mrf"``); they
        merge the four legs of the COSEG chairs and change nothing on generated chairs
        (nor on the oracle network of the tests), where looser values on nearest-prototype
        statistics merge distinct box-like parts (benchmarks/README.md, "Co-segmentation").
    merge_on : {"mrf", "nearest"}
        Where :func:`merge_instances` takes its area and signature statistics: on an MRF
        segmentation with one label per cluster (default; one more MRF pass), or on the
        nearest prototype of every face (cheaper, noisier).
    merge_exclusive : bool
        ``"refined"``: after the MRF, merge parts that are variants of one part on
        different shapes (:func:`merge_exclusive_parts`: almost never on one shape, same
        neighbouring parts) and solve the MRF again with the merged labels.  Off by
        default: whether legs and a swivel base are one part is the labelling's choice.
    mrf_shapes : sequence of int, optional
        Shapes whose MRF is solved (default all); the parts still come from all shapes.
    seed : int
        Seed of the face sampling and of k-means.

    Returns
    -------
    CosegResult
    """
    if method not in ("refined", "subspaces"):
        raise ValueError(f"method must be 'refined' or 'subspaces', got {method!r}")
    if merge_on not in ("mrf", "nearest"):
        raise ValueError(f"merge_on must be 'mrf' or 'nearest', got {merge_on!r}")
    Y = np.asarray(net.Y, dtype=float)
    Yp = np.asarray(net.Y_pinv, dtype=float)
    ks = np.asarray(getattr(net, "basis_sizes", np.full(Y.shape[0], Y.shape[2])))
    N = Y.shape[0]
    _check_counts(N, face_indicator_coeffs, adjacency, weights,
                  evals=evals, face_areas=face_areas, edge_lengths=edge_lengths)
    support = _latent_support(Y, support, support_tol)
    groups = merge_latent_functions(support, threshold=threshold)
    todo = set(range(N)) if mrf_shapes is None else {int(s) for s in mrf_shapes}
    fcs = _face_coefficients(face_indicator_coeffs, ks)
    mrf = _ShapeMRF(adjacency, weights, face_areas, edge_lengths, smoothness, backend,
                    max_sweeps)
    if method == "subspaces":
        return _cosegment_subspaces(Yp, ks, support, groups, fcs, mrf, todo, rank_tol)
    cluster = dict(max_parts=max_parts, n_parts=n_parts, min_silhouette=min_silhouette,
                   samples_per_shape=samples_per_shape, seed=seed)
    return _cosegment_refined(
        Y, groups, fcs, mrf, todo, evals=evals, heat=heat, cluster=cluster,
        merge_effect=merge_effect, merge_area_ratio=merge_area_ratio, merge_on=merge_on,
        merge_exclusive=merge_exclusive,
    )


def _check_counts(N, face_indicator_coeffs, adjacency, weights, **optional) -> None:
    """Every per-shape input holds N entries (the optional ones when given)."""
    if not (len(face_indicator_coeffs) == len(adjacency) == len(weights) == N):
        raise ValueError(f"need {N} face-coefficient, adjacency and weight arrays")
    for name, seq in optional.items():
        if seq is not None and len(seq) != N:
            raise ValueError(f"need {N} {name} arrays, got {len(seq)}")


def _latent_support(Y: np.ndarray, support, support_tol: float) -> np.ndarray:
    """``support`` as a bool array (N, L); by default row norms of Y (N, L, K) above
    ``support_tol`` times each shape's largest (as :meth:`MapNetwork.support`)."""
    if support is None:
        norms = np.linalg.norm(Y, axis=2)
        top = norms.max(axis=1, keepdims=True)
        support = norms > support_tol * np.where(top > 0, top, np.inf)
    return np.asarray(support, dtype=bool)


def _face_coefficients(face_indicator_coeffs, ks) -> list[np.ndarray]:
    """The face indicator coefficients as float arrays (F_s, K_s), sizes checked."""
    fcs = []
    for s, coeffs in enumerate(face_indicator_coeffs):
        fc = np.asarray(coeffs, dtype=float)
        if fc.ndim != 2 or fc.shape[1] != int(ks[s]):
            raise ValueError(f"shape {s}: face coefficients must be (F, {int(ks[s])}), "
                             f"got {fc.shape}")
        fcs.append(fc)
    return fcs


def _cosegment_subspaces(Yp, ks, support, groups, fcs, mrf, todo, rank_tol) -> CosegResult:
    """``method="subspaces"``: labels are the groups of (14), unaries (16), MRF (15)-(17).

    Parameters
    ----------
    Yp : array (N, K, L)
        Pseudo-inverses of the latent maps.
    ks : int array (N,)
    support : bool array (N, L)
    groups : list of lists of int
        The groups of (14).
    fcs : list of N arrays (F_s, K_s)
    mrf : _ShapeMRF
    todo : set of int
        Shapes whose MRF is solved.
    rank_tol : float

    Returns
    -------
    CosegResult
    """
    N = len(fcs)
    presence = (group_presence(support, groups) if groups
                else np.zeros((N, 0), dtype=bool))
    labels, energies = [], np.zeros(N)
    for s in range(N):
        mine = np.flatnonzero(presence[s])  # only groups contained in shape s are labels
        if mine.size == 0 or s not in todo:
            labels.append(np.full(fcs[s].shape[0], -1, dtype=np.int64))
            continue
        Ks = int(ks[s])
        subs = shape_subspaces(Yp[s, :Ks], [groups[g] for g in mine], rank_tol=rank_tol)
        z, energies[s] = mrf.solve(s, unary_potentials(fcs[s], subs))
        labels.append(mine[z].astype(np.int64))
    return CosegResult(labels=labels, groups=groups, presence=presence,
                       energies=energies, parts=[[g] for g in range(len(groups))],
                       prototypes=None, info={"method": "subspaces"})


def _cosegment_refined(
    Y, groups, fcs, mrf, todo, *, evals, heat, cluster, merge_effect, merge_area_ratio,
    merge_on, merge_exclusive,
) -> CosegResult:
    """``method="refined"``: the consistent latent span split by spatial coherence.

    Stages: the latent face embeddings of all shapes and their prototypes
    (:func:`consistent_parts`), the merging of instances (:func:`_merge_instance_stage`),
    the MRF (15)-(17) with one label per part (:func:`_solve_parts`), optionally the
    merging of variants (:func:`_merge_exclusive_stage`).

    Parameters
    ----------
    Y : array (N, L, K)
    groups : list of lists of int
        The groups of (14); their latent functions span the embedding.
    fcs : list of N arrays (F_s, K_s)
    mrf : _ShapeMRF
    todo : set of int
        Shapes whose MRF is solved.
    evals : sequence of N arrays (K_s,) or None
    heat : float
    cluster : dict
        Keyword options of :func:`consistent_parts`.
    merge_effect, merge_area_ratio, merge_on, merge_exclusive
        See :func:`cosegment`.

    Returns
    -------
    CosegResult
    """
    rows = sorted({int(x) for g in groups for x in g})
    if not rows:
        raise ValueError("no latent function is present on any shape")
    N = len(fcs)
    E = [latent_face_embedding(Y[s][rows], fcs[s], evals=None if evals is None else evals[s],
                               heat=heat) for s in range(N)]
    C, info = consistent_parts(E, mrf.face_areas, **cluster)
    solve = partial(_solve_parts, mrf, E, C, todo=todo)
    parts, per_cluster = _merge_instance_stage(
        solve, E, C, fcs, evals, mrf.face_areas, info, merge_effect=merge_effect,
        merge_area_ratio=merge_area_ratio, merge_on=merge_on,
    )
    info.update({"method": "refined", "n_prototypes": int(len(C)), "latent_rows": len(rows),
                 "heat": float(heat)})
    # nothing merged: the per-cluster MRF of the statistics is already the answer
    singles = [[j] for j in range(len(C))]
    seg = per_cluster if per_cluster is not None and parts == singles else solve(parts)
    if merge_exclusive and len(parts) > 1:
        parts, seg = _merge_exclusive_stage(solve, parts, seg, mrf, info)
    labels, presence, energies = seg
    return CosegResult(labels=labels, groups=groups, presence=presence, energies=energies,
                       parts=parts, prototypes=C, info=info)


def _solve_parts(mrf, embeddings, centres, parts, *, todo):
    """The MRF (15) of every shape with one label per part (``"refined"``).

    The unary of part k is the (16)-type distance of a face to the nearest of the part's
    prototypes (:func:`prototype_unaries`).

    Parameters
    ----------
    mrf : _ShapeMRF
    embeddings : list of N arrays (F_s, L')
        :func:`latent_face_embedding` of every shape.
    centres : array (P0, L')
        The prototypes.
    parts : list of P lists of prototype indices
    todo : set of int
        Shapes whose MRF is solved; the others get labels -1.

    Returns
    -------
    labels : list of N int64 arrays (F_s,)
    presence : bool array (N, P)
        Part k got some face of shape s.
    energies : float array (N,)
        Energy (15) reached (0 where not solved).
    """
    N = len(embeddings)
    labels, presence, energies = [], np.zeros((N, len(parts)), dtype=bool), np.zeros(N)
    for s in range(N):
        n_faces = embeddings[s].shape[0]
        if s not in todo or n_faces == 0:
            labels.append(np.full(n_faces, -1, dtype=np.int64))
            continue
        U0 = prototype_unaries(embeddings[s], centres)
        U = np.stack([U0[:, g].min(axis=1) for g in parts], axis=1)
        z, energies[s] = mrf.solve(s, U)
        labels.append(z.astype(np.int64))
        presence[s, np.unique(z)] = True
    return labels, presence, energies


def _merge_instance_stage(solve, E, C, fcs, evals, face_areas, info, *, merge_effect,
                          merge_area_ratio, merge_on):
    """Parts made of the prototypes that are instances of one part (:func:`merge_instances`).

    Parameters
    ----------
    solve : callable
        ``solve(parts)`` -> :func:`_solve_parts` output.
    E : list of N arrays (F_s, L')
    C : array (P0, L')
    fcs : list of N arrays (F_s, K_s)
    evals : sequence of N arrays (K_s,) or None
        Needed for the signatures; without them no merging.
    face_areas : sequence of N arrays (F_s,) or None
    info : dict
        Receives ``merge_effect`` and ``merge_area_ratio`` when merging is tried.
    merge_effect, merge_area_ratio, merge_on
        See :func:`cosegment`.

    Returns
    -------
    parts : list of lists of prototype indices
    per_cluster : :func:`_solve_parts` output with one label per prototype, or None
        The MRF segmentation the statistics were taken on (``merge_on="mrf"``).
    """
    singles = [[j] for j in range(len(C))]
    if not (evals is not None and merge_effect > 0 and len(C) > 1):
        return singles, None
    if merge_on == "mrf":
        per_cluster = solve(singles)
        assign = per_cluster[0]
    else:
        per_cluster = None
        assign = [np.argmax(E[s] @ C.T, axis=1) for s in range(len(E))]
    sig = [spectral_signature(fcs[s], evals[s]) for s in range(len(fcs))]
    parts, effect, ratio = merge_instances(assign, sig, face_areas, len(C),
                                           max_effect=merge_effect,
                                           max_area_ratio=merge_area_ratio)
    info["merge_effect"] = effect.round(4).tolist()
    info["merge_area_ratio"] = ratio.round(4).tolist()
    return parts, per_cluster


def _merge_exclusive_stage(solve, parts, seg, mrf, info):
    """Merge the parts that are variants of one part (:func:`merge_exclusive_parts`).

    Parameters
    ----------
    solve : callable
        ``solve(parts)`` -> :func:`_solve_parts` output.
    parts : list of lists of prototype indices
    seg : :func:`_solve_parts` output for ``parts``
    mrf : _ShapeMRF
        Its adjacency and face areas.
    info : dict
        Receives ``exclusive_merges``.

    Returns
    -------
    parts, seg
        Unchanged when nothing merges, else the merged parts and their MRF solution.
    """
    roles = merge_exclusive_parts(seg[0], mrf.adjacency, mrf.face_areas)
    info["exclusive_merges"] = [g for g in roles if len(g) > 1]
    if len(roles) < len(parts):
        parts = [sorted(x for p in g for x in parts[p]) for g in roles]
        seg = solve(parts)
    return parts, seg
