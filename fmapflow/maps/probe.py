"""Choosing the matcher from the data: a cheap probe of every applicable matcher.

``matcher="auto"`` runs :class:`ProbePolicy`: on a few shapes spread over the collection,
each applicable registered matcher computes its dense point maps around random 3-cycles
``i -> j -> k -> i``, and is scored without ground truth:

* **cycle consistency**: the fraction of source points that come back within
  ``tol * sqrt(area)`` of where they started after the three maps (wrong maps seldom
  compose to the identity across three different shapes);
* **coverage**: the fraction of each target's farthest-point samples that have an image
  point within ``tol * sqrt(area)`` (a map that folds one part onto another, or collapses
  the shape, leaves part of the target uncovered -- and a consistent rigid map of an
  articulated shape still misses the limbs it cannot bend);
* **distortion**: the median relative change of the Euclidean distances between random
  point pairs under a map (intrinsic matchers keep them on near-isometric shapes; an
  alignment that is right up to a similarity keeps them too).

The score is ``cycle * coverage * (1 - distortion)`` (each in [0, 1]).  Matchers are
tried cheapest first (the ``preference`` list: rigid, upright, spectral); a dearer one is
chosen only when its score beats every cheaper one's by more than ``margin`` (relative:
the upright matcher costs about 3x the rigid one per pair, the spectral one more).  The
score of a matcher whose network the run would refine counts ``refine_gain`` more.  Scores
and the choice are logged and kept in the run's store (``fmapflow status --json``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry.mesh import Shape
from ..geometry.sampling import sample_vertices
from ..log import get_logger
from .initial import dense_maps, prepare_matching
from .registry import (
    MatcherPolicy,
    ShapeFacts,
    TopologyPolicy,
    get_matcher,
    matcher_names,
    shape_facts,
)

__all__ = ["AUTO", "ProbePolicy", "ProbeScore", "choose_matcher", "probe_matchers",
           "resolve_matcher", "spread_indices"]

log = get_logger("fmapflow.maps.probe")


@dataclass(frozen=True)
class ProbeScore:
    """How one matcher did on the probe (all fractions in [0, 1])."""

    matcher: str
    cycle: float
    coverage: float
    distortion: float
    score: float
    pairs: int
    seconds: float

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v)
                for k, v in asdict(self).items()}


def spread_indices(descriptors: np.ndarray, n: int, *, seed: int = 0) -> list[int]:
    """``n`` indices spread over the rows of ``descriptors`` (farthest-point sampling from
    a seeded start), so that a probe sees the collection's variety."""
    X = np.asarray(descriptors, dtype=float)
    N = len(X)
    if n >= N:
        return list(range(N))
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(N))]
    dist = np.linalg.norm(X - X[chosen[0]], axis=1)
    while len(chosen) < n:
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0:  # duplicates only
            nxt = next(k for k in range(N) if k not in chosen)
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(X - X[nxt], axis=1))
    return sorted(chosen)


def _triples(n: int, count: int, rng) -> list[tuple[int, int, int]]:
    if n < 3:
        return []
    out: set[tuple[int, int, int]] = set()
    tries = 0
    while len(out) < count and tries < 50 * count:
        tries += 1
        t = tuple(int(x) for x in rng.choice(n, 3, replace=False))
        out.add(t)
    return sorted(out)


