"""The OCC kernel: real DeepCAD files against their recorded boxes, known-answer
solids, typed errors for bad programs, and true-size STEP/STL files."""
import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh

import shapes
from conftest import ABC, BBOX_MISMATCH_FILES, compilable_deepcad_files, needs_abc, needs_deepcad
from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.errors import (CADError, DegenerateCurveError, EmptyResultError, InvalidProgramError,
                                   OpenLoopError, SelfIntersectionError, ZeroExtentError)
from img2cadseq.cad.program import Arc, CADProgram, Extent, ExtentType, Line, Loop, Operation, Profile


@needs_deepcad
@pytest.mark.parametrize("path", compilable_deepcad_files(), ids=lambda p: p.stem)
def test_deepcad_sample_compiles_to_its_recorded_box(path):
    program = read_deepcad_json(path)
    info = kernel.solid_info(kernel.compile_program(program))
    assert info.valid and info.solids == 1 and info.hanging_faces == 0
    recorded_mm = [[v * 1000 for v in c] for c in program.meta["bounding_box"]]
    ours_mm = info.scaled(1000).bbox
    if path.stem in BBOX_MISMATCH_FILES:
        # the recorded box describes another model; ours is the box of the file's own sketch
        assert kernel.bbox_rel_error(recorded_mm, ours_mm) > 0.1
        assert ours_mm[1][2] - ours_mm[0][2] == pytest.approx(31.75)
        return
    assert kernel.bbox_rel_error(recorded_mm, ours_mm) < 1e-6


def test_box_known_answers():
    info = kernel.solid_info(kernel.compile_program(shapes.box(0.04, 0.03, 0.01)))
    assert info.valid and info.solids == 1 and info.faces == 6 and info.hanging_faces == 0
    assert info.face_types["plane"] == 6
    assert info.volume == pytest.approx(0.04 * 0.03 * 0.01, rel=1e-12)
    assert np.allclose(info.bbox, [[0, 0, 0], [0.04, 0.03, 0.01]], atol=1e-12)


def test_cylinder_and_plate_with_hole():
    cyl = kernel.solid_info(kernel.compile_program(shapes.cylinder(0.02, 0.05)))
    assert cyl.face_types["cylinder"] == 1 and cyl.face_types["plane"] == 2
    assert cyl.volume == pytest.approx(math.pi * 0.02 ** 2 * 0.05, rel=1e-9)
    plate = kernel.solid_info(kernel.compile_program(shapes.plate_with_hole()))
    assert plate.faces == 7 and plate.face_types["cylinder"] == 1
    assert plate.volume == pytest.approx((0.06 * 0.04 - math.pi * 0.006 ** 2) * 0.008, rel=1e-9)


def test_symmetric_and_two_sided_extents():
    sym = replace(shapes.box().extrudes[0], extent=Extent(ExtentType.SYMMETRIC, 0.01))
    info = kernel.solid_info(kernel.compile_program(CADProgram((sym,))))
    assert info.bbox[0][2] == pytest.approx(-0.01) and info.bbox[1][2] == pytest.approx(0.01)
    two = replace(sym, extent=Extent(ExtentType.TWO_SIDES, 0.01, 0.004))
    info = kernel.solid_info(kernel.compile_program(CADProgram((two,))))
    assert info.bbox[0][2] == pytest.approx(-0.004) and info.bbox[1][2] == pytest.approx(0.01)


def test_cut_and_tilted_join():
    cut = kernel.solid_info(kernel.compile_program(shapes.block_with_cut()))
    assert cut.valid and cut.solids == 1
    assert cut.volume == pytest.approx(0.05 * 0.05 * 0.02 - 0.01 * 0.01 * 0.05, rel=1e-9)  # slot z 0.01-0.02
    boss = kernel.solid_info(kernel.compile_program(shapes.tilted_boss()))
    assert boss.valid and boss.solids == 1 and boss.face_types["cylinder"] >= 1


def test_hanging_faces_of_an_open_shell():
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakePolygon, BRepBuilderAPI_MakeFace
    from OCP.gp import gp_Pnt
    poly = BRepBuilderAPI_MakePolygon(gp_Pnt(0, 0, 0), gp_Pnt(1, 0, 0), gp_Pnt(1, 1, 0), True)
    face = BRepBuilderAPI_MakeFace(poly.Wire()).Face()
    assert kernel.hanging_face_count(face) == 1  # a lone face: all its edges are free
    solid = kernel.compile_program(shapes.cylinder())
    assert kernel.hanging_face_count(solid) == 0  # the seam edge is shared with itself


def _with_loop(loop):
    return CADProgram((shapes.one_extrude([loop]),))


