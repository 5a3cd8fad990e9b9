"""Parameter sampling: the structural parameters of every style, and the pose.

Every parameter is drawn through a :class:`Sampler`, which records it under its name
(rounded, so manifests are compact and exact).  The order of the draws is part of the
generator: a shape is a pure function of its seed stream, so reordering, adding or removing
a draw changes the shapes (bump ``GENERATOR_VERSION`` in :mod:`fmapflow.synth.chairs`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import InputError
from .catalog import STYLES

__all__ = ["Sampler", "sample_structure", "sample_pose"]

STYLE_WEIGHTS: dict[str, tuple[float, ...]] = {
    "chairs": (0.55, 0.3, 0.15),
    "stools": (0.45, 0.3, 0.25),
    "tables": (0.65, 0.35),
}


def sample_structure(family: str, rng: np.random.Generator) -> dict[str, Any]:
    """Structural parameters of one shape of ``family``: its style, then that style's.

    Parameters
    ----------
    family : str
        A concrete family (``"chairs"``, ``"stools"`` or ``"tables"``).
    rng : numpy.random.Generator
        The shape's structure stream.

    Returns
    -------
    dict
        JSON-serializable parameters, ``family`` and ``style`` first.
    """
    s = Sampler(rng)
    s.p["family"] = family
    style = s.choice("style", STYLES[family], STYLE_WEIGHTS[family])
    _SAMPLERS[style](s)
    return s.p


def sample_pose(
    rng: np.random.Generator, yaw_jitter_deg: float, scale_range: tuple[float, float]
) -> dict[str, float]:
    """The pose ``{"scale", "yaw_deg"}``: log-uniform scale, uniform yaw.

    Parameters
    ----------
    rng : numpy.random.Generator
        The shape's pose stream.
    yaw_jitter_deg : float
        Largest yaw, degrees.
    scale_range : (float, float)
        Range of the scale.

    Returns
    -------
    dict

    Raises
    ------
    InputError
        Bad ``scale_range`` or negative ``yaw_jitter_deg``.
    """
    lo, hi = float(scale_range[0]), float(scale_range[1])
    if not (0 < lo <= hi):
        raise InputError(f"scale_range must satisfy 0 < low <= high, got {scale_range}")
    if yaw_jitter_deg < 0:
        raise InputError(f"yaw_jitter_deg must be >= 0, got {yaw_jitter_deg}")
    u_scale, u_yaw = rng.uniform(size=2)
    return {
        "scale": round(float(math.exp(math.log(lo) + u_scale * (math.log(hi) - math.log(lo)))), 6),
        "yaw_deg": round(float((2 * u_yaw - 1) * yaw_jitter_deg), 4),
    }


class Sampler:
    """Draws named parameters into ``p`` (rounded so manifests are compact and exact)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.p: dict[str, Any] = {}

    def u(self, name: str, lo: float, hi: float) -> float:
        """Uniform in [lo, hi), 4 decimals."""
        v = round(float(self.rng.uniform(lo, hi)), 4)
        self.p[name] = v
        return v

    def choice(self, name: str, options, probs=None):
        """One of ``options`` (weights ``probs``, normalised; default uniform)."""
        probs = None if probs is None else np.asarray(probs, float) / np.sum(probs)
        v = options[int(self.rng.choice(len(options), p=probs))]
        v = v.item() if isinstance(v, np.generic) else v
        self.p[name] = v
        return v

    def flag(self, name: str, prob: float) -> bool:
        """True with probability ``prob``."""
        v = bool(self.rng.uniform() < prob)
        self.p[name] = v
        return v

    def set(self, name: str, value):
        """Record a value that is not drawn (no random number is used)."""
        self.p[name] = value
        return value


def _sample_seat(s: Sampler, *, round_prob: float, w=(0.4, 0.56), d=(0.38, 0.54),
                 height=(0.4, 0.5), thick=(0.025, 0.07), cushion_prob: float = 0.2) -> None:
    shape = s.choice("seat_shape", ["box", "round"], [1 - round_prob, round_prob])
    s.u("seat_width", *w)
    if shape == "box":
        s.u("seat_depth", *d)
    else:
        s.set("seat_depth", s.p["seat_width"])
    s.u("seat_height", *height)
    s.u("seat_thickness", *thick)
    if s.flag("cushion", cushion_prob):
        s.u("cushion_thickness", 0.03, 0.07)
        s.u("cushion_inset", 0.0, 0.03)


def _sample_legs(s: Sampler, *, counts, probs, splay=(0.0, 6.0), thick=(0.025, 0.055),
                 inset=(0.0, 0.05)) -> None:
    s.choice("leg_count", counts, probs)
    s.choice("leg_profile", ["box", "round"], [0.55, 0.45])
    s.u("leg_thickness", *thick)
    if s.flag("leg_tapered", 0.4):
        s.u("leg_taper", 0.55, 1.0)
    else:
        s.set("leg_taper", 1.0)
    if s.flag("leg_splayed", 0.35):
        s.u("leg_splay_deg", *splay)
    else:
        s.set("leg_splay_deg", 0.0)
    s.u("leg_inset", *inset)


