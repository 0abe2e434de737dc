"""Normalisation and quantisation of programs, as explicit functions (never done by
the reader).

`normalize` centres the program on its bounding box and scales it by
0.75 / max|coordinate| (DeepCAD's NORM_FACTOR), so the shape fits [-0.75, 0.75]^3
inside the unit cube [-1, 1]^3. The box is the program's additive bounding box (the
union of its New/Join extrusions' profile boxes), which contains the solid, as in
DeepCAD; pass the compiled solid's box for an exact fit.

`quantize` snaps a normalised program to an n-bit grid, as DeepCAD does before
training: 2^n levels k = round((v/b + 1)/2 * 2^n) clipped to [0, 2^n - 1], so that 0 is
on the grid. Origins and distances use b = 1; sketch coordinates and radii use b = 2,
after each sketch's origin is moved to the centre of its profiles (an exact change of
frame; local coordinates then stay within +-1.3 for a program in the unit cube);
angles use b = pi (arc sweeps b = 2pi). Endpoints shared by two curves stay shared, so
loops stay closed; tiny curves may collapse (the kernel then reports a degenerate curve,
as DeepCAD's quantised data has).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.frames import canonical_frame
from img2cadseq.cad.program import Arc, CADProgram, Circle, Extent, Extrude, Line, Loop, Operation, Profile, SketchPlane

NORM_FACTOR = 0.75


def program_bbox(program: CADProgram) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Box of the union of the additive (New/Join) extrusions, in world coordinates."""
    pts = []
    for ext in program.extrudes:
        if ext.operation not in (Operation.NEW, Operation.JOIN):
            continue
        x0, y0, x1, y1 = g2.merge_bboxes(g2.loop_bbox(lp) for lp in ext.loops)
        lo, hi = ext.extent.interval()
        o, X, Y, n = (np.asarray(v, float) for v in (ext.plane.origin, ext.plane.x_axis,
                                                      ext.plane.y_axis, ext.plane.normal))
        for u in (x0, x1):
            for v in (y0, y1):
                for w in (lo, hi):
                    pts.append(o + u * X + v * Y + w * n)
    pts = np.asarray(pts)
    return tuple(pts.min(0).tolist()), tuple(pts.max(0).tolist())


def transform_program(program: CADProgram, scale: float, translate=(0.0, 0.0, 0.0)) -> CADProgram:
    """The program of the solid mapped by p -> scale * p + translate (scale > 0)."""
    t = np.asarray(translate, float)
    m = (scale, 0.0, 0.0, scale)
    out = []
    for ext in program.extrudes:
        plane = replace(ext.plane, origin=tuple((scale * np.asarray(ext.plane.origin) + t).tolist()))
        profiles = tuple(g2.transform_profile(p, m, (0.0, 0.0)) for p in ext.profiles)
        extent = Extent(ext.extent.type, ext.extent.distance_one * scale, ext.extent.distance_two * scale)
        out.append(replace(ext, plane=plane, profiles=profiles, extent=extent))
    return program.with_extrudes(out)


def normalize(program: CADProgram, bbox=None, size: float = NORM_FACTOR) -> tuple[CADProgram, float, tuple]:
    """Centre and scale into the unit cube; returns (program, scale, translate) with
    normalised = scale * original + translate."""
    scale, translate = normalization(bbox or program_bbox(program), size)
    return transform_program(program, scale, translate), scale, translate


def normalization(bbox, size: float = NORM_FACTOR) -> tuple[float, tuple]:
    """(scale, translate) that centre the box [lo, hi] at the origin and bring its
    largest half-extent to `size`; raises ValueError for an empty box."""
    lo, hi = (np.asarray(v, float) for v in bbox)
    half = float(np.max(hi - lo)) / 2.0
    if not half > 0:
        raise ValueError("cannot normalise an empty bounding box")
    scale = size / half
    return scale, tuple((-scale * (lo + hi) / 2.0).tolist())


# --- quantisation -------------------------------------------------------------------

SKETCH_BOUND = 2.0


def _q(v: float, bits: int, bound: float) -> float:
    n = 2 ** bits
    k = min(max(round((v / bound + 1.0) / 2.0 * n), 0), n - 1)
    return (k / n * 2.0 - 1.0) * bound


def _qp(p, bits: int) -> tuple[float, float]:
    return (_q(p[0], bits, SKETCH_BOUND), _q(p[1], bits, SKETCH_BOUND))


def _quantize_curve(c, bits: int):
    if isinstance(c, Line):
        return Line(_qp(c.start, bits), _qp(c.end, bits))
    if isinstance(c, Arc):
        return Arc(_qp(c.start, bits), _qp(c.end, bits), _q(c.sweep, bits, 2 * math.pi))
    return Circle(_qp(c.center, bits), _q(c.radius, bits, SKETCH_BOUND), c.ccw)


def _quantize_plane(plane: SketchPlane, bits: int) -> SketchPlane:
    """Normal as spherical angles (theta, phi) and the x axis as its angle gamma from the
    canonical frame, each on the grid."""
    n = np.asarray(plane.normal, float)
    if plane.handedness() < 0:
        raise ValueError("quantize needs right-handed sketch planes")
    theta = math.acos(max(-1.0, min(1.0, n[2])))
    phi = math.atan2(n[1], n[0])
    cx, cy = canonical_frame(n)
    x = np.asarray(plane.x_axis, float)
    gamma = math.atan2(float(x @ cy), float(x @ cx))
    qt, qf, qg = (_q(a, bits, math.pi) for a in (theta, phi, gamma))
    qn = np.array([math.sin(qt) * math.cos(qf), math.sin(qt) * math.sin(qf), math.cos(qt)])
    ax, ay = canonical_frame(qn)
    qx = math.cos(qg) * ax + math.sin(qg) * ay
    origin = tuple(_q(v, bits, 1.0) for v in plane.origin)
    return SketchPlane(origin, tuple(qx.tolist()), tuple(np.cross(qn, qx).tolist()), tuple(qn.tolist()))


def _centred(ext: Extrude) -> Extrude:
    """The same extrude with its sketch origin moved to the centre of its profiles."""
    x0, y0, x1, y1 = g2.merge_bboxes(g2.loop_bbox(lp) for lp in ext.loops)
    cu, cv = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    o, X, Y = (np.asarray(v, float) for v in (ext.plane.origin, ext.plane.x_axis, ext.plane.y_axis))
    plane = replace(ext.plane, origin=tuple((o + cu * X + cv * Y).tolist()))
    shift = (1.0, 0.0, 0.0, 1.0)
    profiles = tuple(g2.transform_profile(p, shift, (-cu, -cv)) for p in ext.profiles)
    return replace(ext, plane=plane, profiles=profiles)


def quantize(program: CADProgram, bits: int = 8) -> CADProgram:
    """Snap a normalised program (inside the unit cube) to an n-bit grid."""
    if not 2 <= bits <= 24:
        raise ValueError(f"bits must be in [2, 24], got {bits}")
    out = []
    for ext in map(_centred, program.extrudes):
        plane = _quantize_plane(ext.plane, bits)
        profiles = tuple(Profile(tuple(Loop(tuple(_quantize_curve(c, bits) for c in lp.curves))
                                       for lp in p.loops)) for p in ext.profiles)
        extent = Extent(ext.extent.type, _q(ext.extent.distance_one, bits, 1.0),
                        _q(ext.extent.distance_two, bits, 1.0))
        out.append(Extrude(plane, profiles, extent, ext.operation, ext.name))
    return program.with_extrudes(out)
