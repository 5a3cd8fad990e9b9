"""Consistent refinement of a map network: a multi-shape ZoomOut on latent bases.

After (7)-(8) the network's maps ``X_ij = Y_j^+ Y_i`` are consistent but live in K = 30
eigenfunctions, and their point maps are only as sharp as 30 functions allow.  Consistent
ZoomOut (Huang, Ren, Ovsjanikov & Guibas 2020, "Consistent ZoomOut: efficient spectral map
synchronization") grows the functional spaces while keeping the network consistent.  One
step at size k of :func:`consistent_zoomout`:

1. **Point maps from the consistent maps.**  For every pair (i, j) of the pair graph the
   points of j get a point of i, ``T_ji(u) = argmin_v |e_j(u) - e_i(v)|``, where the
   embedding of shape i is ``e_i = Phi_i[:, :k] A_i`` with ``A_i = Y_i^+`` (k x M): the
   values of the M latent functions at its points (``conversion="latent"``, the
   synchronized embedding of the paper); or the pairwise ZoomOut rule ``T_ji(u) = argmin_v
   |Phi_j[u, :k] X_ij - Phi_i[v, :k]|`` (``conversion="pairwise"``).
2. **Functional maps one size up.**  ``C_ij = Phi_j[:, :k']^+ Phi_i[T_ji, :k']`` with
   ``k' = k + step`` (least squares on the points, :mod:`fmapflow.maps.zoomout`).
3. **Synchronization.**  The consistent latent basis of the C_ij: the ``M`` eigenvectors of
   smallest eigenvalue of the map-graph Laplacian ``W`` of ``sum_(i,j) w_ij |C_ij A_i -
   A_j|^2`` under ``sum_i A_i^T A_i = I`` (``M = k'``), and the new maps ``X_ij = A_j
   A_i^+``, i.e. ``Y_i = A_i^+``.  The pair weights ``w_ij`` shrink for pairs whose refitted
   map disagrees with the synchronized one (``1 / (1 + (r_ij / median r)^2)``, reweighted
   once per step), so that a wrong point map does not pull its neighbours.

4. **Orthogonal latent bases** (after the last step).  The M = k' eigenvectors of ``W``
   include directions that nearly vanish on some shapes (high-frequency functions their
   maps lose), so the ``A_i`` come out ill-conditioned (condition numbers 1e3-1e4 on
   SHREC'07 and COSEG at K = 60), and ``X_ij = A_j A_i^+`` amplifies whatever a function
   holds along them.  Every ``A_i`` is replaced by its orthogonal polar factor (the
   nearest orthogonal matrix, :func:`~fmapflow.network.linalg.polar_factor`): the maps
   become orthogonal, still exactly cycle-consistent (``Y_i^+ = Y_i^T``), their point maps
   by latent embeddings are unchanged within a point, and functions transfer much better
   (a geodesic bump carried by ``X_ij`` lands within 0.10 of the true image: SHREC'07
   human .58 -> .73, armadillo .44 -> .83; COSEG part indicators .67 -> .81;
   benchmarks/README.md).  Orthogonal maps are the isometric prior of the functional map
   literature: a run applies this step when its matcher assumes near-isometric shapes
   (:attr:`fmapflow.maps.matcher.Matcher.isometric`, spectral).  On 240 generated chairs
   (rigid) it cost the point maps 5.7 points within a group and 10 across.

Every step runs on a few hundred points per shape (``evecs`` are the eigenfunctions at
those points only), so the cost is independent of the mesh resolution: per step one
nearest-neighbour search per pair in M dimensions and one ``(N k') x (N k')``
eigendecomposition (its M lowest eigenpairs).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..errors import InputError
from ..log import get_logger
from ..maps.zoomout import nearest_rows
from .linalg import polar_factor

__all__ = ["RefineResult", "consistent_zoomout", "latent_pointmap", "refine_members",
           "refine_sizes", "synchronize"]

log = get_logger("fmapflow.network")

CONVERSIONS = ("latent", "pairwise")


@dataclass(frozen=True, eq=False)
class RefineResult:
    """Output of :func:`consistent_zoomout`.

    Attributes
    ----------
    Y : ndarray, shape (N, M, k_end)
        Latent maps ``Y_i`` at the final size (``X_ij = Y_j^+ Y_i``).
    Y_pinv : ndarray, shape (N, k_end, M)
        Their pseudo-inverses, the latent bases ``A_i``.
    sizes : list of int
        Functional-space size after every step (the last is ``k_end``).
    residuals : list of float
        Per step, the weighted mean relative disagreement ``|C_ij A_i - A_j| / |A_j|``
        of the refitted maps with the synchronized network.
    time : float
        Wall-clock seconds.
    """

    Y: np.ndarray
    Y_pinv: np.ndarray
    sizes: list
    residuals: list
    time: float

    @property
    def K(self) -> int:
        return int(self.Y.shape[2])

    @property
    def latent_dim(self) -> int:
        return int(self.Y.shape[1])


def refine_sizes(k0: int, k_end: int, step: int) -> list[int]:
    """Sizes visited by the refinement: ``k0 + step, k0 + 2 step, ..., k_end``."""
    if k_end <= k0:
        return []
    if step < 1:
        raise InputError(f"refinement step must be >= 1, got {step}")
    out = list(range(k0 + step, k_end, step))
    return out + [k_end]


def _check(evecs, Y, Y_pinv, pairs, k_end):
    N = len(evecs)
    Y = np.asarray(Y, dtype=np.float64)
    Y_pinv = np.asarray(Y_pinv, dtype=np.float64)
    if Y.ndim != 3 or Y.shape[0] != N or Y_pinv.shape != (N, Y.shape[2], Y.shape[1]):
        raise InputError(f"Y {Y.shape} / Y_pinv {Y_pinv.shape} do not fit {N} shapes: "
                         "expected (N, L, K) and (N, K, L)")
    for i, e in enumerate(evecs):
        if e.ndim != 2 or e.shape[1] < k_end or e.shape[0] < 1:
            raise InputError(f"evecs[{i}] is {e.shape}: the refinement to K = {k_end} needs "
                             f"(n_points, >= {k_end}) eigenfunction values")
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0 or pairs.min() < 0 or pairs.max() >= N or np.any(pairs[:, 0] ==
                                                                       pairs[:, 1]):
        raise InputError(f"pairs must be distinct ordered shape pairs in 0..{N - 1}")
    return Y, Y_pinv, pairs


def synchronize(C: np.ndarray, pairs: np.ndarray, N: int, M: int, *,
                weights: np.ndarray | None = None) -> np.ndarray:
    """Consistent latent bases of pairwise maps: the M lowest eigenvectors of the map graph.

    Minimizes ``sum_p w_p |C_p A_i - A_j|_F^2`` over ``A = (A_1; ...; A_N)`` with ``A^T A
    = I``, for ``C_p = X_ij`` (k, k) on pair ``p = (i, j)``.  For exactly consistent maps
    of a connected graph the minimum is 0 and ``A_j = C_ij A_i``.

    Parameters
    ----------
    C : ndarray, shape (P, k, k)
    pairs : ndarray, shape (P, 2)
    N, M : int
        Shapes, and latent functions (``M <= N k``).
    weights : ndarray, shape (P,), optional

    Returns
    -------
    ndarray, shape (N, k, M)
        ``A_i``: the latent functions' coefficients on shape i.
    """
    P, k, _ = C.shape
    w = np.ones(P) if weights is None else np.asarray(weights, dtype=np.float64)
    W = np.zeros((N * k, N * k))
    I = np.eye(k)
    for p, (i, j) in enumerate(pairs):
        Cp = w[p] * C[p]
        si, sj = slice(i * k, (i + 1) * k), slice(j * k, (j + 1) * k)
        W[si, si] += Cp.T @ C[p]
        W[sj, sj] += w[p] * I
        W[si, sj] -= Cp.T
        W[sj, si] -= Cp
    vals, vecs = scipy.linalg.eigh(W, subset_by_index=[0, M - 1])
    return vecs.reshape(N, k, M)


def latent_pointmap(evecs_src: np.ndarray, Y_pinv_src: np.ndarray, evecs_tgt: np.ndarray,
                    Y_pinv_tgt: np.ndarray) -> np.ndarray:
    """Point map source -> target of a consistent network by its latent embeddings.

    Every point gets the values of the latent functions there, ``Phi_i Y_i^+`` (n_i, L);
    a source point maps to the target point with the nearest values.

    Parameters
    ----------
    evecs_src : ndarray, shape (n_src, >= K_src)
        Source eigenfunctions at the points to map.
    Y_pinv_src : ndarray, shape (K_src, L)
    evecs_tgt : ndarray, shape (n_tgt, >= K_tgt)
    Y_pinv_tgt : ndarray, shape (K_tgt, L)

    Returns
    -------
    ndarray of int64, shape (n_src,)
        Target point (row of ``evecs_tgt``) of every source point.
    """
    ks, kt = Y_pinv_src.shape[0], Y_pinv_tgt.shape[0]
    return nearest_rows(np.asarray(evecs_src)[:, :ks] @ Y_pinv_src,
                        np.asarray(evecs_tgt)[:, :kt] @ Y_pinv_tgt)


def align_gauge(A: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``A Q`` with the orthogonal ``Q`` (M x M) that brings the latent functions of ``A``
    closest to those of ``target`` (orthogonal Procrustes).

    The maps ``A_j A_i^+`` do not change under a common right factor, so the latent basis
    of a synchronization is only defined up to a rotation: the eigenvectors of a nearly
    degenerate null space come out mixed.  The applications read the latent functions
    themselves (co-segmentation clusters them, shape differences compare them), so the
    refined basis is rotated to the one it refines.

    Parameters
    ----------
    A : ndarray, shape (R, M)
        Stacked latent bases (rows: shapes' coefficients).
    target : ndarray, shape (R, L)
        The same rows of the reference basis (``L <= M``; zero-padded to M).

    Returns
    -------
    ndarray, shape (R, M)
        ``c A Q``, with the common scale c of ``target`` (maps do not see it either).
    """
    M = A.shape[1]
    T = np.zeros((A.shape[0], M))
    L = min(M, target.shape[1])
    T[:, :L] = target[:, :L]
    U, _, Vt = np.linalg.svd(A.T @ T)
    scale = np.linalg.norm(T) / max(np.linalg.norm(A), 1e-300)
    return scale * (A @ (U @ Vt))


