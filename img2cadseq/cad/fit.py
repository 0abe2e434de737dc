"""Fit a program to the evidence: its continuous parameters optimised, its topology fixed.

A decoded program is close to the part but not on it. `fit_program` moves its lengths
(sketch points, circle radii, sketch-plane origins, extents) and one global scale and
translation so that points on its solid come closer to a target cloud, by the two-sided
(unsquared) Chamfer distance that ranks the candidates. What does not move: the curve
types, the loops, the operations, the plane directions and the arcs' sweeps.

The design intent stays. The variables are shared (`SharedLengths`): every distinct
magnitude |v| among the program's lengths is one variable, and each use keeps its sign.
So what snapping made exact stays exact while fitting: a horizontal line's two ends keep
one y, equal radii one radius, a profile symmetric about a sketch axis its +a/-a pairs,
concentric circles of one sketch one centre, coplanar planes one offset, equal extents one
distance, and a value of 0 (a point on a sketch axis) stays 0. Each variable is
theta_0 * exp(phi), so no length changes sign. Lines parallel to each other but not to
the sketch axes (a rectangle turned 30 degrees) are made axis lines first: the sketch's
frame is turned by their angle for the fit (`turn_frames`: the same solid) and turned
back after. Relations that still do not reduce to equal values (tangent joins, a second
family of parallel lines) are held by a penalty on the sine of their angle
(RELATION_WEIGHT), so they drift only a little: the caller snaps the fitted program again,
which makes them exact, and keeps it only when every relation still holds
(`candidates.fit_candidate`).

How the gradient is taken: the solid is compiled and its tessellated surface sampled;
each sample is attached to the generating surface it lies on (`attach`: the side wall of
one curve of one extrude, at curve parameter u and height fraction w, or one of its end
caps at an in-plane point). An attached point is a closed-form function of the variables,
so the Chamfer to the target is differentiated by torch and Adam steps the variables.
The solid is recompiled and the samples re-attached every round; when a round's program
does not compile to a valid solid, the variables go halfway back to the last valid ones,
twice, and then the fit ends at the last valid round. The fit kept is the round with the
lowest Chamfer.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
import torch
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from img2cadseq.cad.errors import CADError
from img2cadseq.cad.geometry2d import outer_loop_index, transform_profile
from img2cadseq.cad.normalize import transform_program
from img2cadseq.cad.program import Arc, CADProgram, Circle, Extent, ExtentType, Line, Loop, Profile
from img2cadseq.cad.snap import part_size, relations

# samples farther than this (times the part's diagonal) from every generating surface
# are left out: tessellation chords of small arcs, seams
ATTACH_REACH = 0.02
# |v| below this (times the diagonal) is a zero: fixed; values within it of each other
# are one variable; line angles within it (radians) are one direction
_ZERO = 1e-9
# the weight of the squared sine of each held angle relation's error, against the Chamfer
RELATION_WEIGHT = 100.0


@dataclass(frozen=True)
class FitSettings:
    """How long and how hard to fit. lr: Adam's step on the log of each length (and on the
    global log scale); the translation steps lr times the part's diagonal."""
    rounds: int = 3                 # compile -> attach -> optimise
    steps: int = 40                 # Adam steps per round
    lr: float = 0.02
    points: int = 1024              # surface samples attached per round
    target_points: int = 2048       # the target cloud is subsampled to at most this
    # per program, a limit for the slow case only: a fit within it is the same on any
    # machine; one that reaches it ends early (the round in progress finishes)
    time_budget_s: float = 5.0
    seed: int = 0


# --- the shared variables -----------------------------------------------------------------

