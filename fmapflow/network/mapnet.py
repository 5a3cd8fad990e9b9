"""A consistent functional map network stored by its latent maps (paper eq. 4-6).

:class:`MapNetwork` keeps the latent maps ``Y_i`` (F_i -> latent space) and their
pseudo-inverses; every map, in or out of the input pair graph, is ``X_ij = Y_j^+ Y_i``
(eq. 4 and 5).  Storing Y is the compact encoding the paper points out (section 2.2): N L K
numbers instead of N^2 K^2.

File format ``NET.npz`` (also written by ``fmapflow solve --out NET.npz``), read with
``allow_pickle=False``:

===============  ==================  =======================================================
key              dtype / shape       meaning
===============  ==================  =======================================================
``Y``            float (N, L, K)     latent maps, zero beyond column K_i
``Y_pinv``       float (N, K, L)     their pseudo-inverses, zero beyond row K_i
``latent_dim``   int, scalar         L
``basis_size``   int (N,)            K_i (optional: K for every shape)
``shape_ids``    unicode (N,)        stable shape ids (optional)
``meta``         unicode, scalar     JSON object of strings / numbers (optional)
===============  ==================  =======================================================
"""

from __future__ import annotations

import json
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import read_npz, require_keys

__all__ = ["MapNetwork"]

_REQUIRED = ("Y", "Y_pinv", "latent_dim")


