"""Separating a decoded sketch's crossing loops (img2cadseq/cad/loop_repair.py): known
answers on hand-built loops, what is left alone, and the decode that uses it."""
import dataclasses

import numpy as np
import pytest

import shapes
from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad import kernel
from img2cadseq.cad.errors import SelfIntersectionError
from img2cadseq.cad.loop_repair import loop_polygon, separate_crossing_loops, untangle_loop
from img2cadseq.cad.program import CADProgram, Line, Loop, Profile
from img2cadseq.encoding.hierarchy import encode_program
from img2cadseq.encoding.tokens import LENIENT, features_to_program


def _valid(program: CADProgram) -> bool:
    try:
        return kernel.solid_info(kernel.compile_program(program)).valid
    except SelfIntersectionError:
        return False


def _compiles(loops) -> bool:
    """Whether the loops, regrouped into profiles as a decode does, make a valid solid."""
    try:
        profiles = tuple(g2.loops_to_profiles(loops))
    except SelfIntersectionError:
        return False
    return _valid(CADProgram((dataclasses.replace(shapes.one_extrude(loops), profiles=profiles),), "t"))


def test_a_hole_poking_out_of_its_outline_is_moved_inside_its_size_kept():
    outer = shapes.rect_loop(0, 0, 1, 1)
    hole = shapes.circle_loop(0.93, 0.5, 0.1)  # 0.03 past the right edge
    assert not _compiles([outer, hole])
    loops, done = separate_crossing_loops([outer, hole])
    assert len(done) == 1 and done[0].moved == 1 and done[0].other == 0 and "moved" in done[0].how
    assert loops[0] == outer
    moved = loops[1].curves[0]
    assert moved.radius == pytest.approx(0.1) and moved.center[1] == pytest.approx(0.5)
    assert 0.85 < moved.center[0] < 0.9  # moved left, just enough
    assert loop_polygon(outer).buffer(-1e-5).contains(loop_polygon(loops[1]))
    assert _compiles(loops)


def test_two_holes_overlapping_inside_one_outline_are_pulled_apart():
    outer = shapes.rect_loop(0, 0, 2, 1)
    a, b = shapes.rect_loop(0.2, 0.2, 1.02, 0.8), shapes.rect_loop(1.0, 0.3, 1.6, 0.7)  # overlap by 0.02
    assert not _compiles([outer, a, b])
    loops, done = separate_crossing_loops([outer, a, b])
    assert [(d.moved, d.other) for d in done] == [(2, 1)] and "scaled" in done[0].how  # the smaller one
    assert loop_polygon(loops[1]).distance(loop_polygon(loops[2])) > 0
    assert _compiles(loops)


@pytest.mark.parametrize("case", ["nested", "touching", "apart", "regions_overlapping", "twice"])
def test_loops_that_need_nothing_are_left_exactly_as_they_are(case):
    outer = shapes.rect_loop(0, 0, 1, 1)
    other = {"nested": shapes.circle_loop(0.5, 0.5, 0.2),
             "touching": shapes.rect_loop(1, 0, 2, 1),
             "apart": shapes.rect_loop(1.5, 0, 2, 1),
             "regions_overlapping": shapes.rect_loop(0.9, 0.2, 1.9, 0.8),  # two regions, fused by the solid
             "twice": shapes.rect_loop(0, 0, 1, 1)}[case]
    loops, done = separate_crossing_loops([outer, other])
    assert done == [] and loops == [outer, other]


def test_a_bow_tie_of_lines_is_reconnected_every_vertex_kept():
    pts = [(0, 0), (1, 0), (0, 1), (1, 1)]  # the third and fourth vertices swapped: edges cross
    bow = Loop(tuple(Line(a, b) for a, b in zip(pts, pts[1:] + pts[:1])))
    assert not loop_polygon(bow).is_valid
    fixed = untangle_loop(bow)
    assert fixed is not None and loop_polygon(fixed).is_valid
    assert loop_polygon(fixed).area == pytest.approx(1.0)
    assert {c.start for c in fixed.curves} == set(pts)
    loops, done = separate_crossing_loops([bow])
    assert loops == [fixed] and len(done) == 1 and "reconnected" in done[0].how
    assert untangle_loop(shapes.circle_loop(0, 0, 1)) is None  # not lines: left alone


def test_a_degenerate_loop_is_left_to_the_compiler_to_name():
    flat = Loop((Line((0, 0), (1, 0)), Line((1, 0), (0, 0))))
    outer = shapes.rect_loop(-1, -1, 2, 2)
    assert loop_polygon(flat).is_empty
    assert separate_crossing_loops([outer, flat]) == ([outer, flat], [])


def test_the_lenient_decode_separates_and_says_so():
    outer, hole = shapes.rect_loop(0, 0, 0.04, 0.04), shapes.circle_loop(0.0372, 0.02, 0.004)
    crossing = CADProgram((dataclasses.replace(shapes.one_extrude([outer]),
                                               profiles=(Profile((outer, hole)),)),), "crossing")
    feats = encode_program(crossing)
    repaired = features_to_program(feats, "r", LENIENT)
    assert repaired.meta == {"separated_loops": 1}
    assert _valid(repaired)
    kept = features_to_program(feats, "k", dataclasses.replace(LENIENT, separate_crossing=False))
    assert "separated_loops" not in kept.meta and not _valid(kept)
    # the hole keeps its size
    radii = [c.radius for p in repaired.extrudes[0].profiles for lp in p.loops for c in lp.curves
             if hasattr(c, "radius") and not isinstance(c, Line)]
    assert np.allclose(sorted(radii)[-1:], [0.004], rtol=1e-6)


def test_an_arc_turning_past_a_full_circle_is_no_polygon():
    from img2cadseq.cad.program import Arc
    wild = Loop((Arc((0.0, 0.0), (1.0, 0.0), 1e9), Line((1.0, 0.0), (0.0, 0.0))))  # what random features can decode to
    assert loop_polygon(wild).is_empty
    outer = shapes.rect_loop(-5, -5, 5, 5)
    assert separate_crossing_loops([outer, wild]) == ([outer, wild], [])
