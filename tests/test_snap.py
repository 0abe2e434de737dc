"""`cad snap`: near-relations made exact (issue 17). Known answers on hand-built programs,
a consistently perturbed generated part, the CLI. Few OpenCascade compiles."""
import json
import math

import pytest

from img2cadseq.cad.deepcad_json import read_deepcad_json, write_deepcad_json
from img2cadseq.cad.program import (XY_PLANE, CADProgram, Circle, Extent, ExtentType, Extrude, Line, Loop,
                                    Operation, Profile, SketchPlane)
from img2cadseq.cad.snap import perturb_consistently, relations, snap_program
from img2cadseq.cad.synth import generate_part, loop_through
from img2cadseq.cli import main

MM = 1e-3


def _ext(loops, d=10 * MM, op=Operation.NEW, z=0.0, name=""):
    plane = SketchPlane((0.0, 0.0, z), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    return Extrude(plane, (Profile(tuple(loops)),), Extent(ExtentType.ONE_SIDE, d), op, name)


def _circle(x, y, r):
    return Loop((Circle((x, y), r, True),))


def _skewed_rectangle():
    d = math.radians(0.3)
    pts = [(0.0, 0.0), (40 * MM, 0.0), (40 * MM + 20 * MM * math.tan(d), 20 * MM), (0.0, 20 * MM)]
    return CADProgram((_ext([loop_through(pts)]),))


def test_rectangle_line_off_by_0_3_degrees_becomes_axis_aligned_and_closed():
    snapped, report = snap_program(_skewed_rectangle(), compile_timeout_s=None)
    curves = snapped.extrudes[0].profiles[0].loops[0].curves
    for a, b in zip(curves, curves[1:] + curves[:1]):
        assert a.end == b.start  # closed, exactly
    for c in curves:
        assert c.start[0] == c.end[0] or c.start[1] == c.end[1]  # exactly axis-aligned
    assert report["valid"] is True
    assert [s["relation"] for s in report["snaps"]] == ["vertical"]
    assert report["snaps"][0]["before"] == pytest.approx(89.7) and report["snaps"][0]["after"] == 90.0


def test_two_holes_become_equal_and_boss_concentric():
    plate = _ext([_circle(0.0, 0.0, 30 * MM), _circle(-15 * MM, 0.0, 4.98 * MM), _circle(15 * MM, 0.0, 5.02 * MM)])
    boss = _ext([_circle(0.01 * MM, 0.0, 8 * MM)], d=5 * MM, op=Operation.JOIN, z=10 * MM - 0.5 * MM)
    snapped, report = snap_program(CADProgram((plate, boss)), validate=False)
    loops = snapped.extrudes[0].profiles[0].loops
    assert loops[1].curves[0].radius == loops[2].curves[0].radius == pytest.approx(5 * MM)
    assert snapped.extrudes[1].profiles[0].loops[0].curves[0].center == (0.0, 0.0) or \
        snapped.extrudes[1].profiles[0].loops[0].curves[0].center == loops[0].curves[0].center
    assert loops[0].curves[0].center == snapped.extrudes[1].profiles[0].loops[0].curves[0].center
    kinds = {s["relation"] for s in report["snaps"]}
    assert {"equal radius", "concentric"} <= kinds
    for s in report["snaps"]:
        assert s["entities"] and "before" in s and "after" in s


def test_extents_9_99_and_10_01_become_equal():
    a = _ext([loop_through([(0, 0), (40 * MM, 0), (40 * MM, 20 * MM), (0, 20 * MM)])], d=9.99 * MM)
    b = _ext([loop_through([(50 * MM, 0), (90 * MM, 0), (90 * MM, 20 * MM), (50 * MM, 20 * MM)])],
             d=10.01 * MM, op=Operation.JOIN)
    snapped, report = snap_program(CADProgram((a, b)), validate=False)
    e1, e2 = (e.extent.distance_one for e in snapped.extrudes)
    assert e1 == e2 == pytest.approx(10 * MM)
    assert report["snaps"][0]["relation"] == "equal extent"
    # with the real size known the value is a whole millimetre
    snapped, _ = snap_program(CADProgram((a, b)), size_mm=90.0, validate=False)
    assert snapped.extrudes[0].extent.distance_one == snapped.extrudes[1].extent.distance_one == 0.01


def test_part_needing_no_snapping_is_unchanged_with_an_empty_report():
    p = generate_part(0)
    snapped, report = snap_program(p)
    assert snapped is p and report["snaps"] == [] and not report["changed"]


@pytest.mark.parametrize("index", [2, 11, 15, 17])
def test_consistently_perturbed_part_snaps_back_to_its_relations(index):
    truth = generate_part(index)
    noisy = perturb_consistently(truth, lambda v, rng: v * (1 + rng.uniform(-1e-4, 1e-4)), seed=index)
    snapped, report = snap_program(noisy, validate=False)
    assert relations(snapped) == relations(truth)


def test_invalid_snap_falls_back(monkeypatch):
    from img2cadseq.cad import snap
    calls = []

    def fake_checker(timeout):
        def check(program):
            calls.append(program)
            # the vertical snap "breaks" the solid: only the unsnapped rectangle is valid
            return None if program.extrudes[0].profiles[0].loops[0].curves[1].start[0] != \
                program.extrudes[0].profiles[0].loops[0].curves[1].end[0] else "InvalidProgramError: test"
        return check
    monkeypatch.setattr(snap, "_checker", fake_checker)
    original = _skewed_rectangle()
    snapped, report = snap_program(original)
    assert snapped == original and report["snaps"] == [] and "lines" in report["dropped"]
    assert report["valid"] is True


def test_cli_snap(tmp_path, capsys):
    src, out = tmp_path / "in.json", tmp_path / "out.json"
    write_deepcad_json(_skewed_rectangle(), src)
    assert main(["cad", "snap", str(src), "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["snaps"][0]["relation"] == "vertical" and report["valid"] is True
    curves = read_deepcad_json(out).extrudes[0].profiles[0].loops[0].curves
    assert all(c.start[0] == c.end[0] or c.start[1] == c.end[1] for c in curves)


@pytest.mark.parametrize("content", [None, "{not json", '{"entities": {}, "sequence": []}'])
def test_cli_snap_bad_input_exits_2_with_one_line(tmp_path, capsys, content):
    src = tmp_path / "in.json"
    if content is not None:
        src.write_text(content)
    assert main(["cad", "snap", str(src), "-o", str(tmp_path / "out.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("img2cadseq: error:") and err.count("\n") == 1
