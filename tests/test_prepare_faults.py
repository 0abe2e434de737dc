"""Faults of the prepare job, made for real (no mocks of Ray or OpenCascade): a model that
hangs, a worker that dies on every try of a shard, a writer SIGKILLed mid-write, a full
disk. The goal each time: nothing that was finished is lost, and a rerun finishes."""
import json
import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
from conftest import REPO, script_in_process

from img2cadseq.config import PrepareConfig, RecordConfig
from img2cadseq.data.datasets import PreparedDataset
from img2cadseq.data.prepare import prepare
from img2cadseq.data.shard_work import marker_path
from img2cadseq.data.shards import ShardFile, temporary_leftovers
from img2cadseq.data.sources import list_items

SMALL = RecordConfig(n_points=512, n_views=2, image_size=64)
SMALL_ARGS = ["--points", "512", "--views", "2", "--image-size", "64"]


def synth_shards(n: int, size: int = 4) -> list[list[str]]:
    """The model ids of each shard of a synth job (the plan sorts the items by id)."""
    ids = [i["id"] for i in list_items("synth", None, n, 0)]
    return [ids[a:a + size] for a in range(0, n, size)]


def config(tmp_path, **kw):
    return PrepareConfig(output=str(tmp_path / "out"), record=SMALL, **kw)


def shard_stamps(out) -> dict:
    return {p.name: p.stat().st_mtime_ns for p in sorted((out / "shards").glob("*.parquet"))}


def all_records(out, n_points: int = SMALL.n_points) -> list[str]:
    """Every model of the folder, read back row by row through the project's reader."""
    ds = PreparedDataset(out)
    ids = []
    for file, row, model_id in ds.index:
        got = ShardFile(out / file).row(row, ["id", "points"])
        assert got["id"] == model_id and got["points"].shape == (n_points, 3)
        ids.append(model_id)
    return ids


def finished_shards_are_whole(out, n_shards: int, temporaries: bool = False) -> list[int]:
    """Each shard with a marker is complete and readable; one without has no file under
    its name (and no temporary left, unless `temporaries`: a writer the stopped job
    killed mid-write). Returns the unfinished shards."""
    unfinished = []
    for k in range(n_shards):
        marker = marker_path(out, k)
        shard = out / "shards" / f"shard-{k:05d}.parquet"
        if marker.is_file():
            done = json.loads(marker.read_text())
            assert ShardFile(shard).column("id") == done["ids"] if done["file"] else not shard.exists()
        else:
            unfinished.append(k)
            assert not shard.exists()
            assert temporaries or not temporary_leftovers(out / "shards", shard.name)
    return unfinished


def _processes_with(env_entry: bytes) -> list[int]:
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                if env_entry in f.read().split(b"\0"):
                    pids.append(int(pid))
        except OSError:
            continue
    return pids


@pytest.mark.slow
def test_a_model_that_hangs_becomes_a_timeout_row_and_the_shard_goes_on(tmp_path, ray_local, monkeypatch):
    """The compile of one model really hangs (records.py's test hook sleeps for good): it
    is killed after model_timeout_s with the child that ran it, its shard's other models
    are built by a fresh child, and no process is left behind."""
    shards = synth_shards(8)
    hung = shards[0][1]
    monkeypatch.setenv("IMG2CADSEQ_TEST_HANG_IDS", hung)
    cfg = config(tmp_path, source="synth", synth_n=8, shard_size=4)
    cfg.resources.model_timeout_s = 5
    lines = []
    t0 = time.perf_counter()
    manifest = prepare(cfg, log=lines.append)
    assert time.perf_counter() - t0 < 120
    out = tmp_path / "out"
    assert manifest["counts"]["records"] == 7 and manifest["counts"]["failed"] == 1
    assert manifest["failures_by_reason"] == {"Timeout": 1}
    [error] = pq.read_table(out / "errors.parquet").to_pylist()
    assert error["id"] == hung and error["error_type"] == "Timeout"
    assert error["reason"].startswith("no record in 5 s")
    # the rest of the hung model's shard went on, in a fresh child
    assert json.loads(marker_path(out, 0).read_text())["ids"] == [i for i in shards[0] if i != hung]
    assert sorted(all_records(out)) == sorted(i for shard in shards for i in shard if i != hung)
    # the stuck child was killed, and the job's other children went with their workers
    entry = f"IMG2CADSEQ_TEST_HANG_IDS={hung}".encode()
    deadline = time.time() + 30
    while _processes_with(entry) and time.time() < deadline:
        time.sleep(0.5)
    assert not _processes_with(entry)


def test_the_model_timeout_is_validated(tmp_path, capsys):
    from img2cadseq.config import ConfigError
    for bad in (0, -1, float("nan"), float("inf"), "60", True):
        cfg = config(tmp_path, source="synth", synth_n=1)
        cfg.resources.model_timeout_s = bad
        with pytest.raises(ConfigError, match="model_timeout_s must be a positive number"):
            prepare(cfg, log=lambda m: None)
    # the job script in this process (a Python start costs 3-7 s; tests/test_prepare.py runs it as a user does)
    proc = script_in_process(REPO / "jobs" / "prepare_data.py", ["--model-timeout", "0", "-o", str(tmp_path / "o")],
                             capsys)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0
    assert "model_timeout_s must be a positive number" in proc.stderr


