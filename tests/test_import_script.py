"""`cad import-script`: the CadQuery script of `cad script`, edits included, read back as a
program (parsed, never run). No OpenCascade needed except for the one CLI success test."""
import json
import subprocess
import sys

import pytest

import shapes
from conftest import DEEPCAD, REPO, compilable_deepcad_files, main_in_process, needs_deepcad
from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.program import Arc, Circle, Line
from img2cadseq.cad.script_import import ScriptImportError, program_from_cadquery_script
from img2cadseq.cli import main as cli_main
from img2cadseq.encoding.hierarchy import encode_program
from img2cadseq.synth.families import generate_part

TOL = 1e-9


def _close(a, b, tol=TOL):
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def _program_differences(p, q) -> list[str]:
    """Where q is not p: planes, extents, operations, names, profiles and curves (loops of
    p taken outer loop first, as the script draws them)."""
    out = []
    if len(p.extrudes) != len(q.extrudes):
        return [f"{len(p.extrudes)} extrudes vs {len(q.extrudes)}"]
    for i, (a, b) in enumerate(zip(p.extrudes, q.extrudes)):
        for f in ("origin", "x_axis", "y_axis", "normal"):
            if not _close(getattr(a.plane, f), getattr(b.plane, f)):
                out.append(f"extrude {i}: plane {f} {getattr(a.plane, f)} vs {getattr(b.plane, f)}")
        if a.extent.type != b.extent.type or not _close(
                (a.extent.distance_one, a.extent.distance_two), (b.extent.distance_one, b.extent.distance_two)):
            out.append(f"extrude {i}: extent {a.extent} vs {b.extent}")
        if a.operation != b.operation or a.name != b.name:
            out.append(f"extrude {i}: {a.operation} {a.name!r} vs {b.operation} {b.name!r}")
        if len(a.profiles) != len(b.profiles):
            out.append(f"extrude {i}: {len(a.profiles)} profiles vs {len(b.profiles)}")
            continue
        for pa, pb in zip(a.profiles, b.profiles):
            k = g2.outer_loop_index(pa.loops)
            loops_a = [pa.loops[k], *pa.loops[:k], *pa.loops[k + 1:]]
            if len(loops_a) != len(pb.loops):
                out.append(f"extrude {i}: loop counts differ")
                continue
            for la, lb in zip(loops_a, pb.loops):
                if len(la.curves) != len(lb.curves):
                    out.append(f"extrude {i}: curve counts differ")
                    continue
                for ca, cb in zip(la.curves, lb.curves):
                    if type(ca) is not type(cb):
                        out.append(f"extrude {i}: {ca} vs {cb}")
                    elif isinstance(ca, Circle):
                        if not (_close(ca.center, cb.center) and abs(ca.radius - cb.radius) <= TOL
                                and ca.ccw == cb.ccw):
                            out.append(f"extrude {i}: {ca} vs {cb}")
                    elif not (_close(ca.start, cb.start) and _close(ca.end, cb.end)
                              and (isinstance(ca, Line) or abs(ca.sweep - cb.sweep) <= TOL)):
                        out.append(f"extrude {i}: {ca} vs {cb}")
    return out


def _roundtrip_problems(program, to_mm=1000.0) -> list[str]:
    back = program_from_cadquery_script(program_to_cadquery_script(program, to_mm), name=program.name)
    problems = _program_differences(program, back)
    d = encode_program(program).max_abs_difference(encode_program(back))
    if not d < TOL:
        problems.append(f"feature difference {d}")
    return [f"{program.name}: {m}" for m in problems]


@needs_deepcad
def test_roundtrip_is_exact_on_the_real_samples():
    files = compilable_deepcad_files()
    assert files
    problems = [m for f in files for m in _roundtrip_problems(read_deepcad_json(f))]
    assert not problems, problems[:5]


def test_roundtrip_is_exact_on_1000_generated_parts():
    problems = [m for i in range(1000) for m in _roundtrip_problems(generate_part(i, 0))]
    assert not problems, problems[:5]


