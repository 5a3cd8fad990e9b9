"""The ``spectral`` matcher: intrinsic matching of organic, near-isometric shapes.

Per shape, WKS descriptors and refinement points on a 100-eigenpair cotangent basis
(:func:`fmapflow.maps.spectral_match.precompute_shape`); per pair, the descriptor-initialized,
refined functional map and its candidates (:func:`fmapflow.maps.spectral_match.match_pair`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry.basis import Basis, compute_basis
from ..geometry.mesh import Shape
from ..log import get_logger
from . import spectral_match as sm
from .matcher import MatchData, Matcher, Requirements

__all__ = ["SpectralMatcher"]

log = get_logger("fmapflow.maps.initial")


class SpectralMatcher(Matcher):
    """Descriptor-initialized, refined functional maps (:mod:`fmapflow.maps.spectral_match`)."""

    name = "spectral"
    summary = "intrinsic matching (organic, near-isometric single-component manifolds)"
    requires = Requirements(manifold=True)
    #: WKS descriptors over the whole basis want this many eigenpairs
    basis_size = 100
    # SHREC'07: the network improves most with it (benchmarks/results/shrec07_network.json)
    round_trip = 0.05
    refine_size = 60
    isometric = True  # refined networks get orthogonal maps (Matcher.isometric)

    def prepare(self, shape: Shape, samples: np.ndarray, *, basis: Basis | None = None,
                seed: int = 0, **options) -> sm.SpectralShape:
        k_need = max(self.basis_size, int(options.get("k_desc", self.basis_size)))
        if basis is not None and (basis.K < k_need or basis.kind != "cotan"
                                  or basis.n_vertices != shape.n_vertices):
            log.debug("shape %s: the given basis (%s, K=%d) is not usable by the spectral "
                      "matcher: computing a cotan basis with %d eigenpairs", shape.id,
                      basis.kind, basis.K, k_need)
            basis = None
        if basis is None:
            basis = compute_basis(shape, k=k_need, method="cotan", seed=seed)
        return sm.precompute_shape(shape, basis, seed=seed, **options)

    def dense_maps(self, data, pairs, vertices, *, options) -> list[np.ndarray]:
        options = dict(options)
        options.pop("n_candidates", None)
        out = []
        for p, (i, j) in enumerate(map(tuple, pairs.tolist())):
            src, dst = data[i].payload, data[j].payload
            match = sm.match_pair(src, dst, n_candidates=1, **options)[0]
            out.append(np.asarray(sm.map_vertices(match, src, dst,
                                                  np.asarray(vertices[p], dtype=np.int64)),
                                  dtype=np.int64))
        return out

    def match(self, data: Sequence[MatchData], pairs, out, dist, *, n_candidates,
              round_trip, options) -> None:
        options = dict(options)
        options.pop("n_candidates", None)
        c = n_candidates
        m = out.shape[1] // c
        cache: dict[tuple[int, int], list[sm.PairMatch]] = {}

        def get(i, j):
            key = (int(i), int(j))
            if key not in cache:
                cache[key] = sm.match_pair(data[i].payload, data[j].payload, n_candidates=c,
                                           **options)
            return cache[key]

        for p, (i, j) in enumerate(pairs):
            src, dst = data[i].payload, data[j].payload
            v = data[i].samples
            fwd = get(i, j)
            bwd = get(j, i) if round_trip is not None else None
            for k, match in enumerate(fwd[:c]):
                img = sm.map_vertices(match, src, dst, v)
                cols = slice(k * m, k * m + v.size)
                if bwd is not None and k < len(bwd):
                    back = sm.map_vertices(bwd[k], dst, src, img)
                    d = np.linalg.norm(src.points[back] - src.points[v], axis=1)
                    dist[p, cols] = d
                    img = np.where(d <= round_trip, img, -1)
                out[p, cols] = img
