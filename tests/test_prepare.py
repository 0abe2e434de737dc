"""The prepare job on a real local Ray instance: shards, errors table, splits, resume."""
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ABC, DEEPCAD, EMPTY_PROFILE_FILES, REPO, deepcad_files, main_in_process, needs_abc, needs_deepcad

from img2cadseq.cad import kernel
from img2cadseq.cli import main as cli_main
from img2cadseq.config import PrepareConfig, RecordConfig
from img2cadseq.data.curate import scaled_targets, tier_names, tier_of
from img2cadseq.data.prepare import prepare
from img2cadseq.data.shards import ShardFile
from img2cadseq.data.splits import hashed_split, load_official_split
from img2cadseq.synth.batch import write_synth_batch

SMALL = RecordConfig(n_points=512, n_views=2, image_size=64)


def config(tmp_path, **kw):
    return PrepareConfig(output=str(tmp_path / "out"), record=kw.pop("record", SMALL), **kw)


def read_rows(out, column):
    manifest = json.loads((out / "manifest.json").read_text())
    values = {}
    for shard in manifest["shards"]:
        f = ShardFile(out / shard["file"])
        for model_id, value in zip(f.column("id"), f.column(column)):
            values[model_id] = value
    return manifest, values


@needs_deepcad
def test_deepcad_job_records_empty_profiles_and_resumes(tmp_path, ray_local):
    cfg = config(tmp_path, source="deepcad", input=str(DEEPCAD), shard_size=4)
    manifest = prepare(cfg, log=lambda m: None)
    out = tmp_path / "out"
    errors = pq.read_table(out / "errors.parquet").to_pylist()
    assert {e["id"] for e in errors} == EMPTY_PROFILE_FILES
    assert {e["error_type"] for e in errors} == {"EmptyProfileError"}
    _, splits = read_rows(out, "split")
    expected = {p.stem for p in deepcad_files()} - EMPTY_PROFILE_FILES
    assert set(splits) == expected
    assert manifest["counts"] == {"models": len(expected) + 2, "records": len(expected), "failed": 2,
                                  "by_split": manifest["counts"]["by_split"], "shards": 3, "shards_resumed": 0}
    assert manifest["failures_by_reason"] == {"EmptyProfileError": 2}
    assert manifest["versions"]["ray"] and manifest["config"]["source"] == "deepcad"
    official = load_official_split(DEEPCAD / "train_val_test_split.json")
    for model_id, split in splits.items():
        assert split == official.get(model_id, hashed_split(model_id))
    assert manifest["splits"]["official_matched"] >= 5  # 00000007, 00000016, ... are in the file

    # resume: nothing is rebuilt; a shard whose marker is gone is rebuilt alone
    shard_files = sorted((out / "shards").glob("*.parquet"))
    stamps = {p: p.stat().st_mtime_ns for p in shard_files}
    (out / "shards" / "shard-00001.done.json").unlink()
    lines = []
    again = prepare(cfg, log=lines.append)
    assert "1 to build" in lines[0] and again["counts"]["shards_resumed"] == 2
    changed = [p.name for p in shard_files if p.stat().st_mtime_ns != stamps[p]]
    assert changed == ["shard-00001.parquet"]
    assert again["counts"]["records"] == manifest["counts"]["records"]


@pytest.mark.parametrize("executor", ["ray_data", "actors"])
def test_synth_job_builds_every_part(tmp_path, ray_local, executor):
    cfg = config(tmp_path, source="synth", synth_n=40, synth_seed=3, shard_size=6)
    cfg.resources.executor = executor
    lines = []
    manifest = prepare(cfg, log=lines.append)
    assert sum(line.startswith("  shard") for line in lines) == 7  # progress: a line per shard
    assert manifest["counts"]["records"] == 40 and manifest["counts"]["failed"] == 0
    assert manifest["splits"]["method"] == "hashed"
    counts = manifest["splits"]["counts"]
    assert counts["train"] > counts["val"] and counts["train"] > counts["test"]
    _, images = read_rows(tmp_path / "out", "id")
    assert len(images) == 40


def test_a_different_config_on_the_same_output_is_refused(tmp_path, ray_local):
    prepare(config(tmp_path, source="synth", synth_n=2), log=lambda m: None)
    with pytest.raises(ValueError, match="prepared with another config .*synth_n"):
        prepare(config(tmp_path, source="synth", synth_n=3), log=lambda m: None)


