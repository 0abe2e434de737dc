"""Separate the loops of a decoded sketch that cross each other, and untangle a loop that crosses itself.

A decode is lossy by a fraction of a quantisation level. Where two loops of a real sketch
nearly touch (a hole close to the outline, two holes side by side), that is enough to make
them cross, and the profile is no solid's (`SelfIntersectionError`, or OCC's face check).
`separate_crossing_loops` repairs the two crossings that leave no doubt what was meant:

- a loop mostly (over half its area) inside a larger one that it crosses: a hole, or an
  island, poking out. It is moved towards the larger loop's centre by the least share of
  `MOVES` (its size kept), or failing that scaled by the mildest factor of `FACTORS` about
  the centre of its part inside, until it lies inside with a margin;
- two loops that overlap inside the same container (two holes of one outline): the
  smaller is scaled about its own centroid until they are apart by a margin.

A loop of lines that crosses itself (a bow-tie: two of its vertices decoded past each
other) first has its vertices reconnected so that it does not (`untangle_loop`), every
vertex kept where it was. Everything else is left exactly as decoded: loops that only
touch, nest or stay apart; loops of separate regions that overlap a little (the solid
fuses them); two copies of one loop (they cancel); a self-crossing loop with arcs.

The test is on polygons: each curve is sampled (arcs and circles every few degrees), so a
crossing by less than the sampling's sagitta can go unseen; OCC still checks the solid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from shapely.errors import GEOSException
from shapely.geometry import Polygon

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.program import TWO_PI, Line, Loop

ARC_STEP = math.radians(5.0)  # polygon sampling of arcs and circles
# the scalings tried, mildest first: a few percent clears a decode's crossing; beyond a
# fifth the loop would no longer be the one decoded
FACTORS = (0.995, 0.99, 0.98, 0.97, 0.95, 0.93, 0.9, 0.85, 0.8)
MARGIN = 1e-4  # clearance kept, x the sketch's bounding-box diagonal
# a loop poking out of its container is first moved towards the container's centre by these
# shares of the way (its size, a designer's dimension, kept), then scaled
MOVES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 1.0)
INSIDE = 0.5   # a loop with more than this share of its area inside a larger one belongs inside it
SAME = 0.99    # two loops of one area, this much inside each other, are one loop twice


@dataclass(frozen=True)
class Separation:
    """One repair: loop `moved` (0-based, in the loops given) changed as `how` says, clear
    of loop `other`."""
    moved: int
    other: int
    how: str


def loop_polygon(loop: Loop) -> Polygon:
    """The loop as a polygon: each line's start, each arc or circle sampled every ARC_STEP;
    an empty polygon for a loop of fewer than 3 distinct points, a non-finite one or an arc
    turning more than a full circle (a degenerate loop, which the compiler names)."""
    pts = []
    for c in loop.curves:
        if isinstance(c, Line):
            pts.append(c.start)
            continue
        if not abs(c.sweep) <= TWO_PI + 1e-9:  # no curve of a valid loop turns more than once (NaN too)
            return Polygon()
        n = max(2, int(math.ceil(abs(c.sweep) / ARC_STEP)))
        pts.extend(c.point_at(k / n) for k in range(n))
    if len(set(pts)) < 3 or not all(math.isfinite(v) for p in pts for v in p):
        return Polygon()
    return Polygon(pts)


def _scaled(loop: Loop, k: float, centre) -> Loop:
    return g2.transform_loop(loop, (k, 0.0, 0.0, k), ((1 - k) * centre[0], (1 - k) * centre[1]))


def _overlap(a: Polygon, b: Polygon) -> float:
    return a.intersection(b).area if a.intersects(b) else 0.0


def _moved(loop: Loop, shift) -> Loop:
    return g2.transform_loop(loop, (1.0, 0.0, 0.0, 1.0), (float(shift[0]), float(shift[1])))


def _first_clear(loop: Loop, fits, centre, towards=None) -> tuple[Loop, Polygon, str] | None:
    """The mildest change of the loop whose polygon `fits`, or None: moved by a share of
    MOVES of the way from its centroid towards `towards` (its size kept), else scaled
    about `centre` by a factor of FACTORS. -> (loop, polygon, what was done)."""
    if towards is not None:
        c = loop_polygon(loop).centroid.coords[0]
        for a in MOVES:
            shift = (a * (towards[0] - c[0]), a * (towards[1] - c[1]))
            candidate = _moved(loop, shift)
            poly = loop_polygon(candidate)
            if fits(poly):
                return candidate, poly, f"moved {a:g} of the way to its container's centre"
    for k in FACTORS:
        candidate = _scaled(loop, k, centre)
        poly = loop_polygon(candidate)
        if fits(poly):
            return candidate, poly, f"scaled by {k:g}"
    return None


def _segments_cross(p, q, r, t) -> bool:
    """Do the segments pq and rt cross at a point inside both (not at an end)?"""
    def side(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2, d3, d4 = side(r, t, p), side(r, t, q), side(p, q, r), side(p, q, t)
    return d1 * d2 < 0 and d3 * d4 < 0


def untangle_loop(loop: Loop, max_passes: int = 8) -> Loop | None:
    """A loop of lines that crosses itself, with its vertices reconnected so it does not
    (2-opt: where edges (a, a+1) and (b, b+1) cross, the vertices between them are taken in
    the reverse order), every vertex where it was; None when it has an arc or circle, or
    stays crossed after max_passes."""
    if not loop.curves or not all(isinstance(c, Line) for c in loop.curves):
        return None
    pts = [c.start for c in loop.curves]
    n = len(pts)
    for _ in range(max_passes):
        crossed = next(((a, b) for a in range(n) for b in range(a + 2, n) if (b + 1) % n != a
                        and _segments_cross(pts[a], pts[(a + 1) % n], pts[b], pts[(b + 1) % n])), None)
        if crossed is None:
            fixed = Loop(tuple(Line(pts[k], pts[(k + 1) % n]) for k in range(n)))
            return fixed if loop_polygon(fixed).is_valid else None
        a, b = crossed
        pts[a + 1:b + 1] = pts[a + 1:b + 1][::-1]
    return None


def separate_crossing_loops(loops: list[Loop]) -> tuple[list[Loop], list[Separation]]:
    """-> (the loops with the crossings of the module docstring repaired, what was done).
    A crossing that no change clears is left as it was, and so are loops the polygon
    library cannot measure: the profile then fails, or compiles, as before."""
    try:
        return _separate(list(loops))
    except (GEOSException, ValueError):
        return list(loops), []


def _separate(loops: list[Loop]) -> tuple[list[Loop], list[Separation]]:
    done: list[Separation] = []
    polys = [loop_polygon(lp) for lp in loops]
    for i, poly in enumerate(polys):
        fixed = None if poly.is_empty or poly.is_valid else untangle_loop(loops[i])
        if fixed is not None:
            loops[i], polys[i] = fixed, loop_polygon(fixed)
            done.append(Separation(i, i, "its vertices reconnected (it crossed itself)"))
    usable = [not p.is_empty and p.is_valid and p.area > 0 for p in polys]  # a loop still crossing itself is left alone
    if sum(usable) < 2:
        return loops, done
    x0, y0, x1, y1 = g2.merge_bboxes(g2.loop_bbox(lp) for lp in loops)
    margin = MARGIN * math.hypot(x1 - x0, y1 - y0)
    n = len(loops)

    def share_inside(i: int, j: int) -> float:  # of loop i's area, inside loop j
        return _overlap(polys[i], polys[j]) / polys[i].area

    def same(i: int, j: int) -> bool:  # one loop twice: `geometry2d.loops_to_profiles` cancels them
        exact = [abs(g2.loop_signed_area(loops[m])) for m in (i, j)]
        return abs(exact[0] - exact[1]) <= 1e-9 * max(exact) and share_inside(i, j) > SAME

    order = sorted((i for i in range(n) if usable[i]), key=lambda i: polys[i].area)
    # 1. a loop mostly inside a larger one, poking out of it
    for i in order:
        for j in order:
            if polys[j].area <= polys[i].area or same(i, j) or not INSIDE < share_inside(i, j) < 1 - 1e-9:
                continue
            inner = polys[j].buffer(-margin)
            if inner.contains(polys[i]):
                continue
            centre = polys[i].intersection(polys[j]).centroid.coords[0]
            found = _first_clear(loops[i], inner.contains, centre, towards=polys[j].centroid.coords[0])
            if found:
                loops[i], polys[i], how = found
                done.append(Separation(i, j, how))
    # 2. two loops overlapping inside the same container
    for a, i in enumerate(order):
        for j in order[a + 1:]:
            if same(i, j) or _overlap(polys[i], polys[j]) <= 0 or polys[i].distance(polys[j]) > margin:
                continue
            shared = [c for c in order if c not in (i, j) and polys[c].area > polys[j].area
                      and polys[c].contains(polys[i]) and polys[c].contains(polys[j])]
            if not shared or share_inside(i, j) > INSIDE:
                continue
            other = polys[j]
            found = _first_clear(loops[i], lambda poly: poly.distance(other) > margin, polys[i].centroid.coords[0])
            if found:
                loops[i], polys[i], how = found
                done.append(Separation(i, j, how))
    return loops, done


__all__ = ["ARC_STEP", "FACTORS", "MOVES", "MARGIN", "Separation", "loop_polygon", "untangle_loop", "separate_crossing_loops"]
