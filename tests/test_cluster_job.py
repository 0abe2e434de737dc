"""`ray job submit` of the prepare job against a `ray start --head` cluster that the test
starts (cluster/local.sh) and stops, with HOME in a temporary folder so the auth token
and Ray's state do not leak between runs."""
import json
import os
import subprocess

import pytest
from conftest import REPO

RAY = REPO / ".venv" / "bin" / "ray"
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not RAY.exists(), reason=f"{RAY} missing: run `make test` to build .venv")]


def test_prepare_job_runs_under_ray_job_submit(tmp_path):
    env = dict(os.environ, HOME=str(tmp_path / "home"))
    env.pop("RAY_ADDRESS", None)
    out = tmp_path / "prepared"
    subprocess.run([str(REPO / "cluster" / "local.sh"), "start", "2"], env=env, check=True,
                   capture_output=True, timeout=180)
    try:
        job = subprocess.run(
            [str(RAY), "job", "submit", "--address", "http://127.0.0.1:8265", "--working-dir", str(REPO), "--",
             "python", "jobs/prepare_data.py", "--source", "synth", "--n", "6", "--points", "256",
             "--views", "1", "--image-size", "64", "-o", str(out)],
            env=env, capture_output=True, text=True, timeout=400)
        assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
        assert "succeeded" in job.stdout
    finally:
        subprocess.run([str(REPO / "cluster" / "local.sh"), "stop"], env=env, capture_output=True, timeout=120)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["records"] == 6 and manifest["counts"]["failed"] == 0
