"""Part builders: seat, legs, rails, back, headrest, arms and bases, and one builder per style.

All dimensions are in canonical units, with the seat (or table top) centred at x = z = 0;
every builder adds primitives to a :class:`~.primitives.Builder` in a fixed order (the
order is part of the generated files).
"""

from __future__ import annotations

import math

import numpy as np

from .catalog import ARM, BACK, BASE, HEADREST, LEG, RAIL, RUNNER, SEAT, SHELF, TABLETOP
from .primitives import Builder, rot_x

__all__ = ["BUILDERS"]


def _seat(b: Builder, p: dict) -> None:
    W, D = p["seat_width"], p["seat_depth"]
    top, t = p["seat_height"], p["seat_thickness"]
    round_seat = p["seat_shape"] == "round"
    if round_seat:
        b.cylinder(SEAT, (0,), (0, top - t, 0), (0, top, 0), W / 2)
    else:
        b.box(SEAT, (0,), (0, top - t / 2, 0), (W, t, D))
    if p.get("cushion"):
        # the cushion sinks 5 mm into the board: intersecting, not welded
        ct, ci = p["cushion_thickness"], p["cushion_inset"]
        if round_seat:
            b.cylinder(SEAT, (1,), (0, top - 0.005, 0), (0, top + ct, 0), W / 2 - ci)
        else:
            b.box(SEAT, (1,), (0, top + ct / 2 - 0.0025, 0), (W - 2 * ci, ct + 0.005, D - 2 * ci))


def _leg_positions(p: dict, half_w: float, half_d: float, round_layout: bool) -> np.ndarray:
    """Top centres (x, z) of the legs; layouts are mirror-symmetric about x = 0."""
    n = int(p["leg_count"])
    t, inset = p["leg_thickness"], p["leg_inset"]
    theta = np.pi / n + 2 * np.pi * np.arange(n) / n  # from +Z toward +X
    if round_layout:
        rad = min(half_w, half_d) - inset - t / 2
        return np.stack([rad * np.sin(theta), rad * np.cos(theta)], 1)
    ax, az = half_w - inset - t / 2, half_d - inset - t / 2
    if n == 4:
        return np.array([[ax, az], [ax, -az], [-ax, -az], [-ax, az]])
    if n == 3:  # two front corners, one back centre
        return np.array([[ax, az], [0.0, -az], [-ax, az]])
    # otherwise: directions pushed onto the rectangle
    d = np.stack([np.sin(theta), np.cos(theta)], 1)
    k = np.maximum(np.abs(d[:, 0]) / ax, np.abs(d[:, 1]) / az)
    return d / k[:, None]


