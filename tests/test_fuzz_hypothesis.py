"""Property-based fuzzing (issue 15): random and mutated DeepCAD JSON, token sequences,
decoder features and input files (images, point files, meshes) raise only the project's
typed errors, and never hang.

The strategies live in img2cadseq/testing/fuzzing.py, shared with jobs/fuzz_inputs.py (which
runs thousands of cases and counts them); here a few hundred, derandomized so that CI
draws the same cases every run. Cases that run OpenCascade go through an IsolatedWorker
whose timeout is the per-case limit; the others run here under hypothesis' deadline.
Mutating the real DeepCAD samples replaces the earlier tests/test_fuzz_inputs.py.
"""
import importlib.util
import json
import subprocess
import sys
from datetime import timedelta

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import REPO, deepcad_files, needs_deepcad, script_in_process
from img2cadseq.isolated import IsolatedWorker
from img2cadseq.testing import fuzzing

pytestmark = pytest.mark.slow

CASE_TIMEOUT_S = 60.0  # one OpenCascade case; generous, the box is shared
HERE = settings(derandomize=True, database=None, deadline=timedelta(seconds=10),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
IN_WORKER = settings(HERE, deadline=None)  # the worker's timeout is the per-case limit


@pytest.fixture(scope="module")
def worker():
    w = IsolatedWorker(preload=("img2cadseq.testing.fuzzing", "img2cadseq.cad.kernel"))
    w.warm_up()
    yield w
    w.close()


@pytest.fixture(scope="module")
def tokenizers():
    """Loaded before the cases, so that no case's time includes the loading."""
    return [fuzzing.tokenizer(e) for e in fuzzing.ENCODINGS]


def assert_typed(result: dict) -> None:
    assert result["status"] in ("ok", "typed"), fuzzing.describe(result)


def in_worker(worker, target: str, case) -> None:
    assert_typed(fuzzing.check(target, case, worker, CASE_TIMEOUT_S))


# --- DeepCAD JSON -> program -> solid ------------------------------------------------------

@pytest.mark.timeout(300)
@settings(IN_WORKER, max_examples=40)
@given(doc=fuzzing.random_json_documents())
def test_random_json_is_refused_with_a_cad_error(worker, doc):
    in_worker(worker, "deepcad", doc)


@pytest.mark.timeout(300)
@settings(IN_WORKER, max_examples=80)
@given(doc=fuzzing.deepcad_like_documents())
def test_random_geometry_compiles_or_raises_a_cad_error(worker, doc):
    in_worker(worker, "deepcad", doc)


@pytest.mark.timeout(300)
@settings(IN_WORKER, max_examples=60)
@given(doc=fuzzing.mutated_documents(fuzzing.synthetic_documents()))
def test_mutated_generated_parts_compile_or_raise_a_cad_error(worker, doc):
    in_worker(worker, "deepcad", doc)


@needs_deepcad
@pytest.mark.timeout(300)
@settings(IN_WORKER, max_examples=80)
@given(doc=st.deferred(lambda: fuzzing.mutated_documents(fuzzing.read_documents(deepcad_files()))))
def test_mutated_real_deepcad_files_compile_or_raise_a_cad_error(worker, doc):
    in_worker(worker, "deepcad", doc)


def test_a_case_past_its_time_limit_is_a_hang(worker):
    result = fuzzing.check("deepcad", fuzzing.synthetic_documents()[0], worker, timeout=1e-3)
    assert result["status"] == "hang", result


# --- token sequences and features -> both decoders -----------------------------------------

@pytest.mark.timeout(180)
@settings(HERE, max_examples=120)
@given(case=fuzzing.token_cases())
def test_random_token_sequences_decode_or_raise_typed_errors(tokenizers, case):
    assert_typed(fuzzing.run_case("tokens", case))


@pytest.mark.timeout(180)
@settings(HERE, max_examples=150)
@given(case=fuzzing.feature_cases())
def test_random_features_decode_or_raise_cad_errors(case):
    assert_typed(fuzzing.run_case("features", case))


# --- input files -> the reconstructor's checks ---------------------------------------------

@pytest.mark.timeout(120)
@settings(HERE, max_examples=80)
@given(case=fuzzing.input_cases("image"))
def test_random_images_load_or_raise_input_error(case):
    assert_typed(fuzzing.run_case("inputs", case))


@pytest.mark.timeout(120)
@settings(HERE, max_examples=80)
@given(case=fuzzing.input_cases("points"))
def test_random_point_files_load_or_raise_input_error(case):
    assert_typed(fuzzing.run_case("inputs", case))


@pytest.mark.timeout(120)
@settings(IN_WORKER, max_examples=80)
@given(case=fuzzing.input_cases("scan"))
def test_random_mesh_files_load_or_raise_input_error(worker, case):
    # in the worker: pymeshlab's readers are C++, a crash or a hang there costs one case
    in_worker(worker, "inputs", case)


# --- the fuzzing job -----------------------------------------------------------------------

def fuzz_job(*args, timeout=300):
    return subprocess.run([sys.executable, str(REPO / "jobs" / "fuzz_inputs.py"), *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.timeout(320)
def test_fuzz_job_counts_cases_and_writes_a_summary(tmp_path):
    r = fuzz_job("--cases", "4", "--targets", "features,inputs", "--out", str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["passed"] and set(summary["targets"]) == {"features", "inputs"}
    for t in summary["targets"].values():
        assert t["cases"] == 4 and t["ok"] + sum(t["typed"].values()) == 4 and t["hangs"] == 0
    assert "features" in r.stdout and "passed" in r.stdout


@pytest.mark.timeout(320)
def test_fuzz_job_counts_a_case_past_the_time_limit_as_a_hang(worker):
    spec = importlib.util.spec_from_file_location("fuzz_inputs", REPO / "jobs" / "fuzz_inputs.py")
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    # no compile of a whole part finishes in a millisecond
    tally = job.fuzz_target("deepcad", st.just(fuzzing.synthetic_documents()[0]), 2, 0, worker, 1e-3)
    assert tally.cases >= 1 and tally.hangs == tally.cases and not tally.untyped
    assert tally.to_dict()["examples"]["hang"][0]["outcome"]["status"] == "hang"


@pytest.mark.parametrize("args", [["--cases", "0"], ["--cases", "x"], ["--targets", "nope"], ["--bogus"],
                                  ["--time-limit", "-1"]])
def test_fuzz_job_refuses_bad_options_with_one_line(args, capsys):
    # the first as a user runs it; the others the same script in this process (a Python start costs 3-7 s)
    if args == ["--cases", "0"]:
        r = fuzz_job(*args, timeout=60)
    else:
        r = script_in_process(REPO / "jobs" / "fuzz_inputs.py", args, capsys)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_fuzzing_imports_without_hypothesis():
    """hypothesis is a dev dependency: the fuzzing module (what an IsolatedWorker preloads)
    imports it only where a strategy is built."""
    code = ("import sys; import img2cadseq.testing.fuzzing; "
            "assert 'hypothesis' not in sys.modules, sorted(m for m in sys.modules if m.startswith('hypothesis'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def test_fuzz_job_without_hypothesis_helps_and_says_what_is_missing(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "hypothesis", None)  # an import of it raises ImportError
    r = script_in_process(REPO / "jobs" / "fuzz_inputs.py", ["--help"], capsys)
    assert r.returncode == 0 and "--cases" in r.stdout, r.stderr
    r = script_in_process(REPO / "jobs" / "fuzz_inputs.py", ["--cases", "2", "--targets", "features"], capsys)
    assert r.returncode == 2 and "hypothesis is not installed" in r.stderr, r.stderr
