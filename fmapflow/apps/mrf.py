"""Potts MRF on a graph: alpha-expansion by exact s-t minimum cuts (paper eqs. 15, 17).

The energy of a labelling ``z`` of n nodes with L labels is

    E(z) = sum_p U[p, z_p] + sum_(p,q) w_pq [z_p != z_q]                          (15, 17)

with unaries ``U`` (n, L) and non-negative weights on the edges.  :mod:`fmapflow.apps.coseg`
solves it on the face graph of every shape; nothing here knows about faces.

Alpha-expansion (Boykov, Veksler, Zabih 2001) sweeps over the labels, each expansion move an
exact s-t minimum cut: by PyMaxflow (Boykov-Kolmogorov; a dependency of fmapflow, ~5x
faster on the co-segmentation MRFs of generated chairs: ``benchmarks/bench_libraries.py``)
or, where it cannot be imported, by
``scipy.sparse.csgraph.maximum_flow`` on capacities rounded to integers (2^30 scale; every
move is then checked on the true energy and rejected if it does not lower it).  The paper
uses TRW-S; for Potts pairwise terms alpha-expansion reaches a local minimum no expansion
move can improve, within a factor 2 of the global minimum (for unaries >= 0, which (16) is),
typically at the global minimum; ``tests/test_coseg.py`` checks both facts and each move's
exactness against brute force (:func:`brute_force_potts`).
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, maximum_flow

__all__ = ["potts_energy", "alpha_expansion", "brute_force_potts", "have_pymaxflow"]


def potts_energy(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, labels) -> float:
    """``sum_p unary[p, z_p] + sum_(p,q) w_pq [z_p != z_q]`` (eq. 15 with the Potts term 17).

    Parameters
    ----------
    unary : array (n, L)
    edges : int array (E, 2)
    weights : array (E,)
    labels : int array_like (n,)

    Returns
    -------
    float
    """
    z = np.asarray(labels, dtype=np.int64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    u = float(np.asarray(unary)[np.arange(len(z)), z].sum())
    return u + float(np.sum(np.asarray(weights, dtype=float)[z[e[:, 0]] != z[e[:, 1]]]))


def have_pymaxflow() -> bool:
    """Whether the PyMaxflow graph-cut library is importable."""
    try:  # optional dependency: imported only to probe for it
        import maxflow  # noqa: F401
    except ImportError:
        return False
    return True


def _mincut_pymaxflow(n, cost0, cost1, ei, ej, cap):
    """Binary minimum cut by PyMaxflow (Boykov-Kolmogorov).

    Parameters
    ----------
    n : int
        Number of nodes.
    cost0, cost1 : arrays (n,), >= 0
        Cost of node p taking x_p = 0 and x_p = 1.
    ei, ej : int arrays (E,)
        Directed pairs.
    cap : array (E,), >= 0
        Cost of ``x_i = 0, x_j = 1``.

    Returns
    -------
    bool array (n,)
        x minimizing ``sum_p cost_{x_p} + sum_e cap_e [x_i = 0, x_j = 1]``; True = 1.
    """
    import maxflow  # optional dependency: only this back-end needs it

    g = maxflow.Graph[float](n, len(ei))
    nodes = g.add_nodes(n)
    # t-edges: cut s->p (cost cost1) when p ends on the sink side (x=1)
    g.add_grid_tedges(nodes, cost1, cost0)
    if len(ei):
        g.add_edges(nodes[ei], nodes[ej], cap, np.zeros_like(cap))
    g.maxflow()
    return g.get_grid_segments(nodes).astype(bool)


def _mincut_scipy(n, cost0, cost1, ei, ej, cap):
    """The cut of :func:`_mincut_pymaxflow` by scipy's integer max-flow.

    Capacities are scaled to a total of 2^30 and rounded, so the cut is exact only up to
    that rounding (:func:`alpha_expansion` rejects moves that do not lower the energy).
    Same parameters and return value as :func:`_mincut_pymaxflow`.
    """
    s, t = n, n + 1
    rows = np.concatenate([np.full(n, s), np.arange(n), ei])
    cols = np.concatenate([np.arange(n), np.full(n, t), ej])
    vals = np.concatenate([cost1, cost0, cap]).astype(float)
    total = float(vals.sum())
    scale = (2.0**30) / total if total > 0 else 1.0
    iv = np.rint(vals * scale).astype(np.int64)
    keep = iv > 0
    C = sp.csr_matrix(
        (iv[keep].astype(np.int32), (rows[keep], cols[keep])), shape=(n + 2, n + 2)
    )
    C.sum_duplicates()
    F = maximum_flow(C, s, t, method="dinic").flow
    R = (C - F).tocsr()
    R.data = np.where(R.data > 0, 1, 0).astype(np.int32)
    R.eliminate_zeros()
    reach = breadth_first_order(R, s, directed=True, return_predecessors=False)
    x = np.ones(n + 2, dtype=bool)
    x[reach] = False
    return x[:n]


def _expansion_move(unary, edges, weights, z, alpha, mincut):
    """Optimal alpha-expansion of labelling z: each node keeps z_p or takes alpha.

    Parameters
    ----------
    unary : array (n, L)
    edges : int array (E, 2)
    weights : array (E,), >= 0
    z : int array (n,)
        Current labelling.
    alpha : int
        The expanding label.
    mincut : callable
        :func:`_mincut_pymaxflow` or :func:`_mincut_scipy`.

    Returns
    -------
    int array (n,)
        The exact minimizer over the 2^n expansion moves (up to the min-cut back-end's
        arithmetic).
    """
    n = len(z)
    p, q = edges[:, 0], edges[:, 1]
    zp, zq = z[p], z[q]
    w = weights
    # 2x2 table per edge, x=0 keep, x=1 alpha:  A=E00, B=E01, C=E10, D=E11
    A = w * (zp != zq)
    B = w * (zp != alpha)  # p keeps, q alpha
    Cc = w * (zq != alpha)  # p alpha, q keeps
    # E = A + (C-A) x_p + (D-C) x_q + (B+C-A-D)(1-x_p) x_q with D = 0
    cost0 = unary[np.arange(n), z].astype(float).copy()
    cost1 = unary[:, alpha].astype(float).copy()
    np.add.at(cost1, p, Cc - A)
    np.add.at(cost1, q, -Cc)
    lam = B + Cc - A  # >= 0 for the Potts metric
    m = np.minimum(cost0, cost1)
    cost0, cost1 = cost0 - m, cost1 - m
    sel = lam > 0
    x = mincut(n, cost0, cost1, p[sel], q[sel], lam[sel])
    out = z.copy()
    out[x] = alpha
    return out


def alpha_expansion(
    unary: np.ndarray,
    edges: np.ndarray,
    weights: np.ndarray,
    *,
    init: np.ndarray | None = None,
    max_sweeps: int = 20,
    backend: str = "auto",
) -> np.ndarray:
    """Minimize the Potts energy (15)+(17) by alpha-expansion.

    Parameters
    ----------
    unary : array (n, L)
    edges : int array (E, 2)
    weights : array (E,), >= 0
    init : int array (n,), optional
        Start labelling; default the unary minimizer.
    max_sweeps : int
        Sweeps over all labels; stops earlier at a sweep without improvement.
    backend : {"auto", "pymaxflow", "scipy"}
        Min-cut solver of each move (``"auto"``: PyMaxflow if installed).

    Returns
    -------
    int64 array (n,)
        A labelling no single expansion move improves (when it converged within
        ``max_sweeps``), energy within a factor 2 of the minimum for ``unary >= 0``.
    """
    U = np.asarray(unary, dtype=float)
    if U.ndim != 2 or U.shape[1] == 0:
        raise ValueError(f"unary must be (n, L) with L >= 1, got {U.shape}")
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    w = np.asarray(weights, dtype=float).ravel()
    if len(w) != len(e):
        raise ValueError(f"{len(w)} weights for {len(e)} edges")
    if np.any(w < 0) or not np.all(np.isfinite(w)) or not np.all(np.isfinite(U)):
        raise ValueError("weights must be finite and >= 0, unaries finite")
    n, L = U.shape
    if backend == "auto":
        backend = "pymaxflow" if have_pymaxflow() else "scipy"
    mincut = {"pymaxflow": _mincut_pymaxflow, "scipy": _mincut_scipy}.get(backend)
    if mincut is None:
        raise ValueError(f"unknown backend {backend!r}")
    z = np.argmin(U, axis=1) if init is None else np.asarray(init, dtype=np.int64).copy()
    if n == 0 or L == 1:
        return z
    energy = potts_energy(U, e, w, z)
    for _ in range(max_sweeps):
        improved = False
        for alpha in range(L):
            cand = _expansion_move(U, e, w, z, alpha, mincut)
            ce = potts_energy(U, e, w, cand)
            if ce < energy - 1e-12 * max(1.0, abs(energy)):
                z, energy, improved = cand, ce, True
        if not improved:
            break
    return z


def brute_force_potts(unary, edges, weights) -> tuple[np.ndarray, float]:
    """Global minimum of the Potts energy by enumeration (tiny graphs only: L^n labellings).

    Parameters
    ----------
    unary : array (n, L)
    edges : int array (E, 2)
    weights : array (E,)

    Returns
    -------
    labels : int64 array (n,)
    energy : float
    """
    U = np.asarray(unary, dtype=float)
    n, L = U.shape
    if L**n > 2_000_000:
        raise ValueError(f"{L}^{n} labellings is too many to enumerate")
    best, best_e = None, np.inf
    for z in itertools.product(range(L), repeat=n):
        en = potts_energy(U, edges, weights, z)
        if en < best_e:
            best, best_e = np.array(z, dtype=np.int64), en
    return best, float(best_e)