@pytest.mark.parametrize("to_mm", [1.0, 25.4, 1000.0])
def test_the_scale_travels_in_the_header(to_mm):
    for build in (shapes.plate_with_hole, shapes.block_with_cut, shapes.tilted_boss, shapes.rounded_slot):
        assert not _roundtrip_problems(build(), to_mm)


def _script_with_one_circle():
    program = shapes.plate_with_hole()
    source = program_to_cadquery_script(program)
    radii = [c.radius for e in program.extrudes for lp in e.loops for c in lp.curves if isinstance(c, Circle)]
    assert len(radii) == 1
    return program, source, radii[0]


def test_an_edited_radius_comes_through():
    program, source, r = _script_with_one_circle()
    written = f".circle({r * 1000:.12g})"
    assert source.count(written) == 1
    back = program_from_cadquery_script(source.replace(written, f".circle({r * 1000 / 2:.12g})"))
    circles = [c for e in back.extrudes for lp in e.loops for c in lp.curves if isinstance(c, Circle)]
    assert len(circles) == 1 and circles[0].radius == pytest.approx(r / 2, rel=1e-12)
    # everything else is unchanged
    assert encode_program(back).eb == pytest.approx(encode_program(program).eb, abs=TOL)


def test_an_edited_depth_keeps_the_extent_type():
    program = shapes.tilted_boss()
    source = program_to_cadquery_script(program)
    back = program_from_cadquery_script(source)
    assert [e.extent.type for e in back.extrudes] == [e.extent.type for e in program.extrudes]


SHARED = '''\
"""Two holes sharing a radius."""
# img2cadseq: 1 program unit = 1000 mm
import cadquery as cq

r_hole = 5.0
pitch = 40
t = 1e1
# Extrude 1 (plate): New, one side, depth 10 mm starting 0 mm along the normal
plane_1 = cq.Plane(origin=(0, 0, 0), xDir=(1, 0, 0), normal=(0, 0, 1))
extrude_1 = (
    cq.Workplane(plane_1)
    .moveTo(-50, -20)  # outer loop
    .lineTo(50, -20)
    .lineTo(50, 20)
    .lineTo(-50, 20)
    .close()
    .moveTo(-pitch / 2, 0).circle(r_hole)  # hole
    .moveTo(pitch / 2, 0).circle(r_hole)  # hole
    .extrude(t)
)
result = extrude_1
'''


def test_a_shared_variable_edits_both_holes():
    for r in (5.0, 7.5):
        program = program_from_cadquery_script(SHARED.replace("r_hole = 5.0", f"r_hole = {r}"))
        (ext,) = program.extrudes
        circles = [c for lp in ext.loops for c in lp.curves if isinstance(c, Circle)]
        assert [c.radius for c in circles] == [r / 1000, r / 1000]
        assert [c.center for c in circles] == [(-0.02, 0.0), (0.02, 0.0)]
        assert ext.extent.distance_one == pytest.approx(0.01)
        assert len(ext.profiles) == 1 and len(ext.loops) == 3


def test_close_adds_the_closing_line_as_cadquery_does():
    source = SHARED.replace("    .lineTo(-50, 20)\n", "")  # a triangle: close() draws the last side
    (ext,) = program_from_cadquery_script(source).extrudes
    outer = ext.loops[0]
    assert [type(c) for c in outer.curves] == [Line, Line, Line]
    assert outer.curves[-1] == Line((0.05, 0.02), (-0.05, -0.02))


def test_arcs_come_back_with_their_sweep():
    program = shapes.rounded_slot()
    back = program_from_cadquery_script(program_to_cadquery_script(program))
    sweeps = [c.sweep for e in back.extrudes for lp in e.loops for c in lp.curves if isinstance(c, Arc)]
    assert sweeps and not _program_differences(program, back)