def _score_matcher(name: str, shapes: Sequence[Shape], triples, *, points: int, tol: float,
                   samples: int, rng) -> ProbeScore:
    t0 = time.perf_counter()
    smp = [sample_vertices(s, samples, seed=0) for s in shapes]
    data = [prepare_matching(s, m, matcher=name, seed=0) for s, m in zip(shapes, smp,
                                                                       strict=True)]
    pairs = sorted({(a, b) for i, j, k in triples for a, b in ((i, j), (j, k), (k, i))})
    maps = dense_maps(data, np.array(pairs, dtype=np.int64))
    T = dict(zip(pairs, maps, strict=True))
    V = [np.asarray(s.vertices, dtype=float) for s in shapes]
    root = [np.sqrt(float(s.area)) for s in shapes]
    back = []
    for i, j, k in triples:
        v = rng.choice(shapes[i].n_vertices, min(points, shapes[i].n_vertices), replace=False)
        a = T[(i, j)][v]
        ok = a >= 0
        b = np.full(v.size, -1)
        b[ok] = T[(j, k)][a[ok]]
        ok &= b >= 0
        c = np.full(v.size, -1)
        c[ok] = T[(k, i)][b[ok]]
        ok &= c >= 0
        d = np.full(v.size, np.inf)
        d[ok] = np.linalg.norm(V[i][c[ok]] - V[i][v[ok]], axis=1) / root[i]
        back.append(d <= tol)
    cover, distort = [], []
    for (i, j), img in T.items():
        good = img >= 0
        if not good.any():
            cover.append(0.0)
            distort.append(1.0)
            continue
        tree = cKDTree(V[j][img[good]])
        near, _ = tree.query(V[j][smp[j]])
        cover.append(float(np.mean(near / root[j] <= tol)))
        u = rng.choice(np.flatnonzero(good), size=(points, 2))
        d_src = np.linalg.norm(V[i][u[:, 0]] - V[i][u[:, 1]], axis=1) / root[i]
        d_dst = np.linalg.norm(V[j][img[u[:, 0]]] - V[j][img[u[:, 1]]], axis=1) / root[j]
        keep = d_src > tol  # relative change of short distances is noise
        rel = np.abs(d_dst[keep] - d_src[keep]) / d_src[keep]
        distort.append(float(min(1.0, np.median(rel))) if rel.size else 1.0)
    cycle = float(np.mean(np.concatenate(back))) if back else 0.0
    coverage, distortion = float(np.mean(cover)), float(np.mean(distort))
    return ProbeScore(matcher=name, cycle=cycle, coverage=coverage, distortion=distortion,
                      score=cycle * coverage * (1.0 - distortion), pairs=len(pairs),
                      seconds=time.perf_counter() - t0)


def probe_matchers(
    shapes: Sequence[Shape],
    names: Sequence[str],
    *,
    cycles: int = 20,
    points: int = 200,
    tol: float = 0.05,
    samples: int = 60,
    seed: int = 0,
) -> list[ProbeScore]:
    """Score matchers on 3-cycles of ``shapes`` (module docstring), in ``names`` order.

    Parameters
    ----------
    shapes : sequence of Shape
        The probe (at least 3; e.g. :func:`spread_indices` of the collection's D2).
    names : sequence of str
        Registered matchers to try.
    cycles : int
        Random 3-cycles (each needs three dense maps).
    points : int
        Source points per cycle and point pairs per map.
    tol : float
        Unit-area distance within which a cycle "comes back" or a target point is covered.
    samples : int
        Farthest-point samples per shape (the matchers' own; the coverage test points).

    Returns
    -------
    list of ProbeScore
    """
    shapes = list(shapes)
    if len(shapes) < 3:
        raise InputError(f"the matcher probe needs at least 3 shapes, got {len(shapes)}")
    triples = _triples(len(shapes), cycles, np.random.default_rng(seed))
    out = []
    for name in names:
        rng = np.random.default_rng([seed, 1])
        try:
            out.append(_score_matcher(name, shapes, triples, points=points, tol=tol,
                                      samples=samples, rng=rng))
        except Exception as exc:  # a matcher that cannot handle the probe is not chosen
            log.warning("matcher probe: %s failed (%s: %s)", name, type(exc).__name__, exc)
    return out