@pytest.mark.slow
def test_a_shard_whose_worker_dies_on_every_retry_is_left_for_the_rerun(tmp_path, ray_local, monkeypatch, capfd):
    """Ray Data's retries-exhausted path: the worker SIGKILLs itself whenever it starts
    shard 1 (every try). The job ends, with error rows for that shard and one line saying
    so (exit 1); the other shards are finished, and the rerun builds the rest alone."""
    from img2cadseq.cli import main
    monkeypatch.setenv("IMG2CADSEQ_TEST_KILL_SHARD", "1")
    out = tmp_path / "out"
    args = ["data", "prepare", "--source", "synth", "--n", "12", "--shard-size", "4", *SMALL_ARGS, "-o", str(out)]
    capfd.readouterr()
    assert main(args) == 1
    err = capfd.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    [error] = [line for line in lines if line.startswith("img2cadseq: error: ")]
    assert "did not finish" in error and "rerun the same command to resume" in error
    assert any("shard     1 lost" in line for line in lines)
    manifest = json.loads((out / "manifest.json").read_text())
    unfinished = finished_shards_are_whole(out, 3)
    assert 1 in unfinished
    assert manifest["failures_by_reason"] == {"ShardNotFinished": 4 * len(unfinished)}
    assert manifest["counts"]["records"] == 4 * (3 - len(unfinished))
    errors = pq.read_table(out / "errors.parquet").to_pylist()
    assert {e["id"] for e in errors} == {i for k in unfinished for i in synth_shards(12)[k]}
    kept = shard_stamps(out)

    monkeypatch.delenv("IMG2CADSEQ_TEST_KILL_SHARD")
    assert main(args) == 0
    err = capfd.readouterr().err
    assert f"{3 - len(unfinished)} already done, {len(unfinished)} to build" in err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["records"] == 12 and manifest["counts"]["failed"] == 0
    assert {k: v for k, v in shard_stamps(out).items() if k in kept} == kept  # finished shards untouched
    assert sorted(all_records(out)) == sorted(i for shard in synth_shards(12) for i in shard)


_WRITER = """
import sys
from pathlib import Path
import numpy as np
from img2cadseq.config import RecordConfig
from img2cadseq.data.shards import array_shapes, write_shard
cfg = RecordConfig(n_points=512, n_views=2, image_size=64)
rng = np.random.default_rng(0)
def noise(shape, dtype):
    shape = tuple(7 if s == -1 else s for s in shape)
    return (rng.integers(0, 255, shape) if dtype in ("uint8", "int8", "int32") else rng.random(shape)).astype(dtype)
template = {name: noise(shape, dtype) for name, (shape, dtype) in array_shapes(cfg).items()}
rows = [dict(template, id=f"big_{i:05d}", source="synth", split="train", tier="", program_json="{}",
             scale=1.0, n_faces=7) for i in range(int(sys.argv[2]))]
print("writing", flush=True)
write_shard(rows, Path(sys.argv[1]), cfg)
print("written", flush=True)
"""


@pytest.mark.slow
def test_a_shard_writer_killed_mid_write_leaves_no_shard_a_reader_would_take(tmp_path, ray_local, monkeypatch):
    """SIGKILL a process while it writes a large shard (a few MB of incompressible rows,
    one row group each) with the job's own writer: no file under the shard's name, only a
    hidden .tmp that is not a whole parquet file; readers never see it, and the rerun
    removes it and builds that shard again."""
    cfg = config(tmp_path, source="synth", synth_n=12, shard_size=4)
    cfg.resources.executor = "actors"  # a dead worker's shard is not retried: left unfinished at once
    monkeypatch.setenv("IMG2CADSEQ_TEST_KILL_SHARD", "1")
    assert prepare(cfg, log=lambda m: None)["failures_by_reason"] == {"ShardNotFinished": 4}
    monkeypatch.delenv("IMG2CADSEQ_TEST_KILL_SHARD")
    out = tmp_path / "out"
    shards = out / "shards"
    shard1 = shards / "shard-00001.parquet"
    assert not marker_path(out, 1).exists() and not shard1.exists()
    kept = shard_stamps(out)

    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(shard1), "3000"], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    assert writer.stdout.readline().strip() == "writing"
    deadline = time.time() + 60
    while time.time() < deadline:  # mid-write: its temporary holds some MB of row groups, not all
        tmps = temporary_leftovers(shards, shard1.name)
        if tmps and tmps[0].stat().st_size > 2_000_000:
            break
        time.sleep(0.01)
    writer.send_signal(signal.SIGKILL)
    writer.wait(30)
    assert writer.returncode == -signal.SIGKILL
    [tmp] = temporary_leftovers(shards, shard1.name)
    assert not shard1.exists()
    assert tmp.name.startswith(".") and tmp.suffix == ".tmp" and tmp.stat().st_size > 2_000_000
    with pytest.raises(Exception, match="[Pp]arquet"):
        pq.ParquetFile(tmp)  # really cut off mid-write: no footer
    # readers: the folder's manifest names whole files only, and a *.parquet glob skips the .tmp
    assert sorted(all_records(out)) == sorted(synth_shards(12)[0] + synth_shards(12)[2])
    assert sorted(p.name for p in shards.glob("*.parquet")) == ["shard-00000.parquet", "shard-00002.parquet"]
    for p in shards.glob("*.parquet"):
        pq.read_table(p)

    lines = []
    manifest = prepare(cfg, log=lines.append)
    assert "2 already done, 1 to build" in lines[0]
    assert any(line.startswith("removed 1 partial file") for line in lines)
    assert not temporary_leftovers(shards, shard1.name)
    assert manifest["counts"]["records"] == 12 and manifest["counts"]["failed"] == 0
    assert {k: v for k, v in shard_stamps(out).items() if k in kept} == kept
    assert sorted(all_records(out)) == sorted(i for shard in synth_shards(12) for i in shard)


