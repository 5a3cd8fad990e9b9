"""The ``upright`` matcher: for +Y-up collections whose parts' proportions differ.

Support surfaces aligned, heights warped monotonically (:mod:`fmapflow.maps.upright`), on
the rigid matcher's per-shape data with surface normals.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from .matcher import MatchData, Requirements
from .matcher_rigid import RigidMatcher
from .rigid import RigidShape, nearest_vertices
from .upright import align_upright_pairs

__all__ = ["UprightMatcher"]


class UprightMatcher(RigidMatcher):
    """Horizontal similarity x monotone height warp (:mod:`fmapflow.maps.upright`)."""

    name = "upright"
    summary = ("upright furniture whose parts' proportions differ (stools and bar chairs "
               "among chairs): support surfaces aligned, heights warped; ~3x slower than "
               "rigid")
    requires = Requirements(upright=True)
    # not refined by default: its collections differ in proportions, and refining COSEG's
    # chairs (one level) cost label transfer .847 -> .812 and co-segmentation .975 -> .955
    refine_size = 0

    def match(self, data: Sequence[MatchData], pairs, out, dist, *, n_candidates,
              round_trip, options) -> None:
        c = n_candidates
        options, max_distance, m, shapes, need = self._batch(data, pairs, out, c, round_trip,
                                                             options)
        try:
            found = align_upright_pairs(shapes, need, k=c, **options)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        als = dict(zip(map(tuple, need.tolist()), found, strict=True))
        for p, (i, j) in enumerate(map(tuple, pairs.tolist())):
            src, dst = shapes[i], shapes[j]
            for k, al in enumerate(als[(i, j)][:c]):
                img = nearest_vertices(dst, al.apply(src.sample_points),
                                       max_distance=max_distance)
                cols = slice(k * m, k * m + img.size)
                back = als[(j, i)] if round_trip is not None else []
                if k < len(back):
                    ok = img >= 0
                    d = np.full(img.size, np.inf)
                    d[ok] = np.linalg.norm(back[k].apply(dst.vertex_tree.data[img[ok]])
                                           - src.sample_points[ok], axis=1)
                    d *= src.radius / np.sqrt(data[i].area)  # normalized -> unit-area distance
                    dist[p, cols] = d
                    img = np.where(d <= round_trip, img, -1)
                out[p, cols] = img

    def _aligned(self, data, pairs, vertices, options):
        """(max_distance, shapes, per pair the source vertices in the target's normalized
        frame, or None where the pair has no alignment)."""
        options, max_distance, _, shapes, _ = self._batch(data, pairs, np.empty((0, 1)), 1,
                                                          None, options)
        try:
            found = align_upright_pairs(shapes, pairs, k=1, **options)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        ys = [found[p][0].apply(shapes[i].vertex_tree.data[np.asarray(vertices[p],
                                                                       dtype=np.int64)])
              if found[p] else None for p, i in enumerate(pairs[:, 0].tolist())]
        return max_distance, shapes, ys

    def dense_positions(self, data, pairs, vertices, *, options) -> list[np.ndarray]:
        _, shapes, ys = self._aligned(data, pairs, vertices, options)
        return [np.full((len(vertices[p]), 3), np.nan) if y is None
                else shapes[j].denormalize(y)
                for p, (j, y) in enumerate(zip(pairs[:, 1], ys, strict=True))]

    def dense_maps(self, data, pairs, vertices, *, options) -> list[np.ndarray]:
        max_distance, shapes, ys = self._aligned(data, pairs, vertices, options)
        return [np.full(len(vertices[p]), -1, dtype=np.int64) if y is None
                else nearest_vertices(shapes[j], y, max_distance=max_distance)
                for p, (j, y) in enumerate(zip(pairs[:, 1], ys, strict=True))]

    def from_arrays(self, arrays, index, shape, samples) -> RigidShape | None:
        if "normals" not in arrays:  # stores of versions before the upright matcher
            return None
        return super().from_arrays(arrays, index, shape, samples)
