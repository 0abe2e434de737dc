"""`cad snap`: near-relations made exact (issue 17). Known answers on hand-built programs,
a consistently perturbed generated part, the CLI. Few OpenCascade compiles."""
import json
import math

import pytest

from img2cadseq.cad.deepcad_json import read_deepcad_json, write_deepcad_json
from img2cadseq.cad.program import (CADProgram, Circle, Extent, ExtentType, Extrude, Line, Loop,
                                    Operation, Profile, SketchPlane)
from img2cadseq.cad.snap import part_size, relations, snap_program
from img2cadseq.cad.snap_measure import perturb_consistently
from img2cadseq.cli import main
from img2cadseq.synth.families import generate_part, loop_through

from conftest import compilable_deepcad_files, needs_deepcad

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
    # off the sketch origin, so that symmetry about a sketch axis has no part in it
    plate = _ext([_circle(40 * MM, 0.0, 30 * MM), _circle(25 * MM, 0.0, 4.98 * MM), _circle(55 * MM, 0.0, 5.02 * MM)])
    boss = _ext([_circle(40.01 * MM, 0.0, 8 * MM)], d=5 * MM, op=Operation.JOIN, z=10 * MM - 0.5 * MM)
    snapped, report = snap_program(CADProgram((plate, boss)), validate=False)
    loops = snapped.extrudes[0].profiles[0].loops
    assert loops[1].curves[0].radius == loops[2].curves[0].radius == pytest.approx(5 * MM)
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
    monkeypatch.setattr(snap, "checker", fake_checker)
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


def _rounded_corner(off_deg: float):
    """A 40 x 20 mm plate whose top-right corner is a 5 mm fillet meeting the top edge
    `off_deg` off tangent (its sweep is short by twice that)."""
    from img2cadseq.cad.program import Arc
    r = 5 * MM
    sweep = math.radians(90.0 - 2.0 * off_deg)
    curves = (Line((0.0, 0.0), (40 * MM, 0.0)), Line((40 * MM, 0.0), (40 * MM, 20 * MM - r)),
              Arc((40 * MM, 20 * MM - r), (40 * MM - r, 20 * MM), sweep), Line((40 * MM - r, 20 * MM), (0.0, 20 * MM)),
              Line((0.0, 20 * MM), (0.0, 0.0)))
    return CADProgram((_ext([Loop(curves)]),))


def test_a_fillet_off_tangent_by_2_degrees_becomes_tangent_to_both_edges():
    snapped, report = snap_program(_rounded_corner(2.0), validate=False)
    curves = snapped.extrudes[0].profiles[0].loops[0].curves
    arc = curves[2]
    assert arc.start_tangent() == pytest.approx(math.pi / 2, abs=1e-12)
    assert arc.end_tangent() == pytest.approx(math.pi, abs=1e-12)
    for a, b in zip(curves, curves[1:] + curves[:1]):
        assert a.end == b.start
    assert [s["relation"] for s in report["snaps"]] == ["tangent"]
    assert relations(snapped)["tangent"] == {((0, 0, 0, 2), (0, 0, 0, 1)), ((0, 0, 0, 2), (0, 0, 0, 3))}


def test_a_profile_near_symmetric_about_the_sketch_y_axis_becomes_exactly_symmetric():
    pts = [(-20 * MM, 0.0), (20.05 * MM, 0.0), (10 * MM, 15 * MM), (-9.96 * MM, 15.03 * MM)]
    snapped, report = snap_program(CADProgram((_ext([loop_through(pts)]),)), validate=False)
    xs = [c.start for c in snapped.extrudes[0].profiles[0].loops[0].curves]
    assert xs[0] == (-xs[1][0], xs[1][1]) and xs[3] == (-xs[2][0], xs[2][1])
    assert "symmetric about the sketch y axis" in {s["relation"] for s in report["snaps"]}
    assert (0, 0, "y") in relations(snapped)["symmetric"]


def test_a_short_rotated_rectangle_gets_exactly_parallel_and_perpendicular_sides():
    """Sides of 6 x 3 mm on a 60 mm plate, each corner moved by up to 0.25 mm: a side turns
    by up to 9 degrees, far beyond a fixed angle tolerance, but within what its length allows."""
    from img2cadseq.synth.families import rect_loop
    plate = loop_through([(0.0, 0.0), (60 * MM, 0.0), (60 * MM, 40 * MM), (0.0, 40 * MM)])
    slot = rect_loop(30 * MM, 20 * MM, 6 * MM, 3 * MM, angle=math.radians(25))
    moved = [(x + dx * MM, y + dy * MM) for (x, y), (dx, dy) in
             zip([c.start for c in slot.curves], [(0.2, -0.1), (-0.15, 0.2), (0.1, 0.15), (-0.2, -0.2)])]
    truth = CADProgram((_ext([plate, slot]),))
    snapped, _ = snap_program(CADProgram((_ext([plate, loop_through(moved)]),)), validate=False)
    assert relations(snapped)["parallel"] >= relations(truth)["parallel"]


def _tally(pairs):
    out = {}
    for truth, noisy in pairs:
        snapped, _ = snap_program(noisy, validate=False)
        T, S = relations(truth), relations(snapped)
        for k in T:
            t = out.setdefault(k, [0, 0, 0])
            t[0] += len(S[k] & T[k]); t[1] += len(S[k]); t[2] += len(T[k])
    return out


