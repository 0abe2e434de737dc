"""`ray job submit` of the jobs against a `ray start --head` cluster that the module
starts (cluster/local.sh) and stops, with HOME in a temporary folder so the auth token
and Ray's state do not leak between runs."""
import json
import os
import subprocess

import numpy as np
import pytest
from conftest import REPO

from img2cadseq.encoding.tokens import ProgramCodes, TokenLayout, assemble

RAY = REPO / ".venv" / "bin" / "ray"
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not RAY.exists(), reason=f"{RAY} missing: run `make test` to build .venv")]


@pytest.fixture(scope="module")
def cluster_env(tmp_path_factory):
    from img2cadseq.ray_session import free_port
    # a free agent port: the session's private Ray instance may already hold 52365
    env = dict(os.environ, HOME=str(tmp_path_factory.mktemp("home")), RAY_AGENT_PORT=str(free_port(21000, 22000)),
               RAY_CLUSTER_TMP=f"/tmp/ray-test-{os.getpid()}")
    env.pop("RAY_ADDRESS", None)
    # a private instance's State API address (ray_session.state_api_pinned, set while this
    # worker's ray_local runs): the job CLI sends its requests there, and that instance
    # refuses the cluster's auth token ("Invalid authentication token")
    env.pop("RAY_API_SERVER_ADDRESS", None)
    try:
        subprocess.run([str(REPO / "cluster" / "local.sh"), "start", "2"], env=env, check=True,
                       capture_output=True, timeout=400)
        yield env
    finally:  # also when the start fails half-way: never leave a cluster behind
        subprocess.run([str(REPO / "cluster" / "local.sh"), "stop"], env=env, capture_output=True, timeout=120)


def _submit(env, *args, timeout=400):
    job = subprocess.run([str(RAY), "job", "submit", "--address", "http://127.0.0.1:8265", "--working-dir",
                          str(REPO), "--", "python", *args], env=env, capture_output=True, text=True, timeout=timeout)
    assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
    assert "succeeded" in job.stdout
    return job


def test_prepare_job_runs_under_ray_job_submit(cluster_env, tmp_path):
    out = tmp_path / "prepared"
    _submit(cluster_env, "jobs/prepare_data.py", "--source", "synth", "--n", "6", "--points", "256",
            "--views", "1", "--image-size", "64", "-o", str(out))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["records"] == 6 and manifest["counts"]["failed"] == 0


def _write_tokens(run, n=32, seed=0):
    """A tokens folder of valid random programs (what jobs/encode_tokens.py writes)."""
    rng = np.random.default_rng(seed)
    layout = TokenLayout(eb_size=4, sp_size=4, cc_size=4, seq_len=16)
    seqs = []
    for _ in range(n):
        loops = int(rng.integers(1, 3))
        codes = ProgramCodes(eb=[int(rng.integers(4))], sp=rng.integers(4, size=loops).tolist(), sp_block=[0] * loops,
                             cc=[rng.integers(4, size=int(rng.integers(2, 5))).tolist() for _ in range(loops)])
        seqs.append(assemble(codes, layout))
    (run / "tokens").mkdir(parents=True)
    np.savez_compressed(run / "tokens" / "tokens.npz", ids=np.array([f"m{i}" for i in range(n)]),
                        splits=np.array(["train"] * n), tokens=np.array(seqs, np.int32))
    (run / "tokens" / "layout.json").write_text(json.dumps({"layout": layout.to_dict()}))


def test_diffusion_training_runs_under_ray_job_submit(cluster_env, tmp_path):
    run = tmp_path / "run"
    _write_tokens(run)
    _submit(cluster_env, "jobs/train_diffusion.py", "--run", str(run), "--profile", "tiny", "--workers", "1")
    assert (run / "diffusion" / "model.pt").is_file()
    assert list((run / "diffusion" / "ray").glob("*/checkpoint_*"))
    events = [json.loads(line)["event"] for line in (run / "diffusion" / "events.jsonl").read_text().splitlines()]
    assert events == ["start", "end"]
