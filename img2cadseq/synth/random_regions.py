"""Random 2-D sketch regions for the random part generator (`random_parts`), CAD-Recode style.

A region is a union of primitives (circles, rectangles, rotated rectangles, regular and
random convex polygons, stadiums, rounded rectangles) minus other primitives, combined
with shapely's 2-D booleans. Circles are polygonised for shapely, but every primitive
remembers the true circles its boundary came from, so the boundary of the result is
turned back into exact curves: runs of polygon edges on one remembered circle become one
`Arc` (a whole ring on one circle a `Circle`), with the endpoints moved onto the true
circle (two circles meeting: their exact intersection), and collinear polygon edges merge
into one `Line`. Each polygon of the result becomes one `Profile` (its exterior and holes).

A drawn region is refused (and the caller draws again) when it is not what a sketch in a
CAD program should be: too many loops, too many curves in a loop, a curve that is tiny next
to the sketch, or a sliver thinner than a small fraction of the sketch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box
from shapely.geometry.polygon import orient

from img2cadseq.cad.program import Arc, Circle, Line, Loop, Point2, Profile

QUAD_SEGS = 64                        # polygon edges per quarter circle handed to shapely
_STEP = math.pi / (2 * QUAD_SEGS)     # angle one of those edges turns
_SAGITTA = 1.0 - math.cos(_STEP / 2)  # how far an edge's midpoint lies inside its circle, over r
MAX_LOOPS = 5
MAX_CURVES_PER_LOOP = 29
MIN_CURVE = 0.01                      # shortest curve, as a fraction of the sketch size
MIN_WIDTH = 0.01                      # thinnest part of the region, as a fraction of the sketch size
MIN_SWEEP = math.radians(3.0)         # an arc turning less than this is refused

# primitive -> weight; rectangles and circles dominate real sketches (DeepCAD)
PRIMITIVES = {"circle": 0.30, "rect": 0.46, "rotated_rect": 0.06, "regular_polygon": 0.06,
              "convex_polygon": 0.06, "stadium": 0.03, "rounded_rect": 0.03}
UNION_PRIMITIVES = {"rect": 0.55, "rotated_rect": 0.1, "regular_polygon": 0.1, "convex_polygon": 0.1,
                    "circle": 0.1, "stadium": 0.05}
HOLE_PRIMITIVES = {"circle": 0.66, "rect": 0.14, "stadium": 0.07, "rounded_rect": 0.04,
                   "regular_polygon": 0.06, "rotated_rect": 0.03}


class SketchRefused(ValueError):
    """The drawn region is not a usable sketch; the caller draws another."""


@dataclass(frozen=True)
class TrueCircle:
    cx: float
    cy: float
    r: float


@dataclass
class Shape2:
    """A shapely geometry and the true circles its curved boundary lies on."""
    geom: object
    circles: list[TrueCircle]


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[k] for k in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _rot(points, cx: float, cy: float, angle: float) -> list[Point2]:
    c, s = math.cos(angle), math.sin(angle)
    return [(cx + c * x - s * y, cy + s * x + c * y) for x, y in points]


def primitive(rng: np.random.Generator, kind: str, cx: float, cy: float, w: float, h: float) -> Shape2:
    """One primitive of `kind` centred at (cx, cy) that fits a w x h box (about)."""
    if kind == "circle":
        r = 0.5 * min(w, h)
        return Shape2(Point(cx, cy).buffer(r, quad_segs=QUAD_SEGS), [TrueCircle(cx, cy, r)])
    if kind == "rect":
        return Shape2(box(cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), [])
    if kind == "rotated_rect":
        angle = float(rng.uniform(0, math.pi))
        a, b = 0.5 * w * float(rng.uniform(0.5, 1.0)), 0.5 * h * float(rng.uniform(0.3, 1.0))
        return Shape2(Polygon(_rot([(-a, -b), (a, -b), (a, b), (-a, b)], cx, cy, angle)), [])
    if kind == "regular_polygon":
        n = int(rng.integers(3, 9))
        r, phase = 0.5 * min(w, h), float(rng.uniform(0, 2 * math.pi))
        pts = [(r * math.cos(phase + 2 * math.pi * k / n), r * math.sin(phase + 2 * math.pi * k / n))
               for k in range(n)]
        return Shape2(Polygon(_rot(pts, cx, cy, 0.0)), [])
    if kind == "convex_polygon":
        pts = rng.uniform(-0.5, 0.5, size=(int(rng.integers(4, 10)), 2)) * (w, h) + (cx, cy)
        hull = shapely.convex_hull(shapely.MultiPoint([tuple(p) for p in pts]))
        return Shape2(hull if isinstance(hull, Polygon) else box(cx - 0.5 * w, cy - 0.5 * h,
                                                                 cx + 0.5 * w, cy + 0.5 * h), [])
    if kind == "stadium":
        long_, short = max(w, h), min(w, h)
        r = 0.5 * short * float(rng.uniform(0.4, 1.0))
        half = max(0.5 * long_ - r, 0.05 * long_)
        angle = (0.0 if w >= h else 0.5 * math.pi) + (float(rng.uniform(0, math.pi)) if rng.random() < 0.3 else 0.0)
        (x0, y0), (x1, y1) = _rot([(-half, 0.0), (half, 0.0)], cx, cy, angle)
        geom = LineString([(x0, y0), (x1, y1)]).buffer(r, quad_segs=QUAD_SEGS)
        return Shape2(geom, [TrueCircle(x0, y0, r), TrueCircle(x1, y1, r)])
    if kind == "rounded_rect":
        r = min(w, h) * float(rng.uniform(0.08, 0.35))
        x0, x1, y0, y1 = cx - 0.5 * w + r, cx + 0.5 * w - r, cy - 0.5 * h + r, cy + 0.5 * h - r
        geom = box(x0, y0, x1, y1).buffer(r, quad_segs=QUAD_SEGS)
        return Shape2(geom, [TrueCircle(x, y, r) for x in (x0, x1) for y in (y0, y1)])
    raise ValueError(f"unknown primitive {kind!r}")


def _round_size(rng: np.random.Generator, w: float, h: float) -> tuple[float, float]:
    """Circles and regular polygons look round: a square box most of the time."""
    return (min(w, h), min(w, h)) if rng.random() < 0.7 else (w, h)


def draw_region(rng: np.random.Generator, w: float, h: float, single_face: bool) -> Shape2:
    """A random region in the w x h box centred at the origin: a base (one primitive, or
    a union of two or three overlapping ones, or, unless `single_face`, two to four
    disjoint ones), minus zero to four primitives (mostly holes inside it, some notches)."""
    mode = rng.random()
    if single_face or mode < 0.75:
        kind = _pick(rng, PRIMITIVES)
        ww, hh = (w, h) if kind not in ("circle", "regular_polygon") else _round_size(rng, w, h)
        base = primitive(rng, kind, 0.0, 0.0, ww, hh)
        if (0.65 < mode < 0.75) if not single_face else mode > 0.8:  # a union of overlapping primitives
            for _ in range(int(rng.integers(1, 3))):
                kind = _pick(rng, UNION_PRIMITIVES)
                cx, cy = rng.uniform(-0.35, 0.35) * w, rng.uniform(-0.35, 0.35) * h
                ww, hh = w * float(rng.uniform(0.25, 0.7)), h * float(rng.uniform(0.25, 0.7))
                extra = primitive(rng, kind, float(cx), float(cy), ww, hh)
                base = Shape2(base.geom.union(extra.geom), base.circles + extra.circles)
    else:  # disjoint faces in the cells of a grid
        count = int(rng.integers(2, 5))
        cols = count if rng.random() < 0.6 else 2
        rows = math.ceil(count / cols)
        cw, ch = w / cols, h / rows
        geoms, circles = [], []
        for k in range(count):
            kind = _pick(rng, HOLE_PRIMITIVES)
            cx, cy = -0.5 * w + (k % cols + 0.5) * cw, -0.5 * h + (k // cols + 0.5) * ch
            s = float(rng.uniform(0.4, 0.8))
            p = primitive(rng, kind, cx, cy, s * cw, s * ch)
            geoms.append(p.geom)
            circles += p.circles
        base = Shape2(shapely.union_all(geoms), circles)
    if rng.random() < 0.4:
        holes = int(rng.choice([1, 2, 3, 4], p=[0.62, 0.2, 0.1, 0.08]))
        pattern = rng.random() < 0.5  # equal holes on a circle or in a row, as drawn parts have
        kind = _pick(rng, HOLE_PRIMITIVES)
        size = float(rng.uniform(0.08, 0.35)) * min(w, h)
        minx, miny, maxx, maxy = base.geom.bounds
        phase = float(rng.uniform(0, 2 * math.pi))
        ring = float(rng.uniform(0.15, 0.35)) * min(w, h)
        for k in range(holes):
            if not pattern:
                kind = _pick(rng, HOLE_PRIMITIVES)
                size = float(rng.uniform(0.06, 0.35)) * min(w, h)
                cx, cy = 0.5 * (minx + maxx), 0.5 * (miny + maxy)
                cx, cy = cx + rng.uniform(-0.35, 0.35) * (maxx - minx), cy + rng.uniform(-0.35, 0.35) * (maxy - miny)
            elif holes == 1:
                cx, cy = base.geom.centroid.x, base.geom.centroid.y
            else:
                a = phase + 2 * math.pi * k / holes
                cx, cy = ring * math.cos(a), ring * math.sin(a)
            aspect = float(rng.uniform(1.0, 2.5)) if kind in ("rect", "stadium", "rounded_rect") else 1.0
            cut = primitive(rng, kind, float(cx), float(cy), size * aspect, size)
            if rng.random() < 0.92 and not base.geom.buffer(-0.03 * min(w, h)).contains(cut.geom):
                continue  # mostly holes inside the region; sometimes a notch in its edge
            base = Shape2(base.geom.difference(cut.geom), base.circles + cut.circles)
    return base


# --- boundary -> exact curves ----------------------------------------------------------

def _on_circles(p: np.ndarray, circles: list[TrueCircle], tol: float) -> set[int]:
    return {k for k, c in enumerate(circles)
            if abs(math.hypot(p[0] - c.cx, p[1] - c.cy) - c.r) <= _SAGITTA * c.r * 1.05 + tol}


def _circle_intersection(a: TrueCircle, b: TrueCircle, near: np.ndarray) -> np.ndarray | None:
    d = math.hypot(b.cx - a.cx, b.cy - a.cy)
    if d < 1e-12 or d > a.r + b.r or d < abs(a.r - b.r):
        return None
    t = (a.r * a.r - b.r * b.r + d * d) / (2 * d)
    hgt = math.sqrt(max(a.r * a.r - t * t, 0.0))
    ux, uy = (b.cx - a.cx) / d, (b.cy - a.cy) / d
    mx, my = a.cx + t * ux, a.cy + t * uy
    cands = [np.array([mx - hgt * uy, my + hgt * ux]), np.array([mx + hgt * uy, my - hgt * ux])]
    return min(cands, key=lambda q: float(np.linalg.norm(q - near)))


def _project(p: np.ndarray, c: TrueCircle) -> np.ndarray:
    v = p - (c.cx, c.cy)
    return np.array([c.cx, c.cy]) + v * (c.r / max(float(np.linalg.norm(v)), 1e-300))


def _ring_loop(coords: np.ndarray, circles: list[TrueCircle], scale: float) -> Loop:
    """The closed ring (counter-clockwise or not, last point not repeated) as exact curves."""
    tol = 1e-9 * scale
    m = len(coords)
    on = [_on_circles(p, circles, tol) for p in coords]
    labels = []  # per edge i -> i+1: the circle it runs along, or None for a line
    for i in range(m):
        j = (i + 1) % m
        common = [k for k in on[i] & on[j]
                  if np.linalg.norm(coords[j] - coords[i]) <= 2 * circles[k].r * math.sin(_STEP / 2) * 1.02 + tol]
        labels.append(min(common, key=lambda k: circles[k].r) if common else None)
    if all(lab is not None and lab == labels[0] for lab in labels):
        c = circles[labels[0]]
        return Loop((Circle((c.cx, c.cy), c.r, True),))
    # start at a vertex where the label changes, or where a line turns
    def corner(i: int) -> bool:
        a, b = labels[i - 1], labels[i]
        if a != b:
            return True
        if a is not None:
            return False
        u, v = coords[i] - coords[i - 1], coords[(i + 1) % m] - coords[i]
        cross = u[0] * v[1] - u[1] * v[0]
        return abs(cross) > 1e-5 * np.linalg.norm(u) * np.linalg.norm(v)
    corners = [i for i in range(m) if corner(i)]
    if len(corners) < 2:
        raise SketchRefused("degenerate ring")
    # exact corner positions: on the true circles of the curves that meet there
    fixed = {}
    for i in corners:
        arcs = [lab for lab in (labels[i - 1], labels[i]) if lab is not None]
        p = coords[i]
        if len(arcs) == 2 and arcs[0] != arcs[1]:
            q = _circle_intersection(circles[arcs[0]], circles[arcs[1]], p)
            p = q if q is not None and np.linalg.norm(q - p) < 0.01 * scale else _project(p, circles[arcs[0]])
        elif arcs:
            p = _project(p, circles[arcs[0]])
        fixed[i] = (float(p[0]), float(p[1]))
    curves = []
    for a, b in zip(corners, corners[1:] + corners[:1]):
        start, end, lab = fixed[a], fixed[b], labels[a]
        if lab is None:
            curves.append(Line(start, end))
            continue
        c = circles[lab]
        idx = [(a + t) % m for t in range(((b - a) % m) + 1)]
        turned = 0.0
        for s, t in zip(idx, idx[1:]):
            u, v = coords[s] - (c.cx, c.cy), coords[t] - (c.cx, c.cy)
            turned += math.atan2(u[0] * v[1] - u[1] * v[0], float(u @ v))
        a0 = math.atan2(start[1] - c.cy, start[0] - c.cx)
        a1 = math.atan2(end[1] - c.cy, end[0] - c.cx)
        sweep = (a1 - a0) % (2 * math.pi)
        if turned < 0:
            sweep -= 2 * math.pi
        if abs(sweep - turned) > 0.1:  # the exact ends moved past the polygon's: trust the polygon
            sweep = turned
        if abs(sweep) < MIN_SWEEP or abs(sweep) > 2 * math.pi - MIN_SWEEP:
            raise SketchRefused("arc too short or nearly closed")
        curves.append(Arc(start, end, sweep))
    for cv in curves:
        if cv.length < MIN_CURVE * scale:
            raise SketchRefused("a curve is tiny next to the sketch")
    if len(curves) > MAX_CURVES_PER_LOOP:
        raise SketchRefused(f"{len(curves)} curves in a loop")
    return Loop(tuple(curves))


def region_profiles(region: Shape2, scale: float, max_loops: int = MAX_LOOPS,
                    max_faces: int | None = None) -> tuple[Profile, ...]:
    """The region's polygons as profiles of exact curves; SketchRefused when the region
    is empty, has more than `max_loops` loops or `max_faces` faces, or has slivers."""
    geom = region.geom
    if geom.is_empty or not geom.is_valid:
        raise SketchRefused("empty or invalid region")
    polys = list(geom.geoms) if isinstance(geom, MultiPolygon) else [geom] if isinstance(geom, Polygon) else None
    if polys is None or not all(isinstance(p, Polygon) for p in polys):
        raise SketchRefused("the region is not made of polygons")
    if max_faces is not None and len(polys) > max_faces:
        raise SketchRefused(f"{len(polys)} faces")
    loops = sum(1 + len(p.interiors) for p in polys)
    if loops > max_loops:
        raise SketchRefused(f"{loops} loops")
    eroded = geom.buffer(-0.5 * MIN_WIDTH * scale, quad_segs=4)
    parts = list(eroded.geoms) if isinstance(eroded, MultiPolygon) else [eroded]
    if len(parts) != len(polys) or sum(len(p.interiors) for p in parts if isinstance(p, Polygon)) != loops - len(polys):
        raise SketchRefused("a sliver or a near-touch")
    profiles = []
    for p in sorted(polys, key=lambda q: -q.area):
        p = orient(p, 1.0)
        rings = [p.exterior, *p.interiors]
        profiles.append(Profile(tuple(_ring_loop(np.asarray(r.coords)[:-1], region.circles, scale) for r in rings)))
    return tuple(profiles)
