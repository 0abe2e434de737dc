"""The sequence-side stages on real Ray Train (a private local instance, 2 CPUs): the
three VQ-VAEs, tokens, the diffusion model, generation, and resuming after a worker is
killed. Tiny models on a few generated parts: this checks the plumbing, not quality
(the closing note of the issue has the quality figures of the `cpu` profile)."""
import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from img2cadseq.config import ConfigError, DataResources, PrepareConfig, RecordConfig
from img2cadseq.data.prepare import prepare
from img2cadseq.encoding.tokens import parse
from img2cadseq.pipeline.unconditional import generate
from img2cadseq.train.config import apply_overrides, diffusion_profile, vqvae_profile
from img2cadseq.train.diffusion_stage import train_diffusion
from img2cadseq.runs.stages import load_tokens
from img2cadseq.train.tokens_stage import auto_max_len, encode_tokens, evaluate_autoencoding
from img2cadseq.train.vqvae_stage import train_vqvae

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, ray_local):
    out = tmp_path_factory.mktemp("data")
    prepare(PrepareConfig(source="synth", synth_n=24, output=str(out), shard_size=8,
                          record=RecordConfig(n_points=128, render=False),
                          resources=DataResources(executor="actors")), log=lambda *a, **k: None)
    return out


@pytest.fixture(scope="module")
def tiny_run(tiny_data, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    cfgs = [apply_overrides(vqvae_profile("tiny", level), {"run": str(run), "data": str(tiny_data)})
            for level in ("eb", "sp", "cc")]
    metrics = train_vqvae(cfgs, log=lambda *a: None)
    autoencode = evaluate_autoencoding(run, tiny_data, log=lambda *a: None)
    encode_tokens(run, tiny_data, log=lambda *a: None)
    return run, metrics, autoencode


def _csv_steps(path: Path) -> list[int]:
    with open(path) as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def test_vqvae_levels_export_models_metrics_and_tokens(tiny_run):
    run, metrics, autoencode = tiny_run
    for level in ("eb", "sp", "cc"):
        assert (run / "vqvae" / level / "model.pt").is_file()
        steps = _csv_steps(run / "vqvae" / level / "metrics.csv")
        assert steps == sorted(set(steps)) and steps[-1] == 40
        m = metrics[level]
        assert 0 <= m["type_accuracy"] <= 1 and 0 <= m["param_accuracy"] <= 1 and m["codes_used"] >= 1
    assert autoencode["programs"] >= 1 and 0 <= autoencode["compile_rate"] <= 1
    assert json.loads((run / "vqvae" / "autoencode.json").read_text())["programs"] == autoencode["programs"]
    arrays, layout = load_tokens(run)
    assert arrays["tokens"].shape == (len(arrays["ids"]), layout.seq_len)
    for seq in arrays["tokens"]:
        parse(seq, layout)  # every stored sequence is a program


def test_a_length_cap_leaves_the_longer_programs_out_of_the_tokens_and_counts_them(tiny_run, tiny_data, tmp_path):
    run = tiny_run[0]
    full, _ = load_tokens(run)
    lengths = (full["tokens"] != 0).sum(1)  # PAD (0) only follows END
    capped = tmp_path / "capped"
    capped.mkdir()
    (capped / "vqvae").symlink_to(run / "vqvae")
    cap = int(np.median(lengths))
    summary = encode_tokens(capped, tiny_data, log=lambda *a: None, max_len=cap)
    arrays, layout = load_tokens(capped)
    kept = int((lengths <= cap).sum())
    assert len(arrays["ids"]) == kept < len(full["ids"])
    assert layout.seq_len <= cap and summary["max_len"] == cap
    assert sum(summary["left_out_long"].values()) == len(full["ids"]) - kept
    with pytest.raises(ConfigError, match="--max-len"):
        encode_tokens(capped, tiny_data, log=lambda *a: None, max_len=-1)
    auto = encode_tokens(capped, tiny_data, log=lambda *a: None, max_len="auto")
    assert auto["max_len"] == auto_max_len(lengths) and auto["layout"]["seq_len"] <= auto["max_len"]


def test_diffusion_trains_and_generate_writes_steps_json_and_contact_sheet(tiny_run, tmp_path):
    run = tiny_run[0]
    cfg = apply_overrides(diffusion_profile("tiny"), {"run": str(run)})
    metrics = train_diffusion(cfg, log=lambda *a: None)
    assert metrics["steps"] == 40 and np.isfinite(metrics["loss"])
    out = tmp_path / "samples"
    summary = generate(run, 6, out, steps=10, seed=1, log=lambda *a: None)
    samples = json.loads((out / "samples.json").read_text())
    assert len(samples) == 6 and summary["n"] == 6
    assert summary["invalid_rate"] == pytest.approx(1 - sum(s["valid"] for s in samples) / 6)
    for s in samples:
        assert s["valid"] == (out / f"{s['name']}.step").is_file() == (out / f"{s['name']}.json").is_file()
        assert s["valid"] or s["reason"]
    with Image.open(out / "contact_sheet.png") as im:
        assert im.width >= 128 and im.height >= 128
    # valid parts only: draws in rounds, never past 4 draws a part, keeps at most the n asked for
    valid = generate(run, 2, tmp_path / "valid", steps=10, seed=1, log=lambda *a: None, valid_only=True)
    assert valid["valid_only"] and 1 <= valid["drawn"] <= 8 and valid["valid"] <= valid["drawn"]
    assert valid["drawn"] == 8 or valid["valid"] >= 2  # stopped by the cap, or by having enough
    kept = sorted(p.stem for p in (tmp_path / "valid").glob("*.step"))
    assert kept == sorted(valid["parts"]) and len(kept) == min(valid["valid"], 2)


def test_training_resumes_after_a_worker_is_killed_twice_and_skips_a_corrupted_checkpoint(tiny_run, tmp_path):
    """Two DDP workers. Rank 1 is SIGKILLed after the first checkpoint; Ray Train restarts
    the group, which resumes from it. Once the restarted group has registered a newer
    checkpoint, that latest checkpoint's state.pt is truncated and the new rank 1 is killed
    too: the second restart (max_failures=2) skips the corrupted checkpoint for the one
    before it, says so in events.jsonl, and the run finishes with every step logged once."""
    src = tiny_run[0]
    run = tmp_path / "run"
    (run / "tokens").mkdir(parents=True)
    for name in ("tokens.npz", "layout.json"):
        (run / "tokens" / name).write_bytes((src / "tokens" / name).read_bytes())
    cfg = apply_overrides(diffusion_profile("tiny"), {
        "run": str(run), "schedule": {"max_steps": 1000, "checkpoint_every": 100, "log_every": 50, "batch_size": 8},
        "resources": {"num_workers": 2, "cpus_per_worker": 0.5, "max_failures": 2}})
    stage = run / "diffusion"
    kills = []

    def registered_checkpoints() -> list[tuple[int, str]]:
        # Ray Train records a checkpoint in this snapshot only once its controller has polled
        # every worker's report (every 2 s); the folder on disk appears earlier, and a worker
        # killed in between would restart the group from scratch
        found = []
        for snap in stage.glob("ray/*/checkpoint_manager_snapshot.json"):
            try:
                results = json.loads(snap.read_text()).get("checkpoint_results", [])
            except (OSError, json.JSONDecodeError):  # caught while being rewritten
                continue
            found += [(r["metrics"]["step"], str(snap.parent / r["checkpoint_dir_name"])) for r in results]
        return sorted(found)

    def rank1_pid() -> int | None:
        try:
            return int((stage / "workers" / "rank1.pid").read_text())
        except (OSError, ValueError):
            return None

    def kill_twice():
        deadline = time.time() + 600
        while time.time() < deadline and len(kills) < 2:
            ckpts, pid = registered_checkpoints(), rank1_pid()
            if not kills and ckpts and pid:
                os.kill(pid, signal.SIGKILL)
                kills.append({"pid": pid, "step": ckpts[-1][0]})
            elif kills and pid and pid != kills[0]["pid"] and len(ckpts) >= 2 and ckpts[-1][0] > kills[0]["step"]:
                (step, latest), (previous_step, previous) = ckpts[-1], ckpts[-2]
                state = Path(latest) / "state.pt"
                state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
                os.kill(pid, signal.SIGKILL)
                kills.append({"pid": pid, "step": step, "corrupted": Path(latest).name,
                              "previous": Path(previous).name, "previous_step": previous_step})
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_twice, daemon=True)
    watcher.start()
    metrics = train_diffusion(cfg, log=lambda *a: None)
    watcher.join(5)
    assert len(kills) == 2, f"the workers were not killed twice mid-run: {kills}"
    events = [json.loads(line) for line in (stage / "events.jsonl").read_text().splitlines()]
    resumes = [e for e in events if e["event"] == "resume"]
    assert len(resumes) == 2 and resumes[0]["step"] == kills[0]["step"]
    (skipped,) = [e for e in events if e["event"] == "checkpoint_unreadable"]
    # resumed from the newest older checkpoint on disk: the one registered before the
    # corrupted one, or one written after the watcher read the registry (names sort by time)
    assert skipped["checkpoint"] == kills[1]["corrupted"]
    assert kills[1]["previous"] <= skipped["resumed_from"] < kills[1]["corrupted"]
    assert kills[1]["previous_step"] <= resumes[1]["step"] < kills[1]["step"]
    assert rank1_pid() not in (kills[0]["pid"], kills[1]["pid"])  # a new worker took over each time
    assert metrics["steps"] == 1000
    steps = _csv_steps(stage / "metrics.csv")
    assert steps == sorted(set(steps)) and steps[-1] == 1000  # rows after each checkpoint were redone once