def _point_maps(E: list[np.ndarray], pairs: np.ndarray) -> list[np.ndarray]:
    """``T_ji`` for every pair (i, j): nearest row of ``E[i]`` for every row of ``E[j]``."""
    return [nearest_rows(E[j], E[i]) for i, j in pairs]


def consistent_zoomout(
    evecs: Sequence[np.ndarray],
    Y: np.ndarray,
    Y_pinv: np.ndarray,
    pairs: np.ndarray,
    *,
    k_end: int = 60,
    step: int = 10,
    conversion: str = "latent",
    reweight: bool = True,
    sizes: Sequence[int] | None = None,
    orthogonal: bool = True,
) -> RefineResult:
    """Refine a consistent map network to ``k_end`` eigenfunctions per shape (see module).

    Parameters
    ----------
    evecs : sequence of ndarray, each (n_i, >= k_end)
        Eigenfunction values at the refinement points of every shape (e.g. a few hundred
        farthest-point samples); the least-squares fits treat the points as a uniform
        quadrature.
    Y, Y_pinv : ndarray, shapes (N, L, K0) and (N, K0, L)
        The network to refine (e.g. :func:`fmapflow.network.solve.solve_single_level`'s).
    pairs : array_like of int, shape (P, 2)
        Ordered pairs (i, j) whose point maps drive the refinement (the pair graph).
    k_end : int
        Final functional-space size (``> K0``; ``<= K0`` returns the network unchanged).
    step : int
        Size increment per step (ZoomOut's).
    conversion : {"latent", "pairwise"}
        Point maps from the synchronized embeddings, or pair by pair (see module).
    reweight : bool
        Down-weight pairs that disagree with the synchronized maps (see module).
    sizes : sequence of int, optional
        The sizes of the steps, instead of :func:`refine_sizes` ``(K0, k_end, step)``
        (a size may repeat: another step at the same size).
    orthogonal : bool
        Replace the final latent bases by their orthogonal polar factors (step 4 of the
        module docstring); False keeps the synchronization's bases (for comparison).

    Returns
    -------
    RefineResult
    """
    if conversion not in CONVERSIONS:
        raise InputError(f"conversion must be one of {CONVERSIONS}, got {conversion!r}")
    t0 = time.perf_counter()
    evecs = [np.asarray(e, dtype=np.float64) for e in evecs]
    k0 = np.shape(Y)[-1]
    schedule = refine_sizes(k0, k_end, step) if sizes is None else [int(s) for s in sizes]
    Y, Yp, pairs = _check(evecs, Y, Y_pinv, pairs, max(schedule, default=k0))
    N, k = len(evecs), k0
    Yp0 = Yp
    sizes, residuals = [], []
    for k_next in schedule:
        if conversion == "latent":
            E = [evecs[i][:, :k] @ Yp[i] for i in range(N)]
            T = _point_maps(E, pairs)
        else:
            T = [nearest_rows(evecs[j][:, :k] @ (Yp[j] @ Y[i]), evecs[i][:, :k])
                 for i, j in pairs]
        pinvs = [np.linalg.pinv(e[:, :k_next]) for e in evecs]
        C = np.stack([pinvs[j] @ evecs[i][T[p], :k_next] for p, (i, j) in enumerate(pairs)])
        w = np.ones(len(pairs))
        A = synchronize(C, pairs, N, k_next, weights=w)
        r = _disagreement(C, A, pairs)
        if reweight:
            w = _pair_weights(r)
            A = synchronize(C, pairs, N, k_next, weights=w)
            r = _disagreement(C, A, pairs)
        k = k_next
        Yp = A
        Y = np.stack([np.linalg.pinv(a, rcond=1e-6) for a in A])
        sizes.append(k)
        residuals.append(float(np.sum(w * r) / np.sum(w)))
        log.debug("consistent zoomout: K=%d, disagreement %.3f", k, residuals[-1])
    if sizes:
        if orthogonal:
            Yp = polar_factor(Yp)  # step 4 (module docstring)
        # in the gauge of the network it refines (padded with zeros beyond K0): a common
        # rotation and scale, so the bases stay orthogonal up to that scale
        ref = np.zeros((N, k, Yp0.shape[2]))
        ref[:, : Yp0.shape[1]] = Yp0
        Yp = align_gauge(Yp.reshape(N * k, -1), ref.reshape(N * k, -1)).reshape(N, k, -1)
        Y = np.stack([np.linalg.pinv(a, rcond=1e-6) for a in Yp])
    return RefineResult(Y=Y, Y_pinv=Yp, sizes=sizes, residuals=residuals,
                        time=time.perf_counter() - t0)


