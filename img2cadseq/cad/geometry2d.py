"""Exact 2-D geometry on loops of lines, arcs and circles (no discretisation).

Areas, bounding boxes and winding numbers treat arcs analytically, so the outer loop
of a profile and the nesting of loops are decided from the true geometry.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

from img2cadseq.cad.errors import SelfIntersectionError
from img2cadseq.cad.program import TWO_PI, Arc, Circle, Curve, Line, Loop, Point2, Profile


def _cross(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


def segment_area(arc: Arc | Circle) -> float:
    """Signed area between an arc and its chord (positive when the arc turns left)."""
    if isinstance(arc, Circle):
        return math.copysign(math.pi * arc.radius ** 2, arc.sweep)
    r, s = arc.radius, arc.sweep
    return 0.5 * r * r * (s - math.sin(s))


def loop_signed_area(loop: Loop) -> float:
    """Shoelace over the chord polygon plus each arc's circular segment; > 0 is ccw."""
    area = 0.0
    for c in loop.curves:
        if isinstance(c, Circle):
            area += segment_area(c)
            continue
        area += 0.5 * _cross(c.start[0], c.start[1], c.end[0], c.end[1])
        if isinstance(c, Arc):
            area += segment_area(c)
    return area


def _angle_in_sweep(angle: float, a0: float, sweep: float) -> bool:
    """Is direction `angle` on the arc that starts at direction a0 and turns by sweep?"""
    if sweep >= 0:
        return (angle - a0) % TWO_PI <= sweep
    return (a0 - angle) % TWO_PI <= -sweep


def curve_bbox(c: Curve) -> tuple[float, float, float, float]:
    """Exact (xmin, ymin, xmax, ymax), including an arc's axis extremes."""
    if isinstance(c, Circle):
        (x, y), r = c.center, c.radius
        return (x - r, y - r, x + r, y + r)
    xs = [c.start[0], c.end[0]]
    ys = [c.start[1], c.end[1]]
    if isinstance(c, Arc):
        cx, cy = c.center
        r = c.radius
        a0 = math.atan2(c.start[1] - cy, c.start[0] - cx)
        for k, (dx, dy) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
            if _angle_in_sweep(k * math.pi / 2, a0, c.sweep):
                xs.append(cx + r * dx)
                ys.append(cy + r * dy)
    return (min(xs), min(ys), max(xs), max(ys))


def merge_bboxes(boxes) -> tuple[float, float, float, float]:
    boxes = list(boxes)
    return (min(b[0] for b in boxes), min(b[1] for b in boxes),
            max(b[2] for b in boxes), max(b[3] for b in boxes))


def loop_bbox(loop: Loop) -> tuple[float, float, float, float]:
    return merge_bboxes(curve_bbox(c) for c in loop.curves)


def _subtended_angle(p: Point2, c: Curve) -> float:
    """Signed angle the curve sweeps as seen from p (p not on the curve)."""
    if isinstance(c, Circle):
        inside = math.dist(p, c.center) < c.radius
        return c.sweep if inside else 0.0
    ax, ay = c.start[0] - p[0], c.start[1] - p[1]
    bx, by = c.end[0] - p[0], c.end[1] - p[1]
    chord_angle = math.atan2(_cross(ax, ay, bx, by), ax * bx + ay * by)
    if isinstance(c, Line):
        return chord_angle
    # arc = chord + (closed curve arc + reversed chord); the latter winds once around
    # the points of its circular segment, in the arc's turning direction.
    if math.dist(p, c.center) >= c.radius:
        return chord_angle
    ex, ey = c.end[0] - c.start[0], c.end[1] - c.start[1]
    m = c.mid
    side_p = _cross(ex, ey, p[0] - c.start[0], p[1] - c.start[1])
    side_m = _cross(ex, ey, m[0] - c.start[0], m[1] - c.start[1])
    if abs(side_p) <= 1e-12 * (ex * ex + ey * ey):
        # p on the chord (inside the circle, so between the endpoints): the chord angle
        # is +-pi with the sign of a rounding error; the arc turns pi the way it sweeps.
        return math.copysign(math.pi, c.sweep)
    if side_p * side_m > 0:
        return chord_angle + math.copysign(TWO_PI, c.sweep)
    return chord_angle


def winding_number(p: Point2, loop: Loop) -> int:
    total = sum(_subtended_angle(p, c) for c in loop.curves)
    return int(round(total / TWO_PI))


