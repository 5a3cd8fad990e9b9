"""The ``rigid`` matcher: similarity alignment of the whole shapes (man-made shapes, soups).

Per shape, :func:`fmapflow.maps.rigid.rigid_shape` (surface sample, principal frame, voxel
grid); per pair, the best similarity transforms of :func:`fmapflow.maps.rigid.align_pairs`
and the nearest target vertex of every transformed source sample.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry.mesh import Shape
from .matcher import MatchData, Matcher, with_reverse
from .rigid import (
    RigidShape,
    align_pairs,
    nearest_vertices,
    pair_correspondences,
    rigid_shape,
    rigid_shape_from_arrays,
    rigid_shapes_to_arrays,
)

__all__ = ["RigidMatcher"]


class RigidMatcher(Matcher):
    """Similarity alignment (:mod:`fmapflow.maps.rigid`)."""

    name = "rigid"
    summary = "rigid alignment (man-made shapes, polygon soups)"
    # on generated chairs the filter drops mostly correct correspondences between
    # different chairs, whose counterparts legitimately lie off the round trip
    round_trip = None
    # refined in single-level runs of manifold meshes only: there it costs seconds and lifts
    # SHREC'07 fourleg and airplane; on polygon soups (kNN bases) it can collapse, and above
    # one level the larger latent spaces cost x2.2 (fmapflow.config.refinement_defaults)
    refine_size = 60
    refine_levels = 1
    refine_manifold = True
    # the alignment places a point precisely within its part: the network's point maps
    # take it as a prior (guided_pointmap)
    spatial = True
    stored_prefix = "rigid_"

    def prepare(self, shape: Shape, samples: np.ndarray, *, basis=None, seed: int = 0,
                **options) -> RigidShape:
        return rigid_shape(shape, sample_ids=samples, seed=seed, **options)

    @staticmethod
    def _batch(data, pairs, out, n_candidates, round_trip, options):
        """(alignment options, max_distance, m, per-shape data, pairs + missing reverses)."""
        options = dict(options)
        max_distance = options.pop("max_distance", None)
        options.pop("k", None)
        return (options, max_distance, out.shape[1] // n_candidates,
                [d.payload for d in data], with_reverse(pairs, round_trip))

    def match(self, data: Sequence[MatchData], pairs, out, dist, *, n_candidates,
              round_trip, options) -> None:
        c = n_candidates
        options, max_distance, m, shapes, need = self._batch(data, pairs, out, c, round_trip,
                                                             options)
        al = align_pairs(shapes, need, k=c, **options)
        row = {(int(a), int(b)): r for r, (a, b) in enumerate(need)}
        for k in range(c):
            corr = pair_correspondences(shapes, need, al, candidate=k, max_distance=max_distance)
            for p in range(len(pairs)):
                i, j = int(pairs[p, 0]), int(pairs[p, 1])
                img = corr[p]
                cols = slice(k * m, k * m + img.size)
                if round_trip is not None:
                    r = row[(j, i)]
                    if al.valid[p, k] and al.valid[r, k]:
                        src = data[i]
                        back = al.alignment(r, k)
                        ok = img >= 0
                        pts = np.asarray(src.payload.denormalize(src.payload.sample_points))
                        d = np.full(img.size, np.inf)
                        # image vertex (input units of j) carried back by the reverse alignment
                        dst_v = shapes[j].denormalize(shapes[j].vertex_tree.data[img[ok]])
                        d[ok] = np.linalg.norm(back.apply(dst_v) - pts[ok], axis=1)
                        d /= np.sqrt(src.area)
                        dist[p, cols] = d
                        img = np.where(d <= round_trip, img, -1)
                out[p, cols] = img

    def dense_positions(self, data, pairs, vertices, *, options) -> list[np.ndarray]:
        options, _, _, shapes, _ = self._batch(data, pairs, np.empty((0, 1)), 1, None, options)
        al = align_pairs(shapes, pairs, k=1, **options)
        out = []
        for p, i in enumerate(pairs[:, 0].tolist()):
            v = np.asarray(vertices[p], dtype=np.int64)
            if not al.valid[p, 0]:
                out.append(np.full((v.size, 3), np.nan))
                continue
            x = shapes[i].denormalize(shapes[i].vertex_tree.data[v])
            out.append(al.alignment(p, 0).apply(x))
        return out

    def dense_maps(self, data, pairs, vertices, *, options) -> list[np.ndarray]:
        max_distance = options.get("max_distance")
        out = []
        for (_, j), y in zip(pairs.tolist(), self.dense_positions(data, pairs, vertices,
                                                                   options=options),
                             strict=True):
            if np.isnan(y).any():  # no alignment (a whole pair: all rows or none)
                out.append(np.full(len(y), -1, dtype=np.int64))
                continue
            dst = data[j].payload
            out.append(nearest_vertices(dst, dst.normalize(y), max_distance=max_distance))
        return out

    def to_arrays(self, payloads: Sequence[RigidShape]) -> dict[str, np.ndarray]:
        return rigid_shapes_to_arrays(list(payloads))

    def from_arrays(self, arrays, index, shape, samples) -> RigidShape | None:
        if "frame" not in arrays:
            return None
        rigid = rigid_shape_from_arrays(arrays, index, shape.vertices, shape_id=shape.id)
        # the stored data are only valid for the same samples
        return rigid if np.array_equal(rigid.sample_ids, samples) else None
