"""The matchers by name, and the interface of the policies that pick one for ``"auto"``.

Adding a matcher: write its module (a :class:`~fmapflow.maps.matcher.Matcher` subclass)
and add one line to :data:`MATCHERS`.  ``Config.matcher``, the CLI's ``--matcher`` choices
and the workflow all read this registry.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

from ..errors import InputError
from ..geometry.mesh import Shape
from ..log import get_logger
from .matcher import Matcher
from .matcher_rigid import RigidMatcher
from .matcher_spectral import SpectralMatcher
from .matcher_upright import UprightMatcher

__all__ = [
    "MATCHERS",
    "MatcherPolicy",
    "ShapeFacts",
    "TopologyPolicy",
    "get_matcher",
    "matcher_names",
    "register_matcher",
    "shape_facts",
]

log = get_logger("fmapflow.maps.registry")

#: Registered matchers by name.
MATCHERS: dict[str, Matcher] = {
    m.name: m for m in (RigidMatcher(), SpectralMatcher(), UprightMatcher())
}


def matcher_names() -> tuple[str, ...]:
    """Names of the registered matchers, in registration order."""
    return tuple(MATCHERS)


def get_matcher(name: str) -> Matcher:
    """The registered matcher ``name``; InputError listing the choices if there is none."""
    try:
        return MATCHERS[name]
    except (KeyError, TypeError):
        raise InputError(f"unknown matcher {name!r}: use one of {', '.join(MATCHERS)} "
                         "(or auto)") from None


def register_matcher(matcher: Matcher, *, replace: bool = False) -> None:
    """Register a matcher instance under its ``name`` (a plug-in's entry point).

    Workers look matchers up by name, so a plug-in must be imported in the workers too
    (e.g. through a Dask worker preload).
    """
    if not isinstance(matcher, Matcher):
        raise InputError(f"{matcher!r} is not a fmapflow.maps.matcher.Matcher")
    if matcher.name == "auto" or (matcher.name in MATCHERS and not replace):
        raise InputError(f"a matcher named {matcher.name!r} is already registered")
    MATCHERS[matcher.name] = matcher


# --------------------------------------------------------------------------------------
# matcher="auto"
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShapeFacts:
    """What the scan of a collection knows about a shape (for :class:`MatcherPolicy`).

    Attributes
    ----------
    id : str
    manifold : bool
        A single-component manifold mesh.
    reason : str or None
        Why not, when known (e.g. ``"3 connected components"``).
    """

    id: str
    manifold: bool
    reason: str | None = None


def shape_facts(shape: Shape) -> ShapeFacts:
    """The :class:`ShapeFacts` of a loaded shape."""
    reason = None
    if shape.n_components != 1:
        reason = f"{shape.n_components} connected components"
    elif not shape.is_manifold_mesh:
        reason = (f"non-manifold ({shape.n_nonmanifold_edges} edges, "
                  f"{shape.n_nonmanifold_vertices} vertices)")
    return ShapeFacts(id=shape.id, manifold=reason is None, reason=reason)


class MatcherPolicy(ABC):
    """How ``matcher="auto"`` picks a registered matcher for a collection
    (:data:`fmapflow.maps.probe.AUTO` is the default policy)."""

    #: Shapes of the collection the policy wants loaded (0: it decides from facts only).
    n_shapes: int = 0

    @abstractmethod
    def choose(self, facts: Sequence[ShapeFacts], shapes: Sequence[Shape] | None = None) -> str:
        """The name of the matcher for shapes described by ``facts`` (non-empty), given
        up to :attr:`n_shapes` of them loaded."""


class TopologyPolicy(MatcherPolicy):
    """The first matcher of ``preference`` whose :class:`Requirements` every shape meets.

    A manifold requirement is met when every shape is a single-component manifold mesh;
    an upright requirement is never assumed (nothing in a mesh says that a collection is
    upright), so such matchers are the user's choice.

    Parameters
    ----------
    preference : sequence of str
        Registered matcher names, most specific first (default: spectral, then rigid,
        which requires nothing).
    """

    def __init__(self, preference: Sequence[str] = ("spectral", "rigid")):
        self.preference = tuple(preference)

    def choose(self, facts: Sequence[ShapeFacts], shapes: Sequence[Shape] | None = None) -> str:
        facts = list(facts)
        if not facts:
            raise InputError("choose_matcher: no shapes given")
        bad = [f for f in facts if not f.manifold]
        for name in self.preference:
            req = get_matcher(name).requires
            if req.upright or (req.manifold and bad):
                continue
            if req.manifold:
                log.info("matcher: %s (all %d shapes are single-component manifold meshes)",
                         name, len(facts))
            elif bad:
                why = f", e.g. {bad[0].id}: {bad[0].reason}" if bad[0].reason else ""
                log.info("matcher: %s (%d of %d shapes are not single-component manifold "
                         "meshes%s)", name, len(bad), len(facts), why)
            else:
                log.info("matcher: %s", name)
            return name
        raise InputError(f"no matcher of {self.preference} applies to these shapes")
