"""Measuring the snapping (`cad.snap`): noise that keeps a part's relations, and the
relations such noise can fake. Used by jobs/measure_snap.py, the benchmarks and the
tests, not by the product.

`perturb_consistently` moves every distinct length by its own random amount (equal
values alike), so a part's relations hold before and after; `near_relations` lists the
length relations a perturbation of a given amplitude can create by chance.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from img2cadseq.cad.program import Arc, CADProgram, Circle, Extent, Line, Loop, Profile
from img2cadseq.cad.snap import part_size, relations


def perturb_consistently(program: CADProgram, noise, seed: int = 0) -> CADProgram:
    """Every distinct length (a coordinate of a sketch point, a radius, an extent
    distance, a plane origin coordinate) moved by its own random amount, equal values by
    the same amount: `noise(value, rng) -> new value`. Sweeps and axes are left alone."""
    rng = np.random.default_rng(seed)
    table: dict[float, float] = {}

    def f(v: float) -> float:
        key = float(np.float64(v).round(12))
        if key not in table:
            table[key] = float(noise(key, rng))
        return table[key]

    def pt(p):
        return (f(p[0]), f(p[1]))

    def curve(c):
        if isinstance(c, Circle):
            return Circle(pt(c.center), abs(f(c.radius)), c.ccw)
        if isinstance(c, Arc):
            return Arc(pt(c.start), pt(c.end), c.sweep)
        return Line(pt(c.start), pt(c.end))
    out = []
    for e in program.extrudes:
        profiles = tuple(Profile(tuple(Loop(tuple(curve(c) for c in lp.curves)) for lp in p.loops))
                         for p in e.profiles)
        plane = replace(e.plane, origin=tuple(f(v) for v in e.plane.origin))
        extent = Extent(e.extent.type, math.copysign(abs(f(abs(e.extent.distance_one))), e.extent.distance_one),
                        math.copysign(abs(f(abs(e.extent.distance_two))), e.extent.distance_two)
                        if e.extent.distance_two else 0.0)
        out.append(replace(e, plane=plane, profiles=profiles, extent=extent))
    return program.with_extrudes(out)


def near_relations(program: CADProgram, amplitude: float) -> dict[str, set]:
    """The length relations (radius, concentric, coplanar, extent) that hold to within
    twice `amplitude` (absolute): pairs a perturbation of that amplitude can make equal,
    which no tolerance can then tell from real ones (see jobs/measure_snap.py)."""
    near = relations(program, rel_eps=2.0 * amplitude / part_size(program)[0])
    return {k: near[k] for k in ("radius", "concentric", "coplanar", "extent")}
