"""jobs/train_shipped.py, the shipped model's recipe: its options and its length cap (the
training itself is the stages' own tests at tiny size; the job at full size is
docs/shipped-model.md)."""
import pytest

from conftest import REPO, script_in_process

JOB = REPO / "jobs" / "train_shipped.py"


@pytest.mark.parametrize("args, message", [
    (["--n", "0"], "--n and --diffusion-batch-size must be at least 1"),
    (["--stage-steps", "decoder=5"], "unknown stage 'decoder'"),
    (["--max-len", "long"], "--max-len: 'long' is not auto or a token count"),
    (["--cadprompt", "/nonexistent/cadprompt"], "is not a folder (give the real parts, or --no-real)"),
])
def test_train_shipped_rejects_bad_options_in_one_line(tmp_path, args, message, capsys):
    r = script_in_process(JOB, ["--out", str(tmp_path / "run"), *args], capsys)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()  # nothing written for a bad command


def test_the_automatic_length_cap_is_the_99th_percentile_rounded_up_to_8():
    from img2cadseq.train.tokens_stage import auto_max_len, parse_max_len
    assert auto_max_len(list(range(1, 101))) == 104        # p99 of 1..100 is 99.01
    assert auto_max_len([208] * 10) == 208
    assert parse_max_len("auto") == "auto" and parse_max_len("96") == 96
    with pytest.raises(ValueError, match="'-3' is not auto or a token count"):
        parse_max_len("-3")