def test_a_storage_root_holds_the_checkpoints_and_accumulation_widens_the_global_batch(tiny_run, tmp_path):
    src = tiny_run[0]
    run = tmp_path / "run"
    (run / "tokens").mkdir(parents=True)
    for name in ("tokens.npz", "layout.json"):
        (run / "tokens" / name).write_bytes((src / "tokens" / name).read_bytes())
    store = tmp_path / "store"
    cfg = apply_overrides(diffusion_profile("tiny"), {
        "run": str(run), "schedule": {"max_steps": 6, "checkpoint_every": 3, "accumulate": 2, "batch_size": 4},
        "resources": {"storage_path": str(store)}})
    metrics = train_diffusion(cfg, log=lambda *a: None)
    assert metrics["steps"] == 6 and (run / "diffusion" / "model.pt").is_file()
    assert not (run / "diffusion" / "ray").exists()
    [folder] = store.iterdir()  # <run name>-<hash of the stage folder>/<stage>
    assert folder.name.startswith("run-") and list((folder / "diffusion").glob("*/checkpoint_*"))
    start = json.loads((run / "diffusion" / "events.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start" and start["global_batch"] == 4 * 1 * 2
    assert _csv_steps(run / "diffusion" / "metrics.csv")[-1] == 6


def test_a_data_folder_without_ray_layers_is_refused_in_one_line(tiny_data, tmp_path, capsys):
    """Data prepared before the dense targets existed: the dense image -> points stage says
    to re-run the preparation (exit 2), before any training starts."""
    import shutil

    from img2cadseq.cli import main
    from conftest import main_in_process
    old = tmp_path / "old"
    shutil.copytree(tiny_data, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["record_config"]["layer_size"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    r = main_in_process(main, ["train", "image2points", "--run", str(tmp_path / "run"), "--data", str(old),
                               "--profile", "tiny"], capsys)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "re-run img2cadseq data prepare" in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "run" / "image2points_base" / "model.pt").exists()
