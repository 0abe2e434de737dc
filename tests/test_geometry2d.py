"""Known answers for the curve model and the exact 2-D geometry."""
import math

import pytest

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.program import Arc, Circle, Line, Loop


def square(x0=0.0, y0=0.0, s=1.0):
    p = [(x0, y0), (x0 + s, y0), (x0 + s, y0 + s), (x0, y0 + s)]
    return Loop(tuple(Line(a, b) for a, b in zip(p, p[1:] + p[:1])))


def test_arc_centre_radius_and_tangents():
    quarter = Arc((1.0, 0.0), (0.0, 1.0), math.pi / 2)
    assert quarter.center == pytest.approx((0.0, 0.0), abs=1e-15)
    assert quarter.radius == pytest.approx(1.0)
    assert quarter.start_tangent() == pytest.approx(math.pi / 2)
    assert quarter.end_tangent() == pytest.approx(math.pi)
    assert quarter.mid == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))
    major = Arc((1.0, 0.0), (0.0, -1.0), 1.5 * math.pi)  # the long way round, ccw
    assert major.center == pytest.approx((0.0, 0.0), abs=1e-15)
    assert major.mid == pytest.approx((-math.sqrt(0.5), math.sqrt(0.5)))
    cw = Arc((0.0, 1.0), (1.0, 0.0), -math.pi / 2)
    assert cw.center == pytest.approx((0.0, 0.0), abs=1e-15)
    assert cw.curvature == pytest.approx(-1.0)


def test_signed_area_of_square_circle_and_slot():
    assert g2.loop_signed_area(square(s=2.0)) == pytest.approx(4.0)
    assert g2.loop_signed_area(square(s=2.0).reversed()) == pytest.approx(-4.0)
    assert g2.loop_signed_area(Loop((Circle((3.0, 1.0), 2.0),))) == pytest.approx(4 * math.pi)
    # stadium: 2 x 1 rectangle with two half discs of radius 0.5
    slot = Loop((Line((0, 0), (2, 0)), Arc((2, 0), (2, 1), math.pi),
                 Line((2, 1), (0, 1)), Arc((0, 1), (0, 0), math.pi)))
    assert g2.loop_signed_area(slot) == pytest.approx(2.0 + math.pi * 0.25)


def test_arc_bbox_includes_axis_extremes():
    half_top = Arc((1.0, 0.0), (-1.0, 0.0), math.pi)
    assert g2.curve_bbox(half_top) == pytest.approx((-1.0, 0.0, 1.0, 1.0))
    half_bottom = Arc((1.0, 0.0), (-1.0, 0.0), -math.pi)
    assert g2.curve_bbox(half_bottom) == pytest.approx((-1.0, -1.0, 1.0, 0.0))


def test_winding_numbers_are_exact_near_arcs():
    # the semicircle-ended slot: its arc centres lie on the arcs' chords
    slot = Loop((Arc((0, 1), (0, -1), math.pi), Line((0, -1), (3, -1)),
                 Arc((3, -1), (3, 1), math.pi), Line((3, 1), (0, 1))))
    assert g2.winding_number((0.0, 0.0), slot) == 1   # an arc centre, on its chord
    assert g2.winding_number((-0.9, 0.0), slot) == 1  # inside the circular segment
    assert g2.winding_number((-1.1, 0.0), slot) == 0
    assert g2.winding_number((1.5, 0.0), slot.reversed()) == -1


def test_loops_to_profiles_nests_and_cancels_duplicates():
    outer = square(0, 0, 10)
    hole = Loop((Circle((5.0, 5.0), 2.0),))
    island = Loop((Circle((5.0, 5.0), 1.0),))
    apart = square(20, 0, 1)
    profiles = g2.loops_to_profiles([hole, island, apart, outer])
    assert [len(p.loops) for p in profiles] == [2, 1, 1]
    assert profiles[0].loops[0] == outer and profiles[0].loops[1] == hole
    # the same loop twice cancels (the XOR of the regions)
    assert [len(p.loops) for p in g2.loops_to_profiles([outer, hole, hole])] == [1]


def test_outer_loop_found_from_geometry():
    loops = [Loop((Circle((5.0, 5.0), 1.0),)), square(0, 0, 10)]
    assert g2.outer_loop_index(loops) == 1
