"""The pairwise map of two shapes by one matcher alone (no network): ``fmapflow match``.

What the network starts from, to compare with what it returns: the matcher's dense point
map (:meth:`fmapflow.maps.matcher.Matcher.dense_maps`) between two meshes, in the vertex
ids of their files.
"""

from __future__ import annotations

from collections.abc import MutableMapping

import numpy as np

from ..errors import InputError
from ..geometry.mesh import Shape
from ..geometry.sampling import sample_vertices
from .initial import dense_maps, prepare_matching
from .probe import choose_matcher
from .registry import get_matcher

__all__ = ["align_shapes", "file_rows", "match_shapes"]


def file_rows(shape: Shape, vertices, *, what: str = "source") -> np.ndarray:
    """Cleaned-mesh rows of file vertex ids; InputError naming the ids that are out of
    range or were removed by cleaning."""
    v = np.asarray(vertices, dtype=np.int64).ravel()
    n_file = (shape.n_vertices if shape.source_vertex_ids is None
              else int(shape.source_vertex_ids.max()) + 1)
    bad = v[(v < 0) | (v >= n_file)]
    if bad.size:
        raise InputError(f"{what} {shape.id!r}: vertex id(s) {bad[:5].tolist()} out of range "
                         f"(ids 0..{n_file - 1})")
    rows = shape.map_vertex_ids(v)
    if (rows < 0).any():
        raise InputError(f"{what} {shape.id!r}: vertex id(s) {v[rows < 0][:5].tolist()} were "
                         "removed by cleaning (unreferenced or degenerate)")
    return rows


def _file_ids(shape: Shape, rows: np.ndarray) -> np.ndarray:
    if shape.source_vertex_ids is None:
        return rows
    out = np.full(rows.shape, -1, dtype=np.int64)
    ok = rows >= 0
    out[ok] = shape.source_vertex_ids[rows[ok]]
    return out


def match_shapes(
    source: Shape,
    target: Shape,
    *,
    matcher: str = "auto",
    vertices=None,
    samples: int = 60,
    seed: int = 0,
    source_samples: np.ndarray | None = None,
    target_samples: np.ndarray | None = None,
    cache: MutableMapping | None = None,
) -> tuple[np.ndarray, str]:
    """The matcher's dense map from ``source`` to ``target``.

    Parameters
    ----------
    source, target : Shape
    matcher : str
        A registered matcher or ``"auto"`` (for two shapes: chosen from their topology).
    vertices : array_like of int, optional
        File vertex ids of the source to map (default: every vertex of the file).
    samples, seed : int
        The matcher's samples per shape and seed (a run's: ``Config.samples``, ``.seed``).
    source_samples, target_samples : ndarray, optional
        Use these sample vertices (cleaned-mesh ids) instead of farthest-point samples --
        a run's stored samples reproduce its matcher exactly.
    cache : mutable mapping, optional
        The matcher's per-shape data by ``(shape id, matcher)``, filled and reused (e.g.
        an :class:`collections.OrderedDict` that the caller bounds): repeated calls on the
        same shapes then prepare each once (the spectral matcher's bases and
        descriptors are most of a call's time).  One cache per set of samples (a run's).

    Returns
    -------
    image : ndarray of int64
        Target file vertex id per requested source vertex (-1: the pair has no map; with
        ``vertices=None``, also for source file vertices removed by cleaning).
    matcher : str
        The matcher used.
    """
    name, data, rows = _prepared(source, target, matcher, vertices, samples, seed,
                                 source_samples, target_samples, cache)
    img = dense_maps(data, np.array([[0, 1]]), vertices=[rows])[0]
    out = _file_ids(target, img)
    if vertices is None and source.source_vertex_ids is not None:
        full = np.full(int(source.source_vertex_ids.max()) + 1, -1, dtype=np.int64)
        full[source.source_vertex_ids] = out
        out = full
    return out, name


def align_shapes(
    source: Shape,
    target: Shape,
    *,
    matcher: str,
    vertices,
    samples: int = 60,
    seed: int = 0,
    source_samples: np.ndarray | None = None,
    target_samples: np.ndarray | None = None,
    cache: MutableMapping | None = None,
) -> np.ndarray:
    """Where a spatial matcher's alignment puts source vertices (target input coordinates).

    The same alignment as :func:`match_shapes` (same arguments), before its nearest-vertex
    step (:meth:`fmapflow.maps.matcher.Matcher.dense_positions`).

    Returns
    -------
    ndarray, shape (len(vertices), 3)
        NaN rows where the pair has no alignment.
    """
    name, data, rows = _prepared(source, target, matcher, vertices, samples, seed,
                                 source_samples, target_samples, cache)
    return get_matcher(name).dense_positions(data, np.array([[0, 1]]), [rows], options={})[0]


def _prepared(source, target, matcher, vertices, samples, seed, source_samples,
              target_samples, cache):
    """(matcher name, per-shape data of the two shapes, source rows) of a pairwise call."""
    name = choose_matcher([source, target]) if matcher == "auto" else matcher
    smp = [sample_vertices(s, samples, seed=seed) if given is None else np.asarray(given)
           for s, given in ((source, source_samples), (target, target_samples))]
    data = []
    for s, m in zip((source, target), smp, strict=True):
        key = (s.id, name)
        if cache is not None and key in cache:
            if hasattr(cache, "move_to_end"):  # an OrderedDict bounded by its owner: LRU
                cache.move_to_end(key)
            data.append(cache[key])
            continue
        d = prepare_matching(s, m, matcher=name, seed=seed)
        if cache is not None:
            cache[key] = d
        data.append(d)
    if vertices is None:
        rows = np.arange(source.n_vertices)
    else:
        rows = file_rows(source, vertices)
    return name, data, rows