def interior_point(loop: Loop) -> Point2:
    """A point strictly inside the loop, just off the middle of its longest curve."""
    if len(loop.curves) == 1 and isinstance(loop.curves[0], Circle):
        # off the centre, which other loops often share (a hole concentric with a slot end)
        (cx, cy), r = loop.curves[0].center, loop.curves[0].radius
        return (cx + 0.5 * r * math.cos(1.0), cy + 0.5 * r * math.sin(1.0))
    c = max(loop.curves, key=lambda cv: cv.length)
    x0, y0, x1, y1 = loop_bbox(loop)
    eps = 1e-6 * math.hypot(x1 - x0, y1 - y0)
    px, py = c.point_at(0.5)
    if isinstance(c, Line):
        heading = c.start_tangent()
    else:
        heading = c.start_tangent() + 0.5 * c.sweep
    side = 1.0 if loop_signed_area(loop) > 0 else -1.0  # interior is on the left of a ccw loop
    return (px - side * eps * math.sin(heading), py + side * eps * math.cos(heading))


def outer_loop_index(loops: Sequence[Loop]) -> int:
    """The outer loop of a profile encloses the others, so it has the largest area."""
    return max(range(len(loops)), key=lambda i: abs(loop_signed_area(loops[i])))


def loops_to_profiles(loops: Sequence[Loop]) -> list[Profile]:
    """Group loops into profiles by nesting (even depth = outer, odd = hole).

    The region this gives is the XOR of the loop interiors: identical loops cancel in
    pairs, which is what a union of non-overlapping sketch regions amounts to.
    """
    loops = list(loops)
    n = len(loops)
    areas = [abs(loop_signed_area(lp)) for lp in loops]
    probes = [interior_point(lp) for lp in loops]
    contains = [[False] * n for _ in range(n)]  # contains[j][i]: loop j encloses loop i
    for i in range(n):
        for j in range(n):
            if i != j and areas[j] >= areas[i] * (1 - 1e-9):
                contains[j][i] = winding_number(probes[i], loops[j]) != 0
    alive = [True] * n
    for i in range(n):
        for j in range(i + 1, n):
            if alive[i] and alive[j] and contains[i][j] and contains[j][i]:
                alive[i] = alive[j] = False  # the same loop twice: cancels out
    parents = {i: [j for j in range(n) if alive[j] and contains[j][i]] for i in range(n) if alive[i]}
    depth = {i: len(ps) for i, ps in parents.items()}
    outers = sorted((i for i in parents if depth[i] % 2 == 0), key=lambda i: -areas[i])
    holes: dict[int, list[int]] = {i: [] for i in outers}
    for i in parents:
        if depth[i] % 2 == 1:
            parent = min(parents[i], key=lambda j: areas[j])  # the innermost container
            if parent not in holes:  # only loops that cross each other nest inconsistently
                raise SelfIntersectionError(f"loops {parent + 1} and {i + 1} of a sketch cross each other")
            holes[parent].append(i)
    return [Profile((loops[o],) + tuple(loops[h] for h in holes[o])) for o in outers]


# --- transforms -----------------------------------------------------------------

def transform_point(p: Point2, m: tuple[float, float, float, float], t: Point2) -> Point2:
    """Apply q = M p + t with M = ((m0, m1), (m2, m3)) row-major."""
    return (m[0] * p[0] + m[1] * p[1] + t[0], m[2] * p[0] + m[3] * p[1] + t[1])


def transform_curve(c: Curve, m: tuple[float, float, float, float], t: Point2) -> Curve:
    """Map a curve by a similarity (scaled rotation or reflection) M p + t."""
    det = m[0] * m[3] - m[1] * m[2]
    flip = det < 0
    if isinstance(c, Line):
        return Line(transform_point(c.start, m, t), transform_point(c.end, m, t))
    if isinstance(c, Arc):
        return Arc(transform_point(c.start, m, t), transform_point(c.end, m, t),
                   -c.sweep if flip else c.sweep)
    scale = math.sqrt(abs(det))
    return Circle(transform_point(c.center, m, t), c.radius * scale, c.ccw != flip)


def transform_loop(loop: Loop, m, t) -> Loop:
    return Loop(tuple(transform_curve(c, m, t) for c in loop.curves))


def transform_profile(profile: Profile, m, t) -> Profile:
    return Profile(tuple(transform_loop(lp, m, t) for lp in profile.loops))
