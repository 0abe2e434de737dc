"""Shared fixtures. Real DeepCAD/ABC samples are read from ../shared/data beside the
clone (or $IMG2CADSEQ_SHARED_DATA); tests that need them skip with a reason without."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("IMG2CADSEQ_SHARED_DATA", REPO.parent / "shared" / "data"))
DEEPCAD = SHARED_DATA / "deepcad"
ABC = SHARED_DATA / "abc"

# Ray Train's controller polls its workers every RAY_TRAIN_HEALTH_CHECK_INTERVAL_S (2 s by
# default), and a run's start, reports and end each wait for a poll: a tiny training stage
# on 2 CPUs takes about 20 s of which 4 s are these waits. Set before any Ray instance starts
# (the tests' own and the jobs' they run), so every Ray process inherits it.
os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.25")
# Ray's metrics agent and usage reporting: no test reads them, and on an idle instance they took
# a third of its background CPU (0.18 -> 0.12 of a CPU, measured), seconds of every Ray minute.
os.environ.setdefault("RAY_enable_metrics_collection", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

# Files with an extrude that names no profile (see shared/data/README.md).
EMPTY_PROFILE_FILES = {"00000073", "00000175"}
# Its properties.bounding_box (0.61 x 0.61 x 0.020 m, below z=0) matches no geometry in the
# file: both sketches span 0.34 x 0.48 m and its only extrude goes 0.03175 m up.
BBOX_MISMATCH_FILES = {"00950156"}


def deepcad_files() -> list[Path]:
    if not DEEPCAD.is_dir():
        return []
    return sorted(p for p in DEEPCAD.glob("*.json") if p.name != "train_val_test_split.json")


def compilable_deepcad_files() -> list[Path]:
    return [p for p in deepcad_files() if p.stem not in EMPTY_PROFILE_FILES]


needs_deepcad = pytest.mark.skipif(not DEEPCAD.is_dir(), reason=f"real DeepCAD samples not found at {DEEPCAD}")
needs_abc = pytest.mark.skipif(not ABC.is_dir(), reason=f"real ABC samples not found at {ABC}")


def start_private_ray(port: int) -> None:
    """The tests' private local Ray instance (2 CPUs), with its dashboard on `port` (Ray
    Train's State API queries need one: pin them to it, ray_session.state_api_pinned)."""
    import ray
    ray.init(address="local", num_cpus=2, include_dashboard=True, dashboard_host="127.0.0.1",
             dashboard_port=port, log_to_driver=False)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (`make test TEST_WORKERS=2`: -n 2 --dist loadgroup) each module
    runs on one worker, so its module fixtures are built once, and every module with a
    test of the tiny demo run (`demo_run`, minutes to build) runs on the same worker, so
    the run is built once per test run. The other worker meanwhile runs the other modules; each
    worker that needs Ray starts its own private instance (`ray_local`)."""
    demo_modules = {item.module.__name__ for item in items if "demo_run" in item.fixturenames}
    for item in items:
        name = item.module.__name__
        item.add_marker(pytest.mark.xdist_group("demo_run" if name in demo_modules else name))


@pytest.fixture(scope="session")
def ray_local():
    """One private local Ray instance for the tests that need Ray (tests/test_multinode.py,
    which needs a cluster of its own, ends it and starts it again)."""
    import ray

    from img2cadseq.ray_session import free_port, state_api_pinned
    port = free_port()
    with state_api_pinned(port):
        start_private_ray(port)
        yield ray
        ray.shutdown()


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models are overhead-bound: one thread is faster and immune to a busy 2-CPU box
    (use with `pytestmark = pytest.mark.usefixtures("one_thread")`)."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """The main job on a tiny config (6 parts, tiny profile): a trained run folder, shared
    by the tests of the job itself and of the serving endpoint. -> (run folder, process).

    The job runs in one Ray instance that every stage uses as it is (tests/one_ray_instance.py;
    on its own each stage starts one: 13 in all), and scores the evaluation on 1,000 points
    per shape, not 10,000 (no test reads those values beyond their ranges)."""
    import sys
    reuse = os.environ.get("IMG2CADSEQ_TEST_DEMO_RUN")  # a folder this same command made, to iterate on tests
    if reuse and (Path(reuse) / "job.stdout").is_file():
        return Path(reuse), subprocess.CompletedProcess([], 0, (Path(reuse) / "job.stdout").read_text(), "")
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sys.executable, str(REPO / "tests" / "one_ray_instance.py"), str(REPO / "jobs" / "run_all.py"),
                        "--out", str(out), "--n", "6", "--families", "all", "--profile", "tiny", "--max-steps", "0",
                        "--ablation", "--samples", "3", "--examples", "2", "--candidates", "3",
                        "--eval-models", "0", "--eval-points", "1000"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    (out / "job.stdout").write_text(r.stdout)  # for IMG2CADSEQ_TEST_DEMO_RUN
    return out, r


def in_spawned_pool(fn, items: list, workers: int = 2) -> list:
    """fn(chunk) for `workers` chunks of `items` in as many spawned processes (never forked:
    forking after OpenCascade deadlocks, docs/perf-notes), the results flattened in order:
    the 2 CPUs for a test's thousand compiles. fn must be importable (a module's function)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    size = -(-len(items) // workers)
    chunks = [items[a:a + size] for a in range(0, len(items), size)]
    with ProcessPoolExecutor(len(chunks), mp_context=multiprocessing.get_context("spawn")) as pool:
        return [r for part in pool.map(fn, chunks) for r in part]


def compile_infos(programs: list) -> list:
    """solid_info(compile_program(p)) or the CADError compiling p raised, for each p."""
    from img2cadseq.cad import kernel
    from img2cadseq.cad.errors import CADError
    out = []
    for program in programs:
        try:
            out.append(kernel.solid_info(kernel.compile_program(program)))
        except CADError as e:
            out.append(e)
    return out


@pytest.fixture(scope="session")
def seed0_parts():
    """The 1,000 generated parts of seed 0, each with solid_info(compile_program(part)) or
    the CADError compiling it raised: compiled once a session (in two processes) for the tests
    that need the same parts compiled (test_synth's validity rate and sample,
    test_roundtrip_synth's originals). -> [(program, SolidInfo | CADError)]."""
    from img2cadseq.synth import families
    programs = families.generate(1000, seed=0)
    return list(zip(programs, in_spawned_pool(compile_infos, programs)))


def main_in_process(main, argv: list[str], capsys) -> subprocess.CompletedProcess:
    """`main(argv)` of a command in this process, as `python -m ...` would run it: its exit
    status (a SystemExit's, as the interpreter would report it) with what it wrote to
    stdout and stderr. For the many bad-input checks of a command's message and exit
    status, beside at least one true subprocess run of it: each Python start imports torch,
    Ray and peft (3-7 s on 2 CPUs)."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): printed to stderr, status 1
        err, code = err + f"{code}\n", 1
    return subprocess.CompletedProcess(argv, code, out, err)


def script_in_process(script, args: list[str], capsys) -> subprocess.CompletedProcess:
    """`python SCRIPT ARGS...` in this process (runpy, sys.argv set): main_in_process for a
    job script, its own code included."""
    import runpy
    import sys
    before = sys.argv
    sys.argv = [str(script), *map(str, args)]
    try:
        return main_in_process(lambda _: runpy.run_path(str(script), run_name="__main__"), list(args), capsys)
    finally:
        sys.argv = before
