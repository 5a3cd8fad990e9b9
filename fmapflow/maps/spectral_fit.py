"""The functional-map fit and refinement of the spectral matcher.

The energy (descriptor preservation, Laplacian commutativity, orientation) and its two
solvers, the linear least-squares fit (:func:`fit_fmap`) and the orthogonal
majorize-minimize iterations (:func:`orthogonal_refine`); :func:`orientation_score`; and
:func:`fit_and_refine`, one start of a pair map (fit, orthogonal refinement, ZoomOut).
The pipeline is described in :mod:`fmapflow.maps.spectral_match`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from .zoomout import nearest_rows, zoomout

if TYPE_CHECKING:  # annotations only: spectral_shape imports this module
    from .spectral_shape import SpectralShape

__all__ = [
    "laplacian_mask",
    "fit_fmap",
    "orthogonal_refine",
    "orientation_score",
    "fit_and_refine",
]


def laplacian_mask(evals_src: np.ndarray, evals_dst: np.ndarray) -> np.ndarray:
    """Laplacian-commutativity weights ``((lambda_src_i - lambda_dst_j) / lambda_max)^2``.

    ``sum_ij mask_ij P_ij^2 = |Lambda_src P - P Lambda_dst|^2 / lambda_max^2`` for diagonal
    eigenvalue matrices; ``lambda_max`` is the largest eigenvalue of either shape.

    Parameters
    ----------
    evals_src, evals_dst : ndarray, shape (k,)

    Returns
    -------
    ndarray, shape (k, k)
    """
    ls = np.asarray(evals_src, dtype=np.float64)
    ld = np.asarray(evals_dst, dtype=np.float64)
    scale = max(float(ls[-1]), float(ld[-1]), 1e-12)
    return ((ls[:, None] - ld[None, :]) / scale) ** 2


def fit_fmap(
    desc_src: np.ndarray,
    desc_dst: np.ndarray,
    evals_src: np.ndarray,
    evals_dst: np.ndarray,
    *,
    ops_src: np.ndarray | None = None,
    ops_dst: np.ndarray | None = None,
    w_lap: float = 100.0,
    w_orient: float = 100.0,
    orient_sign: float = 1.0,
) -> np.ndarray:
    """Pull-back functional map from descriptors, Laplacian and orientation terms.

    Minimizes over P (k x k), the map taking target coefficients to source coefficients::

        |P B - A|^2 / |A|^2
        + w_lap * sum_ij mask_ij P_ij^2                      (see laplacian_mask)
        + w_orient * sum_f |P O_dst_f - s O_src_f P|^2 / sum_f |O_src_f|^2

    with A, B the descriptor coefficients of the source and target and s = ``orient_sign``
    (+1 orientation-preserving, -1 reversing).  Every term is normalized, so the weights
    are relative and shape-independent.  Without the orientation term the rows of P
    decouple into k independent ``k x k`` systems; with it the normal equations form one
    ``k^2 x k^2`` positive semi-definite system (``k = 20``: 400 unknowns, a millisecond or
    two; entries that no term pins down are set to zero, :func:`_solve_psd`).

    The orientation term is homogeneous in P, so a large weight also *shrinks* the blocks
    the descriptors do not pin down (on a symmetric shape: the antisymmetric
    eigenfunctions); the shrunk map still points the right way, and
    :func:`orthogonal_refine` restores its scale.

    Parameters
    ----------
    desc_src, desc_dst : ndarray, shape (k, d)
        Descriptor coefficients (same descriptors, same order).
    evals_src, evals_dst : ndarray, shape (>= k,)
    ops_src, ops_dst : ndarray, shape (n_ops, >= k, >= k), optional
        Orientation operators of corresponding descriptors.
    w_lap, w_orient : float
    orient_sign : float

    Returns
    -------
    P : ndarray, shape (k, k)
        ``X_{dst -> src}`` in the conventions' orientation.
    """
    A = np.asarray(desc_src, dtype=np.float64)
    B = np.asarray(desc_dst, dtype=np.float64)
    k = A.shape[0]
    lap = w_lap * laplacian_mask(evals_src[:k], evals_dst[:k])  # weight of every P_ij
    nA = max(float(np.sum(A * A)), 1e-300)
    BB = (B @ B.T) / nA
    rhs = (A @ B.T) / nA  # (k, k)
    use_orient = w_orient > 0 and ops_src is not None and ops_dst is not None
    if not use_orient:
        P = np.empty((k, k))
        for i in range(k):
            P[i] = _solve_psd(BB + np.diag(lap[i]), rhs[i])
        return P
    Os = np.asarray(ops_src, dtype=np.float64)[:, :k, :k]
    Od = np.asarray(ops_dst, dtype=np.float64)[:, :k, :k]
    return _fit_oriented(BB, rhs, lap, Os, Od, _orientation_cross(Os, Od), w_orient, orient_sign)


def _orientation_cross(Os: np.ndarray, Od: np.ndarray) -> np.ndarray:
    """``K + K^T`` with ``K = sum_f Os_f kron Od_f``, shape (k^2, k^2).

    Row-major ``vec(P)`` (index (i, j) -> i k + j): ``vec(P Od) = (I kron Od^T) p`` and
    ``vec(Os P) = (Os kron I) p``, so ``|P Od - s Os P|^2 = p^T H_o p`` with ``H_o = I kron
    (sum Od Od^T) + (sum Os^T Os) kron I - s (K + K^T)``; on orthogonal P only the cross
    term varies.
    """
    f, k = Os.shape[0], Os.shape[1]
    K = (Os.reshape(f, k * k).T @ Od.reshape(f, k * k)).reshape(k, k, k, k)
    K = np.ascontiguousarray(K.transpose(0, 2, 1, 3)).reshape(k * k, k * k)
    return K + K.T


def _fit_oriented(BB, rhs, lap, Os, Od, cross, w_orient, orient_sign):
    """The ``k^2 x k^2`` normal equations of :func:`fit_fmap` with the orientation term."""
    k, f = BB.shape[0], Os.shape[0]
    wo = w_orient / max(float(np.sum(Os * Os)), 1e-300)
    # Built in place on the 4-index view H4[i, j, l, m] (no np.kron temporaries).
    H = (-wo * float(orient_sign)) * cross
    Od_cols = Od.transpose(1, 0, 2).reshape(k, f * k)  # row j: Od_f[j, m] over (f, m)
    Os_rows = Os.reshape(f * k, k)  # column i: Os_f[m, i] over (f, m)
    right = BB + wo * (Od_cols @ Od_cols.T)  # acts on the column index of P
    left = wo * (Os_rows.T @ Os_rows)  # acts on the row index of P
    H4 = H.reshape(k, k, k, k)
    for i in range(k):
        H4[i, :, i, :] += right
        H4[:, i, :, i] += left
    H[np.diag_indices_from(H)] += lap.ravel()
    return _solve_psd(H, rhs.ravel()).reshape(k, k)


def _solve_psd(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``H^-1 b`` for a positive semi-definite H (normal equations).

    H is singular when the terms leave some entries of P free: few descriptors, and
    equal eigenvalues, which the Laplacian term does not penalize (a polygon soup's
    kNN basis has several near-zero ones).  Cholesky first; if it fails, a ridge of 1e-9
    times the mean diagonal sets the free entries to zero (the minimum-norm choice) and
    leaves the others as they are."""
    try:
        return scipy.linalg.cho_solve(scipy.linalg.cho_factor(H, check_finite=False), b,
                                      check_finite=False)
    except np.linalg.LinAlgError:
        ridge = 1e-9 * max(float(np.trace(H)) / max(len(H), 1), 1e-300)
        return scipy.linalg.solve(H + ridge * np.eye(len(H)), b, assume_a="sym")


