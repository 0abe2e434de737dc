"""Config files and options: an unknown key, a wrong type or a negative size is one line
(exit 2) that names the key, from every command that takes a --config."""
import subprocess
import sys

import pytest

from conftest import script_in_process
from img2cadseq.config import ConfigError, PrepareConfig, checked_value, from_dict
from img2cadseq.train.config import apply_overrides, diffusion_profile

CASES = [
    ("jobs/train_diffusion.py", "schedule:\n  batch_size: -4\n", "schedule.batch_size: must not be negative"),
    ("jobs/train_diffusion.py", "schedule:\n  lr: fast\n", "schedule.lr: expected a number, got 'fast'"),
    ("jobs/train_vqvae.py", "model:\n  widht: 64\n", "unknown key 'widht'"),
    ("jobs/train_align.py", "amp: 'yes'\n", "amp: expected true or false"),
    ("jobs/train_image2points.py", "model: 3\n", "model: expected a mapping"),
    ("jobs/prepare_data.py", "shard_size: -1\n", "shard_size: must not be negative"),
    ("jobs/prepare_data.py", "record:\n  elevation_range: [10]\n", "record.elevation_range: expected 2 values"),
    ("jobs/prepare_data.py", "resources:\n  workers: two\n", "resources.workers: expected an integer"),
]


@pytest.mark.parametrize("job,text,message", CASES, ids=[f"{c[0].split('/')[1][:-3]}-{i}" for i, c in enumerate(CASES)])
def test_a_bad_config_file_is_one_line_naming_the_key(tmp_path, job, text, message, capsys):
    (tmp_path / "bad.yaml").write_text(text)
    extra = ["--run", str(tmp_path / "run"), "--data", str(tmp_path / "data")] if "train" in job \
        else ["--output", str(tmp_path / "out")]
    args = ["--config", str(tmp_path / "bad.yaml"), *extra]
    if next(c for c in CASES if c[0] == job) == (job, text, message):  # each job's first case as a user runs it
        r = subprocess.run([sys.executable, job, *args], capture_output=True, text=True, timeout=180)
    else:  # the others the same script in this process (a Python start costs 3-7 s)
        r = script_in_process(job, args, capsys)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr and "Traceback" not in r.stderr


def test_a_negative_option_is_one_line_naming_it(tmp_path):
    r = subprocess.run([sys.executable, "jobs/train_diffusion.py", "--run", str(tmp_path / "run"), "--batch-size", "-8"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 2 and "batch_size: must not be negative" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_checked_values_known_answers():
    assert checked_value(float, "1e-4", "lr") == 1e-4  # PyYAML reads 1e-4 as a string
    assert checked_value(int, 8.0, "n") == 8 and isinstance(checked_value(int, 8.0, "n"), int)
    assert checked_value(float | None, None, "x") is None
    assert checked_value(tuple[float, float], [-20, 60], "r") == (-20.0, 60.0)  # items may be negative
    for hint, value, message in [(int, True, "expected an integer"), (float, float("nan"), "expected a number"),
                                 (int, 2.5, "expected an integer"), (str, 3, "expected a string"),
                                 (tuple[int, ...], "abc", "expected a list"), (float, -0.5, "must not be negative")]:
        with pytest.raises(ConfigError, match=message):
            checked_value(hint, value, "key")


def test_nested_keys_are_named_in_full():
    with pytest.raises(ConfigError, match=r"^config\.resources\.cpus_per_worker: must not be negative"):
        from_dict(PrepareConfig, {"resources": {"cpus_per_worker": -1}})
    with pytest.raises(ConfigError, match=r"^f\.yaml\.model\.depth: expected an integer"):
        apply_overrides(diffusion_profile("tiny"), {"model": {"depth": "deep"}}, "f.yaml")


def test_the_placement_strategy_is_one_of_ray_trains():
    import argparse

    from img2cadseq.commands.train import _overrides, add_common_arguments
    assert apply_overrides(diffusion_profile("tiny"), {}).resources.placement_strategy == "PACK"
    cfg = apply_overrides(diffusion_profile("tiny"), {"resources": {"placement_strategy": "SPREAD"}})
    assert cfg.resources.placement_strategy == "SPREAD"
    with pytest.raises(ConfigError, match="placement_strategy must be one of PACK, SPREAD"):
        apply_overrides(diffusion_profile("tiny"), {"resources": {"placement_strategy": "spread"}})
    p = argparse.ArgumentParser()
    add_common_arguments(p)
    args = p.parse_args(["--run", "r", "--placement-strategy", "SPREAD"])
    assert _overrides(args)["resources"] == {"placement_strategy": "SPREAD"}