def _sample_back(s: Sampler, *, styles, probs, height=(0.3, 0.55), recline=(0.0, 18.0)) -> None:
    style = s.choice("back_style", styles, probs)
    s.u("back_height", *height)
    s.u("back_width_ratio", 0.8, 1.0)
    s.u("back_thickness", 0.02, 0.06 if style in ("solid", "curved") else 0.035)
    s.u("back_recline_deg", *recline)
    if style in ("slats", "spindles", "ladder"):
        s.choice("back_members", [2, 3, 4, 5, 6], [0.15, 0.3, 0.25, 0.2, 0.1])
        s.u("back_post_width", 0.025, 0.045)
    if style == "curved":
        s.u("back_curvature", 0.02, 0.09)


def _sample_arms(s: Sampler, *, prob: float, styles, probs) -> None:
    if not s.flag("arms", prob):
        return
    style = s.choice("arm_style", styles, probs)
    s.u("arm_height", 0.16, 0.26)
    s.u("arm_width", 0.035, 0.08)
    s.u("arm_length_ratio", 0.6, 0.95)
    s.u("arm_outset", 0.0, 0.04)
    if style == "post":
        s.flag("arm_rear_post", 0.4)


def _sample_headrest(s: Sampler, prob: float) -> None:
    if s.flag("headrest", prob):
        s.u("headrest_width_ratio", 0.45, 0.75)
        s.u("headrest_height", 0.09, 0.16)
        s.u("headrest_thickness", 0.04, 0.08)
        s.u("headrest_gap", 0.02, 0.07)
        s.choice("headrest_posts", [1, 2], [0.4, 0.6])


def _sample_stretchers(s: Sampler, styles, probs, *, height, thick) -> None:
    if s.choice("stretchers", styles, probs) != "none":
        s.u("stretcher_height", *height)
        s.u("stretcher_thickness", *thick)


def _sample_aprons(s: Sampler, prob: float, *, height) -> None:
    if s.flag("aprons", prob):
        s.u("apron_height", *height)


def _sample_foot(s: Sampler, probs, *, radius, thick, spokes, spoke_probs,
                 spoke_length) -> None:
    """Foot of a column: a disc, or radial spokes."""
    if s.choice("foot", ["disc", "spokes"], probs) == "disc":
        s.u("foot_radius", *radius)
        s.u("foot_thickness", *thick)
    else:
        s.choice("spokes", spokes, spoke_probs)
        s.u("spoke_length", *spoke_length)


def _sample_four_leg(s: Sampler) -> None:
    _sample_seat(s, round_prob=0.12)
    if s.p["seat_shape"] == "round":
        _sample_legs(s, counts=[3, 4, 5], probs=[0.35, 0.45, 0.2])
    else:
        _sample_legs(s, counts=[4, 3], probs=[0.92, 0.08])
    _sample_back(s, styles=["solid", "slats", "ladder", "spindles", "curved"],
                 probs=[0.3, 0.2, 0.2, 0.15, 0.15])
    _sample_arms(s, prob=0.3, styles=["post", "panel"], probs=[0.65, 0.35])
    _sample_headrest(s, 0.08)
    _sample_stretchers(s, ["none", "box", "h", "side"], [0.45, 0.25, 0.15, 0.15],
                       height=(0.08, 0.22), thick=(0.012, 0.025))
    _sample_aprons(s, 0.45, height=(0.03, 0.09))


def _sample_swivel(s: Sampler) -> None:
    _sample_seat(s, round_prob=0.05, height=(0.42, 0.55), thick=(0.04, 0.09), cushion_prob=0.3)
    _sample_back(s, styles=["solid", "curved"], probs=[0.55, 0.45], height=(0.35, 0.6),
                 recline=(3.0, 20.0))
    s.u("back_gap", 0.03, 0.1)
    s.u("spine_width", 0.04, 0.08)
    _sample_arms(s, prob=0.6, styles=["post"], probs=[1.0])
    _sample_headrest(s, 0.35)
    s.choice("spokes", [5, 4], [0.8, 0.2])
    s.u("spoke_length", 0.24, 0.34)
    s.u("column_radius", 0.02, 0.04)
    s.flag("casters", 0.85)
    s.flag("mechanism", 0.7)


def _sample_sled(s: Sampler) -> None:
    _sample_seat(s, round_prob=0.0, thick=(0.02, 0.05))
    _sample_back(s, styles=["solid", "curved", "slats", "ladder"], probs=[0.35, 0.35, 0.15, 0.15])
    _sample_arms(s, prob=0.3, styles=["loop", "post"], probs=[0.7, 0.3])
    s.u("runner_radius", 0.008, 0.018)
    s.u("runner_inset", 0.0, 0.05)
    s.u("runner_overhang", -0.04, 0.05)
    s.u("runner_bend", 0.03, 0.08)
    s.flag("runner_bars", 0.5)