def _legs(b: Builder, p: dict, top_y: float, half_w: float, half_d: float,
          round_layout: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    """Add the legs; return each leg's axis (bottom, top) for rails."""
    xz = _leg_positions(p, half_w, half_d, round_layout)
    t, taper = p["leg_thickness"], p["leg_taper"]
    splay = math.radians(p["leg_splay_deg"])
    axes = []
    for k, (x, z) in enumerate(xz):
        out = np.array([x, 0.0, z])
        out = out / (np.linalg.norm(out) + 1e-12)
        top = np.array([x, top_y, z])
        # splayed legs lean outward; their length is chosen so the foot rests on y = 0
        bottom = top + top_y * np.array([0, -1.0, 0]) + top_y * math.tan(splay) * out
        if p["leg_profile"] == "round":
            b.cylinder(LEG, (k,), bottom, top, t / 2 * taper, t / 2)
        else:
            b.beam(LEG, (k,), bottom, top, t, t, side=(1, 0, 0), taper=taper)
        axes.append((bottom, top))
    return axes


def _at_height(axis: tuple[np.ndarray, np.ndarray], y: float) -> np.ndarray:
    bottom, top = axis
    return bottom + (top - bottom) * ((y - bottom[1]) / (top[1] - bottom[1]))


def _stretchers(b: Builder, p: dict, axes) -> None:
    """Stretchers between the legs (style ``p['stretchers']``, at ``p['stretcher_height']``)."""
    style = p["stretchers"]
    if style == "none":
        return
    y, rt = p["stretcher_height"], p["stretcher_thickness"]
    key = "stretcher"
    pts = [_at_height(a, y) for a in axes]
    n = len(pts)
    round_rails = p.get("leg_profile") == "round"

    def rail(i, a, c):
        if round_rails:
            b.cylinder(RAIL, (key, i), a, c, rt / 2)
        else:
            b.beam(RAIL, (key, i), a, c, rt, rt, side=(0, 1, 0))

    if style == "ring":
        rad = float(np.mean([math.hypot(q[0], q[2]) for q in pts]))
        b.sweep(RAIL, (key, 0), _ring(b, rad, y), (0, 1, 0), radius=rt / 2, closed=True)
    elif style == "box" or n != 4:
        for i in range(n):
            rail(i, pts[i], pts[(i + 1) % n])
    elif style in ("h", "side"):
        # legs are ordered front+X, back+X, back-X, front-X: side rails join 0-1 and 3-2
        rail(0, pts[0], pts[1])
        rail(1, pts[3], pts[2])
        if style == "h":
            rail(2, (pts[0] + pts[1]) / 2, (pts[3] + pts[2]) / 2)


def _ring(b: Builder, rad: float, y: float) -> np.ndarray:
    """Closed horizontal circle of radius ``rad`` about the vertical axis at height ``y``."""
    m = b.segments(2 * np.pi * rad, lo=24, hi=128)
    phi = 2 * np.pi * np.arange(m) / m
    return np.stack([rad * np.sin(phi), np.full_like(phi, y), rad * np.cos(phi)], 1)


def _aprons(b: Builder, p: dict, axes, top_y: float) -> None:
    """Vertical boards just under the seat/top joining consecutive legs (if ``aprons``)."""
    if not p.get("aprons"):
        return
    ah = p["apron_height"]
    y = top_y - ah / 2
    pts = [_at_height(a, y) for a in axes]
    n = len(pts)
    for i in range(n):
        a, c = pts[i], pts[(i + 1) % n]
        b.beam(RAIL, ("apron", i), a, c, ah, 0.02, side=(0, 1, 0))


def _back(b: Builder, p: dict) -> tuple[float, float, float]:
    """Add the backrest (reclined about the seat's rear edge).

    Returns (width, top y, z) of the back's top edge in the upright back frame; the
    builder's transform is left set so the headrest follows the recline.
    """
    W, D, Hs = p["seat_width"], p["seat_depth"], p["seat_height"]
    style = p["back_style"]
    Wb, Hb, tb = W * p["back_width_ratio"], p["back_height"], p["back_thickness"]
    gap = p.get("back_gap", 0.0)
    y0 = Hs + gap
    z_edge = -D / 2
    if p["seat_shape"] == "round":
        # a narrower back standing on the rim, so its corners do not hang in the air
        Wb *= 0.8
        z_edge = -math.sqrt(max((W / 2) ** 2 - (Wb / 2) ** 2, 0.0))
    zc = z_edge + tb / 2
    R = rot_x(-p["back_recline_deg"])  # negative: the top leans backward (-Z)
    pivot = np.array([0.0, Hs, z_edge])
    b.frames[BACK] = R
    b.frames[HEADREST] = R
    if p["style"] == "swivel":
        # the spine: a bar under the seat rear rising behind the back (not reclined)
        sw = p["spine_width"]
        ys = Hs - p["seat_thickness"]
        b.box(BACK, ("spine", 0), (0, ys - 0.015, z_edge + 0.06), (sw, 0.03, 0.16))
        b.transform = (R, pivot)
        b.box(BACK, ("spine", 1), (0, (ys + y0 + 0.12) / 2 - 0.015, zc - tb / 2 - 0.012),
              (sw, y0 + 0.12 - ys + 0.03, 0.024))
    b.transform = (R, pivot)
    if style == "solid":
        b.box(BACK, ("panel",), (0, y0 + Hb / 2, zc), (Wb, Hb, tb))
    elif style == "curved":
        c = p["back_curvature"]
        s = np.linspace(-1, 1, b.segments(Wb, lo=8) + 1)
        path = np.stack([s * Wb / 2, np.full_like(s, y0 + Hb / 2), zc + c * (s**2 - 0.5)], 1)
        b.sweep(BACK, ("panel",), path, (0, 1, 0), rect=(tb, Hb))
    else:
        n = int(p["back_members"])
        pw = p["back_post_width"]
        for sgn, k in ((1, 0), (-1, 1)):
            x = sgn * (Wb / 2 - pw / 2)
            if style == "spindles":
                b.cylinder(BACK, ("post", k), (x, y0, zc), (x, y0 + Hb, zc), pw / 2)
            else:
                b.box(BACK, ("post", k), (x, y0 + Hb / 2, zc), (pw, Hb, tb))
        rail_h = min(0.12, 0.3 * Hb)
        inner = Wb - 2 * pw
        if style == "ladder":
            ys = y0 + Hb * np.linspace(0.35, 1.0, n) - rail_h / 2 * np.linspace(0.3, 1.0, n)
            for i, yy in enumerate(ys):
                b.box(BACK, ("rail", i), (0, yy, zc), (inner + 0.01, rail_h * 0.6, tb * 0.8))
        else:
            b.box(BACK, ("top",), (0, y0 + Hb - rail_h / 2, zc), (inner + 0.01, rail_h, tb))
            b.box(BACK, ("bottom",), (0, y0 + 0.02, zc), (inner + 0.01, 0.04, tb * 0.9))
            xs = (np.arange(n) + 1) / (n + 1) * inner - inner / 2
            sw = min(0.06, inner / (2 * n))
            for i, x in enumerate(xs):
                lo, hi = y0 + 0.03, y0 + Hb - rail_h + 0.01
                if style == "spindles":
                    b.cylinder(BACK, ("member", i), (x, lo, zc), (x, hi, zc), min(sw, tb) / 2)
                else:
                    b.box(BACK, ("member", i), (x, (lo + hi) / 2, zc), (sw, hi - lo, tb * 0.6))
    return Wb, y0 + Hb, zc


def _headrest(b: Builder, p: dict, back_w: float, back_top: float, zc: float) -> None:
    """Headrest above the back (inside the back's recline transform)."""
    if not p.get("headrest"):
        return
    w = back_w * p["headrest_width_ratio"]
    hh, th, g = p["headrest_height"], p["headrest_thickness"], p["headrest_gap"]
    y = back_top + g + hh / 2
    b.box(HEADREST, ("pad",), (0, y, zc), (w, hh, th))
    n = int(p["headrest_posts"])
    xs = [0.0] if n == 1 else [w / 4, -w / 4]
    for i, x in enumerate(xs):
        b.cylinder(HEADREST, ("post", i), (x, back_top - 0.03, zc), (x, y, zc), 0.008)


def _arms(b: Builder, p: dict) -> None:
    """Two arms, one per side (+X is instance key 0)."""
    if not p.get("arms"):
        return
    W, D, Hs, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    style, ha, aw = p["arm_style"], p["arm_height"], p["arm_width"]
    al = D * p["arm_length_ratio"]
    pad_t = 0.03
    z_back = -D / 2 + p.get("back_thickness", 0.03)
    z_front = z_back + al
    ytop = Hs + ha
    post = min(aw * 0.7, 0.035)
    for sgn, k in ((1, 0), (-1, 1)):
        x = sgn * (W / 2 + p["arm_outset"] - aw / 2)
        if style == "loop":
            r = min(0.015, aw / 3)
            path = _fillet_path(
                [(x, ytop, z_back - 0.01), (x, ytop, z_front), (x, Hs - st / 2, z_front)],
                radius=0.06, h=b.h,
            )
            b.sweep(ARM, (k,), path, (1, 0, 0), radius=r)
            continue
        y_lo = Hs - st - 0.02
        zs = [z_front - 0.04] + ([z_back + 0.04] if p.get("arm_rear_post") else [])
        if p["style"] == "swivel":
            # office-chair arms: a bracket under the seat side carries one post just
            # outside the seat, with the pad centred on it
            x = sgn * (W / 2 + p["arm_outset"] + post / 2)
            zm = (z_back + z_front) / 2 - 0.03
            inner = W / 2 - 0.08
            outer = abs(x) + post / 2
            b.box(ARM, (k,), (sgn * (inner + outer) / 2, Hs - st - 0.012, zm),
                  (outer - inner, 0.024, 0.07))
            zs = [zm]
            y_lo = Hs - st - 0.024
        b.box(ARM, (k,), (x, ytop - pad_t / 2, (z_back + z_front) / 2), (aw, pad_t, al))
        if style == "panel":
            hgt = ytop - pad_t - (Hs - st)
            b.box(ARM, (k,), (x, Hs - st + hgt / 2, (z_back + z_front) / 2),
                  (aw * 0.8, hgt, al * 0.95))
            continue
        for z in zs:
            b.box(ARM, (k,), (x, (y_lo + ytop - pad_t) / 2, z),
                  (post, ytop - pad_t - y_lo, post))


def _fillet_path(corners, *, radius: float, h: float) -> np.ndarray:
    """Polyline with rounded corners (quadratic Bezier fillets), sampled every ~h."""
    C = np.asarray(corners, float)
    pts = [C[0]]
    for i in range(1, len(C) - 1):
        d_in, d_out = C[i] - C[i - 1], C[i + 1] - C[i]
        l_in, l_out = np.linalg.norm(d_in), np.linalg.norm(d_out)
        t = min(radius, 0.45 * l_in, 0.45 * l_out)
        a, c = C[i] - d_in / l_in * t, C[i] + d_out / l_out * t
        seg = _line(pts[-1], a, h)
        pts.extend(seg[1:])
        s = np.linspace(0, 1, 7)[1:, None]
        pts.extend((1 - s) ** 2 * a + 2 * s * (1 - s) * C[i] + s**2 * c)
    pts.extend(_line(pts[-1], C[-1], h)[1:])
    return np.asarray(pts)


def _line(a, c, h: float) -> np.ndarray:
    n = max(1, math.ceil(np.linalg.norm(np.asarray(c) - a) / h))
    s = np.linspace(0, 1, n + 1)[:, None]
    return (1 - s) * np.asarray(a) + s * np.asarray(c)


def _spoke_directions(n: int) -> list[np.ndarray]:
    """Unit horizontal directions of ``n`` spokes, mirror-symmetric about x = 0."""
    phase = 0.0 if n % 2 else np.pi / n
    return [np.array([np.sin(th), 0.0, np.cos(th)])
            for th in (phase + 2 * np.pi * k / n for k in range(n))]


def _spoke_base(b: Builder, p: dict, column_top: float, *, casters: bool) -> None:
    """Column, hub and radial spokes (+ casters) of a swivel base (label BASE)."""
    L, rc = p["spoke_length"], p["column_radius"]
    cr = 0.03  # caster wheel radius
    glide = 0.015  # height of the spoke ends without casters
    end_y = 2 * cr + 0.01 if casters else glide
    hub_y = end_y + 0.04
    b.cylinder(BASE, ("hub",), (0, hub_y - 0.03, 0), (0, hub_y + 0.03, 0), rc * 1.8)
    b.cylinder(BASE, ("column",), (0, hub_y, 0), (0, column_top, 0), rc)  # into the hub
    for k, d in enumerate(_spoke_directions(int(p["spokes"]))):
        end = d * L + np.array([0, end_y + 0.012, 0])
        b.beam(BASE, ("spoke", k), np.array([0, hub_y, 0]) + d * rc, end, 0.045, 0.03,
               side=np.cross(d, (0, 1, 0)))
        if casters:
            c = d * (L - 0.01)
            b.cylinder(BASE, ("spoke", k), c + (0, end_y - 0.01, 0), c + (0, end_y + 0.01, 0),
                       0.01)
            axis = np.cross(d, (0, 1, 0)) * 0.0125
            wc = d * (L - 0.035) + np.array([0, cr, 0])
            b.cylinder(BASE, ("spoke", k), wc - axis, wc + axis, cr, side=(0, 1, 0))
        else:
            f = d * (L - 0.015)
            b.cylinder(BASE, ("spoke", k), f, f + (0, end_y + 0.012, 0), 0.018)


def _disc_foot(b: Builder, p: dict, column_top: float) -> None:
    """A foot disc on the floor and the column standing in it (label BASE)."""
    ft = p["foot_thickness"]
    b.cylinder(BASE, ("foot",), (0, 0, 0), (0, ft, 0), p["foot_radius"])
    b.cylinder(BASE, ("column",), (0, ft - 0.005, 0), (0, column_top, 0), p["column_radius"])


def _upper_body(b: Builder, p: dict) -> None:
    """Arms, back and headrest of a chair; the back's recline ends with them."""
    _arms(b, p)
    _headrest(b, p, *_back(b, p))
    b.transform = None


def _build_four_leg(b: Builder, p: dict) -> None:
    _build_stool(b, p)
    _upper_body(b, p)


def _build_swivel(b: Builder, p: dict) -> None:
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    under = Hs - st
    if p.get("mechanism"):
        b.box(BASE, ("mechanism",), (0, under - 0.025, 0), (0.18, 0.05, 0.2))
        under -= 0.05
    _spoke_base(b, p, under + 0.005, casters=p["casters"])
    _upper_body(b, p)


def _build_sled(b: Builder, p: dict) -> None:
    _seat(b, p)
    W, D, Hs, st = p["seat_width"], p["seat_depth"], p["seat_height"], p["seat_thickness"]
    r = p["runner_radius"]
    x = W / 2 - p["runner_inset"] - r
    zf, zb = D / 2 - 0.03, -D / 2 + 0.03
    y_top = Hs - st - r + 0.002
    for sgn, k in ((1, 0), (-1, 1)):
        xx = sgn * x
        path = _fillet_path(
            [(xx, y_top, zf - 0.06), (xx, y_top, zf), (xx, r, zf + p["runner_overhang"]),
             (xx, r, zb - 0.02), (xx, y_top, zb), (xx, y_top, zb + 0.06)],
            radius=p["runner_bend"], h=b.h,
        )
        b.sweep(RUNNER, (k,), path, (1, 0, 0), radius=r)
    if p.get("runner_bars"):
        for i, z in enumerate((zf + p["runner_overhang"] * 0.5 - 0.04, zb + 0.04)):
            b.cylinder(RAIL, ("bar", i), (-x, r, z), (x, r, z), r * 0.8, side=(0, 1, 0))
    _upper_body(b, p)


def _build_stool(b: Builder, p: dict) -> None:
    """Seat on legs with optional stretchers and aprons (also the base of a four-leg chair)."""
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    top_y = Hs - st + min(0.01, st / 2)  # legs run a little into the seat
    axes = _legs(b, p, top_y, p["seat_width"] / 2, p["seat_depth"] / 2,
                 p["seat_shape"] == "round")
    _stretchers(b, p, axes)
    _aprons(b, p, axes, Hs - st)


def _build_swivel_stool(b: Builder, p: dict) -> None:
    _seat(b, p)
    Hs, st = p["seat_height"], p["seat_thickness"]
    if p["foot"] == "disc":
        _disc_foot(b, p, Hs - st + 0.005)
    else:
        _spoke_base(b, p, Hs - st + 0.005, casters=False)
    if p.get("foot_ring"):
        rad, y = p["foot_ring_radius"], p["stretcher_height"]
        b.sweep(RAIL, ("ring",), _ring(b, rad, y), (0, 1, 0),
                radius=p["stretcher_thickness"] / 2, closed=True)
        # two struts hold the ring on the column (+X and -X)
        for sgn, k in ((1, 0), (-1, 1)):
            b.cylinder(RAIL, ("strut", k), (0, y, 0), (sgn * rad, y, 0),
                       p["stretcher_thickness"] / 2, side=(0, 1, 0))


def _table_top(b: Builder, p: dict) -> None:
    W, D, H, t = p["top_width"], p["top_depth"], p["top_height"], p["top_thickness"]
    if p["top_shape"] == "round":
        b.cylinder(TABLETOP, (0,), (0, H - t, 0), (0, H, 0), W / 2)
    else:
        b.box(TABLETOP, (0,), (0, H - t / 2, 0), (W, t, D))


def _build_four_leg_table(b: Builder, p: dict) -> None:
    _table_top(b, p)
    W, D, H, t, ov = (p["top_width"], p["top_depth"], p["top_height"], p["top_thickness"],
                      p["top_overhang"])
    top_y = H - t + 0.005
    axes = _legs(b, p, top_y, W / 2 - ov, D / 2 - ov, p["top_shape"] == "round")
    _aprons(b, p, axes, H - t)
    _stretchers(b, p, axes)
    if p.get("shelf"):
        pts = np.array([_at_height(a, p["shelf_height"]) for a in axes])
        lo, hi = pts.min(0), pts.max(0)
        st = p["shelf_thickness"]
        b.box(SHELF, (0,), ((lo + hi) / 2 * (1, 0, 1) + (0, p["shelf_height"], 0)),
              (hi[0] - lo[0], st, hi[2] - lo[2]))


def _build_pedestal_table(b: Builder, p: dict) -> None:
    _table_top(b, p)
    H, t, rc = p["top_height"], p["top_thickness"], p["column_radius"]
    if p["foot"] == "disc":
        _disc_foot(b, p, H - t + 0.005)
    else:
        L = p["spoke_length"]
        b.cylinder(BASE, ("column",), (0, 0.02, 0), (0, H - t + 0.005, 0), rc)
        for k, d in enumerate(_spoke_directions(int(p["spokes"]))):
            # feet slope from the column down to the floor
            b.beam(BASE, ("foot", k), d * rc * 0.5 + (0, 0.09, 0), d * L + (0, 0.012, 0),
                   0.05, 0.024, side=np.cross(d, (0, 1, 0)))


BUILDERS = {
    "four_leg": _build_four_leg,
    "swivel": _build_swivel,
    "sled": _build_sled,
    "stool": _build_stool,
    "bar_stool": _build_stool,
    "swivel_stool": _build_swivel_stool,
    "four_leg_table": _build_four_leg_table,
    "pedestal_table": _build_pedestal_table,
}
