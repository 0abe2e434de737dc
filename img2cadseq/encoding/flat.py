"""The ablation's flat, HNC-CAD-like encoding ("Model 1" of the paper's ablation study):
the same three row levels as `encoding.hierarchy`, without the SP importance sort and
with absolute instead of relative CC coordinates.

Extrude-Block (EB), one 10-d row per extrude: exactly the hierarchical rows
(`hierarchy.encode_block` / `hierarchy.decode_block`, canonical sketch frame per normal).

Sketch-Patch (SP), one 4-d row per loop: [d, x_0, y_0, theta_0]
  - Loops keep the program's own order within each block (no sort by S_m).
  - d = sqrt(w^2 + h^2): the diagonal of the loop's exact bounding box, a plain size
    term in place of the score S_m (which only existed to sort by). The decoder does not
    read it.
  - (x_0, y_0, theta_0) as in the hierarchical row: the start point of the loop's first
    curve and its start tangent. The start point is where the loop's absolute path
    begins; theta_0 is not needed to decode (it is kept so the SP row and VQ-VAE are
    the same shape and spec).

Curve-Cluster (CC), one 8-d row per curve, each loop ended by an EOS row:
    [x, y, x_m, y_m, sweep, Line, Arc/Circle, EOS]
  - Every coordinate is absolute in the block's canonical sketch frame (DeepCAD /
    HNC-CAD style); a curve starts where the previous one ends (the first at the SP
    start point), so (x, y) is the curve's end point. The last curve of a loop ends on
    the loop's start point.
  - (x_m, y_m): the point halfway along the curve: a line's midpoint, an arc's mid
    point, a circle's right-most point (opposite its start). Start, mid and end make the
    arc HNC-CAD's three-point arc; for a circle (end = start) the mid point is what fixes
    centre and radius.
  - sweep: signed turning angle (0 for a line, in (-2pi, 2pi) for an arc, +-2pi for a
    circle). Arcs are decoded from (start, end, sweep), exactly; a circle is a one-curve
    loop (its Arc/Circle row has a zero chord when exact; a decoded one is a circle
    whatever its chord, since an arc alone cannot close), centred halfway between start
    and mid point, counter-clockwise when sweep >= 0.
  - Loops are canonicalised first as in the hierarchical encoding (counter-clockwise,
    starting at the lowest-left vertex), so the two encodings describe the same curves
    and differ only in order and coordinates.

What differs from `encoding.hierarchy`: the SP order (program order, not descending
S_m), SP column 0 (d, not S_m) and the whole CC row (absolute end point, mid point and
sweep instead of [l, dtheta, kappa, dx, dy] in the curve's Frenet frame). The row
shapes, the type one-hot columns and the EB rows are the same, so the three VQ-VAEs and
the token layout are unchanged. The loop-closure loss reads relative rows, so the flat
CC level trains without it (its loops close by construction when the last end point is
right).

Decoding uses the same `HierarchyConfig`; its lenient options mean here: loops whose end
misses the start by less than `snap_tolerance` x their size are closed (the gap spread
over the vertices), arc sweeps within `angle_snap_deg` of the grid snap to it (absolute
points are not snapped: errors do not accumulate along the path), arcs sweeping at most
`min_arc_sweep` (a zero sweep, by default) become lines.

`decode_program_flat(encode_program_flat(p))` compiles to the same solid as p.
`ENCODINGS` names both encodings for the training and token stages.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.program import Arc, CADProgram, Circle, Curve, Line, Loop
from img2cadseq.config import ConfigError
from img2cadseq.encoding.hierarchy import (
    EOS_ROW,
    LINE,
    HierarchyConfig,
    ProgramFeatures,
    close_near_gap,
    decode_blocks,
    decode_program,
    encode_blocks,
    encode_program,
    loop_start,
    n_curve_rows,
    snap_angle,
)

# --- encoding ---------------------------------------------------------------------------

def halfway_point(c: Curve) -> tuple[float, float]:
    """The point halfway along a curve (a circle's: opposite its start, the right-most point)."""
    if isinstance(c, Circle):
        return (c.center[0] + c.radius, c.center[1])
    return c.point_at(0.5)


def flat_cc_row(c: Curve) -> list[float]:
    """[x, y, x_m, y_m, sweep, Line, Arc/Circle, EOS] of one curve (absolute coordinates)."""
    is_line = isinstance(c, Line)
    sweep = 0.0 if is_line else float(c.sweep)
    return [float(c.end[0]), float(c.end[1]), *map(float, halfway_point(c)), sweep,
            1.0 if is_line else 0.0, 0.0 if is_line else 1.0, 0.0]


def encode_loop_flat(loop: Loop) -> tuple[list[float], list[list[float]]]:
    """(SP row [d, x_0, y_0, theta_0], CC rows with the closing EOS) of a canonical loop."""
    x0, y0, theta0 = loop_start(loop)
    bx0, by0, bx1, by1 = g2.loop_bbox(loop)
    rows = [flat_cc_row(c) for c in loop.curves] + [list(EOS_ROW)]
    return [math.hypot(bx1 - bx0, by1 - by0), x0, y0, theta0], rows


def encode_program_flat(program: CADProgram) -> ProgramFeatures:
    """Flat features: hierarchical EB rows, loops in program order, absolute CC rows."""
    return encode_blocks(program, encode_loop_flat)


# --- decoding ---------------------------------------------------------------------------

def _circle_on_diameter(start, mid, sweep: float) -> Circle:
    """The circle through start and the point opposite it; counter-clockwise when sweep >= 0."""
    centre = (0.5 * (start[0] + mid[0]), 0.5 * (start[1] + mid[1]))
    return Circle(centre, 0.5 * math.dist(start, mid), sweep >= 0)


def decode_loop_flat(sp_row, cc_rows, cfg: HierarchyConfig = HierarchyConfig()) -> Loop:
    """Rebuild a loop from its SP row and absolute CC rows (read up to the first EOS).

    With the default config this is the exact inverse of `encode_loop_flat`; the lenient
    options are described in the module docstring.
    """
    p = (float(sp_row[1]), float(sp_row[2]))
    rows = list(cc_rows)
    n_curves = n_curve_rows(rows)
    curves: list[Curve] = []
    for row in rows[:n_curves]:
        kind = int(np.argmax(row[5:8]))
        end, mid, sweep = (float(row[0]), float(row[1])), (float(row[2]), float(row[3])), float(row[4])
        if kind == LINE:
            curves.append(Line(p, end))
        elif n_curves == 1:
            # an arc alone never closes a loop: a one-curve Arc/Circle loop is a circle, however
            # far its decoded end is from its start
            curves.append(_circle_on_diameter(p, mid, sweep))
            end = p
        else:
            sweep = snap_angle(sweep, cfg)
            curves.append(Line(p, end) if abs(sweep) <= cfg.min_arc_sweep else Arc(p, end, sweep))
        p = end
    return Loop(tuple(close_near_gap(curves, cfg)))


def decode_program_flat(feats: ProgramFeatures, cfg: HierarchyConfig = HierarchyConfig(),
                        name: str = "") -> CADProgram:
    return decode_blocks(feats, decode_loop_flat, cfg, name)


# --- choosing an encoding by name -------------------------------------------------------

Encoder = Callable[[CADProgram], ProgramFeatures]
Decoder = Callable[[ProgramFeatures, HierarchyConfig, str], CADProgram]
ENCODINGS: dict[str, tuple[Encoder, Decoder]] = {
    "hierarchical": (encode_program, decode_program),
    "flat": (encode_program_flat, decode_program_flat),
}


def check_encoding(encoding: str) -> str:
    """The name itself, or ConfigError when it is not an encoding."""
    if not isinstance(encoding, str) or encoding not in ENCODINGS:
        raise ConfigError(f"unknown encoding {encoding!r}; known: {', '.join(ENCODINGS)}")
    return encoding


def encoder_for(encoding: str) -> Encoder:
    return ENCODINGS[check_encoding(encoding)][0]


def decoder_for(encoding: str) -> Decoder:
    return ENCODINGS[check_encoding(encoding)][1]


__all__ = ["ENCODINGS", "check_encoding", "decode_loop_flat", "decode_program_flat", "decoder_for",
           "encode_loop_flat", "encode_program_flat", "encoder_for", "flat_cc_row", "halfway_point"]