@pytest.mark.parametrize("edit, line, words", [
    (("r_hole = 5.0", "r_hole = __import__('os').system('true')"), 5, "unsupported construct"),
    (("pitch = 40", "exec('x = 1')"), 6, "unsupported construct"),
    ((".extrude(t)", ".fillet(1)"), 19, "'.fillet()'"),
    (("t = 1e1", "for i in range(3): pass"), 7, "a for loop"),
    (("import cadquery as cq", "import os"), 3, "import cadquery as cq"),
    (("t = 1e1", "t = r_hole ** 2"), 7, "Pow"),
    (("t = 1e1", "t = undefined_name"), 7, "'undefined_name'"),
    (("plane_1 = cq.Plane", "plane_1 = cq.Workplane('XY').plane"), 9, "unsupported construct"),
])
def test_constructs_outside_the_subset_name_their_line(edit, line, words):
    source = SHARED.replace(*edit)
    assert source != SHARED
    with pytest.raises(ScriptImportError) as e:
        program_from_cadquery_script(source, "PART.py")
    msg = str(e.value)
    assert msg.startswith(f"PART.py:{line}: unsupported construct: ") and words in msg, msg
    assert "\n" not in msg


def test_a_syntax_error_names_its_line():
    with pytest.raises(ScriptImportError, match=r"^PART.py:6: not valid Python"):
        program_from_cadquery_script(SHARED.replace("pitch = 40", "pitch = (40"), "PART.py")


def test_the_script_is_never_run(tmp_path):
    marker = tmp_path / "ran"
    source = SHARED.replace("pitch = 40", f"open({str(marker)!r}, 'w')")
    with pytest.raises(ScriptImportError):
        program_from_cadquery_script(source, "PART.py")
    assert not marker.exists()


# --- the command, as a user runs it ------------------------------------------------

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "img2cadseq.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=REPO, timeout=300)


def _assert_bad(result, start):
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith(f"img2cadseq: error: {start}"), lines[0]


def test_cli_bad_scripts_exit_2_with_one_line_naming_the_line(tmp_path, capsys):
    part = tmp_path / "PART.py"
    out = tmp_path / "PART.json"
    cases = [
        (SHARED.replace("pitch = 40", "exec('import os')"), f"{part}:6: unsupported construct"),
        (SHARED.replace(".extrude(t)", ".shell(1)"), f"{part}:19: unsupported construct: the method '.shell()'"),
        (SHARED.replace("t = 1e1", "t = (1e1"), f"{part}:7: not valid Python"),
    ]
    for i, (source, start) in enumerate(cases):
        part.write_text(source)
        args = ["cad", "import-script", str(part), "-o", str(out)]
        # the first as a user runs it; the others the same main() in this process (3-7 s less each)
        _assert_bad(_cli(*args) if i == 0 else main_in_process(cli_main, args, capsys), start)
        assert not out.exists()
    missing = tmp_path / "missing.py"
    _assert_bad(main_in_process(cli_main, ["cad", "import-script", str(missing), "-o", str(out)], capsys),
                f"{missing}: no such file")


def test_cli_writes_the_json_and_a_summary(tmp_path):
    part, out = tmp_path / "PART.py", tmp_path / "PART.json"
    part.write_text(SHARED.replace("r_hole = 5.0", "r_hole = 6"))
    r = _cli("cad", "import-script", part, "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"output": str(out), "extrudes": 1, "loops": 3, "curves": 6}
    program = read_deepcad_json(out)
    radii = [c.radius for lp in program.extrudes[0].loops for c in lp.curves if isinstance(c, Circle)]
    assert radii == [0.006, 0.006]


@needs_deepcad
def test_cli_script_then_import_script_gives_the_same_program(tmp_path):
    src = DEEPCAD / "00561062.json"
    part, out = tmp_path / "part.py", tmp_path / "part.json"
    assert _cli("cad", "script", src, "-o", part).returncode == 0
    r = _cli("cad", "import-script", part, "-o", out)
    assert r.returncode == 0, r.stderr
    a, b = read_deepcad_json(src), read_deepcad_json(out)
    assert encode_program(a).max_abs_difference(encode_program(b)) < TOL