@dataclass(frozen=True, eq=False)
class MapNetwork:
    """Latent-basis encoding of a functional map network.

    Attributes
    ----------
    Y : ndarray, shape (N, L, K)
        Latent maps ``Y_i`` (L x K_i, zero-padded to K columns).
    Y_pinv : ndarray, shape (N, K, L)
        Pseudo-inverses ``Y_i^+`` (K_i x L, zero-padded to K rows).
    basis_sizes : ndarray of int, shape (N,)
        K_i.
    shape_ids : list of str, optional
        Stable ids of the shapes (see :mod:`fmapflow.conventions`); shape i has id
        ``shape_ids[i]``.  Ids can be used wherever a shape index is accepted.
    meta : dict
        Free-form provenance (strings and numbers), stored as JSON.

    Raises
    ------
    InputError
        If the arrays have inconsistent shapes, hold NaN/inf or nonzero padding, or the ids
        are not unique.
    """

    Y: np.ndarray
    Y_pinv: np.ndarray
    basis_sizes: np.ndarray
    shape_ids: list[str] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        Y, Yp, ks, ids, meta = _validated(
            self.Y, self.Y_pinv, self.basis_sizes, self.shape_ids, self.meta, "<MapNetwork>"
        )
        for name, value in (
            ("Y", Y), ("Y_pinv", Yp), ("basis_sizes", ks), ("shape_ids", ids), ("meta", meta)
        ):
            object.__setattr__(self, name, value)

    # ---------------------------------------------------------------------------------------

    @classmethod
    def from_latent(cls, result, basis_sizes, *, shape_ids=None, meta=None) -> MapNetwork:
        """Build from a :class:`~fmapflow.network.latent.LatentResult` (or anything with
        ``Y`` and ``Y_pinv``)."""
        return cls(
            Y=result.Y,
            Y_pinv=result.Y_pinv,
            basis_sizes=np.asarray(basis_sizes),
            shape_ids=None if shape_ids is None else list(shape_ids),
            meta=dict(meta or {}),
        )

    @property
    def n_shapes(self) -> int:
        return int(self.Y.shape[0])

    @property
    def latent_dim(self) -> int:
        return int(self.Y.shape[1])

    @property
    def K(self) -> int:
        """Padded basis size (the largest K_i)."""
        return int(self.Y.shape[2])

    def index(self, shape: int | str) -> int:
        """Index of a shape given by index (int) or id (str)."""
        if isinstance(shape, str):
            if self.shape_ids is None:
                raise KeyError(f"shape id {shape!r} given but the network has no shape ids")
            try:
                return self._id_index[shape]
            except KeyError:
                raise KeyError(f"unknown shape id {shape!r}") from None
        if isinstance(shape, bool) or not isinstance(shape, int | np.integer):
            raise TypeError(f"a shape is an index or an id string, got {shape!r}")
        i = int(shape)
        if not -self.n_shapes <= i < self.n_shapes:
            raise IndexError(f"shape index {i} out of range for {self.n_shapes} shapes")
        return i % self.n_shapes

    @property
    def _id_index(self) -> dict[str, int]:
        return {s: k for k, s in enumerate(self.shape_ids or ())}

    def map(self, i: int | str, j: int | str) -> np.ndarray:
        """The functional map ``X_ij = Y_j^+ Y_i`` from shape i to shape j (eq. 4-5).

        Defined for every pair, in or out of the input graph.

        Returns
        -------
        ndarray, shape (K_j, K_i)
            Takes coefficient vectors on F_i to coefficient vectors on F_j.
        """
        i, j = self.index(i), self.index(j)
        Ki, Kj = int(self.basis_sizes[i]), int(self.basis_sizes[j])
        return self.Y_pinv[j, :Kj] @ self.Y[i, :, :Ki]

    def transfer(self, f: np.ndarray, i: int | str, j: int | str) -> np.ndarray:
        """Transfer functions from shape i to shape j: ``X_ij f``.

        Parameters
        ----------
        f : ndarray, shape (K_i,) or (K_i, c)
            Coefficient vector(s) on F_i.

        Returns
        -------
        ndarray, shape (K_j,) or (K_j, c)
        """
        f = np.asarray(f, dtype=float)
        Ki = int(self.basis_sizes[self.index(i)])
        if f.ndim not in (1, 2) or f.shape[0] != Ki:
            raise ValueError(f"f must have shape ({Ki},) or ({Ki}, c) for shape {i!r}, "
                             f"got {f.shape}")
        return self.map(i, j) @ f

    def to_block_matrix(self) -> np.ndarray:
        """The padded map matrix X of (6): block row j, block column i holds X_ij.

        Returns
        -------
        ndarray, shape (N K, N K)
        """
        N, L, K = self.Y.shape
        return self.Y_pinv.reshape(N * K, L) @ np.swapaxes(self.Y, 0, 1).reshape(L, N * K)

    def cycle_error(
        self, i: int | str, j: int | str, k: int | str, *, relative: bool = True
    ) -> float:
        """Deviation from cycle consistency (Definition 2) on the loop i -> j -> k.

        For latent maps with orthogonal rows (Proposition 3), a function carried through j
        either vanishes or arrives as if mapped directly, i.e.
        ``X_jk X_ij = X_ik (X_ji X_ij)``: the composed map equals the direct map restricted
        to the part of F_i that survives the trip to j (``X_ji X_ij`` is that projector).
        Returns ``||X_jk X_ij - X_ik X_ji X_ij||_F``, divided, if ``relative``, by the larger
        of the norms of the two sides (floored at ``sqrt(eps) ||X_jk|| ||X_ij||``, so that a
        loop that annihilates everything, e.g. no latent function shared by i, j and k, counts
        as consistent instead of as 0/0).  For full similarity this is ``||X_jk X_ij - X_ik||``
        relative to ``||X_ik||``.
        """
        Xij, Xji = self.map(i, j), self.map(j, i)
        Xjk, Xik = self.map(j, k), self.map(i, k)
        via = Xjk @ Xij
        direct = Xik @ (Xji @ Xij)
        err = float(np.linalg.norm(via - direct))
        if not relative:
            return err
        floor = np.sqrt(np.finfo(float).eps) * float(np.linalg.norm(Xjk) * np.linalg.norm(Xij))
        scale = max(float(np.linalg.norm(via)), float(np.linalg.norm(direct)), floor)
        return err / scale if scale > 0 else 0.0

    def support(self, *, tol: float = 0.1) -> np.ndarray:
        """Latent functions present on each shape: row norm > ``tol`` x the largest row norm.

        Returns
        -------
        ndarray of bool, shape (N, L)
        """
        norms = np.linalg.norm(self.Y, axis=2)
        top = norms.max(axis=1, keepdims=True)
        return norms > tol * np.where(top > 0, top, np.inf)

    def coarse(self, size: int, *, min_energy: float = 0.8) -> MapNetwork:
        """The network seen through the first ``size`` eigenfunctions of every shape.

        A refined network (:mod:`fmapflow.network.refine`, Consistent ZoomOut) holds, besides
        the latent functions of (8) carried to the larger basis, latent functions that live
        in its higher frequencies (34 of 60 on the COSEG chairs at K = 60), some of them
        nearly absent on part of the shapes.  Co-segmentation (14)-(17) clusters latent
        coordinates ``Y_i f`` of face indicators; through those functions the faces of
        man-made shapes no longer cluster by part (COSEG chairs refined, accuracy through
        the coarse functions / through all: upright 0.955 / 0.28, spectral 0.718 / 0.528;
        benchmarks/README.md).  This keeps
        latent function l when at least ``min_energy`` of its squared norm over all shapes
        lies in the first ``size`` coefficients, cuts the bases to those coefficients
        (``A_i[:size, kept]``) and takes their pseudo-inverses.

        The refinement rotates its latent basis to the gauge of the network it refines
        (:func:`~fmapflow.network.refine.align_gauge`), so the kept functions are those of
        (8), now fitted at the larger size.  A network with ``K <= size`` is returned as
        it is.

        Parameters
        ----------
        size : int
            Eigenfunctions per shape of the coarse network (the run's ``basis_size``).
        min_energy : float
            Fraction, in (0, 1], of a latent function's energy that must lie in the first
            ``size`` coefficients.

        Returns
        -------
        MapNetwork
            Basis sizes ``min(K_i, size)``; ``meta["coarse"] = size``.

        Raises
        ------
        InputError
            For a size below 1, a fraction outside (0, 1] or no latent function at that
            size.
        """
        if isinstance(size, bool) or int(size) < 1:
            raise InputError(f"coarse size must be a positive integer, got {size!r}")
        if not 0.0 < float(min_energy) <= 1.0:
            raise InputError(f"min_energy must lie in (0, 1], got {min_energy!r}")
        size = int(size)
        if size >= self.K:
            return self
        A = self.Y_pinv[:, :size]  # (N, size, L)
        low = np.einsum("nkl,nkl->l", A, A)
        total = np.einsum("nkl,nkl->l", self.Y_pinv, self.Y_pinv)
        keep = (total > 0) & (low >= float(min_energy) * total)
        if not keep.any():
            raise InputError(f"no latent function has {min_energy:.0%} of its energy in "
                             f"the first {size} eigenfunctions")
        Ac = np.ascontiguousarray(A[:, :, keep])
        ks = np.minimum(self.basis_sizes, size)
        Yc = np.linalg.pinv(Ac, rcond=1e-6)  # (N, L', size)
        # pinv leaves round-off where A has zero rows (beyond K_i); the format wants zeros
        Yc = Yc * (np.arange(size)[None, None, :] < ks[:, None, None])
        return MapNetwork(Y=Yc, Y_pinv=Ac, basis_sizes=ks, shape_ids=self.shape_ids,
                          meta={**self.meta, "coarse": size})

    # ---------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write the ``NET.npz`` format (module docstring) atomically to exactly ``path``."""
        path = Path(path)
        arrays = {
            "Y": self.Y,
            "Y_pinv": self.Y_pinv,
            "latent_dim": np.int64(self.latent_dim),
            "basis_size": self.basis_sizes.astype(np.int64),
            "meta": np.array(json.dumps(self.meta, sort_keys=True)),
        }
        if self.shape_ids is not None:
            arrays["shape_ids"] = np.array(self.shape_ids, dtype=str)
        # Write next to the target, then rename: readers never see a half-written file.
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            with open(tmp, "xb") as fh:
                np.savez(fh, **arrays)  # a file object: no ".npz" appended to the name
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> MapNetwork:
        """Read and validate a ``NET.npz`` file.

        Raises
        ------
        InputError
            Naming the file, for a missing/unreadable file, pickled content, a missing key,
            inconsistent shapes, NaN/inf, nonzero padding, bad ids or bad metadata.
        """
        path = Path(path)
        data = read_npz(path)
        require_keys(data, _REQUIRED, path)
        Y, Yp = data["Y"], data["Y_pinv"]
        if Y.ndim != 3:
            raise InputError(f"{path}: 'Y' must have shape (N, L, K), got {Y.shape}")
        ld = data["latent_dim"]
        if ld.ndim != 0 or not np.issubdtype(ld.dtype, np.integer):
            raise InputError(f"{path}: 'latent_dim' must be an integer scalar, got {ld!r}")
        if int(ld) != Y.shape[1]:
            raise InputError(
                f"{path}: 'latent_dim' is {int(ld)} but 'Y' has {Y.shape[1]} latent rows"
            )
        ks = data.get("basis_size")
        if ks is None:
            ks = np.full(Y.shape[0], Y.shape[2], dtype=np.int64)
        ids = data.get("shape_ids")
        if ids is not None:
            if ids.ndim != 1 or ids.dtype.kind != "U":
                raise InputError(
                    f"{path}: 'shape_ids' must be a 1-D unicode array, got {ids.dtype} "
                    f"{ids.shape}"
                )
            ids = [str(s) for s in ids]
        meta = {}
        if "meta" in data:
            m = data["meta"]
            if m.ndim != 0 or m.dtype.kind != "U":
                raise InputError(f"{path}: 'meta' must be a JSON string")
            try:
                meta = json.loads(str(m))
            except json.JSONDecodeError as exc:
                raise InputError(f"{path}: 'meta' is not valid JSON ({exc})") from None
        Y, Yp, ks, ids, meta = _validated(Y, Yp, ks, ids, meta, str(path))
        return cls(Y=Y, Y_pinv=Yp, basis_sizes=ks, shape_ids=ids, meta=meta)


