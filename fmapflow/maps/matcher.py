"""The matcher protocol: what every pairwise initial matcher provides.

A matcher turns shapes into point correspondences between the network's samples in two
steps: :meth:`Matcher.prepare` computes its per-shape data once per shape (picklable, so
workers can compute and cache it), and :meth:`Matcher.match` matches the samples of a
batch of ordered pairs.  Everything else -- input checks, the round-trip reliability
filter, the functional correspondences of (1) -- is shared (:mod:`fmapflow.maps.initial`).

A matcher also declares what it needs (:class:`Requirements`: manifold meshes, upright
input), how many eigenpairs of the network's basis it uses, its default round-trip
threshold, and which of its per-shape data the workflow should keep in the store (so that
the inter-latent tasks (12) do not recompute it).  Matchers are found by name in
:mod:`fmapflow.maps.registry`; adding one is one module plus one line there.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from ..errors import InputError
from ..geometry.basis import Basis
from ..geometry.mesh import Shape

__all__ = ["MatchData", "Matcher", "Requirements", "check_data_pairs", "check_samples",
           "with_reverse"]


@dataclass(frozen=True)
class Requirements:
    """What a matcher assumes about its input shapes.

    Attributes
    ----------
    manifold : bool
        Every shape is a single-component manifold mesh (intrinsic matchers).
    upright : bool
        The collection is consistently oriented, +Y up and facing one way.
    """

    manifold: bool = False
    upright: bool = False


@dataclass(frozen=True, eq=False)
class MatchData:
    """Per-shape data of the initial matching (computed once per shape, picklable).

    Attributes
    ----------
    shape_id : str
    matcher : str
        Name of the matcher that prepared it (:func:`fmapflow.maps.registry.get_matcher`).
    samples : ndarray of int64, shape (m,)
        The network's sample vertices (farthest-point samples).
    payload : object
        The matcher's own per-shape data (e.g. :class:`~fmapflow.maps.rigid.RigidShape`).
    n_vertices : int
    area : float
        Surface area in input units (round-trip distances are divided by its square root).
    prepare_seconds : float
        Wall time of the preparation.
    """

    shape_id: str
    matcher: str
    samples: np.ndarray
    payload: Any
    n_vertices: int = 0
    area: float = 1.0
    prepare_seconds: float = 0.0

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[0])


class Matcher(ABC):
    """A pairwise initial matcher (subclass it and register an instance by name).

    Class attributes
    ----------------
    name : str
        Registry name (``Config.matcher``, ``fmapflow run --matcher``).
    summary : str
        One line for ``--help``: what the matcher is for.
    requires : Requirements
    basis_size : int or None
        Eigenpairs of the shape's cotangent/kNN basis the matcher wants (None: it needs
        no basis).  The workflow computes ``max(basis_size, K)`` eigenpairs once and
        gives the first K to the network.
    round_trip : float or None
        Default round-trip threshold (unit-area distance) of :func:`match_samples`.
    refine_size : int
        The consistent refinement's size in a run of this matcher when the configuration
        leaves it to the data (0: off), for runs of at most ``refine_levels`` levels
        (:func:`fmapflow.config.refinement_defaults` has the measurements).
    refine_levels : int or None
        The deepest hierarchy whose runs get that default refinement (None: any).
    refine_manifold : bool
        Whether that default needs every shape to be a single-component manifold mesh.
    isometric : bool
        Whether the matcher assumes near-isometric shapes: a refined network of its runs
        then gets orthogonal maps (:mod:`fmapflow.network.refine`, step 4).  Measured: on
        SHREC'07 (spectral) function transfer .495 -> .692 within 0.10, point maps .715
        -> .718; on 240 generated chairs (rigid, refined) the point maps fell from .847
        -> .790 within a group and .804 -> .701 across, so the others keep the
        synchronization's bases.
    spatial : bool
        Whether its dense map comes from a spatial alignment of the two shapes (rigid,
        upright).  Point maps of the network then take it as a prior
        (:func:`fmapflow.maps.pointmap.guided_pointmap`; ``fmapflow transfer
        --conversion``); an intrinsic matcher's map (spectral) is not one.
    stored_prefix : str or None
        Prefix of the per-shape arrays the workflow stores for the representatives of a
        level-1 group (None: nothing is stored; inter-latent tasks prepare again).
    """

    name: ClassVar[str]
    summary: ClassVar[str]
    requires: ClassVar[Requirements] = Requirements()
    basis_size: ClassVar[int | None] = None
    round_trip: ClassVar[float | None] = None
    refine_size: ClassVar[int] = 0
    refine_levels: ClassVar[int | None] = None
    refine_manifold: ClassVar[bool] = False
    isometric: ClassVar[bool] = False
    spatial: ClassVar[bool] = False
    stored_prefix: ClassVar[str | None] = None

    @abstractmethod
    def prepare(self, shape: Shape, samples: np.ndarray, *, basis: Basis | None, seed: int,
                **options) -> Any:
        """The matcher's per-shape data of ``shape`` with the network samples ``samples``."""

    @abstractmethod
    def match(self, data: Sequence[MatchData], pairs: np.ndarray, out: np.ndarray,
              dist: np.ndarray, *, n_candidates: int, round_trip: float | None,
              options: dict) -> None:
        """Fill ``out`` (target vertex per sample, -1 = none) and ``dist`` (round-trip
        distance, NaN = not computed), both ``(P, n_candidates * m)``, for ``pairs``
        (checked, ``(P, 2)``); candidate k fills columns ``k * m:(k + 1) * m``."""

    @abstractmethod
    def dense_maps(self, data: Sequence[MatchData], pairs: np.ndarray,
                   vertices: Sequence[np.ndarray], *, options: dict) -> list[np.ndarray]:
        """The matcher's dense point map of each pair (checked, ``(P, 2)``): the target
        vertex (cleaned mesh) of every source vertex in ``vertices[p]``; -1 where the
        pair has no map (e.g. no valid alignment)."""

    def dense_positions(self, data: Sequence[MatchData], pairs: np.ndarray,
                        vertices: Sequence[np.ndarray], *, options: dict) -> list[np.ndarray]:
        """A :attr:`spatial` matcher's alignment of each pair (checked, ``(P, 2)``): where
        it puts every source vertex in ``vertices[p]``, in the target's input coordinates,
        ``(n, 3)``; NaN rows where the pair has no alignment."""
        raise NotImplementedError(f"matcher {self.name!r} places no points in space")

    def to_arrays(self, payloads: Sequence[Any]) -> dict[str, np.ndarray]:
        """Numeric arrays (names without :attr:`stored_prefix`) of several shapes' data."""
        raise NotImplementedError(f"matcher {self.name!r} stores no per-shape data")

    def from_arrays(self, arrays: dict[str, np.ndarray], index: int, shape: Shape,
                    samples: np.ndarray) -> Any | None:
        """Per-shape data ``index`` back from :meth:`to_arrays` output, or None when the
        arrays lack what this matcher needs (stores of older versions)."""
        return None

    def __repr__(self) -> str:
        return f"<matcher {self.name!r}>"