def test_relations_recovered_on_generated_parts_at_half_a_percent():
    """The measurement of jobs/measure_snap.py on 40 parts, as a floor (P >= 0.9,
    R >= 0.8; parallel recall is the lowest here, 0.83, as ring washers' notches stay
    exactly parallel in the noise and so are held where they are): every distinct
    length moved by 0.5% of the diagonal (equal values alike). The exact figures per
    relation type are in the README; coplanar and equal-extent precision are left out,
    as the generator's own near-coincidences (bosses sunk 0.3 and 0.32 mm) bound them."""
    from img2cadseq.cad.snap import part_size

    def pairs():
        for i in range(40):
            truth = generate_part(i)
            amp = 0.005 * part_size(truth)[0]
            yield truth, perturb_consistently(truth, lambda v, rng: v + amp * rng.choice((-1.0, 1.0)), seed=i)
    for kind, (tp, found, true) in _tally(pairs()).items():
        if found and kind not in ("coplanar", "extent"):
            assert tp / found >= 0.9, (kind, tp, found)
        if true:
            assert tp / true >= 0.8, (kind, tp, true)


@needs_deepcad
def test_snapping_real_deepcad_parts_keeps_them_valid():
    from img2cadseq.cad.validity import solid_problem
    for path in compilable_deepcad_files():
        program = read_deepcad_json(path)
        if solid_problem(program) is not None:
            continue
        snapped, report = snap_program(program, compile_timeout_s=None)
        assert report["valid"] in (True, None), (path.name, report)
        if report["snaps"]:
            assert solid_problem(snapped) is None, path.name
            assert relations(snapped, 1e-6)["parallel"] >= relations(program, 1e-9)["parallel"], path.name


def test_box_grid_rounds_to_a_hundredth_of_the_part_only_when_asked():
    a = _ext([loop_through([(0, 0), (40 * MM, 0), (40 * MM, 20 * MM), (0, 20 * MM)])], d=9.99 * MM)
    b = _ext([loop_through([(50 * MM, 0), (100 * MM, 0), (100 * MM, 20 * MM), (50 * MM, 20 * MM)])],
             d=10.01 * MM, op=Operation.JOIN)
    plain, _ = snap_program(CADProgram((a, b)), validate=False)
    boxed, report = snap_program(CADProgram((a, b)), validate=False, box_grid=True)
    assert report["round_grid"] == pytest.approx(1 * MM)  # 100 mm / 100
    assert plain.extrudes[0].extent.distance_one == pytest.approx(10 * MM, abs=1e-12)
    assert boxed.extrudes[0].extent.distance_one == boxed.extrudes[1].extent.distance_one == 0.01


# --- the design grid ---------------------------------------------------------------------

def test_design_grid_reads_metric_or_inch_from_the_values():
    from img2cadseq.cad.design_grid import INCH_STEPS_MM, METRIC_STEPS_MM, design_grid, exactly_on_grid
    assert design_grid([25.4, 6.35, 9.525, 3.175], 0.5) == ("inch", INCH_STEPS_MM)
    assert design_grid([20.0, 5.0, 12.5, 3.0], 0.5) == ("metric", METRIC_STEPS_MM)
    assert design_grid([20.03, 5.01, 12.49], 0.5)[0] == "metric"        # near the grid counts too
    assert design_grid([], 0.5)[0] == "metric"                           # a tie is metric
    assert exactly_on_grid([20.0, 7.123], METRIC_STEPS_MM) and not exactly_on_grid([20.02, 7.123], METRIC_STEPS_MM)


def test_an_exact_file_comes_back_unchanged_and_a_noisy_one_goes_to_the_grid():
    from shapes import plate_with_hole
    exact = plate_with_hole(w=0.06, h=0.04, t=0.008, r=0.006)   # metres: 60 x 40 x 8 mm, r 6 mm
    size_mm = part_size(exact)[1] * 1000.0
    snapped, report = snap_program(exact, size_mm=size_mm, validate=False)
    assert report["units"] == "metric, exact: nothing rounded" and snapped == exact
    # every length 0.2% off: radius 6.012, thickness 8.016 mm ... go back to 6 and 8
    noisy = perturb_consistently(exact, lambda v, rng: v * 1.002)
    snapped, report = snap_program(noisy, size_mm=part_size(noisy)[1] * 1000.0, validate=False)
    assert report["units"] == "metric"
    circle = [c for lp in snapped.extrudes[0].loops for c in lp.curves if isinstance(c, Circle)][0]
    assert circle.radius == pytest.approx(0.006, abs=1e-12)
    assert snapped.extrudes[0].extent.distance_one == pytest.approx(0.008, abs=1e-12)
    # a value farther from the grid than 0.5% of itself is left where it is
    far = perturb_consistently(exact, lambda v, rng: v * 1.03)
    snapped, _ = snap_program(far, size_mm=part_size(far)[1] * 1000.0, validate=False)
    circle = [c for lp in snapped.extrudes[0].loops for c in lp.curves if isinstance(c, Circle)][0]
    assert circle.radius == pytest.approx(0.006 * 1.03, abs=1e-12)


def test_cad_snap_rounds_a_deepcad_json_by_its_own_size(tmp_path):
    from shapes import plate_with_hole
    noisy = perturb_consistently(plate_with_hole(), lambda v, rng: v * 1.002)
    write_deepcad_json(noisy, tmp_path / "in.json")
    assert main(["cad", "snap", str(tmp_path / "in.json"), "-o", str(tmp_path / "out.json")]) == 0
    circle = [c for lp in read_deepcad_json(tmp_path / "out.json").extrudes[0].loops for c in lp.curves
              if isinstance(c, Circle)][0]
    assert circle.radius == pytest.approx(0.006, abs=1e-9)
    assert main(["cad", "snap", str(tmp_path / "in.json"), "-o", str(tmp_path / "kept.json"), "--no-round"]) == 0
    circle = [c for lp in read_deepcad_json(tmp_path / "kept.json").extrudes[0].loops for c in lp.curves
              if isinstance(c, Circle)][0]
    assert circle.radius == pytest.approx(0.006 * 1.002, abs=1e-9)
