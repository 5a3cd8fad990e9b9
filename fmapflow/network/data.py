"""Functional correspondences on a pair graph: the input of the network solvers.

One container, :class:`PairCorrespondences`, holds the noisy functional correspondences
(C_ij, D_ij) of every ordered pair of a graph, stacked and zero-padded so that the solvers
can work on whole arrays (see :mod:`fmapflow.conventions`).  Zero-padded columns are exact
no-ops for the L2,1 data term (a zero column has zero norm), and padded basis rows are kept
at zero by the solvers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import read_npz, require_keys
from ..maps.correspondence import normalize_correspondences

__all__ = ["PairCorrespondences", "default_lambda", "lambda_zero", "load_correspondences",
           "stack_pair_correspondences"]


@dataclass(frozen=True)
class PairCorrespondences:
    """Functional correspondences (C_ij, D_ij) for the ordered pairs of a graph.

    Attributes
    ----------
    pairs : ndarray of int, shape (P, 2)
        Row ``(i, j)`` is the pair "shape i -> shape j"; shapes are numbered 0..N-1.
    C : ndarray of float, shape (P, K, m)
        ``C[p, :K_i, :m_p]`` are functions on shape ``i = pairs[p, 0]`` (zero-padded).
    D : ndarray of float, shape (P, K, m)
        ``D[p, :K_j, :m_p]`` are the corresponding functions on shape ``j = pairs[p, 1]``.
    basis_sizes : ndarray of int, shape (N,)
        K_i of every shape (``K = basis_sizes.max()``).
    """

    pairs: np.ndarray
    C: np.ndarray
    D: np.ndarray
    basis_sizes: np.ndarray

    @property
    def n_shapes(self) -> int:
        return int(self.basis_sizes.shape[0])

    @property
    def n_pairs(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def K(self) -> int:
        """Padded basis size (the largest K_i)."""
        return int(self.C.shape[1])

    def degree(self) -> float:
        """Mean vertex degree of the (undirected) pair graph."""
        und = {tuple(sorted(map(int, p))) for p in self.pairs}
        return 2.0 * len(und) / self.n_shapes

    @classmethod
    def from_arrays(
        cls,
        pairs,
        C,
        D,
        *,
        basis_sizes=None,
        source: str = "<arrays>",
    ) -> PairCorrespondences:
        """Validate and stack correspondences.

        Parameters
        ----------
        pairs : array_like of int, shape (P, 2)
        C, D : array (P, K, m) or sequence of P arrays (K_i, m_p) / (K_j, m_p)
        basis_sizes : array_like of int, shape (N,), optional
            Defaults to K for every shape (all shapes the same size).
        source : str
            Name used in error messages (a file name).

        Raises
        ------
        InputError
            With a message naming ``source`` and the problem.
        """
        def fail(msg: str):
            raise InputError(f"{source}: {msg}")

        try:
            pairs = np.asarray(pairs)
        except Exception as exc:  # ragged nonsense
            fail(f"'pairs' is not an integer array ({exc})")
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            fail(f"'pairs' must have shape (P, 2), got {pairs.shape}")
        if pairs.shape[0] == 0:
            fail("'pairs' is empty: no correspondences given")
        if not np.issubdtype(pairs.dtype, np.integer):
            if np.issubdtype(pairs.dtype, np.floating) and np.all(np.isfinite(pairs)) and np.all(
                pairs == np.round(pairs)
            ):
                pairs = pairs.astype(np.int64)
            else:
                fail(f"'pairs' must hold integer shape indices, got dtype {pairs.dtype}")
        pairs = pairs.astype(np.int64)
        if (pairs < 0).any():
            fail("'pairs' holds negative shape indices")
        self_pairs = np.flatnonzero(pairs[:, 0] == pairs[:, 1])
        if self_pairs.size:
            p = int(self_pairs[0])
            fail(f"pair {p} is ({pairs[p, 0]}, {pairs[p, 1]}): a shape paired with itself")
        key = pairs[:, 0] * (pairs.max() + 1) + pairs[:, 1]
        if np.unique(key).size != key.size:
            fail("'pairs' lists the same ordered pair more than once")

        P = pairs.shape[0]
        C_list = _as_list(C, P, "C", fail)
        D_list = _as_list(D, P, "D", fail)

        n_from_pairs = int(pairs.max()) + 1
        if basis_sizes is None:
            ks = {c.shape[0] for c in C_list} | {d.shape[0] for d in D_list}
            if len(ks) != 1:
                fail("shapes have different basis sizes: give 'basis_size' (N,)")
            basis_sizes = np.full(n_from_pairs, ks.pop(), dtype=np.int64)
        basis_sizes = np.asarray(basis_sizes)
        if basis_sizes.ndim != 1 or not np.issubdtype(basis_sizes.dtype, np.number):
            fail(f"'basis_size' must be a 1-D integer array, got shape {basis_sizes.shape}")
        basis_sizes = basis_sizes.astype(np.int64)
        N = basis_sizes.shape[0]
        if n_from_pairs > N:
            fail(f"'pairs' refers to shape {n_from_pairs - 1} but 'basis_size' lists only {N}")
        if (basis_sizes < 1).any():
            fail("'basis_size' must be positive")
        present = np.zeros(N, dtype=bool)
        present[pairs.ravel()] = True
        if not present.all():
            missing = np.flatnonzero(~present)
            fail(
                f"shape(s) {missing[:10].tolist()} appear in no pair; every shape 0..{N - 1} "
                "needs at least one correspondence"
            )

        K = int(basis_sizes.max())
        m = max(c.shape[1] for c in C_list)
        Cs = np.zeros((P, K, m))
        Ds = np.zeros((P, K, m))
        for p, (i, j) in enumerate(pairs):
            c, d = C_list[p], D_list[p]
            if c.shape[0] != basis_sizes[i] or d.shape[0] != basis_sizes[j]:
                # Stacked input is padded to K: accept zero padding beyond K_i.
                c = _unpad(c, basis_sizes[i], f"C[{p}]", fail)
                d = _unpad(d, basis_sizes[j], f"D[{p}]", fail)
            if c.shape[1] != d.shape[1]:
                fail(f"pair {p}: C has {c.shape[1]} columns but D has {d.shape[1]}")
            if not (np.all(np.isfinite(c)) and np.all(np.isfinite(d))):
                fail(f"pair {p} ({i}->{j}): C or D holds NaN or inf")
            Cs[p, : c.shape[0], : c.shape[1]] = c
            Ds[p, : d.shape[0], : d.shape[1]] = d
        return cls(pairs=pairs, C=Cs, D=Ds, basis_sizes=basis_sizes)

    def save(self, path: str | Path) -> None:
        """Write the documented ``CORR.npz`` format (``pairs``, ``C``, ``D``, ``basis_size``)."""
        np.savez(path, pairs=self.pairs, C=self.C, D=self.D, basis_size=self.basis_sizes)


def load_correspondences(path: str | Path) -> PairCorrespondences:
    """Read a ``CORR.npz`` file (see README, "Bring your own correspondences").

    Keys: ``pairs`` int (P, 2); ``C`` and ``D`` float (P, K, m); optional ``basis_size``
    int (N,).  Pickled objects are never loaded.
    """
    path = Path(path)
    data = read_npz(path)
    require_keys(data, ("pairs", "C", "D"), path)
    for key in ("C", "D"):
        if data[key].ndim != 3:
            raise InputError(f"{path}: '{key}' must have shape (P, K, m), got {data[key].shape}")
        if not np.issubdtype(data[key].dtype, np.number):
            raise InputError(f"{path}: '{key}' must be numeric, got {data[key].dtype}")
    if data["C"].shape[0] != data["pairs"].shape[0] or data["D"].shape[0] != data["pairs"].shape[0]:
        raise InputError(
            f"{path}: 'pairs' has {data['pairs'].shape[0]} rows but 'C' has "
            f"{data['C'].shape[0]} and 'D' has {data['D'].shape[0]}"
        )
    return PairCorrespondences.from_arrays(
        data["pairs"], data["C"], data["D"], basis_sizes=data.get("basis_size"), source=str(path)
    )


def lambda_zero(corr: PairCorrespondences, *, iters: int = 50, seed: int = 0) -> float:
    """The weight at and below which X = 0 solves (7).

    From the optimality condition of (7) at X = 0: the zero matrix is optimal iff
    ``lam * ||A^*(G)||_2 <= 1``, where A maps X to the residual blocks ``X_ij C_ij`` and G
    holds the unit columns ``d / ||d||`` of the D_ij (the subgradient of the L2,1 term at
    X = 0).  So ``lambda_zero = 1 / ||A^*(G)||_2``, the analogue of the lasso's lambda_max.
    The operator norm is estimated by power iteration on block arrays (no dense NK x NK
    matrix).
    """
    N, K = corr.n_shapes, corr.K
    norms = np.linalg.norm(corr.D, axis=1, keepdims=True)
    G = np.divide(corr.D, norms, out=np.zeros_like(corr.D), where=norms > 0)
    B = np.einsum("pkm,plm->pkl", G, corr.C)  # block (j, i) of A^*(G), (P, K, K)
    i_idx, j_idx = corr.pairs[:, 0], corr.pairs[:, 1]

    def apply(v):  # A^*(G) @ v, v (N, K)
        out = np.zeros((N, K))
        np.add.at(out, j_idx, np.einsum("pkl,pl->pk", B, v[i_idx]))
        return out

    def apply_t(u):
        out = np.zeros((N, K))
        np.add.at(out, i_idx, np.einsum("pkl,pk->pl", B, u[j_idx]))
        return out

    v = np.random.default_rng(seed).standard_normal((N, K))
    sigma = 0.0
    for _ in range(iters):
        v /= np.linalg.norm(v)
        w = apply_t(apply(v))
        new = float(np.sqrt(np.linalg.norm(w)))
        v = w
        if abs(new - sigma) <= 1e-6 * new:
            sigma = new
            break
        sigma = new
    return 1.0 / sigma if sigma > 0 else np.inf


def default_lambda(corr: PairCorrespondences, *, floor: float = 8.0) -> float:
    """Default weight of the data term in (7).

    The paper's value ``1 / sqrt(D)`` (D = mean vertex degree of the pair graph), kept at
    least ``floor * lambda_zero(corr)``.  On small graphs the paper's value is only a
    small factor above :func:`lambda_zero`, where the nuclear norm wins against the data
    and the solution shrinks or collapses.  On planted partial networks (20-40 % outliers)
    exact recovery needs lam of about 5-8 lambda_zero on the smallest graphs and holds up
    to about 12 lambda_zero (beyond that the outliers start to pull X); hence
    ``floor = 8``.  A larger lam moves (7) toward per-pair robust L2,1 regression, which
    keeps rejecting outliers.  The floor grows slower than the paper's value with the
    degree, but it is still the active one at the paper's sizes (benchmarks/README.md,
    "Model notes"); ``lam`` overrides it everywhere.
    """
    paper = 1.0 / np.sqrt(max(corr.degree(), 1.0))
    return float(max(paper, floor * lambda_zero(corr)))


def _as_list(A, P, name, fail):
    if isinstance(A, np.ndarray) and A.ndim == 3:
        if A.shape[0] != P:
            fail(f"'{name}' has {A.shape[0]} entries but 'pairs' has {P}")
        return [np.asarray(a, dtype=float) for a in A]
    try:
        out = [np.asarray(a, dtype=float) for a in A]
    except Exception as exc:
        fail(f"'{name}' is not numeric ({exc})")
    if len(out) != P:
        fail(f"'{name}' has {len(out)} entries but 'pairs' has {P}")
    for p, a in enumerate(out):
        if a.ndim != 2:
            fail(f"'{name}[{p}]' must be 2-D (K, m), got shape {a.shape}")
    return out


def _unpad(a, k, name, fail):
    if a.shape[0] < k:
        fail(f"'{name}' has {a.shape[0]} rows but its shape's basis size is {k}")
    if np.any(a[k:] != 0):
        fail(f"'{name}' has nonzero rows beyond its shape's basis size {k}")
    return a[:k]


def stack_pair_correspondences(
    pairs,
    C_list: Sequence[np.ndarray],
    D_list: Sequence[np.ndarray],
    *,
    basis_sizes=None,
    normalize: bool = True,
    source: str = "<pairs>",
) -> PairCorrespondences:
    """Assemble per-pair correspondences into the network solvers' input container.

    Parameters
    ----------
    pairs : array_like of int, shape (P, 2)
        Row ``(i, j)``: the correspondences of entry p go from shape i to shape j.
    C_list : sequence of P arrays, shape (K_i, m_p)
    D_list : sequence of P arrays, shape (K_j, m_p)
        Per-pair functional correspondences; m_p may differ between pairs (the container
        zero-pads, and zero columns are no-ops in (7)).
    basis_sizes : array_like of int, shape (N,), optional
        K_i per shape (required when shapes have different basis sizes).
    normalize : bool
        Normalize each pair with :func:`normalize_correspondences` first (section 2.1).
    source : str
        Name used in error messages.

    Returns
    -------
    PairCorrespondences
        See :meth:`fmapflow.network.data.PairCorrespondences.from_arrays`.

    Raises
    ------
    InputError
        On inconsistent input, naming ``source`` and the entry.
    """
    C_list, D_list = list(C_list), list(D_list)
    if len(C_list) != len(D_list):
        raise InputError(f"{source}: {len(C_list)} C arrays but {len(D_list)} D arrays")
    if normalize:
        Cn, Dn = [], []
        for p, (c, d) in enumerate(zip(C_list, D_list, strict=True)):
            try:
                c, d = normalize_correspondences(c, d)
            except ValueError as exc:
                raise InputError(f"{source}: pair {p}: {exc}") from None
            Cn.append(c)
            Dn.append(d)
        C_list, D_list = Cn, Dn
    return PairCorrespondences.from_arrays(
        pairs, C_list, D_list, basis_sizes=basis_sizes, source=source
    )