def _validated(Y, Yp, ks, ids, meta, source: str):
    def fail(msg: str):
        raise InputError(f"{source}: {msg}")

    for name, a in (("Y", Y), ("Y_pinv", Yp)):
        a = np.asarray(a)
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            fail(f"'{name}' must be a float array, got dtype {a.dtype}")
    Y = np.array(Y, dtype=float)
    Yp = np.array(Yp, dtype=float)
    if Y.ndim != 3:
        fail(f"'Y' must have shape (N, L, K), got {Y.shape}")
    N, L, K = Y.shape
    if N == 0 or L == 0 or K == 0:
        fail(f"'Y' is empty, shape {Y.shape}")
    if Yp.shape != (N, K, L):
        fail(f"'Y_pinv' must have shape (N, K, L) = {(N, K, L)}, got {Yp.shape}")
    for name, a in (("Y", Y), ("Y_pinv", Yp)):
        if not np.all(np.isfinite(a)):
            fail(f"'{name}' holds NaN or inf")
    ks = np.asarray(ks)
    if ks.shape != (N,) or not np.issubdtype(ks.dtype, np.integer):
        fail(f"'basis_size' must be an integer array of shape ({N},), got {ks.dtype} {ks.shape}")
    ks = ks.astype(np.int64)
    if ks.min() < 1 or ks.max() > K:
        fail(f"'basis_size' must lie in 1..{K}")
    pad = np.arange(K)[None, :] >= ks[:, None]  # (N, K)
    if np.any(Y * pad[:, None, :]) or np.any(Yp * pad[:, :, None]):
        fail("'Y' / 'Y_pinv' have nonzero entries beyond a shape's basis size")
    if ids is not None:
        ids = list(ids)
        if len(ids) != N or not all(isinstance(s, str) and s for s in ids):
            fail(f"'shape_ids' must be {N} non-empty strings")
        if len(set(ids)) != N:
            fail("'shape_ids' are not unique")
    if not isinstance(meta, dict) or not all(isinstance(k, str) for k in meta):
        fail("'meta' must be a JSON object (dict with string keys)")
    try:
        json.dumps(meta)
    except (TypeError, ValueError) as exc:
        fail(f"'meta' is not JSON-serializable ({exc})")
    Y.setflags(write=False)
    Yp.setflags(write=False)
    ks.setflags(write=False)
    return Y, Yp, ks, ids, meta
