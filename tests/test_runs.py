"""The run-folder layer: a planted pickle in a shared run folder is refused, never run."""
import pickle
import subprocess
import sys

import pytest
import torch

from img2cadseq.config import ConfigError
from img2cadseq.runs import RunLayout, load_diffusion, load_plain


class _Payload:
    """Unpickling this writes a file: the proof that a loader ran foreign code."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def test_a_pickled_object_in_an_export_is_refused_and_never_runs(tmp_path):
    layout = RunLayout(tmp_path / "run")
    layout.diffusion.mkdir(parents=True)
    marker = tmp_path / "pwned"
    with open(layout.diffusion_model, "wb") as f:
        pickle.dump({"kind": "diffusion", "payload": _Payload(str(marker))}, f)
    with pytest.raises(ConfigError, match="not a plain torch export"):
        load_diffusion(layout.diffusion_model)
    assert not marker.exists()
    # the same through the command line: one line, exit 2, and still no payload
    import numpy as np
    np.save(tmp_path / "c.npy", np.random.default_rng(0).normal(size=(64, 3)))
    r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "reconstruct", "--points", str(tmp_path / "c.npy"),
                        "-o", str(tmp_path / "o.step"), "--checkpoint", str(layout.root)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a plain torch export" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not marker.exists()


def test_plain_exports_load(tmp_path):
    path = tmp_path / "x.pt"
    torch.save({"kind": "x", "config": {"a": 1, "b": [1.5, "s"]}, "state_dict": {"w": torch.ones(2)}}, path)
    assert load_plain(path)["config"] == {"a": 1, "b": [1.5, "s"]}