@pytest.mark.parametrize("program, error, words", [
    (_with_loop(Loop((Line((0, 0), (0, 0)), Line((0, 0), (1, 0)), Line((1, 0), (0, 0))))),
     DegenerateCurveError, "zero-length"),
    (_with_loop(Loop((Line((0, 0), (1, 0)), Line((1, 0), (1, 1)), Line((1, 1), (0, 0.5))))),
     OpenLoopError, "open"),
    (CADProgram((shapes.one_extrude([shapes.rect_loop(0, 0, 1, 1)], depth=0.0),)), ZeroExtentError, "zero"),
    (_with_loop(Loop((Line((0, 0), (1, 1)), Line((1, 1), (1, 0)), Line((1, 0), (0, 1)), Line((0, 1), (0, 0))))),
     SelfIntersectionError, "self-intersecting"),
    (CADProgram((shapes.box().extrudes[0], replace(shapes.box().extrudes[0], operation=Operation.CUT,
                                                   name="Cut all"))),
     EmptyResultError, "empty"),
    (CADProgram((replace(shapes.box().extrudes[0], operation=Operation.CUT),)), EmptyResultError, "no body"),
    (_with_loop(Loop((Line((0, 0), (math.nan, 0)), Line((math.nan, 0), (0, 0))))), InvalidProgramError, "finite"),
    (_with_loop(Loop((Arc((0, 0), (1, 0), 0.0), Line((1, 0), (0, 0))))), DegenerateCurveError, "sweep"),
    (CADProgram(shapes.box().extrudes * (kernel.MAX_EXTRUDES + 1)), InvalidProgramError, "too large"),
])
def test_bad_programs_raise_typed_one_line_errors(program, error, words):
    with pytest.raises(error, match=words) as e:
        kernel.compile_program(program)
    assert isinstance(e.value, CADError) and "\n" not in str(e.value)


def test_step_is_written_in_mm_at_true_size(tmp_path):
    shape = kernel.compile_program(shapes.box(0.04, 0.03, 0.01))
    path = tmp_path / "box.step"
    kernel.export_step(shape, path)
    text = path.read_text(errors="replace")
    assert ".MILLI." in text and ".METRE." in text
    back = kernel.solid_info(kernel.read_step(path))
    assert np.allclose(back.bbox, [[0, 0, 0], [40, 30, 10]], atol=1e-6)
    assert back.volume == pytest.approx(12000.0, rel=1e-9)


def test_stl_uses_the_paper_tessellation_in_mm(tmp_path):
    shape = kernel.compile_program(shapes.plate_with_hole())
    path = tmp_path / "plate.stl"
    kernel.export_stl(shape, path)
    mesh = trimesh.load(path)
    assert mesh.is_watertight
    assert np.allclose(mesh.extents, [60, 40, 8], atol=1e-3)
    assert mesh.volume == pytest.approx((60 * 40 - math.pi * 36) * 8, rel=2e-3)
    # 0.1 rad angular deflection: the hole of the plate has at least 2*pi/0.1 segments
    tess = kernel.tessellate(shape)
    verts, tris, face_id = tess.vertices, tess.triangles, tess.face_id
    assert tris.shape[1] == 3 and face_id.shape == (len(tris),)
    assert len(np.unique(face_id)) == 7 and sorted(tess.face_types) == ["cylinder"] + ["plane"] * 6
    assert np.allclose(np.linalg.norm(tess.normals, axis=1), 1.0)
    on_hole = np.abs(np.hypot(verts[:, 0] - 0.03, verts[:, 1] - 0.02) - 0.006) < 1e-9
    assert on_hole.sum() >= 2 * 63


@needs_abc
def test_abc_step_file_reads():
    path = next(ABC.glob("*.step"))
    info = kernel.solid_info(kernel.read_step(path))
    assert info.valid and info.solids >= 1 and info.faces > 0 and info.volume > 0


def test_intersect_keeps_the_part_inside_any_of_its_profiles():
    from img2cadseq.cad.program import XY_PLANE, Extrude
    base = shapes.one_extrude([shapes.rect_loop(0, 0, 1, 1)], 1.0)
    two = Extrude(XY_PLANE, (Profile((shapes.rect_loop(0.1, 0.1, 0.3, 0.3),)),
                             Profile((shapes.rect_loop(0.5, 0.5, 0.9, 0.9),))),
                  Extent(ExtentType.SYMMETRIC, 0.25), Operation.INTERSECT, "Intersect")
    info = kernel.solid_info(kernel.compile_program(CADProgram((base, two))))
    assert info.solids == 2 and info.volume == pytest.approx((0.04 + 0.16) * 0.25, rel=1e-9)
