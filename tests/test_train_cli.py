"""Bad input to the training and generation commands: one line on stderr, exit 2."""
import subprocess
import sys

import pytest

from conftest import main_in_process
from img2cadseq.cli import main


def _run(*args):
    return subprocess.run([sys.executable, "-m", "img2cadseq.cli", *args], capture_output=True, text=True, timeout=120)


BAD_INPUT = [
    (["generate", "--checkpoint", "/nonexistent/run", "--n", "2", "-o", "/tmp/x"], "no diffusion/model.pt"),
    (["train", "vqvae", "--data", "/nonexistent/data", "--run", "/tmp/r", "--profile", "tiny"], "no manifest.json"),
    (["train", "diffusion", "--run", "/nonexistent/run", "--profile", "tiny"], "no tokens and no trained VQ-VAEs"),
    (["train", "vqvae", "--data", "d", "--run", "r", "--profile", "huge"], "invalid choice"),
    (["train", "vqvae", "--data", "d", "--run", "r", "--level", "xx"], "invalid choice"),
]


@pytest.mark.parametrize("args,message", BAD_INPUT)
def test_bad_input_is_one_line_and_exit_2(args, message, capsys):
    command = args[:1] if args[0] == "generate" else args[:2]
    if next(a for a, _ in BAD_INPUT if a[:len(command)] == command) == args:  # each command's first as a user runs it
        r = _run(*args)
    else:  # the others the same main() in this process (a Python start costs 3-7 s)
        r = main_in_process(main, args, capsys)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_config_file_with_an_unknown_key_is_refused(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"schedule": {"lr": 0.1, "learning_rate": 1}}')
    r = _run("train", "diffusion", "--run", str(tmp_path), "--profile", "tiny", "--config", str(cfg))
    assert r.returncode == 2 and "learning_rate" in r.stderr and "Traceback" not in r.stderr