def check_samples(shape: Shape, samples) -> np.ndarray:
    """``samples`` as int64 vertex ids of ``shape``; InputError naming the shape if not."""
    s = np.asarray(samples)
    if s.ndim != 1 or s.size == 0:
        raise InputError(f"shape {shape.id}: samples must be a non-empty 1-D array of vertex "
                         f"ids, got shape {s.shape}")
    if not np.issubdtype(s.dtype, np.integer):
        raise InputError(f"shape {shape.id}: samples must be integer vertex ids, got {s.dtype}")
    s = s.astype(np.int64)
    if s.min() < 0 or s.max() >= shape.n_vertices:
        raise InputError(f"shape {shape.id}: sample vertex ids must be in 0..{shape.n_vertices - 1}"
                         f", got {int(s.min())}..{int(s.max())}")
    return s


def check_data_pairs(data: Sequence[MatchData], pairs) -> tuple[list[MatchData], np.ndarray]:
    """Checked per-shape data (one matcher) and pairs ``(P, 2)`` of indices into it."""
    data = list(data)
    if not data:
        raise InputError("no MatchData given")
    kinds = {d.matcher for d in data}
    if len(kinds) != 1:
        raise InputError(f"shapes were prepared for different matchers {sorted(kinds)}: "
                         "prepare every shape with the same matcher (see choose_matcher)")
    for k, d in enumerate(data):
        if not isinstance(d, MatchData):
            raise InputError(f"data[{k}] is a {type(d).__name__}, not MatchData")
        if d.samples.size == 0:
            raise InputError(f"shape {d.shape_id} (data[{k}]) has no samples")
    try:
        p = np.asarray(pairs)
    except Exception as exc:  # ragged input
        raise InputError(f"pairs is not an integer array ({exc})") from None
    if p.size == 0:
        p = p.reshape(0, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(f"pairs must have shape (P, 2), got {p.shape}")
    if p.size and not np.issubdtype(p.dtype, np.integer):
        raise InputError(f"pairs must hold integer indices into data, got dtype {p.dtype}")
    p = p.astype(np.int64)
    if p.size and (p.min() < 0 or p.max() >= len(data)):
        bad = int(np.flatnonzero((p < 0).any(axis=1) | (p >= len(data)).any(axis=1))[0])
        raise InputError(f"pair {bad} is ({p[bad, 0]}, {p[bad, 1]}): index out of range for "
                         f"{len(data)} shapes")
    self_pairs = np.flatnonzero(p[:, 0] == p[:, 1])
    if self_pairs.size:
        q = int(self_pairs[0])
        raise InputError(f"pair {q} is ({p[q, 0]}, {p[q, 1]}): a shape paired with itself")
    return data, p


def with_reverse(pairs: np.ndarray, round_trip) -> np.ndarray:
    """``pairs``, followed by the reverse pairs it lacks when the round trip needs them."""
    if round_trip is None:
        return pairs
    have = {(int(a), int(b)) for a, b in pairs}
    extra = sorted({(b, a) for a, b in have if (b, a) not in have})
    return np.concatenate([pairs, np.array(extra, dtype=np.int64)]) if extra else pairs
