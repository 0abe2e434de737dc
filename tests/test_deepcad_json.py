"""The DeepCAD reader on real files and on crafted quirks; the writer is lossless."""
import copy
import json

import pytest

from conftest import DEEPCAD, EMPTY_PROFILE_FILES, compilable_deepcad_files, deepcad_files, needs_deepcad
from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.deepcad_json import program_from_deepcad, program_to_deepcad, read_deepcad_json
from img2cadseq.cad.errors import EmptyProfileError, InvalidInputError, OpenLoopError
from img2cadseq.cad.program import Arc, Circle, ExtentType, Operation
from img2cadseq.encoding.hierarchy import encode_program


@needs_deepcad
@pytest.mark.parametrize("stem", sorted(EMPTY_PROFILE_FILES))
def test_empty_profile_extrude_raises_naming_the_feature(stem):
    with pytest.raises(EmptyProfileError, match="Extrude 1") as e:
        read_deepcad_json(DEEPCAD / f"{stem}.json")
    assert e.value.feature == "Extrude 1"
    assert "\n" not in str(e.value)


@needs_deepcad
def test_every_cad_error_keeps_its_type_and_message_across_processes():
    """Ray tasks and process pools pickle what a worker raised or returned."""
    import pickle

    from img2cadseq.cad import errors
    kinds = [k for k in vars(errors).values() if isinstance(k, type) and issubclass(k, errors.CADError)]
    assert EmptyProfileError in kinds and len(kinds) >= 8
    for kind in kinds:
        e = kind("Extrude 1") if kind is EmptyProfileError else kind("a reason")
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is kind and str(back) == str(e), kind
    assert str(pickle.loads(pickle.dumps(EmptyProfileError("Extrude 1")))) == "extrude feature 'Extrude 1' has no profiles"


def test_trailing_unused_sketch_is_ignored():
    data = json.loads((DEEPCAD / "00000251.json").read_text())
    assert data["sequence"][-1]["type"] == "Sketch"
    program = read_deepcad_json(DEEPCAD / "00000251.json")
    assert len(program.extrudes) == 1


@needs_deepcad
def test_curves_are_chained_whatever_their_order_in_the_file():
    program = read_deepcad_json(DEEPCAD / "00000016.json")
    for ext in program.extrudes:
        for loop in ext.loops:
            for a, b in zip(loop.curves, loop.curves[1:] + loop.curves[:1]):
                assert a.end == b.start  # shared exactly after snapping


@needs_deepcad
def test_arc_centres_match_the_file():
    data = json.loads((DEEPCAD / "00000016.json").read_text())
    program = program_from_deepcad(data)
    arcs = [c for e in program.extrudes for lp in e.loops for c in lp.curves if isinstance(c, Arc)]
    assert arcs
    for arc in arcs:
        assert arc.center == pytest.approx((0.0, 0.0), abs=1e-12)
        assert arc.radius == pytest.approx(0.0254)


@needs_deepcad
def test_outer_loop_comes_from_geometry_not_is_outer():
    data = json.loads((DEEPCAD / "00007848_internal_holes.json").read_text())
    program = program_from_deepcad(data)
    prof = program.extrudes[0].profiles[0]
    outer = prof.loops[g2.outer_loop_index(prof.loops)]
    assert len(outer.curves) == 4  # the slot, not one of the circles listed before it
    for sketch in (e for e in data["entities"].values() if e["type"] == "Sketch"):
        for p in sketch["profiles"].values():
            assert all(lp["is_outer"] for lp in p["loops"])  # the flag carries nothing


@needs_deepcad
def test_suffixed_entity_ids_resolve():
    data = json.loads((DEEPCAD / "00000007.json").read_text())
    renamed = copy.deepcopy(data)
    sid = next(k for k, e in renamed["entities"].items() if e["type"] == "Sketch")
    renamed["entities"][sid + "_0"] = renamed["entities"].pop(sid)
    program = program_from_deepcad(renamed)
    assert isinstance(program.extrudes[0].loops[0].curves[0], Circle)