class SharedLengths:
    """The program's lengths as shared variables (module docstring).

    A "slot" is one number of the program: plane origin coordinates (3 per extrude), the
    extent distances (2), and per curve: a line's or an arc's start and end (4), a
    circle's centre (2) and radius (1), in traversal order. `keys[s]` is the variable of
    slot s (-1: fixed at 0), `signs[s]` its sign; `theta0` (V,) the variables' values.
    """

    def __init__(self, program: CADProgram):
        """program: in the frames the fit works in (`turn_frames`)."""
        self.program = program
        diag = part_size(program)[0]
        values = _slot_values(program)
        self.keys = np.full(len(values), -1, np.int64)
        self.signs = np.sign(values)
        mags = np.abs(values)
        order = [i for i in np.argsort(mags, kind="stable") if mags[i] > _ZERO * diag]
        theta, last = [], None
        for i in order:  # single linkage: a chain of values each within _ZERO of the next
            if last is None or mags[i] - last > _ZERO * diag:
                theta.append([])
            theta[-1].append(mags[i])
            self.keys[i] = len(theta) - 1
            last = mags[i]
        self.theta0 = np.array([float(np.mean(g)) for g in theta], np.float64)

    @property
    def size(self) -> int:
        return len(self.theta0)

    def slot_values(self, theta) -> np.ndarray:
        """(S,) the slots' values for variables theta (V,)."""
        theta = np.asarray(theta, np.float64)
        out = np.zeros(len(self.keys))
        used = self.keys >= 0
        out[used] = self.signs[used] * theta[self.keys[used]]
        return out

    def program_at(self, theta, scale: float = 1.0, translate=(0.0, 0.0, 0.0)) -> CADProgram:
        """The program with variables theta, then mapped by p -> scale * p + translate."""
        rebuilt = _rebuild(self.program, self.slot_values(theta))
        return transform_program(rebuilt, float(scale), translate) if (scale != 1.0 or any(translate)) else rebuilt


def _line_turn(e) -> float:
    """The angle (mod a quarter turn) of the extrude's longest family of parallel and
    perpendicular lines, or 0 when none, or when some line already lies on a sketch axis."""
    quarter = 0.5 * math.pi
    lines = [c for lp in e.loops for c in lp.curves if isinstance(c, Line) and c.length > 0]
    mods = [c.start_tangent() % quarter for c in lines]
    if any(min(m, quarter - m) <= _ZERO for m in mods):
        return 0.0
    families: list[list] = []
    for m, c in zip(mods, lines):
        for fam in families:
            d = abs(fam[0] - m)
            if min(d, quarter - d) <= _ZERO:
                fam[1] += c.length
                break
        else:
            families.append([m, c.length])
    return max(families, key=lambda f: f[1])[0] if families else 0.0


def turn_frames(program: CADProgram, turns: list[float]) -> CADProgram:
    """The same solid with each extrude's sketch frame turned by turns[i] (radians, in its
    plane) and its profiles turned back by as much."""
    out = []
    for e, a in zip(program.extrudes, turns):
        if a == 0.0:
            out.append(e)
            continue
        c, s = math.cos(a), math.sin(a)
        X, Y = np.asarray(e.plane.x_axis, float), np.asarray(e.plane.y_axis, float)
        plane = replace(e.plane, x_axis=tuple((c * X + s * Y).tolist()), y_axis=tuple((-s * X + c * Y).tolist()))
        m = (c, s, -s, c)       # p' = R(-a) p, so that p'_x X' + p'_y Y' = p_x X + p_y Y
        out.append(replace(e, plane=plane, profiles=tuple(transform_profile(p, m, (0.0, 0.0)) for p in e.profiles)))
    return program.with_extrudes(out)


def _curve_values(c) -> list[float]:
    if isinstance(c, Circle):
        return [c.center[0], c.center[1], c.radius]
    return [c.start[0], c.start[1], c.end[0], c.end[1]]


def _slot_values(program: CADProgram) -> np.ndarray:
    out: list[float] = []
    for e in program.extrudes:
        out += list(e.plane.origin) + [e.extent.distance_one, e.extent.distance_two]
        for lp in e.loops:
            for c in lp.curves:
                out += _curve_values(c)
    return np.array(out, np.float64)


