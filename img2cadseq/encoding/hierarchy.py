"""The paper's three-level encoding of a sketch-and-extrude program (section 3.1).

Extrude-Block (EB), one 10-d row per extrude:
    [n_x, n_y, n_z, o_x, o_y, o_z, h, New, Join, Cut]
  - n: unit sketch normal; o: sketch origin; h > 0: extrusion depth.
  - Two-sided, symmetric and negative extents are carried by moving the origin along
    the normal to the start of the swept interval [lo, hi] (o' = o + lo*n, h = hi-lo):
    the solid is the same, and every block becomes a one-sided extrude.
  - Intersect is carried as the all-zero boolean one-hot (the paper's one-hot has only
    New/Join/Cut); `decode_program` reads a one-hot whose largest entry is < 0.5 as
    Intersect.
  - The sketch's in-plane x axis is not in the vector: each block is re-expressed in a
    canonical frame that depends only on n (`canonical_frame`), and its curves are
    rotated into that frame, so the 10 numbers fix the plane completely.

Sketch-Patch (SP), one 4-d row per loop: [S_m, x_0, y_0, theta_0]
  - S_m = w*h + alpha*sqrt(w^2+h^2) - beta*(x_m+y_m) over the loop's exact bounding box
    (w, h its size, (x_m, y_m) its min corner); loops of a block are sorted by
    descending S_m (alpha >> beta: size first, position as tie-break).
  - (x_0, y_0): the loop's start point (its lowest-left vertex after canonicalisation,
    the left-most point for a circle); theta_0: the start tangent of its first curve.
  - Profiles are not stored: the decoder regroups loops into faces by nesting
    (`geometry2d.loops_to_profiles`), which gives the same region.

Curve-Cluster (CC), one 8-d row per curve, each loop ended by an EOS row:
    [l, dtheta, kappa, dx, dy, Line, Arc/Circle, EOS]
  - l: chord length; dtheta: turn from the previous curve's end tangent (theta_0 for the
    first curve) to this curve's start tangent, wrapped to (-pi, pi]; kappa: signed
    curvature (0 for a line, +1/r turning left);
  - (dx, dy): the chord (end - start) in the curve's own start-tangent frame (dx along the
    tangent, dy to its left). They make the encoding exact: an arc's sweep is
    2*atan2(dy, dx), which also tells a major arc from a minor one; a full circle has
    l = dx = dy = 0 and radius 1/|kappa|.
  - Loops are canonicalised first: counter-clockwise, starting at the lowest-left vertex.

`decode_program(encode_program(p))` compiles to the same solid as p.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.errors import DegenerateCurveError, InvalidProgramError
from img2cadseq.cad.frames import block_in_frame, canonical_frame
from img2cadseq.cad.loop_repair import separate_crossing_loops
from img2cadseq.cad.program import (
    Arc,
    CADProgram,
    Circle,
    Curve,
    Extent,
    ExtentType,
    Extrude,
    Line,
    Loop,
    Operation,
    SketchPlane,
)

EB_DIM, SP_DIM, CC_DIM = 10, 4, 8
LINE, ARC, EOS = 0, 1, 2  # curve-type one-hot positions (columns 5, 6, 7 of a CC row)
_OPS = (Operation.NEW, Operation.JOIN, Operation.CUT)
# Decoded features and curves past this are no part: the kernel takes coordinates within
# +-1e6 and arcs sweeping over 1e-9 rad (radii under ~3e15). Below it, sums, squares and
# windings of the decoded geometry stay finite.
MAX_DECODED = 1e18


@dataclass(frozen=True)
class HierarchyConfig:
    alpha: float = 1.0    # weight of the diagonal in the loop score
    beta: float = 0.01    # weight of the position penalty (alpha >> beta)
    snap_tolerance: float = 1e-6  # decoded loops closer than this (x loop size) to closed are closed
    circle_chord_ratio: float = 1e-9  # an Arc/Circle row whose chord is below this x radius is a full circle
    min_arc_sweep: float = 0.0    # decoded arcs sweeping less than this (radians) become lines
    angle_snap_deg: float = 0.0   # lossy decoding: directions and sweeps this close to the grid snap to it
    angle_grid_deg: float = 15.0
    separate_crossing: bool = False  # lossy decoding: loops of a block that cross are separated (`cad.loop_repair`)


@dataclass
class ProgramFeatures:
    """Flat arrays of one program's hierarchy.

    eb: (E, 10); sp: (L, 4) with sp_block: (L,) the block of each loop;
    cc: (C, 8) with cc_loop: (C,) the loop of each row (EOS rows included).
    """
    eb: np.ndarray
    sp: np.ndarray
    sp_block: np.ndarray
    cc: np.ndarray
    cc_loop: np.ndarray

    def loop_rows(self, loop_index: int) -> np.ndarray:
        return self.cc[self.cc_loop == loop_index]

    def max_abs_difference(self, other: "ProgramFeatures") -> float:
        """Largest absolute difference of any feature (inf when the layouts differ)."""
        pairs = ((self.eb, other.eb), (self.sp, other.sp), (self.cc, other.cc),
                 (self.sp_block, other.sp_block), (self.cc_loop, other.cc_loop))
        if any(a.shape != b.shape for a, b in pairs) or not (
                np.array_equal(self.sp_block, other.sp_block) and np.array_equal(self.cc_loop, other.cc_loop)):
            return math.inf
        diffs = [np.abs(self.eb - other.eb), np.abs(self.sp - other.sp), np.abs(self.cc - other.cc)]
        # Angles are compared on the circle: pi and -pi are the same direction.
        diffs[1][:, 3] = np.abs(_wrap(self.sp[:, 3] - other.sp[:, 3]))
        diffs[2][:, 1] = np.abs(_wrap(self.cc[:, 1] - other.cc[:, 1]))
        return float(max((d.max() if d.size else 0.0) for d in diffs))


def _wrap(a):
    """Wrap angles (a float or an array) to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


