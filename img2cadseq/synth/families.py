"""Seeded, reproducible procedural mechanical parts as sketch-and-extrude programs.

Every part is a `CADProgram` in metres (the DeepCAD convention) that starts with a New
extrude and compiles with `img2cadseq.cad.kernel.compile_program` to one valid solid.
Families (`FAMILIES`):

- plate_holes: rectangular plate, optionally with arc-rounded corners, with a grid or a
  bolt-circle hole pattern (holes sketched in, cut through, or counterbored).
- flange: disk with bolt-circle holes and a central bore, plus a joined hub boss.
- l_bracket: L profile (optionally filleted) extruded, holes cut through one or both legs.
- t_bracket: inverted-T profile extruded, holes in the base and optionally the web.
- stepped_shaft: coaxial cylinders of decreasing radius joined along the axis, on one or
  both sides of a collar; sometimes a keyway Cut, a bore or a cross hole.
- ring_washer: annulus, optionally notched on its rim or keyed in its bore.
- slotted_block: block with stadium-shaped slots (two lines, two arcs) cut through,
  part-way, or counterbored.
- pocketed_housing: block with a rounded-rectangle pocket cut part-depth, plus mounting
  holes in a base flange, in the pocket floor, or tapped into the walls.
- ribbed_part: base plate plus thin ribs (or a wall with gussets) joined, the ribs
  sketched on planes perpendicular to the plate.
- multi_extrude: block composed with several Join (bosses) and Cut (pockets, holes,
  counterbores) features laid out in separate cells, sometimes a side boss.
- tilted_plane: block with a feature on an inclined sketch plane: a bevel cut (maybe
  with a hole normal to it), an inclined boss (maybe with a coaxial hole), or an
  inclined through hole.

Sizes follow machining practice: parts 15-300 mm overall, walls and plates 2-25 mm,
ribs 2-8 mm, clearance holes for M3-M12 kept about a diameter from edges and from each
other. Joined features sink a little into the body they join (real overlap, not a
shared face), and through cuts overshoot the faces they pass.

`generate(n, seed)` gives part i its own generator seeded with (seed, i), so a part
does not depend on how many are generated.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from img2cadseq.cad.frames import canonical_frame, frame_from_hint
from img2cadseq.cad.program import (
    Arc,
    CADProgram,
    Circle,
    Extent,
    ExtentType,
    Extrude,
    Line,
    Loop,
    Operation,
    Point2,
    Profile,
    SketchPlane,
)

MM = 1e-3
# ISO 273 medium clearance holes for M3, M4, M5, M6, M8, M10, M12 (metres).
HOLE_DIAMETERS = (0.0034, 0.0045, 0.0055, 0.0066, 0.009, 0.011, 0.0135)
# How far a through cut runs past the faces it passes through.
OVERSHOOT = 1.0 * MM
HALF_PI = 0.5 * math.pi

NEW, JOIN, CUT = Operation.NEW, Operation.JOIN, Operation.CUT
ONE_SIDE, SYMMETRIC, TWO_SIDES = ExtentType.ONE_SIDE, ExtentType.SYMMETRIC, ExtentType.TWO_SIDES

Parts = list[Extrude]


# --- random dimensions ---------------------------------------------------------------

def _length(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A uniform length in [lo, hi] metres, rounded to 0.01 mm like a drawing dimension."""
    return round(float(rng.uniform(lo, hi)), 5)


def _hole_diameter(rng: np.random.Generator, max_d: float) -> float:
    """A standard clearance-hole diameter no larger than max_d (callers leave room for M3)."""
    fits = [d for d in HOLE_DIAMETERS if d <= max_d]
    return fits[int(rng.integers(len(fits)))]


def _penetration(rng: np.random.Generator, depth: float) -> float:
    """How far a joined feature sinks into a body `depth` thick (0.3-1.5 mm, under 30 %)."""
    return _length(rng, 0.3 * MM, min(1.5 * MM, 0.3 * depth))


