"""jobs/diagnose.py on the tiny trained run, and known answers for its pieces."""
import json
import subprocess
import sys

import numpy as np

from conftest import REPO, script_in_process
from img2cadseq.eval.diagnostics import _retrieval, codebook_usage


def test_retrieval_known_answers():
    keys = np.eye(6, dtype=np.float32)
    assert _retrieval(keys, keys) == {"top1": 1.0, "top5": 1.0, "models": 6}
    # each query is the next model's key: never its own at rank 1; its own ties with 4 others after it
    shifted = _retrieval(np.roll(keys, -1, axis=0) + 0.1 * keys, keys)
    assert shifted["top1"] == 0.0 and shifted["top5"] == 1.0


def test_diagnose_job_on_the_tiny_run(demo_run, tmp_path, capsys):
    run, _ = demo_run
    r = subprocess.run([sys.executable, str(REPO / "jobs" / "diagnose.py"), "--run", str(run), "--split", "train",
                        "--guidance-models", "2", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads((tmp_path / "diagnostics.json").read_text())
    c = d["condition"]
    assert c["models"] == d["models"] > 0 and c["gain_over_shuffled"] == c["shuffled"] - c["own"]
    assert all(v > 0 for v in (c["own"], c["shuffled"], c["null"]))
    assert d["codebooks"] == codebook_usage(run)
    assert set(d["guidance"]) == {"1", "2", "3"} and len(d["image"]["per_view"]) == 4
    md = (tmp_path / "diagnostics.md").read_text()
    for title in ("Does the denoiser use z_P?", "Does z_P carry shape?", "Codebooks", "ceiling", "The image side",
                  "Guidance"):
        assert title in md
    # the job's bad input in this process (it ran as a user runs it above; a Python start costs 3-7 s)
    bad = script_in_process(REPO / "jobs" / "diagnose.py", ["--run", str(tmp_path / "none")], capsys)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