# --- frames and canonical loops ------------------------------------------------------

def canonicalize_loop(loop: Loop) -> Loop:
    """Counter-clockwise, starting at the lowest-left vertex (x first, then y)."""
    if g2.loop_signed_area(loop) < 0:
        loop = loop.reversed()
    curves = loop.curves
    if len(curves) == 1 and isinstance(curves[0], Circle):
        return loop
    x0, y0, x1, y1 = g2.loop_bbox(loop)
    size = math.hypot(x1 - x0, y1 - y0) or 1.0
    key = [(round(c.start[0] / size, 9), round(c.start[1] / size, 9)) for c in curves]
    k = min(range(len(curves)), key=lambda i: key[i])
    return Loop(curves[k:] + curves[:k])


def loop_score(loop: Loop, alpha: float, beta: float) -> float:
    x0, y0, x1, y1 = g2.loop_bbox(loop)
    w, h = x1 - x0, y1 - y0
    return w * h + alpha * math.hypot(w, h) - beta * (x0 + y0)


# --- encoding ---------------------------------------------------------------------------

def _cc_row(c: Curve, heading: float) -> tuple[list[float], float]:
    """The 8-d row of a curve entered with tangent `heading`, and its end tangent."""
    theta = c.start_tangent()
    dtheta = float(_wrap(theta - heading))
    if isinstance(c, Circle):
        return [0.0, dtheta, c.curvature, 0.0, 0.0, 0.0, 1.0, 0.0], theta
    ex, ey = c.end[0] - c.start[0], c.end[1] - c.start[1]
    ct, st = math.cos(theta), math.sin(theta)
    dx, dy = ex * ct + ey * st, -ex * st + ey * ct
    if isinstance(c, Line):
        return [math.hypot(ex, ey), dtheta, 0.0, dx, dy, 1.0, 0.0, 0.0], theta
    return [math.hypot(ex, ey), dtheta, c.curvature, dx, dy, 0.0, 1.0, 0.0], theta + c.sweep


EOS_ROW = (0.0,) * 7 + (1.0,)  # the CC row that ends a loop


def loop_start(loop: Loop) -> tuple[float, float, float]:
    """(x_0, y_0, theta_0): the start point of a loop's first curve and its start tangent."""
    first = loop.curves[0]
    return first.start[0], first.start[1], float(_wrap(first.start_tangent()))


