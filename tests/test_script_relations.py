"""The editable script names equal values once: shared radii, depths and concentric centres."""
import re

import pytest

import shapes
from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.program import XY_PLANE, CADProgram, Circle, Extent, ExtentType, Extrude, Operation, \
    Profile, SketchPlane
from img2cadseq.cad.script_import import program_from_cadquery_script
from img2cadseq.synth.families import generate_part
from test_cq_script import _check_script
from test_import_script import _roundtrip_problems


def _plate_and_boss(r_boss=0.008, boss_depth=0.01):
    """A plate with two holes of radius 5 mm, and a boss of radius r_boss around a third
    circle (a hole of the boss's sketch) of radius 5 mm, concentric with it."""
    plate = shapes.one_extrude([shapes.rect_loop(-0.05, -0.02, 0.05, 0.02), shapes.circle_loop(-0.02, 0, 0.005),
                                shapes.circle_loop(0.02, 0, 0.005)], 0.01)
    top = SketchPlane((0.0, 0.0, 0.01), XY_PLANE.x_axis, XY_PLANE.y_axis, XY_PLANE.normal)
    boss = Extrude(top, (Profile((shapes.circle_loop(0.03, 0.01, r_boss), shapes.circle_loop(0.03, 0.01, 0.005))),),
                   Extent(ExtentType.ONE_SIDE, boss_depth), Operation.JOIN, "Boss")
    return CADProgram((plate, boss), "plate_and_boss")


def _circles(program):
    return [c for e in program.extrudes for lp in e.loops for c in lp.curves if isinstance(c, Circle)]


def _block(source):
    """The shared-dimension block: {name: value text}."""
    return dict(re.findall(r"^(\w+) = (\S+)  # ", source, re.M))


def test_equal_radii_and_depths_become_one_variable_each():
    source = program_to_cadquery_script(_plate_and_boss())
    assert "# Shared dimensions (mm): edit one to change every feature that uses it" in source
    assert _block(source) == {"r_1": "5", "depth_1": "10", "cx_1": "30", "cy_1": "10"}
    assert source.count(".circle(r_1)") == 3 and source.count(".extrude(depth_1)") == 2
    assert "r_1 = 5  # radius of extrude_1 holes 1, 2, extrude_2 hole 1" in source
    assert "depth_1 = 10  # depth of Extrude 1, Extrude 2" in source
    assert source.count(".moveTo(cx_1, cy_1)") == 2
    # used once: a literal, no variable
    assert ".circle(8)" in source and "moveTo(-20, 0)" in source
    # the block comes before the features, and the Extrude comments name the depth's variable
    assert source.index("r_1 = 5") < source.index("plane_1 = ")
    assert source.count("depth 10 mm (depth_1) starting 0 mm along the normal") == 2


def test_editing_one_variable_edits_every_use():
    program = _plate_and_boss()
    source = program_to_cadquery_script(program)
    back = program_from_cadquery_script(source.replace("r_1 = 5  #", "r_1 = 6.5  #"))
    radii = [c.radius for c in _circles(back)]
    assert radii.count(pytest.approx(0.0065, abs=1e-12)) == 3 and radii.count(pytest.approx(0.008)) == 1
    back = program_from_cadquery_script(source.replace("depth_1 = 10  #", "depth_1 = 12  #"))
    assert [e.extent.distance_one for e in back.extrudes] == pytest.approx([0.012, 0.012], abs=1e-12)
    back = program_from_cadquery_script(source.replace("cx_1 = 30  #", "cx_1 = 25  #"))
    centres = [c.center for lp in back.extrudes[1].loops for c in lp.curves]
    assert [x for xy in centres for x in xy] == pytest.approx([0.025, 0.01, 0.025, 0.01], abs=1e-12)
    assert [c.center for c in _circles(back)[:2]] == [(-0.02, 0.0), (0.02, 0.0)]  # the plate's holes stay


def test_values_used_once_stay_literals():
    source = program_to_cadquery_script(shapes.plate_with_hole())
    assert "Shared dimensions" not in source and not _block(source)
    assert ".circle(6)" in source and ".extrude(8)" in source and "(depth_" not in source
    source = program_to_cadquery_script(_plate_and_boss(boss_depth=0.012))
    assert "depth_" not in source and ".extrude(10)" in source and ".extrude(12)" in source


def test_near_equal_values_are_not_merged():
    program = shapes.one_extrude([shapes.rect_loop(-0.05, -0.02, 0.05, 0.02), shapes.circle_loop(-0.02, 0, 0.005),
                                  shapes.circle_loop(0.02, 0, 0.005 + 1e-12)])
    source = program_to_cadquery_script(CADProgram((program,), "near"))
    assert "r_1" not in source and ".circle(5)" in source and ".circle(5.000000001)" in source


@pytest.mark.parametrize("to_mm", [1.0, 25.4, 1000.0])
def test_the_round_trip_stays_exact_with_shared_variables(to_mm):
    # radii needing more than 12 digits in mm: the variable carries the precise text
    program = _plate_and_boss(r_boss=0.0254 / 3)
    source = program_to_cadquery_script(program, to_mm)
    assert "r_1 = " in source and "depth_1 = " in source
    assert not _roundtrip_problems(program, to_mm)
    thirds = CADProgram((shapes.one_extrude([shapes.rect_loop(-0.05, -0.02, 0.05, 0.02),
                                             shapes.circle_loop(-0.02, 0, 0.01 / 3),
                                             shapes.circle_loop(0.02, 0, 0.01 / 3)], 0.0254 / 7),), "thirds")
    source = program_to_cadquery_script(thirds, to_mm)
    assert source.count(".circle(r_1)") == 2
    assert not _roundtrip_problems(thirds, to_mm)


def test_generated_parts_share_their_equal_holes_and_rebuild():
    shared = 0
    for i in range(40):
        program = generate_part(i, 0)
        source = program_to_cadquery_script(program)
        block = _block(source)
        for name in block:
            # every variable is used at least twice, and nowhere is its value left as a literal circle
            assert len(re.findall(rf"\b{name}\b", source)) >= 3, (program.name, name)
        radii = [c for c in re.findall(r"\.circle\(([^)]*)\)", source)]
        literal = [r for r in radii if not r.startswith("r_")]
        assert len(literal) == len(set(literal)), program.name
        if any(n.startswith("r_") for n in block):
            shared += 1
            if shared <= 3:
                _check_script(program)  # CadQuery runs it and rebuilds the same solid
        assert not _roundtrip_problems(program), program.name
    assert shared >= 5


def test_editing_a_generated_parts_shared_radius_edits_all_its_holes():
    for i in range(40):
        program = generate_part(i, 0)
        source = program_to_cadquery_script(program)
        value = _block(source).get("r_1")
        if value is not None:
            break
    else:
        pytest.fail("no generated part with a shared radius")
    n = source.count(".circle(r_1)")
    old = [c.radius for c in _circles(program)]
    new_mm = float(value) + 0.5
    back = program_from_cadquery_script(source.replace(f"r_1 = {value}  #", f"r_1 = {new_mm}  #"))
    new = [c.radius for c in _circles(back)]
    changed = [(a, b) for a, b in zip(old, new) if abs(a - b) > 1e-12]
    assert len(changed) == n >= 2
    assert all(b == pytest.approx(new_mm / 1000, abs=1e-12) for _, b in changed)