def _polar(M: np.ndarray) -> np.ndarray:
    """Nearest orthogonal matrix (Frobenius): ``U V^T`` of the SVD."""
    U, _, Vt = np.linalg.svd(M)
    return U @ Vt


def orthogonal_refine(
    P: np.ndarray,
    desc_src: np.ndarray,
    desc_dst: np.ndarray,
    evals_src: np.ndarray,
    evals_dst: np.ndarray,
    *,
    ops_src: np.ndarray | None = None,
    ops_dst: np.ndarray | None = None,
    w_lap: float = 100.0,
    w_orient: float = 300.0,
    orient_sign: float = 1.0,
    n_iter: int = 20,
) -> np.ndarray:
    """Minimize the :func:`fit_fmap` energy over orthogonal maps (near-isometries).

    Orthogonality (area preservation) is the constraint the linear fit lacks: it stops the
    orientation term from shrinking the map.  On orthogonal P the descriptor and orientation
    terms are ``const - 2 tr(P^T G(P))`` for a gradient G linear in P, so a
    majorize-minimize (generalized power) iteration ``P <- polar(G(P) + c P)`` (c = the
    spectral norm of G, which makes each step an ascent step) decreases the energy
    monotonically.  Starts from ``polar(P)``; each iteration costs one ``k^2 x k^2``
    matrix-vector product (the orientation term in Kronecker form) and one ``k x k`` SVD.

    Parameters
    ----------
    P : ndarray, shape (>= k, >= k)
        Initial map (its leading ``k x k`` block, k = ``desc_src.shape[0]``).
    desc_src, desc_dst, evals_src, evals_dst, ops_src, ops_dst, w_lap, orient_sign
        As in :func:`fit_fmap`.
    w_orient : float
        Relative weight of the orientation term (no shrinkage here, so it can be larger).
    n_iter : int

    Returns
    -------
    ndarray, shape (k, k)
        Orthogonal.
    """
    A = np.asarray(desc_src, dtype=np.float64)
    B = np.asarray(desc_dst, dtype=np.float64)
    k = A.shape[0]
    nA = max(float(np.sum(A * A)), 1e-300)
    lin = 2.0 * (A @ B.T) / nA
    lap2 = 2.0 * w_lap * laplacian_mask(evals_src[:k], evals_dst[:k])
    cross = None
    if w_orient > 0 and ops_src is not None and ops_dst is not None:
        Os = np.asarray(ops_src, dtype=np.float64)[:, :k, :k]
        Od = np.asarray(ops_dst, dtype=np.float64)[:, :k, :k]
        cross = _orientation_cross(Os, Od)
        w_orient = w_orient / max(float(np.sum(Os * Os)), 1e-300)
    return _orthogonal_iterations(P, lin, lap2, cross, w_orient * orient_sign, n_iter)