def encode_loop(loop: Loop, cfg: HierarchyConfig) -> tuple[list[float], list[list[float]]]:
    """(SP row, CC rows with the closing EOS) of a canonical loop."""
    x0, y0, theta0 = loop_start(loop)
    heading = theta0
    rows = []
    for c in loop.curves:
        row, heading = _cc_row(c, heading)
        rows.append(row)
    rows.append(list(EOS_ROW))
    sp = [loop_score(loop, cfg.alpha, cfg.beta), x0, y0, theta0]
    return sp, rows


def encode_block(ext: Extrude) -> tuple[list[float], list[Loop]]:
    """The 10-d EB row of an extrude and its loops, canonicalised, in the canonical frame
    (in the extrude's own order)."""
    plane, loops, depth = block_in_frame(ext)
    onehot = [1.0 if ext.operation is op else 0.0 for op in _OPS]
    return [*plane.normal, *plane.origin, depth, *onehot], [canonicalize_loop(lp) for lp in loops]


LoopEncoder = Callable[[Loop], tuple[list[float], list[list[float]]]]


def encode_blocks(program: CADProgram, loop_encoder: LoopEncoder,
                  loop_order: Callable[[list[Loop]], list[Loop]] = list) -> ProgramFeatures:
    """Features of a program: EB rows from `encode_block`, and per block the loops in
    `loop_order`, each turned into (SP row, CC rows) by `loop_encoder`."""
    eb, sp, sp_block, cc, cc_loop = [], [], [], [], []
    for b, ext in enumerate(program.extrudes):
        eb_row, loops = encode_block(ext)
        eb.append(eb_row)
        for lp in loop_order(loops):
            sp_row, cc_rows = loop_encoder(lp)
            cc_loop += [len(sp)] * len(cc_rows)
            sp.append(sp_row)
            sp_block.append(b)
            cc += cc_rows
    return ProgramFeatures(np.asarray(eb, float).reshape(-1, EB_DIM), np.asarray(sp, float).reshape(-1, SP_DIM),
                           np.asarray(sp_block, np.int64), np.asarray(cc, float).reshape(-1, CC_DIM),
                           np.asarray(cc_loop, np.int64))


def encode_program(program: CADProgram, cfg: HierarchyConfig = HierarchyConfig()) -> ProgramFeatures:
    def by_descending_score(loops: list[Loop]) -> list[Loop]:
        return sorted(loops, key=lambda lp: -loop_score(lp, cfg.alpha, cfg.beta))
    return encode_blocks(program, lambda lp: encode_loop(lp, cfg), by_descending_score)


# --- decoding ---------------------------------------------------------------------------

def snap_angle(a: float, cfg: HierarchyConfig) -> float:
    """a moved onto the nearest multiple of cfg.angle_grid_deg when within cfg.angle_snap_deg."""
    if cfg.angle_snap_deg <= 0:
        return a
    grid = math.radians(cfg.angle_grid_deg)
    k = round(a / grid)
    return k * grid if abs(a - k * grid) <= math.radians(cfg.angle_snap_deg) else a