def _rebuild(program: CADProgram, values: np.ndarray) -> CADProgram:
    it = iter(values.tolist())

    def take(n):
        return [next(it) for _ in range(n)]

    def curve(c):
        if isinstance(c, Circle):
            x, y, r = take(3)
            return Circle((x, y), abs(r), c.ccw)
        x0, y0, x1, y1 = take(4)
        return Arc((x0, y0), (x1, y1), c.sweep) if isinstance(c, Arc) else Line((x0, y0), (x1, y1))
    out = []
    for e in program.extrudes:
        origin = tuple(take(3))
        d1, d2 = take(2)
        profiles = tuple(Profile(tuple(Loop(tuple(curve(c) for c in lp.curves)) for lp in p.loops))
                         for p in e.profiles)
        out.append(replace(e, plane=replace(e.plane, origin=origin), profiles=profiles,
                           extent=Extent(e.extent.type, d1, d2)))
    return program.with_extrudes(out)


# --- attaching surface samples to the surfaces that generate them -------------------------

@dataclass
class Attached:
    """Surface samples as functions of the slots. Per sample: its extrude `ext`, its kind
    (0 line wall, 1 arc wall, 2 circle wall, 3 low cap, 4 high cap), the first slot of its
    curve `slot` (walls), its curve parameter `u` (walls: along the line, the arc's sweep,
    or the circle's angle in radians), its height fraction `w` (walls) and its in-plane
    point `q` (caps, fixed)."""
    ext: np.ndarray
    kind: np.ndarray
    slot: np.ndarray
    u: np.ndarray
    w: np.ndarray
    q: np.ndarray                       # (M, 2)
    sweep: np.ndarray                   # arcs' sweeps (0 elsewhere)
    dropped: int = 0


@dataclass
class _Frame:
    origin_slot: int
    extent_slot: int
    axes: np.ndarray                    # (3, 3): x, y, normal
    type: ExtentType
    curves: list = field(default_factory=list)      # [(curve, first slot)]


def _curve_slots(program: CADProgram) -> dict[tuple, tuple]:
    """{(extrude, profile, loop, curve): (first slot, curve)}: the keys of `snap.relations`."""
    out, s = {}, 0
    for i, e in enumerate(program.extrudes):
        s += 5
        for j, p in enumerate(e.profiles):
            for k, lp in enumerate(p.loops):
                for m, c in enumerate(lp.curves):
                    out[(i, j, k, m)] = (s, c)
                    s += 3 if isinstance(c, Circle) else 4
    return out


def angle_pairs(program: CADProgram) -> list[tuple[int, int, float, float]]:
    """The angle relations the program holds that shared values do not: [(slot a, slot b,
    turn of a, turn of b)], a and b lines parallel (or perpendicular: the turn is a quarter)
    or a line and an arc tangent at their join (the arc's chord turned by -sweep/2 at its
    start, +sweep/2 at its end). Axis lines are left out: their shared values hold them."""
    held = relations(program)
    slots = _curve_slots(program)
    out = []
    for a, b in held["parallel"]:
        if a in held["axis"] and b in held["axis"]:
            continue
        (sa, ca), (sb, cb) = slots[a], slots[b]
        diff = (cb.start_tangent() - ca.start_tangent()) % math.pi
        out.append((sa, sb, 0.0, 0.5 * math.pi if abs(diff - 0.5 * math.pi) < 0.25 * math.pi else 0.0))
    for arc_key, line_key in held["tangent"]:
        (sa, arc), (sb, _) = slots[arc_key], slots[line_key]
        at_start = line_key[3] == (arc_key[3] - 1) % len(program.extrudes[arc_key[0]].profiles[arc_key[1]]
                                                         .loops[arc_key[2]].curves)
        out.append((sa, sb, (-0.5 if at_start else 0.5) * arc.sweep, 0.0))
    return out


