"""Evaluation metrics of the paper's section 4.1 and Table 1 (pure numpy / scipy).

* Point-based maps: the Kim, Lipman, Funkhouser 2011 protocol -- geodesic error of each
  mapped ground-truth point, normalized by sqrt(target area), summarized by the fraction of
  points below thresholds in [0, 0.25] (:func:`correspondence_errors`, :func:`kim_curve`).
* Segment-based maps: the alignment error of eq. (13) in coefficient space
  (:func:`segment_alignment_error`).
* Co-segmentation: fraction of area labelled right after the best one-to-one label
  matching, the Table 1 measure (:func:`coseg_accuracy`).
* Comparison with human segmentations: Rand index (:func:`rand_index`; the Chen et al. 2009
  benchmark plots ``1 - RI``, :func:`rand_index_error`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = [
    "coseg_label_matching",
    "KIM_THRESHOLDS",
    "kim_curve",
    "correspondence_errors",
    "symmetric_correspondence_errors",
    "segment_alignment_error",
    "coseg_accuracy",
    "rand_index",
    "rand_index_error",
]

#: Thresholds of the Kim et al. 2011 curves: 0 to 0.25 (in units of sqrt(area)), step 0.01.
KIM_THRESHOLDS = np.linspace(0.0, 0.25, 26)
KIM_THRESHOLDS.setflags(write=False)


def kim_curve(errors, thresholds=KIM_THRESHOLDS) -> np.ndarray:
    """Fraction of errors at or below each threshold (Kim et al. 2011 curves).

    Parameters
    ----------
    errors : array_like, any shape
        Normalized geodesic errors (e.g. from :func:`correspondence_errors`, pooled over
        all ordered pairs of a class).  NaN or inf (a point mapped to an unreachable
        component) counts as above every threshold.
    thresholds : array_like, shape (T,)
        Default: 0, 0.01, ..., 0.25.

    Returns
    -------
    ndarray, shape (T,)
        Non-decreasing in the threshold when thresholds are sorted; 0 for no errors.
    """
    e = np.asarray(errors, dtype=float).ravel()
    t = np.asarray(thresholds, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"thresholds must be 1-D, got shape {t.shape}")
    if e.size == 0:
        return np.zeros(t.shape)
    finite = np.sort(e[np.isfinite(e)])
    # Count of errors <= t for every t at once; non-finite errors never count.
    return np.searchsorted(finite, t, side="right") / e.size


def _check_rows(pred, true, rows, area):
    pred = np.asarray(pred)
    true = np.asarray(true)
    D = np.asarray(rows, dtype=float)
    if pred.ndim != 1 or true.shape != pred.shape:
        raise ValueError(f"pred {pred.shape} and true {true.shape} must be equal-length 1-D")
    for name, a in (("pred_vertices", pred), ("true_vertices", true)):
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{name} must hold integer vertex indices, got {a.dtype}")
    if D.ndim != 2 or D.shape[0] != pred.shape[0]:
        raise ValueError(
            f"geodesic_rows must be (k, n) with k = {pred.shape[0]} points, got {D.shape}"
        )
    n = D.shape[1]
    for name, a in (("pred_vertices", pred), ("true_vertices", true)):
        if a.size and (a.min() < 0 or a.max() >= n):
            raise ValueError(f"{name} must lie in 0..{n - 1} (the target's vertices)")
    if not np.isfinite(area) or area <= 0:
        raise ValueError(f"area must be positive, got {area}")
    pred, true = pred.astype(np.int64), true.astype(np.int64)
    k = np.arange(pred.shape[0])
    # Row k must be the distances *from* true_vertices[k]: catches swapped or reordered rows.
    at_source = D[k, true]
    scale = np.where(np.isfinite(D), np.abs(D), 0.0).max(axis=1, initial=0.0)
    off = ~(np.abs(at_source) <= 1e-6 * np.maximum(scale, 1e-300))
    if off.any():
        bad = int(np.flatnonzero(off)[0])
        raise ValueError(
            f"geodesic_rows[{bad}] is not 0 at true_vertices[{bad}] = {true[bad]}: rows must "
            "hold distances from the ground-truth target vertices, in the same order"
        )
    return pred, true, D, k


def correspondence_errors(pred_vertices, true_vertices, geodesic_rows, area) -> np.ndarray:
    """Normalized geodesic errors of mapped points (Kim et al. 2011 protocol, section 4.1).

    Parameters
    ----------
    pred_vertices : array_like of int, shape (k,)
        Image on the target shape of each ground-truth source point (0-based vertices).
    true_vertices : array_like of int, shape (k,)
        Ground-truth target vertex of each point.
    geodesic_rows : ndarray, shape (k, n)
        Row p: geodesic distances on the target from ``true_vertices[p]`` to all n target
        vertices (e.g. :func:`fmapflow.evaluation.geodesic.geodesic_distances` with
        ``sources=true_vertices``).  Checked to be 0 at ``true_vertices[p]``.
    area : float
        Surface area of the target.

    Returns
    -------
    ndarray, shape (k,)
        ``d(pred_p, true_p) / sqrt(area)``.  A left/right flip is an error, as in the
        paper's protocol (see :func:`symmetric_correspondence_errors` for diagnostics).
    """
    pred, true, D, k = _check_rows(pred_vertices, true_vertices, geodesic_rows, area)
    return D[k, pred] / np.sqrt(area)


def symmetric_correspondence_errors(
    pred_vertices, true_vertices, geodesic_rows, area, sym_pairs
) -> np.ndarray:
    """Symmetry-aware errors: the smaller of the error and the error to the mirror point.

    For diagnostics only (how much of the error is left/right flips); the paper's protocol
    counts a flip as an error (:func:`correspondence_errors`).

    Parameters
    ----------
    pred_vertices, true_vertices, geodesic_rows, area
        As in :func:`correspondence_errors`; the k rows must cover every point that
        appears in ``sym_pairs`` (row p = ground-truth point p).
    sym_pairs : array_like of int, shape (q, 2)
        Row indices ``(p, p')`` of mirror-image points (each point in at most one pair);
        points in no pair have no alternative.

    Returns
    -------
    ndarray, shape (k,)
        ``min(d(pred_p, true_p), d(pred_p, true_p')) / sqrt(area)``.
    """
    pred, true, D, k = _check_rows(pred_vertices, true_vertices, geodesic_rows, area)
    S = np.asarray(sym_pairs)
    if S.size == 0:
        S = np.zeros((0, 2), dtype=np.int64)
    if S.ndim != 2 or S.shape[1] != 2 or not np.issubdtype(S.dtype, np.integer):
        raise ValueError(f"sym_pairs must be an integer (q, 2) array, got {S.shape} {S.dtype}")
    if S.size and (S.min() < 0 or S.max() >= pred.shape[0]):
        raise ValueError(f"sym_pairs must index points 0..{pred.shape[0] - 1}")
    mirror = k.copy()
    flat = S.ravel()
    if np.unique(flat).size != flat.size:
        raise ValueError("a point appears in more than one symmetric pair")
    mirror[S[:, 0]] = S[:, 1]
    mirror[S[:, 1]] = S[:, 0]
    return np.minimum(D[k, pred], D[mirror, pred]) / np.sqrt(area)


def segment_alignment_error(X, f_src, f_tgt, *, gram=None) -> np.ndarray:
    """Alignment error of eq. (13) between a functional map and segment correspondences.

    With ``f_s''`` the image of the source segment's (projected) indicator, ``X f_s``:

    ``e = 1 - <f_s', f_s''> / (<f_s', f_s'>^(1/2) <f_s'', f_s''>^(1/2))``.

    Inner products are taken in coefficient space: for a basis orthonormal in the mass
    inner product (the Laplacian eigenbases of section 2.1) this equals the L2 inner
    product of the projected functions.  Pass ``gram`` for another basis.

    Parameters
    ----------
    X : ndarray, shape (K_j, K_i)
        Functional map F_i -> F_j.
    f_src : ndarray, shape (K_i, S) or (K_i,)
        Coefficients of the source segment indicators (one column per correspondence).
    f_tgt : ndarray, shape (K_j, S) or (K_j,)
        Coefficients of the corresponding ground-truth target segment indicators.
    gram : ndarray, shape (K_j, K_j), optional
        Gram matrix ``Phi_j^T M_j Phi_j`` of the target basis (default identity).

    Returns
    -------
    ndarray, shape (S,) (or a float for 1-D input)
        Errors in [0, 2]: 0 for a perfect alignment, 1 for orthogonal functions.  A segment
        mapped to the zero function (or a zero target indicator) gets 1: no alignment.
    """
    X = np.asarray(X, dtype=float)
    a = np.asarray(f_src, dtype=float)
    b = np.asarray(f_tgt, dtype=float)
    single = a.ndim == 1
    if single:
        a = a[:, None]
        if b.ndim == 1:
            b = b[:, None]
    if X.ndim != 2 or a.ndim != 2 or b.ndim != 2:
        raise ValueError(f"X {X.shape}, f_src {a.shape}, f_tgt {b.shape}: wrong dimensions")
    if X.shape[1] != a.shape[0] or X.shape[0] != b.shape[0] or a.shape[1] != b.shape[1]:
        raise ValueError(
            f"X {X.shape} maps (K_i, S) = {a.shape} to (K_j, S); f_tgt has shape {b.shape}"
        )
    img = X @ a
    G = np.eye(X.shape[0]) if gram is None else np.asarray(gram, dtype=float)
    if G.shape != (X.shape[0], X.shape[0]):
        raise ValueError(f"gram must be ({X.shape[0]}, {X.shape[0]}), got {G.shape}")
    Gb = G @ b
    num = np.einsum("ks,ks->s", Gb, img)
    nb = np.sqrt(np.maximum(np.einsum("ks,ks->s", Gb, b), 0.0))
    ni = np.sqrt(np.maximum(np.einsum("ks,ks->s", G @ img, img), 0.0))
    den = nb * ni
    ok = den > 1e-300
    cos = np.zeros_like(num)
    cos[ok] = num[ok] / den[ok]
    err = 1.0 - np.clip(cos, -1.0, 1.0)
    return float(err[0]) if single else err


def _label_codes(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    values, codes = np.unique(labels, return_inverse=True)
    return values, codes.ravel()


def coseg_accuracy(
    pred_labels_list: Sequence,
    true_labels_list: Sequence,
    face_areas_list: Sequence | None,
    *,
    per_shape: bool = False,
) -> float:
    """Co-segmentation accuracy: fraction of area labelled right after label matching.

    The paper's Table 1 measure.  Predicted labels are matched one-to-one to ground-truth
    labels by maximizing the matched area (Hungarian algorithm on the area-overlap matrix,
    ``scipy.optimize.linear_sum_assignment``); predicted labels left unmatched (more
    predicted than true labels) count as wrong.

    Parameters
    ----------
    pred_labels_list : sequence of N int arrays, shape (F_s,)
        Predicted label of each face of shape s (any integers).
    true_labels_list : sequence of N int arrays, shape (F_s,)
        Ground-truth labels (consistent across shapes, e.g. COSEG's 1-3).
    face_areas_list : sequence of N float arrays (F_s,), or None
        Face areas (None: every face weighs the same).  Each shape's total is normalized to
        1, so every shape counts equally whatever its scale or resolution.
    per_shape : bool
        False (default): one matching for the whole collection, since co-segmentation
        labels are meant to be consistent across shapes.  True: a separate matching per
        shape (never lower; it forgives inconsistent labels).

    Returns
    -------
    float
        Mean over shapes of the correctly-labelled area fraction, in [0, 1].
    """
    N = len(pred_labels_list)
    if len(true_labels_list) != N or (face_areas_list is not None and len(face_areas_list) != N):
        raise ValueError("pred_labels_list, true_labels_list and face_areas_list differ in length")
    if N == 0:
        raise ValueError("no shapes given")
    preds, trues, weights = [], [], []
    for s in range(N):
        p = np.asarray(pred_labels_list[s]).ravel()
        t = np.asarray(true_labels_list[s]).ravel()
        if p.shape != t.shape:
            raise ValueError(f"shape {s}: {p.size} predicted labels but {t.size} true labels")
        w = (
            np.ones(p.size)
            if face_areas_list is None
            else np.asarray(face_areas_list[s], dtype=float).ravel()
        )
        if w.shape != p.shape:
            raise ValueError(f"shape {s}: {w.size} face areas for {p.size} faces")
        if np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError(f"shape {s}: face areas must be finite, >= 0, with positive sum")
        preds.append(p)
        trues.append(t)
        weights.append(w / w.sum())

    if per_shape:
        return float(np.mean([_matched_fraction([p], [t], [w]) for p, t, w in zip(
            preds, trues, weights, strict=True)]))
    return _matched_fraction(preds, trues, weights) / N


def coseg_label_matching(
    pred_labels_list: Sequence, true_labels_list: Sequence, face_areas_list: Sequence
) -> tuple[dict[int, int], np.ndarray, np.ndarray, np.ndarray]:
    """The collection-wide one-to-one label matching of :func:`coseg_accuracy`.

    Returns
    -------
    match : dict
        Predicted label -> matched true label (unmatched predicted labels are absent).
    W : ndarray, shape (n_pred, n_true)
        Area overlap (each shape's area normalized to 1) of predicted and true labels.
    pred_values, true_values : ndarray
        The labels of W's rows and columns.
    """
    weights = [np.asarray(a, dtype=float).ravel() / np.sum(a) for a in face_areas_list]
    pv, pc = _label_codes(np.concatenate([np.asarray(p).ravel() for p in pred_labels_list]))
    tv, tc = _label_codes(np.concatenate([np.asarray(t).ravel() for t in true_labels_list]))
    W = np.zeros((pv.size, tv.size))
    np.add.at(W, (pc, tc), np.concatenate(weights))
    r, c = linear_sum_assignment(W, maximize=True)
    return {int(pv[i]): int(tv[j]) for i, j in zip(r, c, strict=True)}, W, pv, tv


def _matched_fraction(preds, trues, weights) -> float:
    match, W, pv, tv = coseg_label_matching(preds, trues, weights)
    row = {int(v): k for k, v in enumerate(pv)}
    col = {int(v): k for k, v in enumerate(tv)}
    return float(sum(W[row[a], col[b]] for a, b in match.items()))


def _contingency(a, b, weights):
    a = np.asarray(a).ravel()
    b = np.asarray(b).ravel()
    if a.shape != b.shape:
        raise ValueError(f"label arrays differ in length: {a.size} vs {b.size}")
    if a.size == 0:
        raise ValueError("empty label arrays")
    w = np.ones(a.size) if weights is None else np.asarray(weights, dtype=float).ravel()
    if w.shape != a.shape:
        raise ValueError(f"{w.size} weights for {a.size} elements")
    if np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
        raise ValueError("weights must be finite, >= 0, with positive sum")
    _, ac = _label_codes(a)
    _, bc = _label_codes(b)
    # Sparse contingency table via unique (label_a, label_b) codes: O(n log n), no n^2 pairs.
    key = ac.astype(np.int64) * (int(bc.max()) + 1) + bc
    _, kc = np.unique(key, return_inverse=True)
    n_ab = np.bincount(kc.ravel(), weights=w)
    n_a = np.bincount(ac, weights=w)
    n_b = np.bincount(bc, weights=w)
    return n_ab, n_a, n_b, w


def rand_index(labels_a, labels_b, weights=None) -> float:
    """Rand index RI between two labellings (1 = identical partitions).

    ``RI`` is the fraction of element pairs on which the two labellings agree (both "same
    segment" or both "different segments"); label values do not matter.  With weights
    (e.g. face areas) a pair (p, q) weighs ``w_p w_q``.  Computed from the contingency
    table in O(n log n).

    Parameters
    ----------
    labels_a, labels_b : array_like of int, shape (n,)
    weights : array_like, shape (n,), optional

    Returns
    -------
    float
        RI in [0, 1].  Note: the Chen et al. 2009 benchmark reports the *error*
        ``1 - RI`` under the name "Rand Index"; use :func:`rand_index_error` for that.
    """
    n_ab, n_a, n_b, w = _contingency(labels_a, labels_b, weights)
    total = w.sum()
    self_pairs = np.dot(w, w)
    # Unordered pairs of distinct elements, weighted: (sum^2 - sum of squares) / 2.
    pairs = 0.5 * (total * total - self_pairs)
    if pairs <= 0:
        return 1.0
    same_ab = 0.5 * (np.dot(n_ab, n_ab) - self_pairs)
    same_a = 0.5 * (np.dot(n_a, n_a) - self_pairs)
    same_b = 0.5 * (np.dot(n_b, n_b) - self_pairs)
    disagree = same_a + same_b - 2.0 * same_ab
    return float(np.clip(1.0 - disagree / pairs, 0.0, 1.0))


def rand_index_error(labels_a, labels_b, weights=None) -> float:
    """``1 - RI``: the "Rand Index" error plotted by Chen et al. 2009 (0 = identical)."""
    return 1.0 - rand_index(labels_a, labels_b, weights)
