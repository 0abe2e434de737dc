"""Snapping: make the design intent of a decoded program exact.

A decoded program comes out with small numeric errors: a line 0.3 degrees off
horizontal, two holes of radii 4.98 and 5.02, a boss 0.01 off the centre of its flange.
`snap_program` finds such near-relations and makes them exact, in this order (GROUPS):

- symmetry: a profile whose points (vertices, circle centres) all have a mirror partner
  about the sketch x or y axis becomes exactly symmetric;
- lines: horizontal / vertical in the sketch frame, and parallel / perpendicular to each
  other, per sketch. A line of length L may turn (about its midpoint) by up to
  4 tol / L, so that its endpoints move at most 2 tol, and never by more than
  `angle_tolerance_deg`. Each vertex is recomputed as the intersection of its two lines,
  or projected onto the line where a line meets an arc, so loops stay closed and arcs
  stay attached; a turn that would move a vertex by more than 4 tol is dropped;
- tangents: a line-arc join within the two curves' turn bounds (at most TANGENT_CAP_DEG)
  becomes tangent;
- equal radii of full circles (over the whole program);
- concentric circles: circles whose sketch normals are parallel and whose axes lie within
  CONCENTRIC_REACH tolerances share one axis (a boss on its flange, a bore through a hub);
- coplanar sketch planes: planes with parallel normals whose offsets along the normal
  are within the tolerance get one offset (the origin moves along the normal only);
- equal extents: extrude distances within the tolerance become equal.

Clustered values go to their mean. When the part's real size is known (`size_mm`: its
largest bounding-box extent in millimetres), radii, extents and plane offsets then go to
the design grid (`cad.design_grid`): the part is read as metric or inch from its values, and
each value goes to the coarsest step of that system (1, 0.5, 0.1 mm; or 1/8 down to
1/64 in) within a tenth of the step, 0.5 % of the value and the tolerance; distinct clusters never round onto
one value, and a value already on the grid does not move. A part with any value exactly on
its grid already (`exactly_on_grid`) is exact: nothing of it is rounded. Without `size_mm` nothing is rounded: a grid of 1/100 of the box
is only an option (`box_grid`), as it moves exact values (a 10 mm extent on a 40 mm part
became 10.026 mm, the box itself being what is noisy).

The length tolerance `tol` is `tolerance` (default 0.005) times the diagonal of the part's
bounding box (`normalize.program_bbox`): the error one coordinate may carry. Radii and
extents must also agree within 2 % of their value, so small holes of different standard
sizes (or a 3 mm plate and a 3.5 mm pocket) are not merged on a large part.
`round_values=False` skips the rounding.

Every snap is recorded in the report (relation, entities, before, after). The snapped
program is compiled (`kernel.compile_valid`, in an isolated child process under a time
limit by default: a program can hang OpenCascade; `cad.validity`); if its solid is not
valid, the snap groups are applied one at a time and a group that breaks validity is
dropped (the report says which and why). Not snapped: arcs' radii and centres, symmetry
about other lines.

`relations` lists the relations of these kinds that a program holds exactly; the noise
that measures the snapping is in `cad.snap_measure`.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from img2cadseq.cad.design_grid import Rounder, design_grid, exactly_on_grid
from img2cadseq.cad.normalize import program_bbox
from img2cadseq.cad.program import Arc, CADProgram, Circle, Extent, Extrude, Line, Loop, Point2, Profile
from img2cadseq.cad.validity import COMPILE_TIMEOUT_S, checker

DEFAULT_TOLERANCE = 0.005
DEFAULT_ANGLE_TOLERANCE_DEG = 15.0
RADIUS_REL_TOLERANCE = 0.02
# circles' axes are merged within this many tolerances (see _snap_centres)
CONCENTRIC_REACH = 4.0
# a line-arc join may turn by up to this (a short arc's tangent is poorly known)
TANGENT_CAP_DEG = 40.0
# profile points are paired with their mirror images within this many tolerances
SYMMETRY_REACH = 3.0
GROUPS = ("symmetry", "lines", "tangents", "radii", "centres", "planes", "extents")
# changes smaller than this (times the part size, or in radians) are no change at all
_EPS = 1e-12
_QUARTER = 0.5 * math.pi


def _label(program: CADProgram, i: int, j: int | None = None, k: int | None = None, m: int | None = None) -> str:
    ext = program.extrudes[i]
    s = f"extrude {i + 1}" + (f" '{ext.name}'" if ext.name else "")
    for word, v in (("profile", j), ("loop", k), ("curve", m)):
        if v is not None:
            s += f", {word} {v + 1}"
    return s


def _clusters_1d(values: list[float], tol_fn) -> list[list[int]]:
    """Indices grouped by single linkage on sorted values (gap <= tol_fn(a, b))."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    groups: list[list[int]] = []
    for i in order:
        if groups and values[i] - values[groups[-1][-1]] <= tol_fn(values[groups[-1][-1]], values[i]):
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def _clusters_points(points: list[np.ndarray], tol: float) -> list[list[int]]:
    """Single-linkage groups of points closer than tol (small n: quadratic is fine)."""
    parent = list(range(len(points)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a
    for a in range(len(points)):
        for b in range(a + 1, len(points)):
            if np.linalg.norm(points[a] - points[b]) <= tol:
                parent[find(a)] = find(b)
    out: dict[int, list[int]] = {}
    for a in range(len(points)):
        out.setdefault(find(a), []).append(a)
    return list(out.values())


# --- lines ------------------------------------------------------------------------

def _mod_quarter(a: float) -> float:
    return a % _QUARTER


def _diff_quarter(a: float, b: float) -> float:
    """a - b wrapped into [-pi/4, pi/4)."""
    return (a - b + 0.25 * math.pi) % _QUARTER - 0.25 * math.pi


def _unit(angle: float) -> tuple[float, float]:
    """Exact unit vectors for multiples of pi/2, so axis-aligned lines come out exact."""
    q = angle / _QUARTER
    if abs(q - round(q)) < 1e-12:
        return [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(round(q)) % 4]
    return (math.cos(angle), math.sin(angle))


def _intersect(p, u, q, w):
    """Intersection of the lines p + t u and q + s w (None when parallel); exact in the
    coordinates an axis-aligned line fixes."""
    cross = u[0] * w[1] - u[1] * w[0]
    if abs(cross) < 1e-9:
        return None
    if u[1] == 0.0 or w[1] == 0.0 or u[0] == 0.0 or w[0] == 0.0:
        x = y = None
        for (pt, d) in ((p, u), (q, w)):
            if d[1] == 0.0:
                y = pt[1]
            if d[0] == 0.0:
                x = pt[0]
        if x is not None and y is not None:
            return (x, y)
        if y is not None:  # a horizontal one: x on the other line
            pt, d = (q, w) if u[1] == 0.0 else (p, u)
            return (pt[0] + (y - pt[1]) * d[0] / d[1], y)
        pt, d = (q, w) if u[0] == 0.0 else (p, u)
        return (x, pt[1] + (x - pt[0]) * d[1] / d[0])
    t = ((q[0] - p[0]) * w[1] - (q[1] - p[1]) * w[0]) / cross
    return (p[0] + t * u[0], p[1] + t * u[1])


def _project(v, p, u):
    if u[1] == 0.0:
        return (v[0], p[1])
    if u[0] == 0.0:
        return (p[0], v[1])
    t = (v[0] - p[0]) * u[0] + (v[1] - p[1]) * u[1]
    return (p[0] + t * u[0], p[1] + t * u[1])


def _turn_bound(length: float, tol: float, cap: float) -> float:
    """The most a line of this length may turn (about its midpoint): its endpoints move
    at most 2 tol (each coordinate of each endpoint carries up to tol of error), and
    never more than `cap` radians."""
    return min(cap, 4.0 * tol / length) if length > 0 else 0.0


def _parallel_sets(mods: list[float]) -> list[list[int]]:
    """Indices of directions (mod 90 degrees) grouped where they are exactly equal (to
    1e-12 rad, across the wrap at 90 degrees); every index in one set."""
    units: list[list[int]] = []
    for n in sorted(range(len(mods)), key=lambda n: mods[n]):
        if units and abs(_diff_quarter(mods[n], mods[units[-1][0]])) <= 1e-12:
            units[-1].append(n)
        else:
            units.append([n])
    if len(units) > 1 and abs(_diff_quarter(mods[units[0][0]], mods[units[-1][0]])) <= 1e-12:
        units[0] += units.pop()
    return units


def _direction_groups(mods: list[float], bounds: list[float], lengths: list[float],
                      fixed: list[bool]) -> list[tuple[float, list[int]]]:
    """[(common direction, members)] of directions mod 90 degrees. The sketch axes seed
    one group at 0, and each set of lines already exactly parallel in the input (`fixed`)
    one at its direction; those groups never turn. Then the other lines join, longest
    first, the group whose direction is nearest within their own bound, as long as the group's new direction
    (length^2-weighted mean) stays within every member's bound; else they start a group.
    Longest first, so that short lines (wide bounds) follow long ones instead of chaining
    groups together."""
    units = _parallel_sets(mods)
    # [direction, weight, members]; the axes' group is fixed, and so is each set of lines
    # exactly parallel in the input: taken as exact (a real part's file: without this, two
    # deliberate directions 6 degrees apart on DeepCAD 00561068 merged), others may join it
    groups: list[list] = [[0.0, float("inf"), []]]
    free = []  # the units that may turn
    for unit in units:
        if len(unit) == 1 or not all(fixed[q] for q in unit):
            free.append(unit)
        elif abs(_diff_quarter(mods[unit[0]], 0.0)) <= 1e-12:
            groups[0][2] += unit
        else:
            groups.append([mods[unit[0]], float("inf"), list(unit)])
    for unit in sorted(free, key=lambda u: -max(lengths[n] for n in u)):
        n = min(unit, key=lambda q: bounds[q])  # the unit's direction is as sure as its best line
        w = sum(lengths[q] ** 2 for q in unit)
        best = None
        for g in groups:
            d = abs(_diff_quarter(mods[n], g[0]))
            if d > bounds[n] or (best is not None and d >= best[0]):
                continue
            if g[1] != float("inf"):
                new = g[0] + _diff_quarter(mods[n], g[0]) * w / (g[1] + w)
                if any(abs(_diff_quarter(new, mods[q])) > bounds[q] for q in g[2] + unit):
                    continue
            best = (d, g)
        if best is None:
            groups.append([mods[n], w, list(unit)])
            continue
        g = best[1]
        if g[1] != float("inf"):
            g[0] = (g[0] + _diff_quarter(mods[n], g[0]) * w / (g[1] + w)) % _QUARTER
            g[1] += w
        g[2] += unit
    return [(g[0], g[2]) for g in groups]


def _exactly_parallel(program: CADProgram) -> set[tuple]:
    """(extrude, profile, loop, curve) of every line exactly parallel or perpendicular to
    another line of its sketch."""
    out = set()
    for i, ext in enumerate(program.extrudes):
        keys, mods = [], []
        for j, prof in enumerate(ext.profiles):
            for k, loop in enumerate(prof.loops):
                for m, c in enumerate(loop.curves):
                    if isinstance(c, Line):
                        keys.append((i, j, k, m))
                        mods.append(_mod_quarter(c.start_tangent()))
        out.update(keys[n] for unit in _parallel_sets(mods) if len(unit) > 1 for n in unit)
    return out


def _snap_lines(program: CADProgram, tol: float, cap: float, records: list, exact: set = frozenset()) -> CADProgram:
    """Per sketch: lines grouped by `_direction_groups` become exactly parallel /
    perpendicular to their group's direction; those of the sketch axes' group become
    horizontal / vertical."""
    out = []
    for i, ext in enumerate(program.extrudes):
        lines = []  # (j, k, m, angle, length)
        for j, prof in enumerate(ext.profiles):
            for k, loop in enumerate(prof.loops):
                for m, c in enumerate(loop.curves):
                    if isinstance(c, Line):
                        lines.append((j, k, m, c.start_tangent(), c.length))
        if not lines:
            out.append(ext)
            continue
        mods = [_mod_quarter(a) for *_, a, _ in lines]
        bounds = [_turn_bound(L, tol, cap) for *_, L in lines]
        new_angle: dict[tuple, float] = {}
        plan = []  # (axes group?, kept members)
        fixed = [(i, *line[:3]) in exact for line in lines]
        for index, (target, members) in enumerate(_direction_groups(mods, bounds, [L for *_, L in lines], fixed)):
            kept = [n for n in members if abs(_diff_quarter(target, mods[n])) <= bounds[n] + _EPS]
            if index and len(kept) < 2:  # group 0 is the sketch axes'
                continue
            plan.append((index == 0, kept))
            for n in kept:
                j, k, m, a, _ = lines[n]
                d = _diff_quarter(target, mods[n])
                if abs(d) > _EPS:
                    new = a + d
                    q = new / _QUARTER
                    new_angle[(j, k, m)] = round(q) * _QUARTER if abs(q - round(q)) < 1e-9 else new
        # exactly parallel lines are dropped together, so no drop breaks an exact relation
        twins = {lines[n][:3]: {lines[q][:3] for q in unit} for unit in _parallel_sets(mods) for n in unit}
        ext_new = _rebuilt_within(ext, new_angle, tol, twins)
        if ext_new is None:
            out.append(ext)
            continue
        for axes, kept in plan:
            moved = [n for n in kept if lines[n][:3] in new_angle]
            if axes:
                for n in moved:
                    new = new_angle[lines[n][:3]]
                    rel = "horizontal" if round(new / _QUARTER) % 2 == 0 else "vertical"
                    records.append({"group": "lines", "relation": rel, "entities": [_label(program, i, *lines[n][:3])],
                                    "before": math.degrees(lines[n][3]), "after": math.degrees(new)})
            elif moved:
                records.append({"group": "lines", "relation": "parallel/perpendicular",
                                "entities": [_label(program, i, *lines[n][:3]) for n in kept],
                                "before": [math.degrees(lines[n][3]) for n in kept],
                                "after": [math.degrees(new_angle.get(lines[n][:3], lines[n][3])) for n in kept]})
        out.append(ext_new)
    return program.with_extrudes(out)


def _rebuilt_within(ext: Extrude, new_angle: dict, tol: float, twins: dict) -> Extrude | None:
    """The extrude with its lines turned to `new_angle` ({(profile, loop, curve): angle}),
    dropping (from new_angle, in place) each turn that does not come out as asked (two
    near-parallel neighbours meet far away) or moves a vertex more than 4 tol, with its
    `twins` (the lines exactly parallel to it); None when no turn is left."""
    for _ in range(8):
        if not new_angle:
            return None
        bad = set()
        profiles = []
        for j, prof in enumerate(ext.profiles):
            loops = []
            for k, loop in enumerate(prof.loops):
                turns = {m: new_angle[(j, k, m)] for m in range(len(loop.curves)) if (j, k, m) in new_angle}
                if not turns:
                    loops.append(loop)
                    continue
                new = _rebuild_loop(loop, turns)
                for m, (c, d) in enumerate(zip(loop.curves, new.curves)):
                    if math.dist(c.start, d.start) > 4.0 * tol or math.dist(c.end, d.end) > 4.0 * tol or (
                            m in turns and abs(_wrap(d.start_tangent() - turns[m])) > 1e-9):
                        bad |= {(j, k, q % len(loop.curves)) for q in (m - 1, m, m + 1)} & set(new_angle)
                loops.append(new)
            profiles.append(Profile(tuple(loops)))
        if not bad:
            return replace(ext, profiles=tuple(profiles))
        for key in set().union(*(twins[b] for b in bad)):
            new_angle.pop(key, None)
    return None


def _rebuild_loop(loop: Loop, angles: dict[int, float]) -> Loop:
    curves = loop.curves
    n = len(curves)
    # each line as (anchor, direction, changed)
    infos = {}
    for m, c in enumerate(curves):
        if isinstance(c, Line):
            if m in angles:
                mid = ((c.start[0] + c.end[0]) * 0.5, (c.start[1] + c.end[1]) * 0.5)
                infos[m] = (mid, _unit(angles[m]), True)
            else:
                d = (c.end[0] - c.start[0], c.end[1] - c.start[1])
                L = math.hypot(*d)
                infos[m] = (c.start, (d[0] / L, d[1] / L), False)
    verts = []
    for m in range(n):  # vertex m: end of curve m-1, start of curve m
        v = curves[m].start
        a, b = infos.get((m - 1) % n), infos.get(m)
        if a and b and (a[2] or b[2]):
            x = _intersect(a[0], a[1], b[0], b[1])
            if x is None:  # consecutive parallel lines: keep to the unchanged one
                x = _project(v, *b[:2]) if not b[2] else _project(v, *a[:2])
            v = x
        elif a and a[2]:
            v = _project(v, *a[:2])
        elif b and b[2]:
            v = _project(v, *b[:2])
        verts.append((float(v[0]), float(v[1])))
    new = []
    for m, c in enumerate(curves):
        s, e = verts[m], verts[(m + 1) % n]
        new.append(Line(s, e) if isinstance(c, Line) else Arc(s, e, c.sweep))
    return Loop(tuple(new))


# --- symmetry -----------------------------------------------------------------------

_MIRRORS = {"x": lambda p: (p[0], -p[1]), "y": lambda p: (-p[0], p[1])}  # about the sketch x / y axis


def _profile_points(prof: Profile) -> list[tuple]:
    """Every vertex (curve start) and circle centre of a profile, with radius (0 for a vertex)."""
    return [(c.center, c.radius) if isinstance(c, Circle) else (c.start, 0.0)
            for lp in prof.loops for c in lp.curves]


def _mirror_pairs(points: list[tuple], mirror, reach: float) -> list[int] | None:
    """partner[n]: the point nearest the mirror image of point n (and of its kind), when
    every point has one within reach and the pairing is mutual; else None."""
    partner = []
    for p, r in points:
        mp = mirror(p)
        best = min(range(len(points)), key=lambda q: math.dist(mp, points[q][0]) + (0 if (points[q][1] > 0) == (r > 0) else 1e300))
        if math.dist(mp, points[best][0]) > reach or (points[best][1] > 0) != (r > 0):
            return None
        partner.append(best)
    return partner if all(partner[partner[n]] == n for n in range(len(points))) else None


def _snap_symmetry(program: CADProgram, tol: float, records: list) -> CADProgram:
    """A profile whose points all have mirror partners about the sketch x (or y) axis
    within SYMMETRY_REACH tolerances becomes exactly symmetric: each point goes to the
    mean of itself and its partner's mirror image (points on the axis onto it). Curves
    keep their kind and sweep."""
    out = []
    for i, ext in enumerate(program.extrudes):
        profiles = []
        for j, prof in enumerate(ext.profiles):
            points = _profile_points(prof)
            for axis, mirror in _MIRRORS.items():
                partner = _mirror_pairs(points, mirror, SYMMETRY_REACH * tol)
                if partner is None:
                    continue
                new = []
                for n, (p, _) in enumerate(points):
                    q = mirror(points[partner[n]][0])
                    new.append(tuple(0.0 if a == -b else float(0.5 * (a + b)) for a, b in zip(p, q)))
                if all(math.dist(a[0], b) <= _EPS * tol for a, b in zip(points, new)):
                    continue  # already symmetric
                prof = _rebuild_profile(prof, new)
                records.append({"group": "symmetry", "relation": f"symmetric about the sketch {axis} axis",
                                "entities": [_label(program, i, j)],
                                "before": [list(p) for p, _ in points], "after": [list(p) for p in new]})
                points = _profile_points(prof)
            profiles.append(prof)
        out.append(replace(ext, profiles=tuple(profiles)))
    return program.with_extrudes(out)


def _rebuild_profile(prof: Profile, points: list[Point2]) -> Profile:
    """The profile with its vertices and circle centres (in `_profile_points` order) moved."""
    loops, n = [], 0
    for lp in prof.loops:
        starts = points[n:n + len(lp.curves)]
        n += len(lp.curves)
        curves = []
        for m, c in enumerate(lp.curves):
            if isinstance(c, Circle):
                curves.append(replace(c, center=starts[m]))
            else:
                end = starts[(m + 1) % len(starts)]
                curves.append(Line(starts[m], end) if isinstance(c, Line) else Arc(starts[m], end, c.sweep))
        loops.append(Loop(tuple(curves)))
    return Profile(tuple(loops))


# --- tangents -----------------------------------------------------------------------

def _wrap(a: float) -> float:
    """a wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _tangent_to_both(arc: Arc, line_in: Line, line_out: Line):
    """(start, end, sweep) of the arc tangent to both lines nearest the given one: it
    turns from line_in's direction to line_out's, and its tangent points sit where they
    move least (the same rule from either end, so a mirrored pair of joins stays
    mirrored). None when the turn changes the arc's sense."""
    t_in, t_out = line_in.start_tangent(), line_out.start_tangent()
    sweep = arc.sweep + _wrap(t_out - t_in - arc.sweep)
    if not (0.0 < abs(sweep) < 2.0 * math.pi and sweep * arc.sweep > 0):
        return None
    u, w = _unit(t_in), _unit(t_out)
    corner = _intersect(line_in.end, u, line_out.start, w)
    if corner is None:  # parallel lines (a slot's end): a half circle across them
        if abs(abs(sweep) - math.pi) > 1e-9:
            return None
        s_a = (arc.start[0] - line_in.end[0]) * u[0] + (arc.start[1] - line_in.end[1]) * u[1]
        s_b = (arc.end[0] - line_in.end[0]) * u[0] + (arc.end[1] - line_in.end[1]) * u[1]
        t = 0.5 * (s_a + s_b)
        start = (line_in.end[0] + t * u[0], line_in.end[1] + t * u[1])
        end = _project(start, line_out.start, w)
        return start, (float(end[0]), float(end[1])), math.copysign(math.pi, arc.sweep)
    d_a = (corner[0] - arc.start[0]) * u[0] + (corner[1] - arc.start[1]) * u[1]
    d_b = (arc.end[0] - corner[0]) * w[0] + (arc.end[1] - corner[1]) * w[1]
    t = 0.5 * (d_a + d_b)
    if t <= 0:
        return None
    start = (corner[0] - t * u[0], corner[1] - t * u[1])
    end = (corner[0] + t * w[0], corner[1] + t * w[1])
    return start, end, sweep


def _tangent_arc(arc: Arc, line_in: Line | None, line_out: Line | None, tol: float, cap: float):
    """(new arc, new end of line_in or None, new start of line_out or None, [errors
    before, radians]) making the arc tangent to the lines it meets whose joins are within
    their turn bounds; None when nothing is near-tangent. One join: the sweep changes, the
    endpoints stay. Both joins: `_tangent_to_both`, the lines keep their directions."""
    def near(line: Line | None, err: float) -> bool:
        bound = min(cap, _turn_bound(line.length, tol, cap) + _turn_bound(arc.chord, tol, cap)) if line else 0.0
        return line is not None and _EPS < abs(err) <= bound
    e_s = _wrap(arc.start_tangent() - line_in.start_tangent()) if line_in else 0.0
    e_e = _wrap(arc.end_tangent() - line_out.start_tangent()) if line_out else 0.0
    if not (near(line_in, e_s) or near(line_out, e_e)):
        return None
    at_start = line_in is not None and (near(line_in, e_s) or abs(e_s) <= _EPS)
    at_end = line_out is not None and (near(line_out, e_e) or abs(e_e) <= _EPS)
    if at_start and at_end:
        both = _tangent_to_both(arc, line_in, line_out)
        # each end carries up to 2 tol of error
        if both is not None and math.dist(both[0], arc.start) <= 4.0 * tol and math.dist(both[1], arc.end) <= 4.0 * tol:
            return Arc(*both), both[0], both[1], [e_s, e_e]
    # one join (or both could not be had): the nearer one
    if near(line_in, e_s) and (not near(line_out, e_e) or abs(e_s) <= abs(e_e)):
        sweep, errs = arc.sweep + 2.0 * e_s, [e_s]
    else:
        sweep, errs = arc.sweep - 2.0 * e_e, [e_e]
    if not 0.0 < abs(sweep) < 2.0 * math.pi or sweep * arc.sweep <= 0:
        return None
    return Arc(arc.start, arc.end, sweep), None, None, errs


def _snap_tangents(program: CADProgram, tol: float, cap: float, records: list) -> CADProgram:
    """Line-arc joins within the turn bounds of the two become tangent (`_tangent_arc`)."""
    out = []
    for i, ext in enumerate(program.extrudes):
        profiles = []
        for j, prof in enumerate(ext.profiles):
            loops = []
            for k, loop in enumerate(prof.loops):
                curves = list(loop.curves)
                n = len(curves)
                for m in range(n):
                    arc = curves[m]
                    if n < 2 or not isinstance(arc, Arc):
                        continue
                    before, after = curves[(m - 1) % n], curves[(m + 1) % n]
                    if (m - 1) % n == (m + 1) % n:
                        after = None  # a line and an arc: one join is all it can have
                    done = _tangent_arc(arc, before if isinstance(before, Line) else None,
                                        after if isinstance(after, Line) else None, tol, cap)
                    if done is None:
                        continue
                    curves[m], new_in_end, new_out_start, errs = done
                    if new_in_end is not None:
                        curves[(m - 1) % n] = Line(curves[(m - 1) % n].start, new_in_end)
                        curves[(m + 1) % n] = Line(new_out_start, curves[(m + 1) % n].end)
                    records.append({"group": "tangents", "relation": "tangent",
                                    "entities": [_label(program, i, j, k, m)] + [
                                        _label(program, i, j, k, q % n) for q in (m - 1, m + 1)
                                        if isinstance(curves[q % n], Line)],
                                    "before": [math.degrees(e) for e in errs], "after": 0.0})
                loops.append(Loop(tuple(curves)) if curves != list(loop.curves) else loop)
            profiles.append(Profile(tuple(loops)))
        out.append(replace(ext, profiles=tuple(profiles)))
    return program.with_extrudes(out)


# --- circles ----------------------------------------------------------------------

def _circles(program: CADProgram):
    for i, ext in enumerate(program.extrudes):
        for j, prof in enumerate(ext.profiles):
            for k, loop in enumerate(prof.loops):
                if len(loop.curves) == 1 and isinstance(loop.curves[0], Circle):
                    yield i, j, k, loop.curves[0]


def _replace_circles(program: CADProgram, changes: dict) -> CADProgram:
    out = []
    for i, ext in enumerate(program.extrudes):
        profiles = []
        for j, prof in enumerate(ext.profiles):
            loops = tuple(Loop((changes[(i, j, k)],)) if (i, j, k) in changes else loop
                          for k, loop in enumerate(prof.loops))
            profiles.append(Profile(loops))
        out.append(replace(ext, profiles=tuple(profiles)))
    return program.with_extrudes(out)


def _snap_radii(program, tol, rounder, records) -> CADProgram:
    circles = list(_circles(program))
    if not circles:
        return program
    radii = [c.radius for *_, c in circles]
    groups = _clusters_1d(radii, lambda a, b: min(tol, RADIUS_REL_TOLERANCE * b))
    means = [sum(radii[n] for n in g) / len(g) for g in groups]
    targets = rounder.round_all(means)
    changes = {}
    for g, t in zip(groups, targets):
        if all(abs(radii[n] - t) <= _EPS * tol for n in g):
            continue
        for n in g:
            i, j, k, c = circles[n]
            changes[(i, j, k)] = replace(c, radius=t)
        records.append({"group": "radii", "relation": "equal radius" if len(g) > 1 else "round radius",
                        "entities": [_label(program, *circles[n][:3]) for n in g],
                        "before": [radii[n] for n in g], "after": t})
    return _replace_circles(program, changes)


def _normal_groups(normals: list[np.ndarray]) -> list[tuple[np.ndarray, list[tuple[int, float]]]]:
    """[(reference normal, [(index, sign)])] for normals parallel (or anti-parallel)."""
    groups = []
    for n, v in enumerate(normals):
        for ref, members in groups:
            dot = float(ref @ v)
            if abs(abs(dot) - 1.0) < 1e-9:
                members.append((n, math.copysign(1.0, dot)))
                break
        else:
            groups.append((v, [(n, 1.0)]))
    return groups


def _snap_centres(program, tol, records) -> CADProgram:
    circles = list(_circles(program))
    if len(circles) < 2:
        return program
    planes = [program.extrudes[i].plane for i, *_ in circles]
    normals = [np.asarray(p.normal, float) for p in planes]
    changes = {}
    for ref, members in _normal_groups(normals):
        if len(members) < 2:
            continue
        # each circle's axis, as its point on the plane through the world origin
        axis_pts = []
        for n, _ in members:
            w = np.asarray(planes[n].to_world(circles[n][3].center), float)
            axis_pts.append(w - (w @ ref) * ref)
        # each axis point carries the errors of its plane's origin and of its centre
        for g in _clusters_points(axis_pts, CONCENTRIC_REACH * tol):
            if len(g) < 2:
                continue
            mean = sum(axis_pts[q] for q in g) / len(g)
            moved, before = [], []
            for q in g:
                n = members[q][0]
                i, j, k, c = circles[n]
                p = planes[n]
                rel = mean - np.asarray(p.origin, float)
                centre = (float(rel @ np.asarray(p.x_axis)), float(rel @ np.asarray(p.y_axis)))
                if math.dist(centre, c.center) > _EPS * tol:
                    changes[(i, j, k)] = replace(c, center=centre)
                    moved.append(q)
                before.append(list(c.center))
            if moved:
                records.append({"group": "centres", "relation": "concentric",
                                "entities": [_label(program, *circles[members[q][0]][:3]) for q in g],
                                "before": before,
                                "after": [list(changes.get(tuple(circles[members[q][0]][:3]),
                                                           circles[members[q][0]][3]).center) for q in g]})
    if not changes:
        return program
    # a radius change from the radii group must survive: rebuild from the current circles
    current = {(i, j, k): c for i, j, k, c in circles}
    merged = {key: replace(current[key], center=c.center) for key, c in changes.items()}
    return _replace_circles(program, merged)


# --- planes and extents -------------------------------------------------------------

def _snap_planes(program, tol, rounder, records) -> CADProgram:
    exts = program.extrudes
    normals = [np.asarray(e.plane.normal, float) for e in exts]
    new_origin = {}
    for ref, members in _normal_groups(normals):
        offs = [float(np.asarray(exts[n].plane.origin, float) @ ref) for n, _ in members]
        groups = _clusters_1d(offs, lambda a, b: tol)
        means = [sum(offs[q] for q in g) / len(g) for g in groups]
        targets = rounder.round_all(means)
        for g, t in zip(groups, targets):
            if all(abs(offs[q] - t) <= _EPS * tol for q in g):
                continue
            for q in g:
                n = members[q][0]
                o = np.asarray(exts[n].plane.origin, float)
                new_origin[n] = tuple(float(v) for v in o + (t - offs[q]) * ref)
            records.append({"group": "planes", "relation": "coplanar" if len(g) > 1 else "round offset",
                            "entities": [_label(program, members[q][0]) for q in g],
                            "before": [offs[q] for q in g], "after": t})
    if not new_origin:
        return program
    return program.with_extrudes(replace(e, plane=replace(e.plane, origin=new_origin[n])) if n in new_origin else e
                                 for n, e in enumerate(exts))


def _snap_extents(program, tol, rounder, records) -> CADProgram:
    values, where = [], []
    for i, e in enumerate(program.extrudes):
        for slot, d in enumerate((e.extent.distance_one, e.extent.distance_two)):
            if d != 0.0:
                values.append(abs(d))
                where.append((i, slot, math.copysign(1.0, d)))
    if not values:
        return program
    groups = _clusters_1d(values, lambda a, b: min(tol, RADIUS_REL_TOLERANCE * b))
    means = [sum(values[q] for q in g) / len(g) for g in groups]
    targets = rounder.round_all(means)
    dist = {(i, s): None for i, s, _ in where}
    for g, t in zip(groups, targets):
        if all(abs(values[q] - t) <= _EPS * tol for q in g):
            continue
        for q in g:
            i, s, sign = where[q]
            dist[(i, s)] = sign * t
        records.append({"group": "extents", "relation": "equal extent" if len(g) > 1 else "round extent",
                        "entities": [f"{_label(program, where[q][0])}, distance {where[q][1] + 1}" for q in g],
                        "before": [values[q] for q in g], "after": t})
    out = []
    for i, e in enumerate(program.extrudes):
        d1 = dist.get((i, 0)) if dist.get((i, 0)) is not None else e.extent.distance_one
        d2 = dist.get((i, 1)) if dist.get((i, 1)) is not None else e.extent.distance_two
        out.append(replace(e, extent=Extent(e.extent.type, d1, d2)) if (d1, d2) != (
            e.extent.distance_one, e.extent.distance_two) else e)
    return program.with_extrudes(out)


# --- the whole ----------------------------------------------------------------------

def part_size(program: CADProgram) -> tuple[float, float]:
    """(bounding-box diagonal, largest extent) of the part, in program units."""
    lo, hi = program_bbox(program)
    span = [b - a for a, b in zip(lo, hi)]
    return math.hypot(*span), max(span)


def _apply(program, groups, tol, ang_tol, rounder, records) -> CADProgram:
    exact = _exactly_parallel(program)  # of the input, before symmetry makes lines exact
    for g in GROUPS:
        if g not in groups:
            continue
        if g == "symmetry":
            program = _snap_symmetry(program, tol, records)
        elif g == "lines":
            program = _snap_lines(program, tol, ang_tol, records, exact)
        elif g == "tangents":
            program = _snap_tangents(program, tol, math.radians(TANGENT_CAP_DEG), records)
        elif g == "radii":
            program = _snap_radii(program, tol, rounder, records)
        elif g == "centres":
            program = _snap_centres(program, tol, records)
        elif g == "planes":
            program = _snap_planes(program, tol, rounder, records)
        else:
            program = _snap_extents(program, tol, rounder, records)
    return program


def _roundable(program: CADProgram) -> list[float]:
    """The values the snap rounds: circle radii, extent distances, plane offsets."""
    out = [c.radius for *_, c in _circles(program)]
    for e in program.extrudes:
        out += [abs(d) for d in (e.extent.distance_one, e.extent.distance_two) if d]
        out.append(abs(float(np.asarray(e.plane.origin, float) @ np.asarray(e.plane.normal, float))))
    return out


def snap_program(program: CADProgram, tolerance: float = DEFAULT_TOLERANCE,
                 angle_tolerance_deg: float = DEFAULT_ANGLE_TOLERANCE_DEG, size_mm: float | None = None,
                 validate: bool = True, compile_timeout_s: float | None = COMPILE_TIMEOUT_S,
                 groups=GROUPS, round_values: bool = True, box_grid: bool = False) -> tuple[CADProgram, dict]:
    """(snapped program, report). `box_grid`: without `size_mm`, round to 1/100 of the
    part's largest extent instead of not at all (off by default: an exact value within
    0.1 of a grid step moves, by up to 0.1 % of the part). The report: tolerance figures, "snaps" (one record per
    snap: group, relation, entities, before, after), "dropped" ({group: reason} of the
    groups left out to keep the solid valid), "valid" (None when not checked), "changed".

    `compile_timeout_s=None` compiles in this process (no time limit)."""
    if not tolerance > 0 or not angle_tolerance_deg > 0:
        raise ValueError("the tolerances must be positive")
    diag, largest = part_size(program)
    tol = tolerance * diag
    system = None
    if size_mm:
        mm = size_mm / largest                       # mm per program unit
        values_mm = [v * mm for v in _roundable(program)]
        system, steps_mm = design_grid(values_mm, tol * mm)
        steps = [] if exactly_on_grid(values_mm, steps_mm) else [s / mm for s in steps_mm]
        if not steps:
            system = f"{system}, exact: nothing rounded"
    else:
        steps = [largest / 100.0] if box_grid else []
    grid = steps[0] if steps else None
    rounder = Rounder(steps, tol if (round_values and steps) else 0.0)
    ang_tol = math.radians(angle_tolerance_deg)
    report = {"tolerance": tolerance, "abs_tolerance": tol, "angle_tolerance_deg": angle_tolerance_deg,
              "round_grid": grid, "round_steps": steps, "units": system, "size_mm": size_mm, "snaps": [],
              "dropped": {}, "valid": None, "changed": False}
    records: list = []
    snapped = _apply(program, groups, tol, ang_tol, rounder, records)
    if not records:
        return program, report
    if validate:
        check = checker(compile_timeout_s)
        problem = check(snapped)
        if problem is not None:  # one group at a time, keeping those that keep the solid valid
            kept, records, snapped = [], [], program
            for g in groups:
                trial_records: list = []
                trial = _apply(program, kept + [g], tol, ang_tol, rounder, trial_records)
                if len(trial_records) == len(records):
                    continue  # this group snaps nothing
                reason = check(trial)
                if reason is None:
                    kept.append(g)
                    records, snapped = trial_records, trial
                else:
                    report["dropped"][g] = reason
            if not records:
                original = check(program)
                report["valid"] = original is None
                if original is not None:
                    report["problem"] = original
            else:
                report["valid"] = True
        else:
            report["valid"] = True
    report["snaps"] = records
    report["changed"] = bool(records)
    return snapped, report


# --- measurement: the relations a program holds exactly --------------------------------

def relations(program: CADProgram, rel_eps: float = 1e-9) -> dict[str, set]:
    """The relations of the kinds snapped that hold within rel_eps (times the part size,
    or radians): {"axis": {line}, "parallel": {(line, line)} (parallel or perpendicular,
    lines of one sketch, axis-aligned ones included), "tangent": {(arc, line)} (a line-arc join),
    "symmetric": {(extrude, profile, "x" | "y")}, "radius": {(circle, circle)},
    "concentric": {(circle, circle)}, "coplanar": {(extrude, extrude)},
    "extent": {((extrude, slot), (extrude, slot))}}."""
    diag, _ = part_size(program)
    eps = rel_eps * diag
    out: dict[str, set] = {k: set() for k in ("axis", "parallel", "tangent", "symmetric", "radius", "concentric", "coplanar",
                                              "extent")}
    for i, ext in enumerate(program.extrudes):
        lines = [((i, j, k, m), c.start_tangent()) for j, p in enumerate(ext.profiles)
                 for k, lp in enumerate(p.loops) for m, c in enumerate(lp.curves) if isinstance(c, Line)]
        for key, a in lines:
            if abs(_diff_quarter(a, 0.0)) <= rel_eps:
                out["axis"].add(key)
        for x in range(len(lines)):
            for y in range(x + 1, len(lines)):
                if abs(_diff_quarter(lines[x][1], lines[y][1])) <= rel_eps:
                    out["parallel"].add((lines[x][0], lines[y][0]))
    for i, ext in enumerate(program.extrudes):
        for j, p in enumerate(ext.profiles):
            for k, lp in enumerate(p.loops):
                cs, n = lp.curves, len(lp.curves)
                for m, c in enumerate(cs):
                    if not isinstance(c, Arc) or n < 2:
                        continue
                    for q, err in ((m - 1, lambda ln: c.start_tangent() - ln.start_tangent()),
                                   (m + 1, lambda ln: c.end_tangent() - ln.start_tangent())):
                        ln = cs[q % n]
                        if isinstance(ln, Line) and abs(_wrap(err(ln))) <= rel_eps:
                            out["tangent"].add(((i, j, k, m), (i, j, k, q % n)))
    for i, ext in enumerate(program.extrudes):
        for j, prof in enumerate(ext.profiles):
            points = _profile_points(prof)
            for axis, mirror in _MIRRORS.items():
                partner = _mirror_pairs(points, mirror, eps)
                if partner is not None:
                    out["symmetric"].add((i, j, axis))
    circles = list(_circles(program))
    for x in range(len(circles)):
        for y in range(x + 1, len(circles)):
            (i1, *r1, c1), (i2, *r2, c2) = circles[x], circles[y]
            a, b = (i1, *r1), (i2, *r2)
            if abs(c1.radius - c2.radius) <= eps:
                out["radius"].add((a, b))
            p1, p2 = program.extrudes[i1].plane, program.extrudes[i2].plane
            n1, n2 = np.asarray(p1.normal, float), np.asarray(p2.normal, float)
            if abs(abs(float(n1 @ n2)) - 1.0) < 1e-9:
                d = np.asarray(p1.to_world(c1.center)) - np.asarray(p2.to_world(c2.center))
                if np.linalg.norm(d - (d @ n1) * n1) <= eps:
                    out["concentric"].add((a, b))
    exts = program.extrudes
    for x in range(len(exts)):
        for y in range(x + 1, len(exts)):
            n1, n2 = np.asarray(exts[x].plane.normal, float), np.asarray(exts[y].plane.normal, float)
            if abs(abs(float(n1 @ n2)) - 1.0) < 1e-9 and abs(
                    float(np.asarray(exts[x].plane.origin) @ n1 - np.asarray(exts[y].plane.origin) @ n1)) <= eps:
                out["coplanar"].add((x, y))
    dists = [((i, s), abs(d)) for i, e in enumerate(exts)
             for s, d in enumerate((e.extent.distance_one, e.extent.distance_two)) if d != 0.0]
    for x in range(len(dists)):
        for y in range(x + 1, len(dists)):
            if abs(dists[x][1] - dists[y][1]) <= eps:
                out["extent"].add((dists[x][0], dists[y][0]))
    return out