BIG_ARGS = ["--source", "synth", "--n", "5", "--shard-size", "2", "--points", "30000", "--views", "1",
            "--image-size", "32"]  # 0.6 MB a model: shards of 2, 2 and 1 models


def _full_disk_then_rerun(out, env: dict, reason: str, free_space, capfd) -> None:
    """Run the CLI (its own process and Ray) on a disk that fills up: exit 1, one line
    naming `reason`, no traceback, no marker (and no file, no .tmp) for a shard that
    could not be written; then `free_space()` and rerun (in this process, on the tests'
    Ray): it finishes, leaving what was finished untouched."""
    from img2cadseq.cli import main
    args = ["data", "prepare", *BIG_ARGS, "-o", str(out)]
    env = {k: v for k, v in env.items() if k != "RAY_ADDRESS"}
    proc = subprocess.run([sys.executable, str(REPO / "jobs" / "prepare_data.py"), *args[2:], "--num-cpus", "2"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("img2cadseq: error: ")]
    assert len(errors) == 1, proc.stderr[-3000:]
    assert errors[0].startswith("img2cadseq: error: shard ") and reason in errors[0], errors
    assert "rerun the same command to resume" in errors[0]
    # a shard that failed removed its .tmp; one the stopping job killed mid-write may leave its own
    unfinished = finished_shards_are_whole(out, 3, temporaries=True)
    assert set(unfinished) & {0, 1}  # a 2-model shard did not fit
    for k in set(range(3)) - set(unfinished):  # the disk cost no model
        assert json.loads(marker_path(out, k).read_text())["errors"] == []
    kept = shard_stamps(out)
    leftovers = list((out / "shards").glob(".*.tmp"))

    free_space()
    capfd.readouterr()
    assert main(args) == 0
    err = capfd.readouterr().err
    assert f"{3 - len(unfinished)} already done, {len(unfinished)} to build" in err
    assert not leftovers or f"removed {len(leftovers)} partial file(s)" in err
    assert not list((out / "shards").glob(".*.tmp"))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["records"] == 5 and manifest["counts"]["failed"] == 0
    assert {k: v for k, v in shard_stamps(out).items() if k in kept} == kept
    assert sorted(all_records(out, 30_000)) == sorted(i for shard in synth_shards(5, 2) for i in shard)


@pytest.mark.slow
def test_a_full_disk_stops_the_job_with_one_line_and_the_rerun_finishes(tmp_path, ray_local, capfd):
    """`ulimit -f` (RLIMIT_FSIZE; a write past it fails with EFBIG, SIGXFSZ ignored) on the
    record workers, by a test hook: Ray itself does not start under the limit (its
    object store is a file of GBs). 1 MB stops the 2-model shards (1.2 MB) and lets the
    1-model one (0.6 MB) and Ray's own log files through; the rerun runs without it."""
    _full_disk_then_rerun(tmp_path / "out", dict(os.environ, IMG2CADSEQ_TEST_WORKER_FSIZE="1000000"),
                          "File too large (EFBIG)", lambda: None, capfd)


@pytest.mark.slow
def test_a_full_tmpfs_stops_the_job_with_one_line_and_the_rerun_finishes(tmp_path, ray_local, capfd):
    """The same on a real full file system (ENOSPC): the output folder is a 1 MB tmpfs
    (needs the right to mount: skipped without), grown to 64 MB for the rerun."""
    out = tmp_path / "out"
    out.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(out)], capture_output=True, text=True)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.strip()}")
    try:
        _full_disk_then_rerun(out, dict(os.environ), "No space left on device (ENOSPC)", lambda: subprocess.run(
            ["mount", "-o", "remount,size=64m", str(out)], check=True), capfd)
    finally:
        subprocess.run(["umount", "-l", str(out)], check=False)
