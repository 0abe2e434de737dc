"""Small hand-built programs with known answers (units: metres)."""
import math

from img2cadseq.cad.program import (XY_PLANE, Arc, CADProgram, Circle, Extent, ExtentType, Extrude, Line,
                                    Loop, Operation, Profile, SketchPlane)


def rect_loop(x0, y0, x1, y1):
    p = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    return Loop(tuple(Line(a, b) for a, b in zip(p, p[1:] + p[:1])))


def circle_loop(cx, cy, r):
    return Loop((Circle((cx, cy), r),))


def one_extrude(loops, depth=0.01, plane=XY_PLANE, extent_type=ExtentType.ONE_SIDE, d2=0.0,
                op=Operation.NEW):
    return Extrude(plane, (Profile(tuple(loops)),), Extent(extent_type, depth, d2), op, "Extrude 1")


def box(w=0.04, h=0.03, d=0.01):
    return CADProgram((one_extrude([rect_loop(0, 0, w, h)], d),), "box")


def cylinder(r=0.02, h=0.05):
    return CADProgram((one_extrude([circle_loop(0, 0, r)], h),), "cylinder")


def plate_with_hole(w=0.06, h=0.04, t=0.008, r=0.006):
    return CADProgram((one_extrude([circle_loop(w / 2, h / 2, r), rect_loop(0, 0, w, h)], t),), "plate")


def block_with_cut(w=0.05, t=0.02):
    """A block with a through slot cut from a second sketch on the XZ plane."""
    xz = SketchPlane((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))
    base = one_extrude([rect_loop(0, 0, w, w)], t)
    slot = Extrude(xz, (Profile((rect_loop(0.02, 0.01, 0.03, 0.03),)),),
                   Extent(ExtentType.SYMMETRIC, 0.1), Operation.CUT, "Cut slot")
    return CADProgram((base, slot), "block_cut")


def tilted_boss():
    """A block with a cylinder joined on a plane tilted 30 degrees about x."""
    a = math.radians(30)
    n = (0.0, -math.sin(a), math.cos(a))
    y = (0.0, math.cos(a), math.sin(a))
    plane = SketchPlane((0.02, 0.02, 0.005), (1.0, 0.0, 0.0), y, n)
    base = one_extrude([rect_loop(0, 0, 0.04, 0.04)], 0.01)
    boss = Extrude(plane, (Profile((circle_loop(0, 0, 0.008),)),), Extent(ExtentType.TWO_SIDES, 0.02, 0.004),
                   Operation.JOIN, "Boss")
    return CADProgram((base, boss), "tilted_boss")


def rounded_slot(length=0.04, r=0.006, t=0.005):
    loop = Loop((Line((0, -r), (length, -r)), Arc((length, -r), (length, r), math.pi),
                 Line((length, r), (0, r)), Arc((0, r), (0, -r), math.pi)))
    return CADProgram((one_extrude([loop], t),), "rounded_slot")