def test_open_loop_is_reported():
    data = {"entities": {
        "S": {"type": "Sketch", "transform": {"origin": {"x": 0, "y": 0, "z": 0}, "x_axis": {"x": 1, "y": 0, "z": 0},
                                              "y_axis": {"x": 0, "y": 1, "z": 0}, "z_axis": {"x": 0, "y": 0, "z": 1}},
              "profiles": {"P": {"loops": [{"is_outer": True, "profile_curves": [
                  {"type": "Line3D", "start_point": {"x": 0, "y": 0, "z": 0}, "end_point": {"x": 1, "y": 0, "z": 0}},
                  {"type": "Line3D", "start_point": {"x": 1, "y": 0, "z": 0}, "end_point": {"x": 1, "y": 1, "z": 0}},
                  {"type": "Line3D", "start_point": {"x": 1, "y": 1, "z": 0}, "end_point": {"x": 0, "y": 0.5, "z": 0}},
              ]}]}}},
        "E": {"type": "ExtrudeFeature", "name": "Extrude 1", "profiles": [{"profile": "P", "sketch": "S"}],
              "extent_type": "OneSideFeatureExtentType", "operation": "NewBodyFeatureOperation",
              "extent_one": {"distance": {"value": 1.0}}}},
        "sequence": [{"type": "Sketch", "entity": "S"}, {"type": "ExtrudeFeature", "entity": "E"}]}
    with pytest.raises(OpenLoopError, match="open"):
        program_from_deepcad(data)


def test_not_a_cad_json_is_invalid_input(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InvalidInputError, match="not valid JSON"):
        read_deepcad_json(bad)
    bad.write_text('{"hello": 1}')
    with pytest.raises(InvalidInputError, match="entities"):
        read_deepcad_json(bad)


@needs_deepcad
@pytest.mark.parametrize("path", compilable_deepcad_files(), ids=lambda p: p.stem)
def test_write_then_read_is_lossless(path):
    program = read_deepcad_json(path)
    again = program_from_deepcad(json.loads(json.dumps(program_to_deepcad(program))))
    assert len(again.extrudes) == len(program.extrudes)
    for a, b in zip(program.extrudes, again.extrudes):
        assert a.operation == b.operation and a.extent == b.extent and a.plane == b.plane
        for la, lb in zip(a.loops, b.loops):
            assert [type(c) for c in la.curves] == [type(c) for c in lb.curves]
            for ca, cb in zip(la.curves, lb.curves):
                assert ca.start == pytest.approx(cb.start, abs=1e-15)
                assert ca.end == pytest.approx(cb.end, abs=1e-15)
                if isinstance(ca, Arc):
                    assert ca.sweep == pytest.approx(cb.sweep, abs=1e-12)
    fa, fb = encode_program(program), encode_program(again)
    assert fa.max_abs_difference(fb) < 1e-12


@needs_deepcad
def test_extent_types_and_operations_are_read():
    sym = read_deepcad_json(DEEPCAD / "00000767.json").extrudes[0]
    assert sym.extent.type is ExtentType.SYMMETRIC
    assert sym.extent.interval() == (-0.0889, 0.0889)  # DeepCAD's symmetric depth is per side
    neg = read_deepcad_json(DEEPCAD / "00000102.json").extrudes[0]
    lo, hi = neg.extent.interval()
    assert lo < 0 and hi == 0.0  # a negative distance flips the side
    ops = [e.operation for e in read_deepcad_json(DEEPCAD / "00561062.json").extrudes]
    assert ops == [Operation.NEW, Operation.JOIN]


@needs_deepcad
def test_every_sample_is_read_or_rejected_with_a_typed_error():
    for path in deepcad_files():
        if path.stem in EMPTY_PROFILE_FILES:
            with pytest.raises(EmptyProfileError):
                read_deepcad_json(path)
        else:
            assert read_deepcad_json(path).extrudes