@needs_abc
def test_abc_curation_bins_by_face_count_and_prepares_the_choice(tmp_path, ray_local):
    folder = tmp_path / "abc"
    write_synth_batch(12, seed=5, out=folder, progress=False)
    for p in folder.glob("*.json"):
        p.unlink()
    (folder / "broken.step").write_text("ISO-10303-21; nonsense")
    real = next(ABC.glob("*.step"))
    (folder / real.name).symlink_to(real)
    cfg = config(tmp_path, source="abc", input=str(folder), curate=True)
    manifest = prepare(cfg, log=lambda m: None)
    curation = json.loads((tmp_path / "out" / "curation.json").read_text())
    faces = {p.stem: kernel.face_count(kernel.read_step(p)) for p in folder.glob("*.step") if p.stem != "broken"}
    assert curation["faces"] == faces and list(curation["unreadable"]) == ["broken"]
    names = tier_names((10, 50, 100))
    targets = scaled_targets((40_000, 120_000, 30_000, 30_000), len(faces))
    for tier, target in zip(curation["tiers"], targets):
        available = [i for i, n in faces.items() if names[tier_of(n, (10, 50, 100))] == tier["tier"]]
        assert tier["available"] == len(available) and tier["target"] == target
        assert tier["chosen"] == min(target, len(available))
        assert set(curation["ids"][tier["tier"]]) <= set(available)
    chosen = {i: t for t, ids in curation["ids"].items() for i in ids}
    _, tiers = read_rows(tmp_path / "out", "tier")
    assert tiers == chosen and manifest["counts"]["records"] == len(chosen)
    assert manifest["curation"]["chosen"] == len(chosen)


def test_prepare_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cases = [["--source", "deepcad", "--input", str(tmp_path / "missing")],
             ["--source", "abc"],
             ["--config", str(tmp_path / "nope.json")],
             ["--shard-size", "0"],
             ["--executor", "threads"]]
    (tmp_path / "bad.json").write_text(json.dumps({"record": {"n_pionts": 3}}))
    cases.append(["--config", str(tmp_path / "bad.json")])
    for i, args in enumerate(cases):
        if i == 0:  # the job as a user runs it
            proc = subprocess.run([sys.executable, str(REPO / "jobs" / "prepare_data.py"), *args, "-o",
                                   str(tmp_path / "o")], capture_output=True, text=True, env=env, timeout=120)
        else:  # what jobs/prepare_data.py runs, in this process (a Python start per case costs 3-7 s)
            proc = main_in_process(cli_main, ["data", "prepare", *args, "-o", str(tmp_path / "o")], capsys)
        assert proc.returncode == 2, (args, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("img2cadseq") and ": error: " in lines[0], (args, proc.stderr)


def test_scaled_targets_keep_the_paper_proportions():
    assert scaled_targets((40_000, 120_000, 30_000, 30_000), 220_000) == [40_000, 120_000, 30_000, 30_000]
    assert scaled_targets((40_000, 120_000, 30_000, 30_000), 22) == [4, 12, 3, 3]
    assert sum(scaled_targets((40_000, 120_000, 30_000, 30_000), 13)) == 13
    assert [tier_of(n, (10, 50, 100)) for n in (1, 10, 11, 50, 51, 100, 101)] == [0, 0, 1, 1, 2, 2, 3]
    assert np.all(np.diff([tier_of(n, (10, 50, 100)) for n in range(1, 300)]) >= 0)


def _shard_builders() -> list[int]:
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = open(f"/proc/{pid}/cmdline").read()
        except OSError:
            continue
        if "ShardBuilder" in cmd:
            pids.append(int(pid))
    return pids


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["ray_data", "actors"])
def test_a_worker_killed_mid_job_loses_no_model(tmp_path, ray_local, executor):
    """SIGKILL one record-building worker while the job runs (a crash in native code
    looks the same): Ray Data retries its shard on a restarted actor; the actors
    executor records the shard as unfinished and the rerun builds it."""
    import signal
    import threading
    import time
    cfg = config(tmp_path, source="synth", synth_n=48, shard_size=4)
    cfg.resources.executor = executor
    result = {}
    job = threading.Thread(target=lambda: result.update(manifest=prepare(cfg, log=lambda m: None)))
    job.start()
    shards = tmp_path / "out" / "shards"
    deadline = time.time() + 120
    while time.time() < deadline and not (shards.is_dir() and any(shards.glob("*.done.json"))):
        time.sleep(0.05)
    victims = _shard_builders()
    assert victims, "no worker found to kill"
    os.kill(victims[0], signal.SIGKILL)
    job.join(timeout=300)
    assert not job.is_alive()
    counts = result["manifest"]["counts"]
    if executor == "ray_data":
        assert counts["records"] == 48 and counts["failed"] == 0
    else:
        unfinished = result["manifest"]["failures_by_reason"].get("ShardNotFinished", 0)
        assert counts["records"] + unfinished == 48 and counts["failed"] == unfinished
        assert prepare(cfg, log=lambda m: None)["counts"]["records"] == 48
