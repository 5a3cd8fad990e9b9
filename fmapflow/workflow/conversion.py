"""How a stored network's maps become point maps (``fmapflow transfer --conversion``).

Every point of a shape gets an *embedding* in the network: its spectral coordinates
carried by ``X_st`` against the target's own (an unrefined network), or the values of the
latent functions ``Phi Y^+`` (a refined one, the conversion the refinement itself uses,
:func:`fmapflow.network.refine.latent_pointmap`).

* ``"embedding"``: the target vertex nearest in the embedding.
* ``"guided"``: of the :data:`GUIDED_CANDIDATES` target vertices nearest in the
  embedding, the one nearest in space to the image of the run's matcher, a similarity
  alignment (:func:`fmapflow.maps.pointmap.guided_pointmap`); it needs the input meshes.
* ``"auto"``: guided for the unrefined runs of a spatial matcher
  (:attr:`fmapflow.maps.matcher.Matcher.spatial`: rigid, upright), else embedding.

Measured (``benchmarks/bench_conversion.py``, generated chairs at 2 and 3 levels): guided
beats the embedding alone by 0.4-1.6 points within 0.10 and 8-12 within 0.05, which
brings the network to the level of ``fmapflow match`` (-0.3 to +1.5).  On SHREC'07 airplane
and fourleg the latent embedding of the refined (default) single-level runs did better
alone (guided -1.1 and -1.4 points), hence the rule.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..config import stored_refined
from ..errors import InputError
from ..geometry.mesh import Shape
from ..maps.registry import MATCHERS

__all__ = ["CONVERSIONS", "GUIDED_CANDIDATES", "alignment_prior", "network_embeddings",
           "resolve_conversion"]

#: The point-map conversions of :meth:`fmapflow.workflow.stored.StoredNetwork.transfer`.
CONVERSIONS = ("auto", "embedding", "guided")

#: Shortlist of the guided conversion: 10 and 20 measured alike on generated chairs.
GUIDED_CANDIDATES = 20


def resolve_conversion(config: Mapping, conversion: str = "auto") -> str:
    """The conversion ``conversion`` means for a run of ``config``: "embedding" or
    "guided" (InputError for an unknown name)."""
    if conversion not in CONVERSIONS:
        raise InputError(f"unknown point-map conversion {conversion!r}: use one of "
                         f"{', '.join(CONVERSIONS)}")
    if conversion != "auto":
        return conversion
    matcher = MATCHERS.get(str(config.get("matcher")))
    spatial = matcher is not None and matcher.spatial
    return "guided" if spatial and not stored_refined(config) else "embedding"


def network_embeddings(evecs_src: np.ndarray, evecs_tgt: np.ndarray, *,
                       X: np.ndarray | None = None, Y_pinv_src: np.ndarray | None = None,
                       Y_pinv_tgt: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings of source points and of every target point in the target's space.

    Parameters
    ----------
    evecs_src : ndarray, shape (n_src, >= K_src)
        Source basis at the points to map.
    evecs_tgt : ndarray, shape (n_tgt, >= K_tgt)
    X : ndarray, shape (K_tgt, K_src), optional
        The functional map (unrefined network): ``(Phi_src X^T, Phi_tgt)``.
    Y_pinv_src, Y_pinv_tgt : ndarray, shapes (K_src, L) and (K_tgt, L), optional
        Latent bases (refined network): ``(Phi_src Y_src^+, Phi_tgt Y_tgt^+)``.
    """
    Ps, Pt = np.asarray(evecs_src, dtype=float), np.asarray(evecs_tgt, dtype=float)
    if X is not None:
        return Ps[:, : X.shape[1]] @ X.T, Pt[:, : X.shape[0]]
    if Y_pinv_src is None or Y_pinv_tgt is None:
        raise ValueError("give X, or both Y_pinv_src and Y_pinv_tgt")
    return (Ps[:, : Y_pinv_src.shape[0]] @ Y_pinv_src,
            Pt[:, : Y_pinv_tgt.shape[0]] @ Y_pinv_tgt)


def alignment_prior(target: Shape, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(prior, target vertices) of the guided conversion.

    Parameters
    ----------
    target : Shape
        The cleaned target mesh.
    image : ndarray of int, shape (n,)
        The matcher's image of each source point: a target *file* vertex id, -1 for none.

    Returns
    -------
    prior : ndarray, shape (n, 3)
        Position of each image (NaN rows: none).
    points : ndarray, shape (n_target_vertices, 3)
    """
    points = np.asarray(target.vertices, dtype=float)
    img = np.asarray(image, dtype=np.int64)
    prior = np.full((img.size, 3), np.nan)
    ok = img >= 0
    if ok.any():
        prior[ok] = points[target.map_vertex_ids(img[ok])]
    return prior, points