def _orthogonal_iterations(P, lin, lap2, cross, w_cross, n_iter):
    """Generalized power iterations of :func:`orthogonal_refine` (``cross`` may be None)."""
    k = lin.shape[0]
    P = _polar(np.asarray(P, dtype=np.float64)[:k, :k])
    v = np.ones(k) / np.sqrt(k)
    for _ in range(n_iter):
        # Gradient of the maximized -energy/2: A B^T - mask * P + sum_f (Os P Od^T + Os^T P Od),
        # the last sum being (K + K^T) vec(P).
        G = lin - lap2 * P
        if cross is not None:
            G += (2.0 * w_cross) * (cross @ P.ravel()).reshape(k, k)
        # Shift by the spectral norm of G, estimated by two power steps warm-started from
        # the previous iteration (G changes little), instead of a second SVD.
        GtG = G.T @ G
        for _ in range(2):
            v = GtG @ v
            v /= max(float(np.linalg.norm(v)), 1e-300)
        shift = 1.05 * float(np.sqrt(max(v @ GtG @ v, 0.0)))
        P = _polar(G + shift * P)
    return P


def orientation_score(
    P: np.ndarray, ops_src: np.ndarray, ops_dst: np.ndarray, *, k: int | None = None
) -> float:
    """Relative orientation residual of a pull-back map (0 preserving, ~2 reversing).

    ``sum_f |P O_dst_f - O_src_f P|^2 / sum_f (|P O_dst_f|^2 + |O_src_f P|^2)`` on the
    leading ``k x k`` block.  For an orientation-preserving map the two products agree
    (0); for a reversing one they are opposite (2); a map that mixes both, or unrelated
    descriptors, gives about 1.  On SHREC'07 pairs it separates the ground-truth-like map
    from its mirror image in 97-100 % of the pairs, and it is the best landmark-free
    predictor of a map's accuracy we found (correlation -0.8 with the fraction of correct
    points).

    Parameters
    ----------
    P : ndarray, shape (>= k, >= k)
    ops_src, ops_dst : ndarray, shape (n_ops, >= k, >= k)
    k : int, optional
        Block size (default: the operators' size, capped by P).

    Returns
    -------
    float
    """
    kk = min(P.shape[0], P.shape[1], ops_src.shape[1]) if k is None else int(k)
    Pk = np.ascontiguousarray(P[:kk, :kk])
    a = np.matmul(Pk, ops_dst[:, :kk, :kk])  # (n_ops, kk, kk)
    b = np.matmul(ops_src[:, :kk, :kk], Pk)
    den = float(np.sum(a * a) + np.sum(b * b))
    return float(np.sum((a - b) ** 2) / den) if den > 0 else 1.0



