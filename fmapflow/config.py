"""Run configuration: one typed object, defaults from the paper.

Saved with every result so a run can be reproduced and a resumed run can check that it
matches the configuration it started with.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace

from .errors import InputError
from .maps.registry import get_matcher, matcher_names
from .network.latent import MU, SIGMA_CUT

__all__ = ["Config", "GROUPINGS", "INITIAL_MAPS", "LATENT_GRAPHS", "LATENT_RANKS"]

#: Graphs of latent-space pairs at upper levels.
LATENT_GRAPHS = ("knn", "complete")
#: Level-1 grouping rules (``Config.grouping``).
GROUPINGS = ("rigid", "d2")
#: How (9) chooses the latent dimension.
LATENT_RANKS = ("gap", "cut")

#: What the level-1 pairs give the recovery (7).
INITIAL_MAPS = ("samples", "dense")


@dataclass(frozen=True)
class Config:
    """Parameters of a fmapflow run (paper defaults).

    Attributes
    ----------
    basis_size : int
        K, Laplacian eigenfunctions per shape (paper: 30).
    samples : int
        Farthest-point samples per shape, i.e. functional correspondences per pair (60).
    knn : int
        k of the kNN graph Laplacian used for non-manifold shapes (12).
    basis_points : int or None
        Point budget of a kNN basis: a shape whose vertices plus surface samples would
        exceed it gets its graph on this many evenly spread surface samples, and its
        vertices get the eigenfunctions by extension
        (:func:`fmapflow.geometry.compute_basis`, ``max_points``); None = every vertex is
        a graph node, so the cost grows with the mesh resolution.  Default 2000: faster
        bases for equally accurate maps (see benchmarks/README.md, "Basis point budget").
    group_size : int
        Target size of the level-1 groups of the multi-level algorithm (30).
    interlatent_pairs : int
        Random shape pairs per group pair in problem (12) (60).
    mu : float
        Weight of the soft row-orthogonality term of (8) (100).
    sigma_cut : float
        Singular values of X* below ``sigma_cut * sigma_max`` are dropped in (9) (0.1).
    levels : int or None
        Depth of the hierarchy (1 = single-level); None chooses it from the collection size
        (:func:`fmapflow.network.grouping.levels_for`).  Stored resolved.
    matcher : str
        A registered pairwise matcher (:func:`fmapflow.maps.registry.matcher_names`:
        rigid, spectral, upright) or "auto", the policy
        :data:`fmapflow.maps.registry.AUTO` (rigid or spectral from the shapes); "upright"
        (:mod:`fmapflow.maps.upright`) is for +Y-up collections whose parts' proportions
        differ.  Stored resolved.
    pair_knn : int
        Level-1 pair graph: each shape is matched to its ``pair_knn`` nearest group mates
        in D2 (both directions, the graph made connected); 0 = all ordered pairs (the
        paper's single-level setting).
    correspondences : str or None
        The user's point-correspondence file (CSV/NPZ, :mod:`fmapflow.maps.correspondence`):
        level-1 pairs it covers use it instead of automatic matching.
    d2_pairs : int
        Point pairs of each D2 histogram (sampling noise about ``sqrt(64 / d2_pairs)`` in
        L1; grouping does not need more).
    grouping : {"rigid", "d2"}
        How the level-1 region growing compares the shapes its D2 kNN graph links:
        ``"rigid"``, by a cheap match score of each linked pair (the residual of a light
        rigid alignment, :mod:`fmapflow.workflow.scores`; average linkage,
        :mod:`fmapflow.network.linkage`); ``"d2"``, by the D2 descriptors alone (the
        paper).  Measured on mixed collections (``benchmarks/bench_grouping.py``): group
        purity 0.62 -> 0.88 on generated chairs / stools / tables, 0.91 -> 0.93 on four
        SHREC'07 classes.
    grouping_knn : int
        k of the D2 kNN graph used for region growing (paper 3.2).
    latent_graph : {"knn", "complete"}
        Which pairs of latent spaces get an inter-latent initial map (12) at upper levels.
    latent_knn : int
        k of the latent-space kNN graph when ``latent_graph="knn"``.
    initial : {"samples", "dense"}
        What level-1 pairs give (7): ``"samples"``, the functional correspondences of the
        matched farthest-point samples (paper 4.1); ``"dense"``, the mass-weighted
        pull-back of the matcher's dense point map in the reduced bases
        (``X_ij = Phi_j^T M_j Phi_i[T_ji]``, as correspondences ``C = I``, ``D = X_ij``).
        The user's point correspondences always enter as samples.
    latent_rank : {"gap", "cut"} or None
        How (9) chooses the latent dimension of a level-1 group: ``"gap"``, the largest
        relative gap of the singular values above ``sigma_cut`` (at K/2 or later,
        :func:`fmapflow.network.latent.gap_rank`); ``"cut"``, all of them (the paper).
        None: from the collection (:func:`refinement_defaults`).  Stored resolved.
    refine_size : int or None
        Consistent refinement (:mod:`fmapflow.network.refine`, Consistent ZoomOut): the
        network of every group grows from K = ``basis_size`` to this many eigenfunctions
        per shape, and the upper levels re-synchronize the groups' representatives at this
        size.  ``<= basis_size`` turns it off (the paper's network at K).  None: from the
        run's matcher, depth and meshes (:func:`refinement_defaults`: 60 for spectral; 60
        for rigid in a single-level run of manifold meshes, else off; off for upright).
        Stored resolved.
    refine_step : int
        Eigenfunctions added per refinement step.
    refine_points : int
        Farthest-point vertices per shape that the refinement's point maps run on.
    refine_knn : int
        Refinement pair graph within a group: each shape with its ``refine_knn`` nearest
        group mates in D2 (both directions, connected); 0 = all pairs.
    seed : int
        Seed of every random choice of the run.
    """

    basis_size: int = 30
    samples: int = 60
    knn: int = 12
    basis_points: int | None = 2000
    group_size: int = 30
    interlatent_pairs: int = 60
    mu: float = MU
    sigma_cut: float = SIGMA_CUT
    levels: int | None = None
    matcher: str = "auto"
    pair_knn: int = 0
    correspondences: str | None = None
    d2_pairs: int = 32768
    grouping: str = "rigid"
    grouping_knn: int = 10
    latent_graph: str = "knn"
    latent_knn: int = 10
    initial: str = "samples"
    latent_rank: str | None = None
    refine_size: int | None = None
    refine_step: int = 5
    refine_points: int = 300
    refine_knn: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        if self.matcher != "auto" and self.matcher not in matcher_names():
            raise InputError(f"unknown matcher {self.matcher!r}: use auto or one of "
                             f"{', '.join(matcher_names())}")
        if self.initial not in INITIAL_MAPS:
            raise InputError(f"unknown initial maps {self.initial!r}: use "
                             f"{' or '.join(INITIAL_MAPS)}")
        if self.refine_step < 1 or self.refine_points < 10 or self.refine_knn < 0:
            raise InputError("refine_step must be >= 1, refine_points >= 10 and refine_knn "
                             f">= 0 (got {self.refine_step}, {self.refine_points}, "
                             f"{self.refine_knn})")
        if self.latent_rank is not None and self.latent_rank not in LATENT_RANKS:
            raise InputError(f"unknown latent rank rule {self.latent_rank!r}: use "
                             f"{' or '.join(LATENT_RANKS)}")
        if self.grouping not in GROUPINGS:
            raise InputError(f"unknown grouping {self.grouping!r}: use "
                             f"{' or '.join(GROUPINGS)}")
        if self.latent_graph not in LATENT_GRAPHS:
            raise InputError(f"unknown latent graph {self.latent_graph!r}: use "
                             f"{' or '.join(LATENT_GRAPHS)}")

    @property
    def refining(self) -> bool:
        """Whether the run refines its network beyond ``basis_size``."""
        return (self.refine_size or 0) > self.basis_size

    @property
    def network_size(self) -> int:
        """Eigenfunctions per shape of the stored network (after refinement)."""
        return max(self.basis_size, self.refine_size or 0)

    @classmethod
    def default(cls, name: str):
        """The default value of field ``name`` (the CLI's defaults come from here)."""
        for f in fields(cls):
            if f.name == name:
                return f.default
        raise KeyError(name)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Config:
        data = json.loads(text)
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def refinement_defaults(config: Config, manifold) -> tuple[int, str]:
    """``(refine_size, latent_rank)`` of a run: the configuration's, or where it leaves
    them to the data (None):

    * ``refine_size``: the run matcher's :attr:`~fmapflow.maps.matcher.Matcher.refine_size`
      in runs of at most its :attr:`~fmapflow.maps.matcher.Matcher.refine_levels` levels
      (a configuration whose ``levels`` is still None counts as deeper) and, for a
      matcher with :attr:`~fmapflow.maps.matcher.Matcher.refine_manifold`, on collections
      of single-component manifold meshes only; else off.
      Measured within 0.10 (benchmarks/bench_shrec07_network.py, each class with the
      probe's matcher, the network -> refined):

      - spectral, 60 at any depth: SHREC'07 human .675 -> .776, armadillo .826 -> .854;
      - rigid, 60 in single-level runs of manifold meshes: SHREC'07 fourleg .664 -> .735,
        airplane .758 -> .859 (pyFM's network on the same initial maps: .707, .774); COSEG
        chairs lose a little (label transfer .781 -> .764).  Off on polygon soups, whose
        kNN-graph bases are not intrinsic: 40 generated chairs fell .842 -> .569 within
        0.10 (30 others .859 -> .854).  Off above one level: on 900 generated chairs (3
        levels) the refined latent spaces made the run 2.2 times as long (level 2: x7.3)
        and the across-group accuracy fell .817 -> .802; on the 8401 chairs (3 levels,
        2 workers) the refinement alone took 42 % of a level-1 group task (9.9 of 23.6 s);
      - upright, off: COSEG label transfer .847 -> .812, co-segmentation .975 -> .955.

      Co-segmentation and exploration read a refined network at ``basis_size``
      (:attr:`fmapflow.workflow.stored.StoredNetwork.basis_network`: the solution before
      the refinement where :func:`keeps_solved_network`, else the coarse latent
      functions), and so does function transfer when the refined bases are not orthogonal
      (:meth:`fmapflow.workflow.stored.StoredNetwork.functional_map`).
    * ``latent_rank``: ``"gap"`` when every shape is a single-component manifold mesh,
      else ``"cut"``.  Measured: the gap rule lifts the unrefined SHREC'07 network from
      0.58 to 0.68 and keeps COSEG's co-segmentation (0.975), while on generated chairs
      (kNN bases) it kept 17 latent functions of a group and lost 6 points.
    """
    manifold_all = bool(len(manifold)) and all(bool(m) for m in manifold)
    if config.refine_size is None:
        m = get_matcher(config.matcher)
        deep = m.refine_levels is not None and (config.levels is None
                                                or config.levels > m.refine_levels)
        soup = m.refine_manifold and not manifold_all
        size = 0 if deep or soup else m.refine_size
    else:
        size = config.refine_size
    rank = ("gap" if manifold_all else "cut") if config.latent_rank is None else \
        config.latent_rank
    return size, rank


def refines_matcher(config: Config, manifold, matcher: str | None = None) -> bool:
    """Whether a run of ``config`` (its ``matcher``, or ``matcher`` in its place) on
    meshes with these ``manifold`` flags refines its network above ``basis_size``
    (:func:`refinement_defaults`); the matcher probe weighs its scores by it
    (:class:`fmapflow.maps.probe.ProbePolicy`)."""
    if matcher is not None:
        config = replace(config, matcher=matcher)
    return refinement_defaults(config, manifold)[0] > config.basis_size


def stored_network_size(config: dict) -> int:
    """Eigenfunctions per shape of a store's network, from its recorded configuration
    (stores made before ``refine_size`` existed were not refined)."""
    return max(int(config["basis_size"]), int(config.get("refine_size") or 0))


def refined_orthogonal(config) -> bool:
    """Whether a refined run's latent bases are made orthogonal: its matcher assumes
    near-isometric shapes (:attr:`fmapflow.maps.matcher.Matcher.isometric`).  ``config``:
    a :class:`Config` or a stored configuration (dict) whose matcher is resolved."""
    name = config["matcher"] if isinstance(config, dict) else config.matcher
    try:
        return bool(get_matcher(name).isometric)
    except InputError:  # "auto" before the probe resolved it
        return False


def keeps_solved_network(config) -> bool:
    """Whether a run keeps its level-1 solution of (7)-(8) beside the refined network
    (``Y_solved``, read by :attr:`fmapflow.workflow.stored.StoredNetwork.basis_network`):
    a refined single-level run whose bases are not made orthogonal (:func:`refined_orthogonal`).
    ``config``: a resolved :class:`Config` or a stored configuration (dict)."""
    get = config.get if isinstance(config, dict) else lambda k: getattr(config, k)
    refined = int(get("refine_size") or 0) > int(get("basis_size"))
    return refined and get("levels") == 1 and not refined_orthogonal(config)


def stored_refined(config: dict) -> bool:
    """Whether a store's network was refined (:attr:`Config.refining`)."""
    return int(config.get("refine_size") or 0) > int(config["basis_size"])