class ProbePolicy(MatcherPolicy):
    """``matcher="auto"``: the matcher that does best on a probe of the collection.

    Matchers whose requirements a shape does not meet (manifold meshes for ``spectral``)
    are not tried; an ``upright`` requirement cannot be read from a mesh, so the probe
    tries it and its score says whether the collection behaves as upright.

    Parameters
    ----------
    preference : sequence of str, optional
        Registered matchers, cheapest first (default: rigid, upright, spectral, then any
        other registered one).
    n_shapes : int
        Shapes in the probe.
    margin : float
        A dearer matcher is chosen only when its score exceeds the best of the cheaper
        ones by more than this fraction of it (:meth:`margin_of`: not for a matcher
        whose runs are refined, which needs only the higher score).
    refine_gain : float
        Where the caller says which matchers the run would refine (``refined`` of
        :meth:`choose`), their scores count this fraction more: the probe scores the
        pairwise maps, and the refinement adds what it cannot see.  Measured: rigid
        single-level runs of SHREC'07 airplane and fourleg, within 0.10, .768 -> .845 and
        .656 -> .737 refined (+10 % and +12 %; ``benchmarks/bench_shrec07_run.py``).
        Without it, the airplanes' probe gave upright (never refined) 1.20 times rigid's
        score on one machine (1.07 on another), and the run fell from .845 to .652.
    **options
        Of :func:`probe_matchers`.
    """

    def __init__(self, preference: Sequence[str] | None = None, *, n_shapes: int = 10,
                 margin: float = 0.15, refine_gain: float = 0.10, **options):
        self.preference = tuple(preference) if preference is not None else None
        self.n_shapes = n_shapes
        self.margin = margin
        self.refine_gain = refine_gain
        self.options = options
        self.last: dict | None = None

    def margin_of(self, name: str, refined: Callable[[str], bool] | None = None) -> float:
        """The margin a dearer matcher must beat: none for a matcher whose runs are
        refined (``refined(name)`` where the run says, else the matcher's
        :attr:`~fmapflow.maps.matcher.Matcher.refine_size`), because the probe
        scores the pairwise maps and the refinement adds what it cannot see.  Measured on
        SHREC'07 humans (2 groups): spectral 0.157 against rigid 0.144 on the probe, but
        the network within 0.10 .753 / .670 (same group / across) against .341 / .278."""
        refines = refined(name) if refined is not None else get_matcher(name).refine_size > 0
        return 0.0 if refines else self.margin

    def candidates(self, facts: Sequence[ShapeFacts]) -> list[str]:
        order = self.preference or ("rigid", "upright", "spectral")
        names = [n for n in order if n in matcher_names()]
        names += [n for n in matcher_names() if n not in names and self.preference is None]
        manifold = all(f.manifold for f in facts)
        return [n for n in names if manifold or not get_matcher(n).requires.manifold]

    def choose(self, facts: Sequence[ShapeFacts], shapes: Sequence[Shape] | None = None, *,
               refined: Callable[[str], bool] | None = None) -> str:
        """The matcher of the collection.

        Parameters
        ----------
        facts : sequence of ShapeFacts
            Every shape of the collection (manifold or not).
        shapes : sequence of Shape, optional
            The probe's shapes (fewer than 3: the topology decides).
        refined : callable, optional
            ``refined(name)``: whether the run would refine that matcher's network
            (:func:`fmapflow.config.refinement_defaults`); such scores count
            ``refine_gain`` more.  None: no matcher's.
        """
        facts = list(facts)
        if not facts:
            raise InputError("choose_matcher: no shapes given")
        if shapes is None or len(shapes) < 3:
            log.info("matcher probe: fewer than 3 shapes; choosing from the topology")
            return TopologyPolicy().choose(facts)
        names = self.candidates(facts)
        scores = probe_matchers(shapes, names, **self.options)
        if not scores:
            return TopologyPolicy().choose(facts)
        lift = {s.matcher: 1.0 + (self.refine_gain if refined is not None
                                  and refined(s.matcher) else 0.0) for s in scores}
        chosen = scores[0]
        for s in scores[1:]:  # cheapest first: a dearer matcher must be clearly better
            need = 1.0 + self.margin_of(s.matcher, refined)
            if s.score * lift[s.matcher] > chosen.score * lift[chosen.matcher] * need:
                chosen = s
        self.last = {"chosen": chosen.matcher, "shapes": [s.id for s in shapes],
                     "scores": [s.as_dict() for s in scores],
                     "refined": sorted(n for n, v in lift.items() if v > 1.0)}
        for s in scores:
            log.info("matcher probe: %-9s score %.3f (cycles back %.3f, coverage %.3f, "
                     "distortion %.3f; %d pairs, %.1f s)", s.matcher, s.score, s.cycle,
                     s.coverage, s.distortion, s.pairs, s.seconds)
        log.info("matcher: %s (best on a probe of %d shapes; --matcher NAME overrides)",
                 chosen.matcher, len(shapes))
        return chosen.matcher


#: The policy of ``matcher="auto"``.
AUTO: MatcherPolicy = ProbePolicy()


def choose_matcher(shapes: Sequence[Shape], *, policy: MatcherPolicy | None = None) -> str:
    """The matcher for a collection by the ``auto`` policy (default :data:`AUTO`, the
    probe; with fewer than 3 shapes it decides from their topology: ``"spectral"`` when
    every shape is a single-component manifold mesh, ``"rigid"`` otherwise).

    Raises
    ------
    InputError
        If ``shapes`` is empty.
    """
    shapes = list(shapes)
    policy = AUTO if policy is None else policy
    return policy.choose([shape_facts(s) for s in shapes], shapes[: max(policy.n_shapes, 0)]
                         if policy.n_shapes else None)


def resolve_matcher(name: str, facts: Sequence[ShapeFacts],
                    shapes: Sequence[Shape] | None = None) -> str:
    """``name`` checked against the registry, or the :data:`AUTO` choice for ``"auto"``."""
    if name == "auto":
        return AUTO.choose(facts, shapes)
    return get_matcher(name).name
