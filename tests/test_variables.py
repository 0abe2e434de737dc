"""Known answers for a part's named dimensions (cad/variables.py) and editing them: the
script names every radius, depth and circle centre, an edit changes what it names and
nothing else, and a bad edit is one line naming the variable."""
import math

import pytest

import shapes
from img2cadseq.cad import kernel
from img2cadseq.cad.program import CADProgram
from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.script_import import program_from_cadquery_script
from img2cadseq.cad.variables import EditError, checked_values, edited_program, mm_per_unit, part_variables


def _script(program, min_uses=1):
    return program_to_cadquery_script(program, to_mm=1000.0, min_uses=min_uses)


def test_every_radius_depth_and_centre_is_a_variable():
    script = _script(shapes.plate_with_hole(w=0.06, h=0.04, t=0.008, r=0.006))
    got = {v.name: (v.value, v.kind, v.unit) for v in part_variables(script)}
    assert got == {"cx_1": (30.0, "length", "mm"), "cy_1": (20.0, "length", "mm"), "r_1": (6.0, "radius", "mm"),
                   "depth_1": (8.0, "extent", "mm")}, script
    where = {v.name: v.where for v in part_variables(script)}
    assert where["r_1"] == "radius of extrude_1 hole 1" and where["cy_1"] == "centre y of extrude_1 hole 1"
    assert mm_per_unit(script) == 1000.0
    # the default script names only what is used twice: this part has nothing shared
    assert part_variables(_script(shapes.plate_with_hole(), min_uses=2)) == []
    # and the named script is still the same part
    back = program_from_cadquery_script(script)
    a = kernel.solid_info(kernel.compile_program(shapes.plate_with_hole(w=0.06, h=0.04, t=0.008, r=0.006)))
    b = kernel.solid_info(kernel.compile_program(back))
    assert b.volume == pytest.approx(a.volume, rel=1e-9) and kernel.bbox_rel_error(a.bbox, b.bbox) < 1e-9


def test_an_edited_hole_radius_changes_the_hole_and_nothing_else():
    script = _script(shapes.plate_with_hole(w=0.06, h=0.04, t=0.008, r=0.006))
    program, edited = edited_program(script, {"r_1": 7.5})
    assert "r_1 = 7.5  # radius of extrude_1 hole 1" in edited
    shape = kernel.compile_program(program)
    info = kernel.solid_info(shape).scaled(kernel.METRES_TO_MM)
    assert info.valid
    assert [r * 1000 for r in kernel.cylinder_radii(shape)] == pytest.approx([7.5], abs=1e-9)
    assert info.volume == pytest.approx(60 * 40 * 8 - math.pi * 7.5 ** 2 * 8, rel=1e-9)
    (x0, y0, z0), (x1, y1, z1) = info.bbox
    assert (x1 - x0, y1 - y0, z1 - z0) == pytest.approx((60, 40, 8), abs=1e-6 * 60)
    # the edited program's own script carries the new value under the same name
    assert {v.name: v.value for v in part_variables(_script(program))}["r_1"] == 7.5


def test_equal_radii_share_one_variable():
    program = CADProgram((shapes.one_extrude([shapes.rect_loop(0, 0, 0.08, 0.03), shapes.circle_loop(0.02, 0.015, 0.005),
                                              shapes.circle_loop(0.06, 0.015, 0.005)]),), "two holes")
    variables = part_variables(_script(program))
    radii = [v for v in variables if v.kind == "radius"]
    assert [(v.name, v.value, v.where) for v in radii] == [("r_1", 5.0, "radius of extrude_1 holes 1, 2")]
    edited, _ = edited_program(_script(program), {"r_1": 4})
    assert [r * 1000 for r in kernel.cylinder_radii(kernel.compile_program(edited))] == pytest.approx([4, 4])


@pytest.mark.parametrize("values, message", [
    ({}, "give the new values"),
    ({"r_9": 3}, "unknown variable 'r_9'; the part has cx_1, cy_1, r_1, depth_1"),
    ({"r_1": "abc"}, "r_1: expected a number, got 'abc'"),
    ({"r_1": True}, "r_1: expected a number"),
    ({"r_1": float("nan")}, "r_1: expected a finite number, got nan"),
    ({"depth_1": float("inf")}, "depth_1: expected a finite number"),
    ({"r_1": -2}, "r_1: a radius must be positive, got -2"),
    ({"depth_1": 0}, "depth_1: an extent must be positive, got 0"),
    ({"cx_1": 1, "cy_1": 2, "r_1": 3, "depth_1": 4, "r_2": 5}, "5 variables given; the part has 4"),
    ([1, 2], "give the new values"),
])
def test_a_bad_edit_is_one_line_naming_what_is_wrong(values, message):
    variables = part_variables(_script(shapes.plate_with_hole()))
    with pytest.raises(EditError) as e:
        checked_values(variables, values)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_negative_centre_is_a_position_not_an_error():
    variables = part_variables(_script(shapes.plate_with_hole()))
    assert checked_values(variables, {"cx_1": -4, "r_1": 2}) == {"cx_1": -4.0, "r_1": 2.0}


@pytest.mark.parametrize("value, text", [
    (12.8000000000343, "12.8"),     # a snapped 0.1 mm value with float noise
    (13.0, "13"), (-3.2, "-3.2"), (0.0, "0"),
    (9.525, "9.525"),               # 3/8 in, on the inch grid, written exactly
    (89.383644704, "89.38"),        # on no grid: 4 significant digits
    (1234.5678, "1235"), (0.0123456, "0.01235"),
    (12.806, "12.81"),              # near the grid but off it: not rounded onto it
    (5.000000001, "5"),             # 4 significant digits of an off-grid value
])
def test_a_dimension_is_written_as_a_designer_would(value, text):
    from img2cadseq.cad.design_grid import designer_text, grid_text
    assert designer_text(value) == text
    assert (grid_text(value) is None) == (value in (89.383644704, 1234.5678, 0.0123456, 12.806, 5.000000001))


def test_the_script_writes_grid_values_clean_and_variables_carry_their_text():
    # 12.8 mm with float noise well below any real offset, and an off-grid radius
    program = CADProgram((shapes.one_extrude([shapes.rect_loop(-0.05, -0.02, 0.05, 0.02),
                                              shapes.circle_loop(-0.02, 0, 0.0128000000000343),
                                              shapes.circle_loop(0.02, 0, 0.00893836447)]),), "noise")
    source = _script(program)
    assert ".circle(12.8)" in source or "= 12.8  #" in source
    assert "12.8000000000343" not in source and "8.93836447" in source  # off the grid: kept exact
    by_name = {v.name: v for v in part_variables(source)}
    texts = sorted(v.text for v in by_name.values() if v.kind == "radius")
    assert texts == ["12.8", "8.938"]
    assert [v.value for v in by_name.values() if v.text == "8.938"] == [pytest.approx(8.93836447, abs=1e-12)]
    assert by_name[next(iter(by_name))].to_dict()["text"]  # the API's dicts carry it