def _pair_weights(r: np.ndarray) -> np.ndarray:
    """``1 / (1 + (r / median r)^2)``: pairs that disagree with the synchronized maps count
    less (both refinements reweight this way)."""
    return 1.0 / (1.0 + (r / max(float(np.median(r)), 1e-12)) ** 2)


def _disagreement(C: np.ndarray, A: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``|C_ij A_i - A_j|_F / |A_j|_F`` for every pair."""
    i, j = pairs[:, 0], pairs[:, 1]
    num = np.linalg.norm(np.einsum("pab,pbm->pam", C, A[i]) - A[j], axis=(1, 2))
    return num / np.maximum(np.linalg.norm(A[j], axis=(1, 2)), 1e-300)


def refine_members(
    evecs: Sequence[np.ndarray],
    Y_pinv: Sequence[np.ndarray],
    owner: np.ndarray,
    member_pinv: np.ndarray,
    pairs: np.ndarray,
    *,
    latent_dim: int,
    rounds: int = 2,
    reweight: bool = True,
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Consistent refinement of an upper level: re-synchronize member latent spaces through
    their representative shapes.

    At an upper level the members are latent spaces of groups, each already consistent
    within itself.  A representative shape a of member k has the latent basis ``A_a =
    Y_a^+ B_k`` (K x M), where ``Y_a^+`` (K, L_k) is its map into member k's latent space
    and ``B_k`` (L_k, M) is member k's unknown map into the group's latent space.  Each
    round takes point maps between representatives of different members from the current
    bases (latent embeddings ``Phi_a A_a``), refits their functional maps ``C_ab`` and
    minimizes ``sum w_ab |C_ab Y_a^+ B_k - Y_b^+ B_h|^2`` under ``sum_a A_a^T A_a = I`` (a
    generalized eigenproblem of size ``sum_k L_k``): :func:`synchronize` with the maps
    within every member held fixed, so that they pass through the group unchanged.

    Parameters
    ----------
    evecs : sequence of ndarray, each (n_a, >= K_a)
        Eigenfunctions of the representatives at their refinement points.
    Y_pinv : sequence of ndarray, each (K_a, L_k)
        ``Y_a^+``: representative a's composed map from its member's latent space.
    owner : ndarray of int, shape (R,)
        Member of every representative.
    member_pinv : ndarray, shape (n, Lmax, L)
        The current ``B_k`` (e.g. the pseudo-inverses of (8)'s ``Ybar_k``), zero beyond
        row ``L_k``.
    pairs : ndarray, shape (P, 2)
        Representative pairs (a, b) of different members.
    latent_dim : int
        M, the group's latent dimension after the refinement.
    rounds : int
        Point maps -> fit -> synchronization rounds.

    Returns
    -------
    Ybar : ndarray, shape (n, M, Lmax)
    Ybar_pinv : ndarray, shape (n, Lmax, M)
    residuals : list of float
        Weighted mean disagreement of every round.
    """
    owner = np.asarray(owner, dtype=np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    n, Lmax, _ = member_pinv.shape
    dims = [int(y.shape[1]) for y in Y_pinv]
    L = np.zeros(n, dtype=np.int64)
    for a, k in enumerate(owner):
        L[k] = dims[a]
    off = np.concatenate([[0], np.cumsum(L)])
    B = [np.asarray(member_pinv[k][: L[k]], dtype=np.float64) for k in range(n)]
    G = np.zeros((off[-1], off[-1]))
    for a, k in enumerate(owner):
        G[off[k]:off[k + 1], off[k]:off[k + 1]] += Y_pinv[a].T @ Y_pinv[a]
    G += 1e-9 * np.trace(G) / max(len(G), 1) * np.eye(len(G))
    residuals = []
    for _ in range(rounds):
        emb = [evecs[a][:, : Y_pinv[a].shape[0]] @ (Y_pinv[a] @ B[owner[a]])
               for a in range(len(owner))]
        T = _point_maps(emb, pairs)
        pinvs = {b: np.linalg.pinv(evecs[b][:, : Y_pinv[b].shape[0]]) for b in
                 set(pairs[:, 1].tolist())}
        P = [pinvs[b] @ evecs[a][T[p], : Y_pinv[a].shape[0]] @ Y_pinv[a]
             for p, (a, b) in enumerate(pairs)]  # C_ab Y_a^+ (K_b, L_k)
        w = np.ones(len(pairs))
        for _pass in range(2 if reweight else 1):
            W = np.zeros_like(G)
            for p, (a, b) in enumerate(pairs):
                k, h = owner[a], owner[b]
                sk, sh = slice(off[k], off[k + 1]), slice(off[h], off[h + 1])
                Q = Y_pinv[b]
                W[sk, sk] += w[p] * P[p].T @ P[p]
                W[sh, sh] += w[p] * Q.T @ Q
                W[sk, sh] -= w[p] * P[p].T @ Q
                W[sh, sk] -= w[p] * Q.T @ P[p]
            _, V = scipy.linalg.eigh(W, G, subset_by_index=[0, latent_dim - 1])
            B = [V[off[k]:off[k + 1]] for k in range(n)]
            r = np.array([
                np.linalg.norm(P[p] @ B[owner[a]] - Y_pinv[b] @ B[owner[b]])
                / max(np.linalg.norm(Y_pinv[b] @ B[owner[b]]), 1e-300)
                for p, (a, b) in enumerate(pairs)])
            if reweight:
                w = _pair_weights(r)
        residuals.append(float(np.sum(w * r) / np.sum(w)))
    # in the gauge of the group's (8) basis: one rotation for all members (see align_gauge)
    B0 = [np.asarray(member_pinv[k][: L[k]], dtype=np.float64) for k in range(n)]
    A = np.concatenate([Y_pinv[a] @ B[owner[a]] for a in range(len(owner))])
    ref = np.concatenate([Y_pinv[a] @ B0[owner[a]] for a in range(len(owner))])
    Q = np.linalg.lstsq(A, align_gauge(A, ref), rcond=None)[0]
    B = [b @ Q for b in B]
    Yp = np.zeros((n, Lmax, latent_dim))
    Ybar = np.zeros((n, latent_dim, Lmax))
    for k in range(n):
        Yp[k, : L[k]] = B[k]
        Ybar[k, :, : L[k]] = np.linalg.pinv(B[k], rcond=1e-6)
    return Ybar, Yp, residuals