def _sample_stool(s: Sampler) -> None:
    _sample_seat(s, round_prob=0.6, w=(0.3, 0.45), d=(0.3, 0.42), thick=(0.025, 0.06),
                 cushion_prob=0.15)
    if s.p["seat_shape"] == "round":
        _sample_legs(s, counts=[3, 4, 5], probs=[0.4, 0.45, 0.15], splay=(2.0, 12.0))
    else:
        _sample_legs(s, counts=[4], probs=[1.0], splay=(2.0, 10.0))
    _sample_stretchers(s, ["none", "box"], [0.55, 0.45], height=(0.1, 0.22),
                       thick=(0.012, 0.025))
    _sample_aprons(s, 0.25, height=(0.03, 0.07))


def _sample_bar_stool(s: Sampler) -> None:
    _sample_seat(s, round_prob=0.7, w=(0.3, 0.42), d=(0.3, 0.4), height=(0.62, 0.82),
                 thick=(0.025, 0.06), cushion_prob=0.2)
    if s.p["seat_shape"] == "round":
        _sample_legs(s, counts=[3, 4], probs=[0.4, 0.6], splay=(3.0, 10.0))
    else:
        _sample_legs(s, counts=[4], probs=[1.0], splay=(2.0, 8.0))
    s.set("stretchers", "ring" if s.p["seat_shape"] == "round" else "box")
    s.u("stretcher_height", 0.2, 0.34)
    s.u("stretcher_thickness", 0.01, 0.02)
    s.set("aprons", False)


def _sample_swivel_stool(s: Sampler) -> None:
    _sample_seat(s, round_prob=0.85, w=(0.32, 0.45), d=(0.32, 0.42), height=(0.45, 0.8),
                 thick=(0.04, 0.09), cushion_prob=0.3)
    s.u("column_radius", 0.02, 0.045)
    _sample_foot(s, [0.55, 0.45], radius=(0.16, 0.24), thick=(0.02, 0.05), spokes=[4, 5],
                 spoke_probs=[0.5, 0.5], spoke_length=(0.18, 0.28))
    if s.flag("foot_ring", 0.4 if s.p["seat_height"] > 0.6 else 0.0):
        s.u("stretcher_height", 0.22, 0.34)
        s.u("stretcher_thickness", 0.01, 0.018)
        s.u("foot_ring_radius", 0.14, 0.2)


def _sample_four_leg_table(s: Sampler) -> None:
    shape = s.choice("top_shape", ["box", "round"], [0.8, 0.2])
    if shape == "box":
        s.u("top_width", 0.8, 1.6)
        s.u("top_depth", 0.6, 1.0)
    else:
        s.u("top_width", 0.7, 1.1)
        s.set("top_depth", s.p["top_width"])
    s.u("top_height", 0.68, 0.78)
    s.u("top_thickness", 0.025, 0.06)
    s.u("top_overhang", 0.0, 0.08)
    counts, probs = ([4], [1.0]) if shape == "box" else ([3, 4], [0.4, 0.6])
    _sample_legs(s, counts=counts, probs=probs, splay=(0.0, 5.0), thick=(0.04, 0.08),
                 inset=(0.0, 0.04))
    _sample_aprons(s, 0.7, height=(0.05, 0.12))
    _sample_stretchers(s, ["none", "box", "h"], [0.7, 0.15, 0.15], height=(0.08, 0.2),
                       thick=(0.015, 0.03))
    if s.flag("shelf", 0.2 if s.p["stretchers"] == "none" and shape == "box" else 0.0):
        s.u("shelf_height", 0.1, 0.25)
        s.u("shelf_thickness", 0.015, 0.03)


def _sample_pedestal_table(s: Sampler) -> None:
    shape = s.choice("top_shape", ["round", "box"], [0.7, 0.3])
    s.u("top_width", 0.6, 1.1)
    if shape == "box":
        s.u("top_depth", 0.6, 0.9)
    else:
        s.set("top_depth", s.p["top_width"])
    s.u("top_height", 0.68, 0.78)
    s.u("top_thickness", 0.025, 0.06)
    s.u("column_radius", 0.04, 0.09)
    _sample_foot(s, [0.45, 0.55], radius=(0.2, 0.34), thick=(0.025, 0.06), spokes=[3, 4],
                 spoke_probs=[0.4, 0.6], spoke_length=(0.25, 0.4))


_SAMPLERS = {
    "four_leg": _sample_four_leg,
    "swivel": _sample_swivel,
    "sled": _sample_sled,
    "stool": _sample_stool,
    "bar_stool": _sample_bar_stool,
    "swivel_stool": _sample_swivel_stool,
    "four_leg_table": _sample_four_leg_table,
    "pedestal_table": _sample_pedestal_table,
}
