"""What the generator makes: the part label table, the shape families and their styles.

Re-exported by :mod:`fmapflow.synth.chairs`, the public entry point.
"""

from __future__ import annotations

__all__ = [
    "PART_LABELS",
    "PART_DESCRIPTIONS",
    "LABEL",
    "FAMILIES",
    "STYLES",
    "SEAT",
    "BACK",
    "LEG",
    "ARM",
    "BASE",
    "RUNNER",
    "RAIL",
    "HEADREST",
    "TABLETOP",
    "SHELF",
]

# The label table: the same integer means the same part on every shape of every family.
PART_LABELS: dict[int, str] = {
    0: "seat",
    1: "back",
    2: "leg",
    3: "arm",
    4: "base",
    5: "runner",
    6: "rail",
    7: "headrest",
    8: "tabletop",
    9: "shelf",
}
PART_DESCRIPTIONS: dict[int, str] = {
    0: "seat board or round seat, plus an optional cushion on it",
    1: "backrest: panel, curved shell, slats, spindles, ladder rails, posts and the "
    "spine of an office chair",
    2: "legs of chairs, stools and tables (3-5 per shape)",
    3: "armrests: pads, posts, side panels or bent tube loops",
    4: "swivel or pedestal base: column, hub, mechanism, spokes, casters, foot disc",
    5: "sled runners (bent tubes, one per side)",
    6: "rails: stretchers between legs, aprons under the seat or top, foot rings, "
    "runner cross bars",
    7: "headrest and its posts",
    8: "table top",
    9: "lower shelf of a table",
}
LABEL: dict[str, int] = {name: k for k, name in PART_LABELS.items()}
SEAT, BACK, LEG, ARM, BASE, RUNNER, RAIL, HEADREST, TABLETOP, SHELF = range(10)

# family -> (id prefix, rng code, target edge length of the surface sampling)
FAMILIES: dict[str, tuple[str, int, float]] = {
    "chairs": ("chair", 1, 0.03),
    "stools": ("stool", 2, 0.03),
    "tables": ("table", 3, 0.04),
}
STYLES: dict[str, tuple[str, ...]] = {
    "chairs": ("four_leg", "swivel", "sled"),
    "stools": ("stool", "bar_stool", "swivel_stool"),
    "tables": ("four_leg_table", "pedestal_table"),
}