def _angle_penalty(v: torch.Tensor, pairs: list) -> torch.Tensor:
    """Sum of the squared sines of the pairs' angle errors (see `angle_pairs`)."""
    if not pairs:
        return v.sum() * 0
    sa, sb = (torch.tensor([p[k] for p in pairs]) for k in (0, 1))
    ta, tb = (torch.tensor([p[k] for p in pairs], dtype=v.dtype) for k in (2, 3))

    def direction(s, turn):
        dx, dy = v[s + 2] - v[s], v[s + 3] - v[s + 1]
        n = torch.sqrt(dx * dx + dy * dy) + 1e-300
        c, si = torch.cos(turn), torch.sin(turn)
        return (c * dx - si * dy) / n, (si * dx + c * dy) / n
    ax, ay = direction(sa, ta)
    bx, by = direction(sb, tb)
    # parallel pairs: the sine of the angle between the directions (either way round)
    return ((ax * by - ay * bx) ** 2).sum()


def _frames(program: CADProgram) -> list[_Frame]:
    frames, s = [], 0
    for e in program.extrudes:
        p = e.plane
        f = _Frame(s, s + 3, np.array([p.x_axis, p.y_axis, p.normal], np.float64), e.extent.type)
        s += 5
        for lp in e.loops:
            for c in lp.curves:
                f.curves.append((c, s))
                s += 3 if isinstance(c, Circle) else 4
        frames.append(f)
    return frames


def _interval(kind: ExtentType, d1, d2):
    """[lo, hi] along the normal, as `Extent.interval`, for numbers or tensors (the signs of
    d1 and d2 do not change during a fit, so the comparisons are fixed)."""
    if kind is ExtentType.ONE_SIDE:
        return (d1 * 0, d1) if _number(d1) >= 0 else (d1, d1 * 0)
    if kind is ExtentType.SYMMETRIC:
        return (-abs(d1), abs(d1))
    lo, hi = -d2, d1
    return (lo, hi) if _number(lo) <= _number(hi) else (hi, lo)


def _number(x) -> float:
    return float(x.detach()) if isinstance(x, torch.Tensor) else float(x)


def _wall_distance(c, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance in the plane from each point (P, 2) to the curve, curve parameter u)."""
    if isinstance(c, Line):
        a, b = np.array(c.start), np.array(c.end)
        d = b - a
        t = np.clip(((xy - a) @ d) / max(float(d @ d), 1e-300), 0.0, 1.0)
        return np.linalg.norm(xy - (a + t[:, None] * d), axis=1), t
    centre = np.array(c.center)
    rel = xy - centre
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    r = float(c.radius)
    radial = np.abs(np.linalg.norm(rel, axis=1) - r)
    if isinstance(c, Circle):
        return radial, ang
    a0 = math.atan2(c.start[1] - centre[1], c.start[0] - centre[0])
    turn = np.mod((ang - a0) * math.copysign(1.0, c.sweep), 2 * math.pi)
    t = turn / abs(c.sweep)
    inside = t <= 1.0
    ends = np.minimum(np.linalg.norm(xy - np.array(c.start), axis=1), np.linalg.norm(xy - np.array(c.end), axis=1))
    return np.where(inside, radial, ends), np.clip(t, 0.0, 1.0)


def _inside(profile_polys, xy: np.ndarray, reach: float) -> np.ndarray:
    return shapely.contains_xy(profile_polys.buffer(reach), xy[:, 0], xy[:, 1])


def _region(e, frame: _Frame):
    """The extrude's profiles as one shapely region (curves sampled finely)."""
    polys = []
    for p in e.profiles:
        loops = [np.array([c.point_at(t) for c in lp.curves for t in np.linspace(0, 1, 24, endpoint=False)])
                 for lp in p.loops]
        k = outer_loop_index(p.loops)
        holes = [lp for i, lp in enumerate(loops) if i != k and len(lp) >= 3]
        polys.append(Polygon(loops[k], holes).buffer(0))
    return shapely.union_all(polys)


