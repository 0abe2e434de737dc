"""Checkpoints and exports on disk: plain data only, written atomically, and a latest
checkpoint that does not load gives way to the one before it."""
import json
import os
import pickle
import signal
import subprocess
import sys
import time

import pytest
import torch
from ray.train import Checkpoint

from img2cadseq.config import ConfigError
from img2cadseq.plainfile import load_plain, save_plain
from img2cadseq.train.common import StageLog, first_loadable_state, older_checkpoints


class _Payload:
    """Unpickling this writes a file: the proof that a loader ran foreign code."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def _checkpoint(root, name, state=None, raw: bytes | None = None) -> Checkpoint:
    d = root / name
    d.mkdir(parents=True)
    if raw is not None:
        (d / "state.pt").write_bytes(raw)
    else:
        torch.save(state, d / "state.pt")
    return Checkpoint.from_directory(str(d))


def _events(stage):
    return [json.loads(line) for line in (stage / "events.jsonl").read_text().splitlines()]


def test_a_pickled_latest_checkpoint_never_runs_and_the_previous_one_resumes(tmp_path):
    storage, marker = tmp_path / "ray", tmp_path / "pwned"
    _checkpoint(storage, "checkpoint_2026-01-01_00-00-01.000000", {"step": 100, "model": {"w": torch.ones(2)}})
    latest = _checkpoint(storage, "checkpoint_2026-01-01_00-00-02.000000",
                         raw=pickle.dumps({"step": 200, "payload": _Payload(str(marker))}))
    (tmp_path / "stage").mkdir()
    log = StageLog(tmp_path / "stage")
    state = first_loadable_state([latest, *older_checkpoints(latest)], log)
    assert state["step"] == 100 and not marker.exists()
    (event,) = [e for e in _events(tmp_path / "stage") if e["event"] == "checkpoint_unreadable"]
    assert event["checkpoint"].endswith("02.000000") and event["resumed_from"].endswith("01.000000")
    assert "not a plain torch export" in event["reason"]


def test_a_truncated_latest_checkpoint_falls_back_and_none_loading_is_an_error(tmp_path):
    storage = tmp_path / "ray"
    good = _checkpoint(storage, "checkpoint_a", {"step": 1})
    full = (storage / "checkpoint_a" / "state.pt").read_bytes()
    latest = _checkpoint(storage, "checkpoint_b", raw=full[: len(full) // 2])
    assert [os.path.basename(c.path) for c in older_checkpoints(latest)] == ["checkpoint_a"]
    assert first_loadable_state([latest, *older_checkpoints(latest)])["step"] == 1
    (storage / "checkpoint_a" / "state.pt").write_bytes(b"")
    with pytest.raises(RuntimeError, match="no checkpoint of this run loads"):
        first_loadable_state([latest, good])


_WRITER = """
import sys, torch
from img2cadseq.plainfile import save_plain
save_plain({"w": torch.zeros(%d)}, sys.argv[1])
"""


def test_an_export_writer_killed_mid_write_leaves_the_previous_file_whole(tmp_path):
    path = tmp_path / "model.pt"
    save_plain({"w": torch.ones(3)}, path)
    # a 400 MB tensor takes long enough to write that the SIGKILL lands mid-write
    proc = subprocess.Popen([sys.executable, "-c", _WRITER % (100_000_000,), str(path)])
    deadline = time.time() + 60
    while time.time() < deadline and not (tmp_path / f".model.pt.{proc.pid}.tmp").exists():
        time.sleep(0.01)
    time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert torch.equal(load_plain(path)["w"], torch.ones(3))  # the old file, whole


def test_a_full_disk_leaves_the_previous_export_and_says_so(tmp_path):
    path = tmp_path / "model.pt"
    save_plain({"w": torch.ones(3)}, path)
    script = ("import resource, signal, sys, torch\n"
              "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
              "resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))\n"
              "from img2cadseq.plainfile import save_plain\n"
              "try:\n"
              "    save_plain({'w': torch.zeros(1_000_000)}, sys.argv[1])\n"
              "except (OSError, RuntimeError) as e:\n"
              "    print(type(e).__name__); sys.exit(3)\n")
    r = subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    assert torch.equal(load_plain(path)["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary file left behind


def test_plain_saves_round_trip_and_refuse_nothing_plain(tmp_path):
    save_plain({"kind": "x", "config": {"a": [1, 2.5, "s", None]}, "state_dict": {"w": torch.arange(3)}},
               tmp_path / "a" / "m.pt")
    assert load_plain(tmp_path / "a" / "m.pt")["config"] == {"a": [1, 2.5, "s", None]}
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ConfigError, match="not a plain torch export"):
        load_plain(tmp_path / "junk.pt")