def fit_and_refine(
    src: SpectralShape,
    dst: SpectralShape,
    *,
    k_init: int = 20,
    k_final: int = 50,
    step: int = 10,
    orientation: bool = True,
    orient_sign: float = 1.0,
    w_lap: float = 100.0,
    w_orient: float = 100.0,
    w_orient_refine: float = 300.0,
    n_orthogonal: int = 10,
    feature_weight: float = 2.0,
    refine: str | None = "zoomout",
) -> tuple[np.ndarray, np.ndarray]:
    """Fit, orthogonal refinement and ZoomOut for one start: ``(P, sub_map)``."""
    k0 = min(int(k_init), src.k_fit, dst.k_fit)
    k1 = min(int(k_final), src.k_max, dst.k_max)
    use_orient = orientation and src.ops is not None and dst.ops is not None
    A, B = src.desc[:k0], dst.desc[:k0]
    nA = max(float(np.sum(A * A)), 1e-300)
    rhs = (A @ B.T) / nA
    lap = w_lap * laplacian_mask(src.evals[:k0], dst.evals[:k0])
    cross, w_cross = None, 0.0
    if use_orient and w_orient > 0:
        # The Kronecker cross term is shared by the fit and the orthogonal iterations.
        Os, Od = src.ops[:, :k0, :k0], dst.ops[:, :k0, :k0]
        cross = _orientation_cross(Os, Od)
        P = _fit_oriented((B @ B.T) / nA, rhs, lap, Os, Od, cross, w_orient, orient_sign)
        w_cross = orient_sign * w_orient_refine / max(float(np.sum(Os * Os)), 1e-300)
    else:
        P = fit_fmap(A, B, src.evals, dst.evals, w_lap=w_lap)
    if n_orthogonal > 0:
        P = _orthogonal_iterations(
            P, 2.0 * rhs, 2.0 * lap, cross if w_orient_refine > 0 else None, w_cross,
            n_orthogonal,
        )
    Es, Ed = src.sub_evecs, dst.sub_evecs
    if refine == "zoomout" and k1 > k0:
        feats = {}
        if feature_weight > 0:
            feats = {
                "features_src": feature_weight * dst.sub_feat,
                "features_tgt": feature_weight * src.sub_feat,
            }
        # ZoomOut's "source" is our target: it refines the pull-back P (dst -> src).
        return zoomout(P, Ed, Es, k_end=k1, step=step, weights_tgt=src.sub_weights, **feats)
    return P, nearest_rows(Es[:, :k0] @ P, Ed[:, :k0])