def attach(program: CADProgram, points: np.ndarray) -> Attached:
    """Each surface sample (M, 3) of the program's solid on its nearest generating surface
    (see `Attached`); samples farther than ATTACH_REACH from all are dropped."""
    diag = part_size(program)[0]
    values = _slot_values(program)
    best = np.full(len(points), np.inf)
    rec = {k: np.zeros(len(points), t) for k, t in (("ext", np.int64), ("kind", np.int64), ("slot", np.int64),
                                                    ("u", np.float64), ("w", np.float64), ("sweep", np.float64))}
    q = np.zeros((len(points), 2))
    for i, (e, f) in enumerate(zip(program.extrudes, _frames(program))):
        rel = points - values[f.origin_slot:f.origin_slot + 3]
        local = rel @ f.axes.T                                     # (M, 3): x, y, h
        xy, h = local[:, :2], local[:, 2]
        lo, hi = _interval(f.type, *values[f.extent_slot:f.extent_slot + 2])
        span = max(hi - lo, 1e-300)
        out_of_range = np.maximum(0.0, np.maximum(lo - h, h - hi))
        for c, slot in f.curves:
            d2, u = _wall_distance(c, xy)
            d = np.hypot(d2, out_of_range)
            better = d < best
            kind = 0 if isinstance(c, Line) else (1 if isinstance(c, Arc) else 2)
            for key, v in (("ext", i), ("kind", kind), ("slot", slot), ("u", u), ("w", (h - lo) / span),
                           ("sweep", c.sweep if kind == 1 else 0.0)):
                rec[key] = np.where(better, v, rec[key])
            best = np.minimum(best, d)
        inside = _inside(_region(e, f), xy, ATTACH_REACH * diag)
        for kind, level in ((3, lo), (4, hi)):
            d = np.where(inside, np.abs(h - level), np.inf)
            better = d < best
            rec["ext"] = np.where(better, i, rec["ext"])
            rec["kind"] = np.where(better, kind, rec["kind"])
            q = np.where(better[:, None], xy, q)
            best = np.minimum(best, d)
    keep = best <= ATTACH_REACH * diag
    return Attached(rec["ext"][keep], rec["kind"][keep], rec["slot"][keep], rec["u"][keep],
                    np.clip(rec["w"][keep], 0.0, 1.0), q[keep], rec["sweep"][keep], int((~keep).sum()))


# --- the attached points as functions of the variables ------------------------------------

