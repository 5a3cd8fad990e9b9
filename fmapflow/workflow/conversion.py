"""How a stored network's maps become point maps (``fmapflow transfer --conversion``).

Every point of a shape gets an *embedding* in the network: its spectral coordinates
carried by ``X_st`` against the target's own (an unrefined network), or the values of the
latent functions ``Phi Y^+`` (a refined one, the conversion the refinement itself uses,
:func:`fmapflow.network.refine.latent_pointmap`).

* ``"embedding"``: the target vertex nearest in the embedding.
* ``"guided"``: of the :data:`GUIDED_CANDIDATES` target vertices nearest in the
  embedding, the one nearest in space to where the run's matcher puts the point: its
  alignment for a spatial matcher (rigid: a similarity; upright: with a height warp,
  :meth:`fmapflow.maps.matcher.Matcher.dense_positions`), else its image
  (:func:`fmapflow.maps.pointmap.guided_pointmap`).  It needs the input meshes.
* ``"deformed"``: guided, by the alignment bent onto the target by a smooth displacement
  field fitted within the network's shortlists (:func:`fmapflow.maps.deform.deform_prior`);
  0.1-0.3 s more per pair.
* ``"parts"``: deformed, and then, when both shapes are polygon soups (more than one
  :attr:`~fmapflow.geometry.mesh.Shape.part_labels`), each source part that lands mostly
  in one target part mapped onto it box to box, to the same relative position, and each
  part bent into a target part of another shape that has its own counterpart moved to
  the nearest target part shaped like it
  (:func:`fmapflow.maps.components.fit_components`); otherwise (either shape one part, or
  a shape onto itself) it is deformed.
* ``"auto"``: parts for the runs of a spatial matcher
  (:attr:`fmapflow.maps.matcher.Matcher.spatial`: rigid, upright) that were not given the
  user's correspondences, else embedding.

Measured within 0.10 (``benchmarks/bench_conversion.py``: generated chairs at 2 and 3
levels, rigid, and at 2 levels, upright; ``benchmarks/bench_shrec07_run.py --conversions``:
SHREC'07 airplane and fourleg, one level, rigid): guided beats the embedding alone on the
chairs by 0.3-1.6 points (8-12 within 0.05), about the level of ``fmapflow match``, but
loses 1.1-1.7 points on the refined SHREC'07 runs, whose latent embedding localizes well;
deformed beats guided everywhere, by 0.4-1.4 points on the chairs and 1.4-3.6 on SHREC'07
(+0.3 and +1.9 over the embedding of the refined runs), and ``fmapflow match`` on the
chairs by 0.3-2.9; parts beats deformed on the chairs (soups) by 4.1-7.6 points and
``fmapflow match`` by 5.0-8.5 (13.8-20.5 within 0.05; five collections, 2 and 3 levels,
rigid).  The SHREC'07 meshes are single components: there parts is deformed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..config import stored_refined
from ..errors import InputError
from ..geometry.mesh import Shape
from ..log import get_logger
from ..maps.components import fit_components
from ..maps.deform import deform_prior
from ..maps.pointmap import fmap_to_pointmap, guided_pointmap
from ..maps.registry import MATCHERS
from ..network.refine import latent_pointmap

__all__ = ["CONVERSIONS", "GUIDED_CANDIDATES", "PartsMap", "alignment_prior", "convert_rows",
           "network_embeddings", "parts_map", "resolve_conversion"]

log = get_logger("fmapflow.workflow")

#: The point-map conversions of :meth:`fmapflow.workflow.stored.StoredNetwork.transfer`.
CONVERSIONS = ("auto", "embedding", "guided", "deformed", "parts")

#: Shortlist of the guided conversion: 10 and 20 measured alike on generated chairs.
GUIDED_CANDIDATES = 20


def resolve_conversion(config: Mapping, conversion: str = "auto") -> str:
    """The conversion ``conversion`` means for a run of ``config``: "embedding", "guided",
    "deformed" or "parts" (InputError for an unknown name)."""
    if conversion not in CONVERSIONS:
        raise InputError(f"unknown point-map conversion {conversion!r}: use one of "
                         f"{', '.join(CONVERSIONS)}")
    if conversion != "auto":
        return conversion
    if config.get("correspondences"):  # the user's correspondences replaced the matcher's
        return "embedding"
    matcher = MATCHERS.get(str(config.get("matcher")))
    return "parts" if matcher is not None and matcher.spatial else "embedding"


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


@dataclass(frozen=True, eq=False)
class PartsMap:
    """Every stage of the parts conversion of one pair: what :func:`parts_map` returns.

    Attributes
    ----------
    positions : ndarray, shape (n_src, 3)
        Every source vertex bent onto the target (:func:`~fmapflow.maps.deform.deform_prior`
        of the matcher's alignment); NaN rows where the matcher placed none.
    points : ndarray, shape (n_tgt, 3)
        Target vertices.
    unit : float
        sqrt(target area): the benchmarks divide errors by it.
    deformed : ndarray of int64, shape (n_src,)
        The deformed conversion's map (target rows; -1 for none).
    image : ndarray of int64, shape (n_src,)
        The parts conversion's map: ``deformed`` with the fitted components refitted.
    fitted : ndarray of bool, shape (n_src,)
        The vertices a component fit moved (none unless both shapes are soups).
    placed : ndarray, shape (n_src, 3)
        Every source vertex placed by the matcher's alignment before the bend: the frame
        of the box maps (``fit_components``' ``box_positions``).
    """

    positions: np.ndarray
    points: np.ndarray
    unit: float
    deformed: np.ndarray
    image: np.ndarray
    fitted: np.ndarray
    placed: np.ndarray


def _embeddings(st, source: str, target: str, evecs_src: np.ndarray, evecs_tgt: np.ndarray,
                *, reverse: bool) -> tuple[tuple, tuple | None]:
    """The network's embeddings source -> target and, with ``reverse``, target -> source
    (a refined network has one latent space for both directions)."""
    if stored_refined(st.config):
        net = st.network
        Ai, Aj = net.Y_pinv[net.index(source)], net.Y_pinv[net.index(target)]
        emb = network_embeddings(evecs_src, evecs_tgt, Y_pinv_src=Ai, Y_pinv_tgt=Aj)
        return emb, emb[::-1]
    emb = network_embeddings(evecs_src, evecs_tgt, X=st.functional_map(source, target))
    rev = (network_embeddings(evecs_tgt, evecs_src, X=st.functional_map(target, source))
           if reverse else None)
    return emb, rev


def _soups(st, source: str, target: str) -> tuple[Shape, Shape] | None:
    """The two cleaned meshes when both are polygon soups (more than one part) and
    distinct shapes: the pairs the parts conversion fits."""
    if source == target:
        return None
    src, tgt = st.checked_mesh(source), st.checked_mesh(target)
    return (src, tgt) if src.n_parts > 1 and tgt.n_parts > 1 else None


def _bent(guide, emb, rev) -> np.ndarray:
    """The prior of ``guide`` bent onto the target (every row; at unit target area)."""
    prior, points, unit = guide
    return deform_prior(prior / unit, points / unit, *emb, *rev) * unit


def _parts(guide, emb, rev, soups) -> PartsMap:
    _, points, unit = guide
    y = _bent(guide, emb, rev)
    deformed = guided_pointmap(*emb, y, points, candidates=GUIDED_CANDIDATES)
    if soups is None:
        return PartsMap(y, points, unit, deformed, deformed, np.zeros(len(y), dtype=bool),
                        guide[0])
    # each part snapped onto its counterpart (the whole map is needed: a part votes with
    # all its points), by box maps in the alignment's frame, before the bend
    image, fitted = fit_components(y, points, deformed, soups[0].part_labels,
                                   soups[1].part_labels, box_positions=guide[0])
    return PartsMap(y, points, unit, deformed, image, fitted, guide[0])


def parts_map(st, source: str, target: str) -> PartsMap:
    """The parts conversion of every vertex of ``source``, stage by stage.

    What ``transfer --conversion parts`` computes for a pair, with the intermediate maps
    kept (``benchmarks/bench_part_errors.py`` reads them to tell the errors of the
    deformation from those of the component choice).

    Parameters
    ----------
    st : StoredNetwork
        An open store (:func:`fmapflow.open_store`).
    source, target : str
        Shape ids.

    Returns
    -------
    PartsMap
        Rows index the source's basis vertices (:meth:`StoredNetwork.vertex_ids`) and the
        target's cleaned mesh vertices.

    Raises
    ------
    InputError
        When a mesh cannot be read or the matcher refuses the pair.
    """
    bs, bt = st.basis(source), st.basis(target)
    every = np.arange(bs.n_vertices)
    guide = _prior(st, source, target, every, explicit=True, mode="parts")
    emb, rev = _embeddings(st, source, target, bs.evecs, bt.evecs, reverse=True)
    return _parts(guide, emb, rev, _soups(st, source, target))


def convert_rows(st, source: str, target: str, rows: np.ndarray, conversion: str) -> np.ndarray:
    """Target rows of source ``rows`` through a stored network ``st`` (a
    :class:`~fmapflow.workflow.stored.StoredNetwork`) by ``conversion``: the work of
    :meth:`~fmapflow.workflow.stored.StoredNetwork.transfer_rows`."""
    mode = resolve_conversion(st.config, conversion)
    bs, bt = st.basis(source), st.basis(target)
    bent = mode in ("deformed", "parts")
    every = np.arange(bs.n_vertices) if bent else rows
    guide = (_prior(st, source, target, every, explicit=conversion != "auto", mode=mode)
             if mode != "embedding" and rows.size else None)
    if guide is None:  # the embedding alone
        if stored_refined(st.config):
            net = st.network
            return latent_pointmap(bs.evecs[rows], net.Y_pinv[net.index(source)], bt.evecs,
                                   net.Y_pinv[net.index(target)])
        return fmap_to_pointmap(st.functional_map(source, target), bs.evecs[rows],
                                bt.evecs, method="nn")
    emb, rev = _embeddings(st, source, target, bs.evecs[every], bt.evecs, reverse=bent)
    prior, points, unit = guide
    if not bent:
        return guided_pointmap(*emb, prior, points, candidates=GUIDED_CANDIDATES)
    soups = _soups(st, source, target) if mode == "parts" else None
    if soups is not None:
        return _parts(guide, emb, rev, soups).image[rows]
    return guided_pointmap(emb[0][rows], emb[1], _bent(guide, emb, rev)[rows], points,
                           candidates=GUIDED_CANDIDATES)


def _prior(st, source: str, target: str, rows: np.ndarray, *, explicit: bool,
           mode: str) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(prior, target vertices, sqrt(target area)) for source ``rows``: where a spatial
    matcher's alignment puts them, or another matcher's images.  None when a mesh cannot
    be read and the conversion was only the default (else InputError); such shapes are
    remembered (``st.unreadable``) and every pair converted without them is counted
    (``st.conversion_fallbacks``)."""
    missing = [s for s in (source, target) if s in st.unreadable]
    try:
        if missing and not explicit:
            raise InputError(st.unreadable[missing[0]])
        src, tgt = st.checked_mesh(source), st.checked_mesh(target)
    except InputError as exc:
        if explicit:
            raise InputError(f"the {mode} conversion needs the input meshes: {exc}") from None
        for s in (source, target):
            if s not in st.unreadable:
                try:
                    st.checked_mesh(s)
                except InputError as e:
                    st.unreadable[s] = str(e)
                    log.warning("point maps from %s by the network's embedding alone: %s", s, e)
        st.conversion_fallbacks += 1
        return None
    points = np.asarray(tgt.vertices, dtype=float)
    unit = float(np.sqrt(tgt.area))
    if source == target:  # a shape onto itself: every vertex is its own prior
        return points[rows], points, unit
    vertices = st.vertex_ids(source)[rows]
    matcher = MATCHERS.get(str(st.config["matcher"]))
    spatial = matcher is not None and matcher.spatial
    try:
        found = st._match_meshes(src, tgt, source, target, vertices, positions=spatial)
    except InputError as exc:  # the matcher refused the pair
        if explicit:
            raise
        log.warning("point maps %s -> %s by the network's embedding alone: %s", source,
                    target, exc)
        st.conversion_fallbacks += 1
        return None
    prior = found if spatial else alignment_prior(tgt, found)[0]
    return prior, points, unit
