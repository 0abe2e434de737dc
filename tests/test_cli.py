"""The `img2cadseq cad ...` commands, run as a user would (a subprocess)."""
import json
import subprocess
import sys

import pytest

from conftest import DEEPCAD, REPO, needs_abc, needs_deepcad, ABC


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "img2cadseq.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd or REPO, timeout=300)


def assert_bad_input(result, words):
    assert result.returncode == 2, result.stderr
    assert words in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


@needs_deepcad
def test_compile_info_roundtrip_script(tmp_path):
    src = DEEPCAD / "00561062.json"
    step = tmp_path / "part.step"
    r = run("cad", "compile", src, "-o", step)
    assert r.returncode == 0, r.stderr
    r = run("cad", "info", step, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert set(info) == {"valid", "solids", "faces", "hanging_faces", "face_types", "volume", "bbox"}
    assert info["valid"] and info["solids"] == 1 and info["hanging_faces"] == 0
    from_json = json.loads(run("cad", "info", src, "--json").stdout)
    assert from_json["volume"] == pytest.approx(info["volume"], rel=1e-6)  # mm^3 both ways
    recorded = json.loads(src.read_text())["properties"]["bounding_box"]
    assert info["bbox"][1][0] == pytest.approx(recorded["max_point"]["x"] * 1000, abs=1e-3)

    r = run("cad", "roundtrip", src, "--json")
    assert r.returncode == 0, r.stderr
    rt = json.loads(r.stdout)
    assert rt["max_feature_error"] < 1e-9 and rt["volume_rel_error"] < 1e-6 and rt["bbox_rel_error"] < 1e-6

    script = tmp_path / "part.py"
    assert run("cad", "script", src, "-o", script).returncode == 0
    check = subprocess.run([sys.executable, "-c", f"exec(open({str(script)!r}).read()); "
                            "print(result.val().Volume())"], capture_output=True, text=True, timeout=300)
    assert float(check.stdout) == pytest.approx(info["volume"], rel=1e-6)


@needs_deepcad
def test_compile_normalized_fits_the_cube(tmp_path):
    step = tmp_path / "n.step"
    assert run("cad", "compile", DEEPCAD / "00000016.json", "-o", step, "--normalize").returncode == 0
    bbox = json.loads(run("cad", "info", step, "--json").stdout)["bbox"]
    assert max(abs(v) for c in bbox for v in c) == pytest.approx(750.0, rel=1e-6)  # 0.75 "m" in mm


@needs_deepcad
def test_empty_profile_file_exits_2_naming_the_feature(tmp_path):
    assert_bad_input(run("cad", "compile", DEEPCAD / "00000073.json", "-o", tmp_path / "x.step"), "Extrude 1")
    assert_bad_input(run("cad", "info", DEEPCAD / "00000175.json", "--json"), "has no profiles")


def test_bad_inputs_exit_2_with_one_line(tmp_path):
    assert_bad_input(run("cad", "info", tmp_path / "missing.step"), "no such file")
    junk = tmp_path / "junk.json"
    junk.write_text("[1, 2")
    assert_bad_input(run("cad", "roundtrip", junk), "not valid JSON")
    fake_step = tmp_path / "fake.step"
    fake_step.write_text("hello")
    assert_bad_input(run("cad", "info", fake_step), "not a readable STEP")
    assert_bad_input(run("cad", "info", tmp_path / "part.obj"), "expected a .step")
    assert_bad_input(run("cad", "synth", "--n", "0", "-o", tmp_path / "s"), "--n")


@needs_deepcad
def test_bad_output_path_exits_2(tmp_path):
    assert_bad_input(run("cad", "compile", DEEPCAD / "00000007.json", "-o", tmp_path / "no" / "dir" / "x.step"),
                     "no such directory")
    assert_bad_input(run("cad", "compile", DEEPCAD / "00000007.json", "-o", tmp_path / "x.igs"), "must end")


@needs_abc
def test_info_on_abc_step():
    r = run("cad", "info", next(ABC.glob("*.step")), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["faces"] > 0


def test_synth_writes_json_step_and_summary(tmp_path):
    out = tmp_path / "parts"
    r = run("cad", "synth", "--n", "12", "--seed", "7", "-o", out, "--quiet")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 12 and summary["written"] == 12 and summary["valid_single_solid"] >= 11
    steps, jsons = sorted(out.glob("*.step")), sorted(out.glob("*.json"))
    assert len(steps) == 12 and len(jsons) == 13  # + summary.json
    info = json.loads(run("cad", "info", steps[0], "--json").stdout)
    again = json.loads(run("cad", "info", out / (steps[0].stem + ".json"), "--json").stdout)
    assert info["volume"] == pytest.approx(again["volume"], rel=1e-6)
    assert 1.0 < max(b - a for a, b in zip(*info["bbox"])) < 400.0  # real part sizes, in mm