def decode_loop(sp_row, cc_rows, cfg: HierarchyConfig = HierarchyConfig()) -> Loop:
    """Rebuild a loop from its SP row and CC rows (read up to the first EOS).

    With the default config this is the exact inverse of `encode_loop`. The lenient
    options are for lossy (decoded or generated) rows: `angle_snap_deg` snaps curve
    directions and arc sweeps onto a grid (which stops heading errors from accumulating
    along the relative path), and a loop whose end misses its start by less than
    `snap_tolerance` x its size is closed by spreading the gap over all its vertices.
    """
    p = (float(sp_row[1]), float(sp_row[2]))
    heading = snap_angle(float(sp_row[3]), cfg)
    curves: list[Curve] = []
    rows = list(cc_rows)
    n_curves = n_curve_rows(rows)
    # a full circle is a loop of its own: in a longer loop an Arc/Circle row is an arc
    circle_ratio = cfg.circle_chord_ratio if n_curves == 1 else 0.0
    for row in rows:
        kind = int(np.argmax(row[5:8]))
        if kind == EOS:
            break
        dtheta, kappa, dx, dy = (float(v) for v in row[1:5])  # the chord length is |(dx, dy)|
        theta = snap_angle(heading + dtheta, cfg)
        ct, st = math.cos(theta), math.sin(theta)
        if kind == LINE:
            if cfg.angle_snap_deg > 0:  # a lossy line runs along its (snapped) tangent
                dx, dy = math.hypot(dx, dy), 0.0
            end = (p[0] + dx * ct - dy * st, p[1] + dx * st + dy * ct)
            curves.append(Line(p, end))
            heading = math.atan2(end[1] - p[1], end[0] - p[0])
        elif kappa != 0.0 and math.hypot(dx, dy) <= circle_ratio / abs(kappa):
            r = 1.0 / abs(kappa)
            inv = 1.0 / kappa  # the centre lies 1/kappa along the left normal
            curves.append(Circle((p[0] - inv * st, p[1] + inv * ct), r, kappa > 0))
            heading = theta
            end = p
        else:
            sweep = snap_angle(2.0 * math.atan2(dy, dx), cfg)
            chord = math.hypot(dx, dy)
            if cfg.angle_snap_deg > 0:  # the chord leaves at half the sweep from the tangent
                dx, dy = chord * math.cos(sweep / 2), chord * math.sin(sweep / 2)
            end = (p[0] + dx * ct - dy * st, p[1] + dx * st + dy * ct)
            if abs(sweep) < cfg.min_arc_sweep:
                curves.append(Line(p, end))
            else:
                curves.append(Arc(p, end, sweep))
            heading = theta + sweep
        p = end
    return Loop(tuple(close_near_gap(curves, cfg)))


def n_curve_rows(rows) -> int:
    """How many rows of a loop's CC rows come before its first EOS row (all when none)."""
    return next((k for k, r in enumerate(rows) if int(np.argmax(r[5:8])) == EOS), len(rows))


def close_near_gap(curves: list[Curve], cfg: HierarchyConfig) -> list[Curve]:
    """The curves of a decoded path, closed (`_close_path`) when its end misses its start
    by less than `cfg.snap_tolerance` x its bounding-box diagonal; a full circle as is."""
    if len(curves) > 1 or (curves and not isinstance(curves[0], Circle)):
        x0, y0, x1, y1 = g2.merge_bboxes(g2.curve_bbox(c) for c in curves)
        gap = np.subtract(curves[0].start, curves[-1].end)
        if 0 < math.hypot(*gap) <= cfg.snap_tolerance * math.hypot(x1 - x0, y1 - y0):
            curves = _close_path(curves, gap)
    return curves


def _close_path(curves: list[Curve], gap) -> list[Curve]:
    """Move the k-th of n vertices by k/n of the gap: the last end lands on the start."""
    n = len(curves)
    pts = [np.asarray(curves[0].start, float)] + [np.asarray(c.end, float) + gap * (k + 1) / n
                                                   for k, c in enumerate(curves)]
    pts[-1] = pts[0]
    out: list[Curve] = []
    for c, a, b in zip(curves, pts[:-1], pts[1:]):
        a, b = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        out.append(Line(a, b) if isinstance(c, Line) else Arc(a, b, c.sweep))
    return out


def decode_block(row, loops: list[Loop], index: int) -> Extrude:
    """The one-sided extrude of an EB row (block `index`, 0-based) over decoded loops; loops
    are regrouped into profiles by nesting and empty ones left out."""
    row = np.asarray(row, float)
    n = row[0:3] / np.linalg.norm(row[0:3])
    cx, cy = canonical_frame(n)
    plane = SketchPlane(tuple(row[3:6].tolist()), tuple(cx.tolist()), tuple(cy.tolist()), tuple(n.tolist()))
    onehot = row[7:10]
    op = _OPS[int(np.argmax(onehot))] if onehot.max() >= 0.5 else Operation.INTERSECT
    profiles = tuple(g2.loops_to_profiles([lp for lp in loops if lp.curves]))
    return Extrude(plane, profiles, Extent(ExtentType.ONE_SIDE, float(row[6])), op, f"Extrude {index + 1}")


