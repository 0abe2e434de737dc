"""Per-model time limits where OpenCascade can hang: the reconstructor's candidate
compile and the evaluation's compile tasks run each model in an isolated child process;
a program that really hangs (kernel.HANG_FOR_TESTS, the compile step's test hook) is an
invalid candidate or an error row with reason "time limit", its child is replaced, and the
next model goes on."""
import dataclasses
import subprocess
import sys
import time

import pytest

from conftest import main_in_process
from img2cadseq.cad.kernel import HANG_FOR_TESTS
from img2cadseq.eval.tasks import pair_metrics, pair_metrics_limited, shape_cloud_limited
from img2cadseq.isolated import process_worker
from img2cadseq.pipeline.chain import CandidateSampler
from img2cadseq.pipeline.options import ReconstructOptions
from shapes import box, cylinder

pytestmark = pytest.mark.timeout(300)


def _hanging(program):
    return dataclasses.replace(program, name=HANG_FOR_TESTS)


@pytest.fixture(scope="module")
def warm_worker():
    worker = process_worker()
    worker.warm_up()
    return worker


def test_a_hanging_candidate_is_invalid_with_reason_timeout_and_the_next_one_compiles(warm_worker):
    short = CandidateSampler(None, None, ReconstructOptions(compile_timeout_s=3.0))
    long = CandidateSampler(None, None, ReconstructOptions(compile_timeout_s=120.0))  # its call starts the replacement child
    restarts = warm_worker.restarts
    t0 = time.monotonic()
    hung = short.evaluate(0, [1, 2], _hanging(box()), None, seed=0)
    assert time.monotonic() - t0 < 30
    assert not hung.valid and hung.reason.startswith("time limit: candidate 0:") and hung.program is not None
    assert warm_worker.restarts == restarts + 1  # the stuck child was killed
    ok = long.evaluate(1, [3], box(), None, seed=0)
    assert ok.valid and ok.faces == 6 and ok.shape is None  # checked in the child
    assert ok.solid() is not None  # compiled here on first use
    ranked = CandidateSampler.rank([hung, ok])
    assert [c.sample for c in ranked] == [1, 0]


def test_the_evaluations_pair_task_gives_a_timeout_row_and_goes_on(warm_worker):
    row = pair_metrics_limited(_hanging(box()), box(), n_points=256, seed=0, timeout_s=3.0)
    assert row["error"].startswith("time limit:") and "metrics" not in row
    row = pair_metrics_limited(box(), cylinder(), n_points=256, seed=0, timeout_s=120.0)
    assert row["metrics"] == pair_metrics(box(), cylinder(), n_points=256, seed=0)["metrics"]  # as in-process
    cloud = shape_cloud_limited(_hanging(cylinder()), 128, seed=0, timeout_s=3.0)
    assert not cloud["valid"] and cloud["error"].startswith("time limit:")
    assert shape_cloud_limited(cylinder(), 128, seed=0, timeout_s=120.0)["valid"]


def test_a_decode_failure_reaches_the_row_with_its_own_reason(warm_worker):
    from img2cadseq.cad.errors import EmptyProfileError
    row = pair_metrics_limited(EmptyProfileError("Extrude 1"), box(), n_points=256, seed=0, timeout_s=120.0)
    assert row["error"].startswith("empty profile:") and "Extrude 1" in row["error"]


def test_timeouts_on_ray_workers(ray_local):
    """The same through Ray tasks, as the evaluation submits them: each worker's own child."""
    remote = ray_local.remote(num_cpus=1, max_retries=0)(pair_metrics_limited)
    rows = ray_local.get([remote.remote(_hanging(box()), box(), 128, 0, 0, 20.0),
                          remote.remote(cylinder(), cylinder(), 128, 0, 0, 120.0)])
    assert rows[0]["error"].startswith("time limit:")
    assert "metrics" in rows[1]


def test_reconstruct_refuses_a_non_positive_compile_timeout(tmp_path, capsys):
    from img2cadseq.cli import main
    (tmp_path / "c.xyz").write_text("0 0 0\n1 0 0\n0 1 0\n")
    # `img2cadseq reconstruct` in this process (a Python start costs 3-7 s; tests/test_run_all.py runs it as a user does)
    r = main_in_process(main, ["reconstruct", "--points", str(tmp_path / "c.xyz"), "-o", str(tmp_path / "o.step"),
                               "--compile-timeout", "0"], capsys)
    assert r.returncode == 2 and r.stderr.strip() == \
        "img2cadseq: error: --compile-timeout must be a positive number of seconds"


_UNGUARDED_SCRIPT = """
from img2cadseq.isolated import IsolatedWorker
import os
w = IsolatedWorker()
print("child", w.call("os:getpid", timeout=60) != os.getpid())
"""


def test_a_script_without_a_main_guard_can_use_a_worker(tmp_path):
    """The child is a fresh interpreter: a user's script is not run again inside it (as
    multiprocessing's spawn would), so it needs no `if __name__ == "__main__"`."""
    script = tmp_path / "user_script.py"
    script.write_text(_UNGUARDED_SCRIPT)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["child True"]  # printed once: the script ran once


def test_a_call_that_balloons_fails_in_the_child_and_the_worker_goes_on():
    from img2cadseq.isolated import IsolatedWorker, WorkerError
    worker = IsolatedWorker(memory_limit_bytes=2 * 1024 ** 3)
    try:
        with pytest.raises(WorkerError) as e:
            worker.call("builtins:bytearray", 4 * 1024 ** 3, timeout=60)
        assert e.value.type_name == "MemoryError"
        assert worker.call("builtins:len", [1, 2, 3], timeout=60) == 3
    finally:
        worker.close()


def test_the_child_dies_with_its_parent(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text("from img2cadseq.isolated import IsolatedWorker\nimport time\n"
                      "w = IsolatedWorker()\nprint(w.call('os:getpid', timeout=60), flush=True)\ntime.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    proc.kill()
    proc.wait(30)
    deadline = time.time() + 30
    while time.time() < deadline and _running(child):
        time.sleep(0.1)
    assert not _running(child)


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False