class _Points(torch.nn.Module):
    """The attached samples as functions of the variables: forward(theta (V,), log_scale (),
    shift (3,)) -> (M, 3) points in the world, after the global scale and shift; slots(theta)
    -> (S,) the program's numbers."""

    def __init__(self, lengths: SharedLengths, att: Attached, frames: list[_Frame]):
        super().__init__()
        self.lengths, self.att, self.frames = lengths, att, frames
        self.keys = torch.from_numpy(np.maximum(lengths.keys, 0))
        self.used = torch.from_numpy(lengths.keys >= 0)
        self.signs = torch.from_numpy(lengths.signs)
        self.axes = torch.from_numpy(np.stack([f.axes for f in frames]))            # (E, 3, 3)
        t = {k: torch.from_numpy(np.asarray(getattr(att, k))) for k in ("ext", "kind", "slot", "u", "w", "sweep", "q")}
        self.t = t

    def slots(self, theta: torch.Tensor) -> torch.Tensor:
        return torch.where(self.used, self.signs * theta[self.keys], torch.zeros_like(self.signs))

    def forward(self, theta: torch.Tensor, log_scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        v = self.slots(theta)
        t = self.t
        origins = torch.stack([v[f.origin_slot:f.origin_slot + 3] for f in self.frames])     # (E, 3)
        lohi = torch.stack([torch.stack(_interval(f.type, v[f.extent_slot], v[f.extent_slot + 1]))
                            for f in self.frames])                                          # (E, 2)
        xy = t["q"].clone()
        line = t["kind"] == 0
        if line.any():
            u = t["u"][line]
            ax0, ay0, ax1, ay1 = (v[t["slot"][line] + k] for k in range(4))
            xy[line] = torch.stack([ax0 + u * (ax1 - ax0), ay0 + u * (ay1 - ay0)], 1)
        arc = t["kind"] == 1
        if arc.any():
            sx, sy, ex, ey = (v[t["slot"][arc] + k] for k in range(4))
            sweep = t["sweep"][arc]
            k = 0.5 / torch.tan(sweep / 2)
            cx, cy = 0.5 * (sx + ex) - (ey - sy) * k, 0.5 * (sy + ey) + (ex - sx) * k
            a = t["u"][arc] * sweep
            rx, ry = sx - cx, sy - cy
            xy[arc] = torch.stack([cx + rx * torch.cos(a) - ry * torch.sin(a), cy + rx * torch.sin(a) + ry * torch.cos(a)], 1)
        circ = t["kind"] == 2
        if circ.any():
            cx, cy, r = (v[t["slot"][circ] + k] for k in range(3))
            ang = t["u"][circ]
            xy[circ] = torch.stack([cx + r.abs() * torch.cos(ang), cy + r.abs() * torch.sin(ang)], 1)
        lo, hi = lohi[t["ext"], 0], lohi[t["ext"], 1]
        h = torch.where(t["kind"] == 3, lo, torch.where(t["kind"] == 4, hi, lo + t["w"] * (hi - lo)))
        ax = self.axes[t["ext"]]                                                            # (M, 3, 3)
        world = origins[t["ext"]] + xy[:, :1] * ax[:, 0] + xy[:, 1:] * ax[:, 1] + h[:, None] * ax[:, 2]
        return torch.exp(log_scale) * world + shift


def chamfer_loss(a: torch.Tensor, b: torch.Tensor, b_tree=None) -> torch.Tensor:
    """Two-sided Chamfer (sum of the two mean nearest distances, unsquared) of (M, 3) and
    (N, 3): the value of `geometry.distance.chamfer_distance(a, b, squared=False)`, as a
    torch loss. The nearest pairs come from k-d trees (b_tree: one of b, when reused); only the
    paired distances carry the gradient, which is the Chamfer's gradient wherever it has one."""
    a_np = a.detach().numpy()
    b_tree = b_tree or cKDTree(b.detach().numpy())
    to_b = torch.from_numpy(b_tree.query(a_np)[1])
    to_a = torch.from_numpy(cKDTree(a_np).query(b.detach().numpy())[1])
    return (a - b[to_b]).norm(dim=1).mean() + (b - a[to_a]).norm(dim=1).mean()


@dataclass(frozen=True)
class PictureTerm:
    """A picture the fitted part must fill, seen through the camera found for it (the
    pipeline's `picture` step): every surface point must project inside the picture's mask,
    and every pixel of the mask's outline must have a projected point near it. In pixels of
    the mask, divided by its side, times `weight` against the Chamfer."""
    rotation: np.ndarray        # (3, 3) world -> camera (rows: right, down, forward)
    distance: float             # the camera's distance from the origin
    scale: float                # pixels per unit of x / z
    cx: float
    cy: float
    outside: np.ndarray         # (S, S) float: pixels from each pixel to the mask (0 inside)
    outline: np.ndarray         # (B, 2) the mask's outline pixel centres (u, v)
    weight: float = 1.0


def picture_loss(points: torch.Tensor, term: PictureTerm) -> torch.Tensor:
    """(M, 3) points -> the term's loss (`PictureTerm`): the mean distance outside the mask
    of their projections (bilinear in the distance map, so it has a gradient) plus the mean
    distance from each outline pixel to its nearest projection, over the mask's side."""
    size = term.outside.shape[0]
    cam = points @ torch.from_numpy(np.asarray(term.rotation, np.float64)).T
    z = (cam[:, 2] + term.distance).clamp_min(1e-6)
    uv = term.scale * cam[:, :2] / z[:, None] + torch.tensor([term.cx, term.cy], dtype=points.dtype)
    grid = (uv / size * 2.0 - 1.0)[None, None]                       # align_corners=False
    outside = torch.from_numpy(np.asarray(term.outside, np.float64))[None, None].to(points.dtype)
    inside = torch.nn.functional.grid_sample(outside, grid, mode="bilinear", padding_mode="border",
                                             align_corners=False).mean()
    outline = torch.from_numpy(np.asarray(term.outline, np.float64)).to(points.dtype)
    nearest = torch.from_numpy(cKDTree(uv.detach().numpy()).query(outline.numpy())[1])
    cover = (uv[nearest] - outline).norm(dim=1).mean()
    return term.weight * (inside + cover) / size


def _objective(points: torch.Tensor, target: torch.Tensor, tree, pictures) -> torch.Tensor:
    """The Chamfer to the target plus each picture's term."""
    loss = chamfer_loss(points, target, tree)
    for term in pictures:
        loss = loss + picture_loss(points, term)
    return loss


# --- the fit ------------------------------------------------------------------------------

@dataclass
class FitResult:
    program: CADProgram              # the fitted program (the input when nothing helped)
    chamfer_before: float            # of the fit's own samples, at the start (plus the pictures' terms)
    chamfer_after: float             # the same, at the end (the caller measures its own)
    variables: int
    rounds: int                      # rounds that compiled
    steps: int
    seconds: float
    scale: float
    translate: list
    stopped: str = ""                # why it ended before its rounds, if it did
    parameters_before: list = field(default_factory=list)   # the variables' values
    parameters_after: list = field(default_factory=list)

    def summary(self) -> dict:
        return {"chamfer_before": self.chamfer_before, "chamfer_after": self.chamfer_after, "variables": self.variables,
                "rounds": self.rounds, "steps": self.steps, "seconds": round(self.seconds, 3),
                "scale": self.scale, "translate": self.translate, "stopped": self.stopped,
                "parameters_before": [float(f"{v:.6g}") for v in self.parameters_before],
                "parameters_after": [float(f"{v:.6g}") for v in self.parameters_after]}


def _valid_or_back(lengths, current, phi, log_scale, shift, valid_state, theta0):
    """(solid, program) of the current variables, or, when that program is not a valid
    solid, of the variables halfway back to the last valid ones, twice (the variables are
    set there); (None, reason) when none is valid."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    reason = ""
    for attempt in range(3):
        try:
            return kernel.compile_valid(current)[0], current
        except CADError as e:
            reason = f"{type(e).__name__}: {e}"
        if valid_state is None or attempt == 2:
            break
        with torch.no_grad():
            for var, old in zip((phi, log_scale, shift), valid_state):
                var.copy_(0.5 * (var + old))
            current = lengths.program_at((theta0 * torch.exp(phi)).numpy(), float(torch.exp(log_scale)), shift.numpy())
    if valid_state is not None:
        with torch.no_grad():
            for var, old in zip((phi, log_scale, shift), valid_state):
                var.copy_(old)
    return None, reason


def fit_program(program: CADProgram, target: np.ndarray, settings: FitSettings = FitSettings(),
                shape=None, pictures: tuple[PictureTerm, ...] = ()) -> FitResult:
    """Fit the program to a target cloud (N, 3) in the program's frame (module docstring),
    and to the pictures given (`PictureTerm`: the loss adds each one's term, and the
    round kept is the one of the lowest sum). `shape`: the program's compiled solid, when
    the caller has it. Raises CADError when the program itself does not compile to a
    valid solid."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    t0 = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    target = np.asarray(target, np.float64)
    if len(target) > settings.target_points:
        target = target[rng.choice(len(target), settings.target_points, replace=False)]
    target_t = torch.from_numpy(target)
    tree = cKDTree(target)
    turns = [_line_turn(e) for e in program.extrudes]
    lengths = SharedLengths(turn_frames(program, turns))
    frames = _frames(lengths.program)
    diag = part_size(program)[0]
    phi = torch.zeros(lengths.size, dtype=torch.float64, requires_grad=True)
    log_scale = torch.zeros((), dtype=torch.float64, requires_grad=True)
    shift = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([{"params": [phi, log_scale], "lr": settings.lr},
                            {"params": [shift], "lr": settings.lr * diag}])
    theta0 = torch.from_numpy(lengths.theta0)
    pairs = angle_pairs(lengths.program)
    best = (lengths.program, None, 1.0, [0.0, 0.0, 0.0], lengths.theta0)  # program, chamfer, scale, shift, theta
    first = None
    rounds = steps = 0
    stopped = ""
    current, solid = lengths.program, shape
    valid_state = None
    for _ in range(settings.rounds):
        if solid is None:
            solid, current = _valid_or_back(lengths, current, phi, log_scale, shift, valid_state, theta0)
            if solid is None:
                stopped = f"round {rounds + 1} invalid, also halfway back: {current}"[:200]
                break
        valid_state = (phi.detach().clone(), log_scale.detach().clone(), shift.detach().clone())
        try:
            samples = kernel.surface_samples(solid, settings.points, rng)
        except ValueError as e:
            stopped = str(e)
            break
        att = attach(current, samples)
        if len(att.kind) < 16:
            stopped = "too few surface samples attached"
            break
        model = _Points(lengths, att, frames)
        with torch.no_grad():
            start = float(_objective(torch.from_numpy(samples), target_t, tree, pictures))
        if first is None:
            first = start
        if best[1] is None or start < best[1]:
            with torch.no_grad():
                best = (current, start, float(torch.exp(log_scale)), shift.detach().tolist(),
                        (theta0 * torch.exp(phi)).numpy().copy())
        rounds += 1
        if time.perf_counter() - t0 > settings.time_budget_s:
            stopped = "time budget"
            break
        for _ in range(settings.steps):
            opt.zero_grad()
            theta = theta0 * torch.exp(phi)
            loss = _objective(model(theta, log_scale, shift), target_t, tree, pictures) + \
                RELATION_WEIGHT * _angle_penalty(model.slots(theta), pairs)
            loss.backward()
            opt.step()
            steps += 1
        with torch.no_grad():
            theta = (theta0 * torch.exp(phi)).numpy()
            current = lengths.program_at(theta, float(torch.exp(log_scale)), shift.numpy())
        solid = None
    else:  # the last round's steps are measured too
        solid, current = _valid_or_back(lengths, current, phi, log_scale, shift, valid_state, theta0)
        if solid is None:
            stopped = f"last round invalid, also halfway back: {current}"[:200]
        else:
            with torch.no_grad():
                samples = kernel.surface_samples(solid, settings.points, rng)
                end = float(_objective(torch.from_numpy(samples), target_t, tree, pictures))
                if best[1] is None or end < best[1]:
                    best = (current, end, float(torch.exp(log_scale)), shift.tolist(), (theta0 * torch.exp(phi)).numpy())
    if first is None:
        raise CADError(f"cannot fit: {stopped}")
    prog, score, scale, translate, theta = best
    prog = turn_frames(prog, [-a for a in turns])
    return FitResult(prog, first, score, lengths.size, rounds, steps, time.perf_counter() - t0, scale,
                     [float(v) for v in translate], stopped, lengths.theta0.tolist(), np.asarray(theta).tolist())