LoopDecoder = Callable[[np.ndarray, np.ndarray, HierarchyConfig], Loop]


def check_features(feats: ProgramFeatures) -> None:
    """InvalidProgramError unless every feature is a finite number within MAX_DECODED."""
    for level in ("eb", "sp", "cc"):
        values = np.asarray(getattr(feats, level), float)
        bad = ~(np.abs(values) <= MAX_DECODED)  # NaN too
        if bad.any():
            raise InvalidProgramError(f"decoded {level} features hold {float(values[bad][0]):g}, "
                                      f"not a finite number within +-{MAX_DECODED:g}")


def _checked_loop(loop_decoder: LoopDecoder, sp_row, cc_rows, cfg: HierarchyConfig, where: str) -> Loop:
    """loop_decoder's loop, or a typed error when its rows make no finite curves."""
    try:
        loop = loop_decoder(sp_row, cc_rows, cfg)
    except ZeroDivisionError:  # an arc whose half sweep is 0.0 has no centre
        raise DegenerateCurveError(f"{where}: an arc row sweeps 0 rad") from None
    for k, c in enumerate(loop.curves, 1):
        values = (*c.start, *c.end) if isinstance(c, Line) else (*c.start, *c.end, *c.center, c.radius)
        if not all(abs(v) <= MAX_DECODED for v in values):
            raise InvalidProgramError(f"{where}, curve {k}: a coordinate or radius decodes past +-{MAX_DECODED:g}")
    return loop


def decode_blocks(feats: ProgramFeatures, loop_decoder: LoopDecoder, cfg: HierarchyConfig,
                  name: str = "") -> CADProgram:
    """Features -> program: each block's loops rebuilt by loop_decoder(SP row, CC rows, cfg).
    Features or curves that are not finite numbers (MAX_DECODED) raise InvalidProgramError.
    With cfg.separate_crossing, a block's crossing loops are separated first and the
    program's meta counts them ("separated_loops")."""
    check_features(feats)
    extrudes, separated = [], 0
    for b, row in enumerate(np.asarray(feats.eb, float)):
        loops = [_checked_loop(loop_decoder, feats.sp[i], feats.loop_rows(i), cfg, f"Extrude {b + 1}, loop {k}")
                 for k, i in enumerate(np.flatnonzero(feats.sp_block == b), 1)]
        if cfg.separate_crossing:
            loops, moves = separate_crossing_loops([lp for lp in loops if lp.curves])
            separated += len(moves)
        extrudes.append(decode_block(row, loops, b))
    return CADProgram(tuple(extrudes), name, meta={"separated_loops": separated} if separated else {})


def decode_program(feats: ProgramFeatures, cfg: HierarchyConfig = HierarchyConfig(),
                   name: str = "") -> CADProgram:
    return decode_blocks(feats, decode_loop, cfg, name)


# --- losses -----------------------------------------------------------------------------

def _namespace(x):
    if isinstance(x, np.ndarray):
        return np
    return torch


def loop_closure_residual(cc):
    """Sum of a loop's chord vectors in its start frame: (..., n, 8) -> (..., 2).

    Zero for a closed loop. Works on numpy arrays and torch tensors alike (differentiable
    in the latter), reading each loop up to its first EOS row; padded rows of zeros add
    nothing. The paper's L_closure is the squared norm of this vector.
    """
    xp = _namespace(cc)
    valid = 1 - xp.clip(xp.cumsum(cc[..., 7], -1), 0, 1)
    dx, dy = cc[..., 3] * valid, cc[..., 4] * valid
    sweep = 2 * xp.arctan2(cc[..., 4], cc[..., 3]) * cc[..., 6] * valid
    # tangent at each curve's start: all turns before it, plus the sweeps of earlier arcs
    heading = xp.cumsum(cc[..., 1] * valid, -1) + xp.cumsum(sweep, -1) - sweep
    c, s = xp.cos(heading), xp.sin(heading)
    return xp.stack([xp.sum(c * dx - s * dy, -1), xp.sum(s * dx + c * dy, -1)], -1)