def _fit_count(rng: np.random.Generator, span: float, pitch: float, most: int, least: int = 1) -> int:
    """A random count in [least, most] of items at least `pitch` apart along `span`;
    fewer (down to one) when that many do not fit."""
    fit = 1 + int(span // pitch) if span > 0 else 1
    hi = max(1, min(most, fit))
    return int(rng.integers(min(least, hi), hi + 1))


def _spread(lo: float, hi: float, n: int) -> list[float]:
    """n evenly spaced positions from lo to hi (the midpoint when n is 1)."""
    if n == 1:
        return [0.5 * (lo + hi)]
    return [float(v) for v in np.linspace(lo, hi, n)]


def _grid(xs: Sequence[float], ys: Sequence[float]) -> list[Point2]:
    return [(x, y) for x in xs for y in ys]


def _bolt_circle(radius: float, count: int, phase: float) -> list[Point2]:
    return [(radius * math.cos(phase + k * 2 * math.pi / count),
             radius * math.sin(phase + k * 2 * math.pi / count)) for k in range(count)]


def _max_on_circle(radius: float, pitch: float) -> int:
    """How many points fit on a circle of `radius` with chords at least `pitch` long."""
    return int(math.pi / math.asin(min(1.0, pitch / (2.0 * radius))))


def _slab(rng: np.random.Generator, thickness: float) -> tuple[Extent, float, float]:
    """A body `thickness` thick about its sketch plane in one of the three extent forms:
    (extent, lo, hi), the body spanning [lo, hi] along the plane normal."""
    form = int(rng.integers(3))
    if form == 0:
        return Extent(ONE_SIDE, thickness), 0.0, thickness
    if form == 1:
        return Extent(SYMMETRIC, 0.5 * thickness), -0.5 * thickness, 0.5 * thickness
    below = _length(rng, 0.2 * thickness, 0.8 * thickness)
    return Extent(TWO_SIDES, thickness - below, below), -below, thickness - below


# --- sketch loops ------------------------------------------------------------------

def loop_through(points: Sequence[Point2], sweeps: Sequence[float] | None = None) -> Loop:
    """The closed loop through `points`: side k (points[k] -> points[k+1], the last back
    to the first) is a line, or an arc turning by sweeps[k] radians when that is non-zero."""
    pts = [(float(x), float(y)) for x, y in points]
    sweeps = sweeps or [0.0] * len(pts)
    return Loop(tuple(Arc(a, b, float(s)) if s else Line(a, b)
                      for a, b, s in zip(pts, pts[1:] + pts[:1], sweeps)))


def _placed(points: Sequence[Point2], cx: float, cy: float, angle: float) -> list[Point2]:
    """Points rotated by `angle` about the origin, then moved to (cx, cy)."""
    c, s = math.cos(angle), math.sin(angle)
    return [(cx + c * x - s * y, cy + s * x + c * y) for x, y in points]


def rect_loop(cx: float, cy: float, w: float, h: float, angle: float = 0.0) -> Loop:
    """A w x h rectangle centred at (cx, cy), its w side turned `angle` from the x axis."""
    corners = [(-0.5 * w, -0.5 * h), (0.5 * w, -0.5 * h), (0.5 * w, 0.5 * h), (-0.5 * w, 0.5 * h)]
    return loop_through(_placed(corners, cx, cy, angle))


def rounded_rect_loop(cx: float, cy: float, w: float, h: float, r: float) -> Loop:
    """An axis-aligned w x h rectangle with corner arcs of radius r (0 <= r < min(w, h)/2)."""
    if r <= 0.0:
        return rect_loop(cx, cy, w, h)
    x0, x1, y0, y1 = cx - 0.5 * w, cx + 0.5 * w, cy - 0.5 * h, cy + 0.5 * h
    pts = [(x0 + r, y0), (x1 - r, y0), (x1, y0 + r), (x1, y1 - r),
           (x1 - r, y1), (x0 + r, y1), (x0, y1 - r), (x0, y0 + r)]
    return loop_through(pts, [0.0, HALF_PI] * 4)


def circle_loop(cx: float, cy: float, r: float) -> Loop:
    return Loop((Circle((float(cx), float(cy)), float(r), True),))


def stadium_loop(cx: float, cy: float, length: float, width: float, angle: float = 0.0) -> Loop:
    """A slot: two lines `length` long joined by half-circle arcs of diameter `width`,
    centred at (cx, cy), its long axis turned `angle` from the x axis."""
    half_l, half_w = 0.5 * length, 0.5 * width
    pts = [(-half_l, -half_w), (half_l, -half_w), (half_l, half_w), (-half_l, half_w)]
    return loop_through(_placed(pts, cx, cy, angle), [0.0, math.pi, 0.0, math.pi])


# --- sketch planes and extrudes ------------------------------------------------------

def _vec(v) -> tuple[float, float, float]:
    return tuple(float(c) + 0.0 for c in v)  # + 0.0 turns -0.0 into 0.0


def plane_from_normal(origin, normal, x_hint=None) -> SketchPlane:
    """The right-handed orthonormal sketch frame at `origin` with this normal: x is
    `x_hint` made perpendicular to the normal (by default the world axis least aligned
    with it) and y = normal x x."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    x, y = canonical_frame(n) if x_hint is None else frame_from_hint(n, x_hint)
    return SketchPlane(_vec(origin), _vec(x), _vec(y), _vec(n))


def _xy_plane(z: float) -> SketchPlane:
    """Horizontal plane at height z, normal +z; local (u, v) = world (x, y)."""
    return plane_from_normal((0.0, 0.0, z), (0.0, 0.0, 1.0))


def _front_plane(y: float) -> SketchPlane:
    """Vertical plane at y, normal -y; local (u, v) = world (x, z)."""
    return plane_from_normal((0.0, y, 0.0), (0.0, -1.0, 0.0))


def _side_plane(x: float) -> SketchPlane:
    """Vertical plane at x, normal +x; local (u, v) = world (y, z)."""
    return plane_from_normal((x, 0.0, 0.0), (1.0, 0.0, 0.0))


def _extrude(name: str, op: Operation, plane: SketchPlane, extent: Extent,
             profiles: Sequence[Sequence[Loop]]) -> Extrude:
    """An extrude of several profiles, each given as its loops (outer and holes)."""
    return Extrude(plane, tuple(Profile(tuple(loops)) for loops in profiles), extent, op, name)


def _each(loops: Sequence[Loop]) -> list[tuple[Loop]]:
    """One profile per loop: separate regions such as a set of holes."""
    return [(loop,) for loop in loops]


def _cut_through_z(name: str, z_lo: float, z_hi: float, loops: Sequence[Loop]) -> Extrude:
    """Cut the regions through the slab z_lo..z_hi, sketched on its bottom face."""
    return _extrude(name, CUT, _xy_plane(z_lo), Extent(TWO_SIDES, z_hi - z_lo + OVERSHOOT, OVERSHOOT),
                    _each(loops))


def _cut_down_z(name: str, z_top: float, depth: float, loops: Sequence[Loop]) -> Extrude:
    """Cut the regions `depth` down from the face at z_top, sketched on that face."""
    return _extrude(name, CUT, _xy_plane(z_top), Extent(TWO_SIDES, OVERSHOOT, depth), _each(loops))


def _holes(points: Sequence[Point2], d: float) -> list[Loop]:
    return [circle_loop(x, y, 0.5 * d) for x, y in points]


# --- families ------------------------------------------------------------------------

def _plate_holes(rng: np.random.Generator) -> Parts:
    w = _length(rng, 40 * MM, 250 * MM)
    h = _length(rng, 30 * MM, min(w, 200 * MM))
    t = _length(rng, 3 * MM, max(4 * MM, min(20 * MM, 0.12 * h)))
    short = min(w, h)
    if rng.random() < 0.35:  # bolt circle inside the inscribed circle, maybe a centre bore
        d = _hole_diameter(rng, short / 6)
        bolt_r = _length(rng, 1.5 * d, 0.5 * short - 1.5 * d)
        count = int(rng.integers(3, min(8, _max_on_circle(bolt_r, 2 * d)) + 1))
        centres = _bolt_circle(bolt_r, count, float(rng.uniform(0, 2 * math.pi / count)))
        corner = _length(rng, 1 * MM, 0.2 * short) if rng.random() < 0.6 else 0.0
        bore_max = bolt_r - 1.5 * d
        with_bore = bore_max > 2.5 * MM and rng.random() < 0.6
        bore = [circle_loop(0, 0, _length(rng, 2 * MM, bore_max))] if with_bore else []
    else:  # grid; corner arcs no larger than the edge margin keep corner holes clear
        d = _hole_diameter(rng, short / 5)
        margin = d * float(rng.uniform(1.5, 2.5))
        nx = _fit_count(rng, w - 2 * margin, 2 * d, 4, least=2)
        ny = _fit_count(rng, h - 2 * margin, 2 * d, 3)
        centres = _grid(_spread(-0.5 * w + margin, 0.5 * w - margin, nx),
                        _spread(-0.5 * h + margin, 0.5 * h - margin, ny))
        corner = _length(rng, 0.2 * margin, 0.9 * margin) if rng.random() < 0.6 else 0.0
        bore = []
    outline = rounded_rect_loop(0, 0, w, h, corner)
    holes = _holes(centres, d) + bore
    extent, z_lo, z_hi = _slab(rng, t)
    style = int(rng.integers(3))
    if style == 0:  # holes drawn in the plate sketch
        return [_extrude("plate", NEW, _xy_plane(0.0), extent, [[outline, *holes]])]
    parts = [_extrude("plate", NEW, _xy_plane(0.0), extent, [[outline]]),
             _cut_through_z("holes", z_lo, z_hi, holes)]
    if style == 2 and t >= 6 * MM:  # counterbores 1.6-1.9 d across, still clear of each other
        counterbores = _holes(centres, d * float(rng.uniform(1.6, 1.9)))
        parts.append(_cut_down_z("counterbores", z_hi, _length(rng, 0.25 * t, 0.5 * t), counterbores))
    return parts


def _flange(rng: np.random.Generator) -> Parts:
    outer_r = _length(rng, 25 * MM, 150 * MM)
    t = _length(rng, 5 * MM, max(6 * MM, min(25 * MM, 0.3 * outer_r)))
    d = _hole_diameter(rng, outer_r / 7)
    hub_r = _length(rng, 0.3 * outer_r, min(0.55 * outer_r, outer_r - 3.3 * d))
    bolt_r = float(rng.uniform(hub_r + 1.5 * d, outer_r - 1.5 * d))
    count = int(rng.integers(3, min(12, _max_on_circle(bolt_r, 2 * d)) + 1))
    bolts = _holes(_bolt_circle(bolt_r, count, float(rng.uniform(0, 2 * math.pi / count))), d)
    bore = circle_loop(0, 0, _length(rng, 0.35 * hub_r, min(0.75 * hub_r, hub_r - 2 * MM)))
    hub_h = _length(rng, 5 * MM, 40 * MM)
    extent, z_lo, z_hi = _slab(rng, t)
    p = _penetration(rng, t)
    hub_plane, hub_extent = _xy_plane(z_hi - p), Extent(ONE_SIDE, hub_h + p)
    disk = circle_loop(0, 0, outer_r)
    hub = circle_loop(0, 0, hub_r)
    if rng.random() < 0.5:  # everything in the sketches
        return [_extrude("disk", NEW, _xy_plane(0.0), extent, [[disk, bore, *bolts]]),
                _extrude("hub", JOIN, hub_plane, hub_extent, [[hub, bore]])]
    return [_extrude("disk", NEW, _xy_plane(0.0), extent, [[disk]]),
            _extrude("hub", JOIN, hub_plane, hub_extent, [[hub]]),
            _cut_through_z("bolt holes", z_lo, z_hi, bolts),
            _cut_through_z("bore", z_lo, z_hi + hub_h, [bore])]


def _leg_holes(rng: np.random.Generator, along: tuple[float, float], across: tuple[float, float]) -> list[Loop]:
    """Holes in a leg, in the leg's (along, across) frame: along[0]..along[1] is the clear
    length of the leg, across[0]..across[1] its width."""
    length, width = along[1] - along[0], across[1] - across[0]
    d = _hole_diameter(rng, min(length, width) / 4)
    m = d * float(rng.uniform(1.5, 2.0))
    n_along = _fit_count(rng, length - 2 * m, 2 * d, 3)
    n_across = _fit_count(rng, width - 2 * m, 2 * d, 3)
    return _holes(_grid(_spread(along[0] + m, along[1] - m, n_along),
                        _spread(across[0] + m, across[1] - m, n_across)), d)


def _swap(loops: Sequence[Loop]) -> list[Loop]:
    """Circles with their u and v coordinates exchanged."""
    return [circle_loop(c.center[1], c.center[0], c.radius) for loop in loops for c in loop.curves]


def _l_bracket(rng: np.random.Generator) -> Parts:
    a = _length(rng, 30 * MM, 150 * MM)  # base leg along x
    b = _length(rng, 25 * MM, 150 * MM)  # upright leg along z
    t = _length(rng, 3 * MM, min(15 * MM, 0.25 * min(a, b)))
    w = _length(rng, 20 * MM, 120 * MM)
    f = _length(rng, 1 * MM, min(10 * MM, 0.25 * (min(a, b) - t))) if rng.random() < 0.5 else 0.0
    if f:  # concave fillet in the inner corner: a clockwise quarter arc
        outline = loop_through([(0, 0), (a, 0), (a, t), (t + f, t), (t, t + f), (t, b), (0, b)],
                               [0, 0, 0, -HALF_PI, 0, 0, 0])
    else:
        outline = loop_through([(0, 0), (a, 0), (a, t), (t, t), (t, b), (0, b)])
    extent, lo, hi = _slab(rng, w)
    y_lo, y_hi = -hi, -lo  # the front plane's normal is -y
    parts = [_extrude("bracket", NEW, _front_plane(0.0), extent, [[outline]]),
             _cut_through_z("base holes", 0.0, t, _leg_holes(rng, (t + f, a), (y_lo, y_hi)))]
    if rng.random() < 0.6:  # upright holes, sketched on its outer face (local u = y, v = z)
        holes = _swap(_leg_holes(rng, (t + f, b), (y_lo, y_hi)))
        parts.append(_extrude("upright holes", CUT, _side_plane(0.0),
                              Extent(TWO_SIDES, t + OVERSHOOT, OVERSHOOT), _each(holes)))
    return parts


def _t_bracket(rng: np.random.Generator) -> Parts:
    a = _length(rng, 50 * MM, 200 * MM)  # base width along x
    t = _length(rng, 3 * MM, 15 * MM)  # base thickness
    s = _length(rng, 3 * MM, min(15 * MM, a / 5))  # web thickness
    b = _length(rng, t + 20 * MM, t + 120 * MM)  # overall height
    w = _length(rng, 20 * MM, 120 * MM)
    ha, hs = 0.5 * a, 0.5 * s
    f = _length(rng, 1 * MM, min(8 * MM, 0.25 * (ha - hs), 0.25 * (b - t))) if rng.random() < 0.5 else 0.0
    if f:
        outline = loop_through([(-ha, 0), (ha, 0), (ha, t), (hs + f, t), (hs, t + f), (hs, b),
                                (-hs, b), (-hs, t + f), (-hs - f, t), (-ha, t)],
                               [0, 0, 0, -HALF_PI, 0, 0, 0, -HALF_PI, 0, 0])
    else:
        outline = loop_through([(-ha, 0), (ha, 0), (ha, t), (hs, t), (hs, b), (-hs, b), (-hs, t), (-ha, t)])
    extent, lo, hi = _slab(rng, w)
    across = (-hi, -lo)
    right = _leg_holes(rng, (hs + f, ha), across)
    left = [circle_loop(-c.center[0], c.center[1], c.radius) for loop in right for c in loop.curves]
    parts = [_extrude("tee", NEW, _front_plane(0.0), extent, [[outline]]),
             _cut_through_z("base holes", 0.0, t, right + left)]
    if rng.random() < 0.5:  # holes through the web, sketched on its side (local u = y, v = z)
        holes = _swap(_leg_holes(rng, (t + f, b), across))
        parts.append(_extrude("web holes", CUT, _side_plane(-hs),
                              Extent(TWO_SIDES, s + OVERSHOOT, OVERSHOOT), _each(holes)))
    return parts


def _shaft_chain(rng: np.random.Generator, r: float, z: float, direction: float, count: int,
                 sections: list[tuple[float, float, float]]) -> Parts:
    """`count` joined cylinders, each narrower than the last, from the shoulder at z
    going `direction` (+1 or -1) along the axis; appends (radius, z_lo, z_hi) to sections."""
    parts = []
    for _ in range(count):
        r_next = r * float(rng.uniform(0.55, 0.88))
        if r_next < 3 * MM:
            break
        r = r_next
        length = _length(rng, 10 * MM, 50 * MM)  # six sections at most: 300 mm overall
        p = _penetration(rng, 10 * MM)
        plane = plane_from_normal((0.0, 0.0, z - direction * p), (0.0, 0.0, direction))
        parts.append(_extrude(f"step {len(sections)}", JOIN, plane, Extent(ONE_SIDE, length + p),
                              [[circle_loop(0, 0, r)]]))
        sections.append((r, min(z, z + direction * length), max(z, z + direction * length)))
        z += direction * length
    return parts


def _keyway(rng: np.random.Generator, r: float, z_lo: float, z_hi: float) -> Extrude:
    """An end-milled keyway on a section: a stadium on a plane tangent-parallel to the
    shaft at depth, cut outwards; the plane's local u runs along the axis."""
    free = z_hi - z_lo - 4 * MM  # 2 mm clear of each shoulder
    width = min(float(rng.uniform(0.4, 0.6)) * r, 0.5 * free)
    depth = width * float(rng.uniform(0.35, 0.6))
    straight = float(rng.uniform(0.3, 1.0)) * (free - width)
    shift = float(rng.uniform(-0.5, 0.5)) * (free - width - straight)
    psi = float(rng.uniform(0, 2 * math.pi))
    radial = (math.cos(psi), math.sin(psi), 0.0)
    plane = plane_from_normal(tuple((r - depth) * c for c in radial), radial, (0.0, 0.0, 1.0))
    return _extrude("keyway", CUT, plane, Extent(ONE_SIDE, depth + OVERSHOOT),
                    [[stadium_loop(0.5 * (z_lo + z_hi) + shift, 0.0, straight, width)]])


def _cross_hole(rng: np.random.Generator, r: float, z_lo: float, z_hi: float) -> Extrude:
    """A pin hole straight across a section, through both sides."""
    d = _hole_diameter(rng, min(r, (z_hi - z_lo) / 3))
    psi = float(rng.uniform(0, math.pi))
    plane = plane_from_normal((0.0, 0.0, 0.5 * (z_lo + z_hi)), (math.cos(psi), math.sin(psi), 0.0),
                              (0.0, 0.0, 1.0))
    return _extrude("cross hole", CUT, plane, Extent(SYMMETRIC, r + OVERSHOOT), [[circle_loop(0, 0, 0.5 * d)]])


def _stepped_shaft(rng: np.random.Generator) -> Parts:
    r0 = _length(rng, 8 * MM, 50 * MM)
    extent, z_lo, z_hi = _slab(rng, _length(rng, 10 * MM, 50 * MM))
    sections = [(r0, z_lo, z_hi)]
    parts = [_extrude("collar", NEW, _xy_plane(0.0), extent, [[circle_loop(0, 0, r0)]])]
    parts += _shaft_chain(rng, r0, z_hi, 1.0, int(rng.integers(1, 4)), sections)
    if rng.random() < 0.4:
        parts += _shaft_chain(rng, r0, z_lo, -1.0, int(rng.integers(1, 3)), sections)
    long_enough = [s for s in sections if s[2] - s[1] >= 15 * MM and s[0] >= 5 * MM]
    if long_enough and rng.random() < 0.5:
        parts.append(_keyway(rng, *long_enough[int(rng.integers(len(long_enough)))]))
    elif rng.random() < 0.4 and min(s[0] for s in sections) >= 5 * MM:  # hollow shaft
        bore_r = float(rng.uniform(0.2, 0.45)) * min(s[0] for s in sections)
        bottom, top = min(s[1] for s in sections), max(s[2] for s in sections)
        parts.append(_extrude("bore", CUT, _xy_plane(0.5 * (bottom + top)),
                              Extent(SYMMETRIC, 0.5 * (top - bottom) + OVERSHOOT),
                              [[circle_loop(0, 0, bore_r)]]))
    pinnable = [s for s in sections if s[0] >= 4 * MM and s[2] - s[1] >= 12 * MM]
    if pinnable and rng.random() < 0.35:
        parts.append(_cross_hole(rng, *pinnable[int(rng.integers(len(pinnable)))]))
    return parts


def _ring_washer(rng: np.random.Generator) -> Parts:
    outer_r = _length(rng, 8 * MM, 80 * MM)
    inner_r = _length(rng, 0.3 * outer_r, min(0.75 * outer_r, outer_r - 2 * MM))
    t = _length(rng, 2 * MM, max(3 * MM, min(12 * MM, 0.25 * outer_r)))
    extent, z_lo, z_hi = _slab(rng, t)
    parts = [_extrude("ring", NEW, _xy_plane(0.0), extent,
                      [[circle_loop(0, 0, outer_r), circle_loop(0, 0, inner_r)]])]
    band = outer_r - inner_r
    depth = float(rng.uniform(0.25, 0.5)) * band  # leaves at least half the band
    kind = rng.random()
    if kind < 0.35:  # notches in the rim, radially from outer_r - depth to past the rim
        count = int(rng.integers(1, 5))
        width = float(rng.uniform(0.15, 0.5)) * outer_r
        phase = float(rng.uniform(0, 2 * math.pi))
        angles = [phase + k * 2 * math.pi / count for k in range(count)]
        centre = outer_r - 0.5 * depth + 0.5 * OVERSHOOT
        notches = [rect_loop(centre * math.cos(a), centre * math.sin(a), depth + OVERSHOOT, width, a)
                   for a in angles]
        parts.append(_cut_through_z("notches", z_lo, z_hi, notches))
    elif kind < 0.6:  # a key notch in the bore, from well inside the bore to inner_r + depth
        width = float(rng.uniform(0.2, 0.5)) * inner_r
        a = float(rng.uniform(0, 2 * math.pi))
        start, end = 0.8 * inner_r, inner_r + depth
        centre = 0.5 * (start + end)
        notch = rect_loop(centre * math.cos(a), centre * math.sin(a), end - start, width, a)
        parts.append(_cut_through_z("key notch", z_lo, z_hi, [notch]))
    return parts


def _slot_room(half_w: float, half_h: float, width: float, angle: float, count: int, pitch: float) -> float:
    """The longest straight length for `count` parallel slots of `width`, `pitch` apart
    and turned `angle`, whose group fits in the box |x| <= half_w, |y| <= half_h."""
    c, s = abs(math.cos(angle)), abs(math.sin(angle))
    spread = 0.5 * (count - 1) * pitch
    room = math.inf
    for half, along, across in ((half_w, c, s), (half_h, s, c)):
        free = half - 0.5 * width - spread * across
        if free < 0:
            return -1.0
        if along > 1e-9:
            room = min(room, 2 * free / along)
    return room


def _slotted_block(rng: np.random.Generator) -> Parts:
    w = _length(rng, 30 * MM, 200 * MM)
    h = _length(rng, 30 * MM, min(w, 150 * MM))
    t = _length(rng, 5 * MM, 40 * MM)
    corner = _length(rng, 0.5 * MM, 0.15 * min(w, h)) if rng.random() < 0.5 else 0.0
    extent, z_lo, z_hi = _slab(rng, t)
    parts = [_extrude("block", NEW, _xy_plane(0.0), extent, [[rounded_rect_loop(0, 0, w, h, corner)]])]
    style = int(rng.integers(3))  # 0 through, 1 part-way, 2 counterbored
    width = _hole_diameter(rng, min(w, h) / 7)
    wide = width * float(rng.uniform(1.5, 1.7)) if style == 2 else width
    choice = rng.random()
    angle = 0.0 if choice < 0.4 else HALF_PI if choice < 0.7 else float(rng.uniform(-HALF_PI, HALF_PI))
    gap = max(wide, corner)  # a slot width from the edges, clear of the corner arcs
    pitch = wide * float(rng.uniform(2.0, 3.0))
    half_w, half_h = 0.5 * w - gap, 0.5 * h - gap
    # one slot always has room: 3 * wide <= 0.73 * min(w, h) leaves >= 8 mm of straight
    count = next(k for k in range(int(rng.integers(1, 4)), 0, -1)
                 if _slot_room(half_w, half_h, wide, angle, k, pitch) >= 2 * MM)
    room = _slot_room(half_w, half_h, wide, angle, count, pitch)
    straight = float(rng.uniform(0.4, 1.0)) * room
    c, s = math.cos(angle), math.sin(angle)
    spread = 0.5 * (count - 1) * pitch
    slack_x = half_w - 0.5 * wide - 0.5 * straight * abs(c) - spread * abs(s)
    slack_y = half_h - 0.5 * wide - 0.5 * straight * abs(s) - spread * abs(c)
    ox, oy = float(rng.uniform(-slack_x, slack_x)), float(rng.uniform(-slack_y, slack_y))
    offsets = _spread(-spread, spread, count)
    centres = [(ox - k * s, oy + k * c) for k in offsets]
    slots = [stadium_loop(x, y, straight, width, angle) for x, y in centres]
    if style == 0:
        parts.append(_cut_through_z("slots", z_lo, z_hi, slots))
    elif style == 1:
        parts.append(_cut_down_z("slots", z_hi, _length(rng, 0.3 * t, 0.7 * t), slots))
    else:
        heads = [stadium_loop(x, y, straight, wide, angle) for x, y in centres]
        parts += [_cut_down_z("slot heads", z_hi, _length(rng, 0.25 * t, 0.5 * t), heads),
                  _cut_through_z("slots", z_lo, z_hi, slots)]
    return parts


def _pocketed_housing(rng: np.random.Generator) -> Parts:
    w = _length(rng, 40 * MM, 180 * MM)
    h = _length(rng, 40 * MM, min(w, 160 * MM))
    t = _length(rng, 15 * MM, 60 * MM)
    short = min(w, h)
    variant = int(rng.integers(3))  # 0 flange holes, 1 floor holes, 2 tapped wall holes
    if variant == 2 and short / 4 < 10.5 * MM:
        variant = 1  # walls too thin to take M3 holes
    if variant == 2:  # walls at least three hole diameters thick, corner arcs within half a wall
        wall = _length(rng, 10.5 * MM, min(15 * MM, short / 4))
        corner = _length(rng, 0.5 * MM, 0.5 * wall) if rng.random() < 0.7 else 0.0
    else:
        wall = _length(rng, 3 * MM, min(15 * MM, short / 4))
        corner = _length(rng, 0.5 * MM, 0.2 * short) if rng.random() < 0.7 else 0.0
    pw, ph = w - 2 * wall, h - 2 * wall
    pocket_r = _length(rng, max(corner - wall, 0.5 * MM), 0.4 * min(pw, ph))
    pocket = rounded_rect_loop(0, 0, pw, ph, pocket_r)
    outline = rounded_rect_loop(0, 0, w, h, corner)
    if variant == 0:  # base flange with ears in x carrying the holes
        d = _hole_diameter(rng, min(9 * MM, short / 5))
        ear = _length(rng, 3.2 * d, 4.5 * d)
        rim = _length(rng, 2 * MM, ear)
        fw, fh = w + 2 * ear, h + 2 * rim
        extent, z_lo, z_hi = _slab(rng, _length(rng, 3 * MM, 12 * MM))
        p = _penetration(rng, z_hi - z_lo)
        top = z_hi + t
        ys = _spread(-0.5 * fh + 1.5 * d, 0.5 * fh - 1.5 * d, _fit_count(rng, fh - 3 * d, 2 * d, 3))
        holes = _holes(_grid([-0.5 * (w + ear), 0.5 * (w + ear)], ys), d)
        flange = rounded_rect_loop(0, 0, fw, fh, _length(rng, 1 * MM, 1.5 * d))
        return [_extrude("flange", NEW, _xy_plane(0.0), extent, [[flange]]),
                _extrude("housing", JOIN, _xy_plane(z_hi - p), Extent(ONE_SIDE, t + p), [[outline]]),
                _cut_down_z("pocket", top, _length(rng, 0.4 * t, 0.85 * t), [pocket]),
                _cut_through_z("mounting holes", z_lo, z_hi, holes)]
    extent, z_lo, z_hi = _slab(rng, t)
    depth = _length(rng, 0.4 * t, 0.85 * t)
    parts = [_extrude("housing", NEW, _xy_plane(0.0), extent, [[outline]]),
             _cut_down_z("pocket", z_hi, depth, [pocket])]
    if variant == 1:  # through the floor, a diameter (and the pocket's corner arc) from its walls
        d = _hole_diameter(rng, min(pw, ph) / 5)
        m = max(1.5 * d, pocket_r)
        xs = _spread(-0.5 * pw + m, 0.5 * pw - m, _fit_count(rng, pw - 2 * m, 2 * d, 3))
        ys = _spread(-0.5 * ph + m, 0.5 * ph - m, _fit_count(rng, ph - 2 * m, 2 * d, 3))
        parts.append(_cut_through_z("floor holes", z_lo, z_hi - depth, _holes(_grid(xs, ys), d)))
    else:  # blind holes down the middle of the corner walls, for a lid
        d = _hole_diameter(rng, wall / 3)
        cx, cy = 0.5 * (w - wall), 0.5 * (h - wall)
        parts.append(_cut_down_z("lid holes", z_hi, _length(rng, 0.4 * t, 0.8 * t),
                                 _holes(_grid([-cx, cx], [-cy, cy]), d)))
    return parts


def _rib_outline(rng: np.random.Generator, lo: float, hi: float, base: float, top: float) -> Loop:
    """A rib's side view from u = lo..hi, v = base..top: a rectangle or a trapezoid with
    sloped ends."""
    if rng.random() < 0.5:
        taper = float(rng.uniform(0.2, 1.0)) * min(top - base, 0.5 * (hi - lo) - 1 * MM)
        return loop_through([(lo, base), (hi, base), (hi - taper, top), (lo + taper, top)])
    return rect_loop(0.5 * (lo + hi), 0.5 * (base + top), hi - lo, top - base)


def _ribbed_grid(rng: np.random.Generator) -> Parts:
    """Plate with ribs along x (sketched on xz planes) and maybe across (on yz planes)."""
    w = _length(rng, 50 * MM, 250 * MM)
    h = _length(rng, 40 * MM, min(w, 200 * MM))
    t = _length(rng, 3 * MM, 12 * MM)
    corner = _length(rng, 1 * MM, 0.1 * h) if rng.random() < 0.5 else 0.0
    extent, z_lo, z_hi = _slab(rng, t)
    rib_t = _length(rng, 2 * MM, 8 * MM)
    rib_h = _length(rng, 5 * MM, min(60 * MM, 0.5 * h))
    inset = corner + _length(rng, 2 * MM, 8 * MM)
    p = _penetration(rng, t)
    base, top = z_hi - p, z_hi + rib_h
    edge = inset + 0.5 * rib_t
    parts = [_extrude("plate", NEW, _xy_plane(0.0), extent, [[rounded_rect_loop(0, 0, w, h, corner)]])]
    n_long = _fit_count(rng, h - 2 * edge, rib_t + 10 * MM, 3)
    for k, y in enumerate(_spread(-0.5 * h + edge, 0.5 * h - edge, n_long)):
        outline = _rib_outline(rng, -0.5 * w + inset, 0.5 * w - inset, base, top)
        parts.append(_extrude(f"rib {k}", JOIN, _front_plane(y), Extent(SYMMETRIC, 0.5 * rib_t), [[outline]]))
    n_cross = min(int(rng.integers(0, 3)), int((w - 2 * edge) // (rib_t + 10 * MM)))
    for k, x in enumerate(_spread(-0.5 * w + edge, 0.5 * w - edge, n_cross)):
        outline = _rib_outline(rng, -0.5 * h + inset, 0.5 * h - inset, base, top)
        parts.append(_extrude(f"cross rib {k}", JOIN, _side_plane(x), Extent(SYMMETRIC, 0.5 * rib_t),
                              [[outline]]))
    return parts


def _ribbed_wall(rng: np.random.Generator) -> Parts:
    """Plate with a wall along its back edge, braced by triangular gussets."""
    w = _length(rng, 40 * MM, 200 * MM)  # along x
    h = _length(rng, 30 * MM, 150 * MM)  # along y
    t = _length(rng, 3 * MM, 12 * MM)
    wall_t = _length(rng, 3 * MM, 12 * MM)
    wall_h = _length(rng, 20 * MM, 120 * MM)
    rib_t = _length(rng, 2 * MM, 8 * MM)
    extent, z_lo, z_hi = _slab(rng, t)
    p = _penetration(rng, min(t, wall_t))
    face = 0.5 * h - wall_t  # front face of the wall
    parts = [_extrude("plate", NEW, _xy_plane(0.0), extent, [[rect_loop(0, 0, w, h)]]),
             _extrude("wall", JOIN, _front_plane(0.5 * h), Extent(ONE_SIDE, wall_t),
                      [[rect_loop(0, z_hi - p + 0.5 * (wall_h + p), w, wall_h + p)]])]
    reach = _length(rng, 0.3 * (h - wall_t), 0.8 * (h - wall_t))
    rise = _length(rng, 0.3 * wall_h, 0.9 * wall_h)
    gusset = loop_through([(face + p, z_hi - p), (face - reach, z_hi - p), (face + p, z_hi + rise)])
    end = 0.5 * w - 0.5 * rib_t - _length(rng, 2 * MM, 10 * MM)  # outermost gusset centres
    clear = end - 0.5 * rib_t  # wall free between the outermost gussets: |x| < clear
    if rng.random() < 0.5 and min(2 * clear, wall_h) / 4 >= HOLE_DIAMETERS[0]:
        xs = [-end, end]  # gussets at the ends only, holes through the wall between them
        d = _hole_diameter(rng, min(2 * clear, wall_h) / 4)
        n = _fit_count(rng, 2 * clear - 3 * d, 2 * d, 4)
        z = z_hi + float(rng.uniform(1.5 * d, wall_h - 1.5 * d))
        holes = _holes(_grid(_spread(-clear + 1.5 * d, clear - 1.5 * d, n), [z]), d)
        cuts = [_extrude("wall holes", CUT, _front_plane(0.5 * h),
                         Extent(TWO_SIDES, wall_t + OVERSHOOT, OVERSHOOT), _each(holes))]
    else:
        xs = _spread(-end, end, _fit_count(rng, 2 * end, rib_t + 15 * MM, 4, least=2))
        cuts = []
    for k, x in enumerate(xs):
        parts.append(_extrude(f"gusset {k}", JOIN, _side_plane(x), Extent(SYMMETRIC, 0.5 * rib_t), [[gusset]]))
    parts += cuts
    free = h - wall_t - reach  # plate in front of the gussets
    d = _hole_diameter(rng, min(w, h) / 6)
    if free >= 4 * d and rng.random() < 0.6:
        n = _fit_count(rng, w - 3 * d, 2 * d, 4, least=2)
        y = -0.5 * h + free * float(rng.uniform(0.4, 0.6))
        parts.append(_cut_through_z("plate holes", z_lo, z_hi,
                                    _holes(_grid(_spread(-0.5 * w + 1.5 * d, 0.5 * w - 1.5 * d, n), [y]), d)))
    return parts


def _ribbed_part(rng: np.random.Generator) -> Parts:
    return _ribbed_grid(rng) if rng.random() < 0.6 else _ribbed_wall(rng)


_JOIN_FEATURES = ("round boss", "rect boss")
_CUT_FEATURES = ("round pocket", "rect pocket", "hole", "counterbore")


def _boss_on_top(rng: np.random.Generator, name: str, loops: Sequence[Loop], z_hi: float, t: float) -> Extrude:
    """Join a 3-30 mm boss onto the top face z_hi of a body t thick, sunk a little into it."""
    p = _penetration(rng, t)
    height = _length(rng, 3 * MM, 30 * MM)
    return _extrude(name, JOIN, _xy_plane(z_hi - p), Extent(ONE_SIDE, height + p), [loops])


def _cell_loop(rng: np.random.Generator, round_: bool, cx: float, cy: float, cw: float, ch: float) -> Loop:
    """A circle or a rounded rectangle inside the cw x ch cell centred at (cx, cy)."""
    if round_:
        return circle_loop(cx, cy, _length(rng, 0.25 * min(cw, ch), 0.5 * min(cw, ch)))
    bw, bh = _length(rng, 0.4 * cw, cw), _length(rng, 0.4 * ch, ch)
    return rounded_rect_loop(cx, cy, bw, bh, _length(rng, 0.5 * MM, 0.3 * min(bw, bh)))


def _cell_feature(rng: np.random.Generator, kind: str, cx: float, cy: float, cw: float, ch: float,
                  z_lo: float, z_hi: float) -> Parts:
    """One feature inside a cw x ch cell of the block's top face, centred at (cx, cy)."""
    t = z_hi - z_lo
    small = min(cw, ch)
    if kind == "round boss":
        loops = [_cell_loop(rng, True, cx, cy, cw, ch)]
        r = loops[0].curves[0].radius
        if r >= 4 * MM and rng.random() < 0.5:  # a tube
            loops.append(circle_loop(cx, cy, float(rng.uniform(0.3, 0.6)) * r))
        return [_boss_on_top(rng, kind, loops, z_hi, t)]
    if kind == "rect boss":
        return [_boss_on_top(rng, kind, [_cell_loop(rng, False, cx, cy, cw, ch)], z_hi, t)]
    if kind in ("round pocket", "rect pocket"):
        loop = _cell_loop(rng, kind == "round pocket", cx, cy, cw, ch)
        return [_cut_down_z(kind, z_hi, _length(rng, 0.2 * t, 0.7 * t), [loop])]
    if kind == "hole":
        return [_cut_through_z(kind, z_lo, z_hi, [circle_loop(cx, cy, 0.5 * _hole_diameter(rng, small / 3))])]
    d = _hole_diameter(rng, small / 3.5)  # counterbore
    head = circle_loop(cx, cy, 0.5 * d * float(rng.uniform(1.6, 1.9)))
    return [_cut_down_z("counterbore", z_hi, _length(rng, 0.2 * t, 0.45 * t), [head]),
            _cut_through_z("hole", z_lo, z_hi, [circle_loop(cx, cy, 0.5 * d)])]


def _multi_extrude(rng: np.random.Generator) -> Parts:
    w = _length(rng, 60 * MM, 200 * MM)
    h = _length(rng, 40 * MM, min(w, 150 * MM))
    t = _length(rng, 8 * MM, 40 * MM)
    corner = _length(rng, 1 * MM, 0.1 * min(w, h)) if rng.random() < 0.5 else 0.0
    extent, z_lo, z_hi = _slab(rng, t)
    edge = max(3 * MM, corner) + _length(rng, 0.0, 4 * MM)
    cell = 18 * MM  # the smallest cell: 14 mm usable, room for an M3 hole a diameter from its edge
    nx = min(int(rng.integers(2, 4)), int((w - 2 * edge) // cell))
    ny = min(int(rng.integers(1, 3)), int((h - 2 * edge) // cell))
    cw, ch = (w - 2 * edge) / nx, (h - 2 * edge) / ny
    cells = _grid(_spread(-0.5 * w + edge + 0.5 * cw, 0.5 * w - edge - 0.5 * cw, nx),
                  _spread(-0.5 * h + edge + 0.5 * ch, 0.5 * h - edge - 0.5 * ch, ny))
    chosen = rng.permutation(len(cells))[:int(rng.integers(2, min(5, len(cells)) + 1))]
    kinds = [str(rng.choice(_JOIN_FEATURES)), str(rng.choice(_CUT_FEATURES))]
    kinds += [str(rng.choice(_JOIN_FEATURES + _CUT_FEATURES)) for _ in chosen[2:]]
    features = [_cell_feature(rng, kind, *cells[i], cw - 4 * MM, ch - 4 * MM, z_lo, z_hi)
                for kind, i in zip(kinds, chosen)]
    if t >= 12 * MM and rng.random() < 0.4:  # a boss on the front face (local u = x, v = z)
        r = _length(rng, 3 * MM, 0.5 * t - 1.5 * MM)
        x = float(rng.uniform(-1, 1)) * (0.5 * w - edge - r)
        loops = [circle_loop(x, 0.5 * (z_lo + z_hi), r)]
        if r >= 4 * MM and rng.random() < 0.5:
            loops.append(circle_loop(x, 0.5 * (z_lo + z_hi), float(rng.uniform(0.3, 0.6)) * r))
        p = _penetration(rng, h)
        features.append([_extrude("side boss", JOIN, _front_plane(-0.5 * h + p),
                                  Extent(ONE_SIDE, _length(rng, 3 * MM, 25 * MM) + p), [loops])])
    parts = [_extrude("block", NEW, _xy_plane(0.0), extent, [[rounded_rect_loop(0, 0, w, h, corner)]])]
    for k in rng.permutation(len(features)):
        parts += features[k]
    return parts


def _bevel(rng: np.random.Generator, outward: np.ndarray, half: float, length: float,
           z_lo: float, z_hi: float) -> Parts:
    """Bevel the top edge of the block face facing `outward` (a horizontal unit vector),
    `half` from the centre and `length` long: a cut sketched on the inclined bevel plane,
    maybe with a blind hole normal to the bevel."""
    up = np.array([0.0, 0.0, 1.0])
    drop = _length(rng, 0.2 * (z_hi - z_lo), 0.6 * (z_hi - z_lo))  # down the side face
    run = _length(rng, 0.15 * 2 * half, 0.35 * 2 * half)  # in along the top face
    low = half * outward + (z_hi - drop) * up
    high = (half - run) * outward + z_hi * up
    normal = drop * outward + run * up
    face = math.hypot(drop, run)
    plane = plane_from_normal(0.5 * (low + high), normal, np.cross(up, outward))
    corner_gap = drop * run / face  # from the bevel plane to the edge it removes
    parts = [_extrude("bevel", CUT, plane, Extent(ONE_SIDE, corner_gap + OVERSHOOT),
                      [[rect_loop(0, 0, length + 2 * OVERSHOOT, face + 2 * OVERSHOOT)]])]
    if min(face, length) / 3 >= HOLE_DIAMETERS[0] and rng.random() < 0.6:
        d = _hole_diameter(rng, min(face, length) / 3)
        u = float(rng.uniform(-1, 1)) * (0.5 * length - 1.5 * d)
        depth = float(rng.uniform(0.3, 0.6)) * min(z_hi - z_lo - drop, 2 * half - run)
        parts.append(_extrude("bevel hole", CUT, plane, Extent(TWO_SIDES, OVERSHOOT, depth),
                              [[circle_loop(u, 0, 0.5 * d)]]))
    return parts


def _tilted_direction(alpha: float, phi: float) -> np.ndarray:
    """The unit vector tilted `alpha` from +z towards azimuth `phi`."""
    return np.array([math.sin(alpha) * math.cos(phi), math.sin(alpha) * math.sin(phi), math.cos(alpha)])


def _inclined_boss(rng: np.random.Generator, w: float, h: float, z_lo: float, z_hi: float) -> Parts:
    """A cylinder leaning alpha from vertical, sketched on its inclined base plane at the
    top face and reaching back far enough that its whole base disc is under the top."""
    t = z_hi - z_lo
    r = _length(rng, 4 * MM, min(0.2 * min(w, h), (t - 3 * MM) / 0.6))
    alpha_hi = min(math.radians(50), math.asin(min(1.0, (t - 3 * MM) / (2 * r))))  # >= 17 deg for this r
    alpha = float(rng.uniform(math.radians(15), alpha_hi))
    axis = _tilted_direction(alpha, float(rng.uniform(0, 2 * math.pi)))
    p = _penetration(rng, t)
    x = float(rng.uniform(-1, 1)) * max(0.0, 0.5 * w - 2 * r - 2 * MM)
    y = float(rng.uniform(-1, 1)) * max(0.0, 0.5 * h - 2 * r - 2 * MM)
    origin = np.array([x, y, z_hi])
    length = _length(rng, 8 * MM, 50 * MM)
    # reaching back this far puts the bottom disc at z_hi - 2 r sin(alpha) - p .. z_hi - p
    sink = (r * math.sin(alpha) + p) / math.cos(alpha)
    parts = [_extrude("inclined boss", JOIN, plane_from_normal(origin, axis), Extent(TWO_SIDES, length, sink),
                      [[circle_loop(0, 0, r)]])]
    if rng.random() < 0.6:  # coaxial blind hole from the boss's end face
        d = _hole_diameter(rng, min(1.2 * r, 2 * r - 3 * MM))
        parts.append(_extrude("boss hole", CUT, plane_from_normal(origin + length * axis, axis),
                              Extent(TWO_SIDES, OVERSHOOT, _length(rng, 0.3 * length, 0.9 * length)),
                              [[circle_loop(0, 0, 0.5 * d)]]))
    return parts


def _inclined_hole(rng: np.random.Generator, w: float, h: float, z_lo: float, z_hi: float) -> Parts:
    """A hole through the block leaning alpha from vertical, entering the top face and
    leaving the bottom face about a diameter from the edges."""
    t = z_hi - z_lo
    d = _hole_diameter(rng, 0.2 * min(w, h))
    keep = d + 1.42 * 0.5 * d  # edge margin plus the exit ellipse's half-length (alpha <= 45 deg)
    alpha_hi = min(math.radians(45), math.atan((0.5 * min(w, h) - keep) / (0.5 * t)))
    alpha = float(rng.uniform(min(math.radians(10), alpha_hi), alpha_hi))
    drift = 0.5 * t * math.tan(alpha)
    x = float(rng.uniform(-1, 1)) * (0.5 * w - keep - drift)
    y = float(rng.uniform(-1, 1)) * (0.5 * h - keep - drift)
    axis = _tilted_direction(alpha, float(rng.uniform(0, 2 * math.pi)))
    reach = (0.5 * t + 0.5 * d * math.sin(alpha) + OVERSHOOT) / math.cos(alpha)
    return [_extrude("inclined hole", CUT, plane_from_normal((x, y, 0.5 * (z_lo + z_hi)), axis),
                     Extent(SYMMETRIC, reach), [[circle_loop(0, 0, 0.5 * d)]])]


def _tilted_plane(rng: np.random.Generator) -> Parts:
    w = _length(rng, 40 * MM, 200 * MM)
    h = _length(rng, 30 * MM, min(w, 150 * MM))
    t = _length(rng, 15 * MM, max(16 * MM, min(60 * MM, 0.6 * min(w, h))))
    extent, z_lo, z_hi = _slab(rng, t)
    parts = [_extrude("block", NEW, _xy_plane(0.0), extent, [[rect_loop(0, 0, w, h)]])]
    mode = rng.random()
    if mode < 0.4:  # one bevel, or two on opposite edges
        along_x = rng.random() < 0.5
        outward = np.array([1.0, 0.0, 0.0]) if along_x else np.array([0.0, 1.0, 0.0])
        half, length = (0.5 * w, h) if along_x else (0.5 * h, w)
        sides = [1.0, -1.0] if rng.random() < 0.4 else [float(rng.choice([1.0, -1.0]))]
        for side in sides:
            parts += _bevel(rng, side * outward, half, length, z_lo, z_hi)
    elif mode < 0.7:
        parts += _inclined_boss(rng, w, h, z_lo, z_hi)
    else:
        parts += _inclined_hole(rng, w, h, z_lo, z_hi)
    return parts


_BUILDERS: dict[str, Callable[[np.random.Generator], Parts]] = {
    "plate_holes": _plate_holes,
    "flange": _flange,
    "l_bracket": _l_bracket,
    "t_bracket": _t_bracket,
    "stepped_shaft": _stepped_shaft,
    "ring_washer": _ring_washer,
    "slotted_block": _slotted_block,
    "pocketed_housing": _pocketed_housing,
    "ribbed_part": _ribbed_part,
    "multi_extrude": _multi_extrude,
    "tilted_plane": _tilted_plane,
}

FAMILIES: tuple[str, ...] = tuple(_BUILDERS)


# --- public API ----------------------------------------------------------------------

def generate_program(family: str, rng: np.random.Generator, name: str = "") -> CADProgram:
    """One random part of `family`, every number drawn from `rng`."""
    build = _BUILDERS.get(family)
    if build is None:
        raise ValueError(f"unknown part family {family!r}; known: {', '.join(FAMILIES)}")
    return CADProgram(tuple(build(rng)), name or family, {"family": family})


def _checked_families(families: Sequence[str] | None) -> tuple[str, ...]:
    families = FAMILIES if families is None else tuple(families)
    if not families:
        raise ValueError("no part families given")
    for family in families:
        if family not in _BUILDERS:
            raise ValueError(f"unknown part family {family!r}; known: {', '.join(FAMILIES)}")
    return families


def part_name(index: int, seed: int = 0, families: Sequence[str] | None = None) -> str:
    families = _checked_families(families)
    return f"{families[index % len(families)]}_{seed}_{index:05d}"


def family_of(name: str) -> str | None:
    """The family of a generated part's name (`part_name`; "random" for a part of
    `random_parts`), None for any other id."""
    head, _, rest = name.rpartition("_")
    family, _, seed = head.rpartition("_")
    known = family in _BUILDERS or family == "random"
    return family if known and seed.isdigit() and rest.isdigit() else None


def generate_part(index: int, seed: int = 0, families: Sequence[str] | None = None) -> CADProgram:
    """Part `index` of the batch `generate(n, seed, families)`, for any n > index."""
    families = _checked_families(families)
    family = families[index % len(families)]
    return generate_program(family, np.random.default_rng([seed, index]), part_name(index, seed, families))


def generate(n: int, seed: int = 0, families: Sequence[str] | None = None) -> list[CADProgram]:
    """n parts; part i is of family families[i % len(families)] and drawn from its own
    generator seeded with (seed, i), so it is the same whatever n is."""
    families = _checked_families(families)
    return [generate_part(i, seed, families) for i in range(n)]
