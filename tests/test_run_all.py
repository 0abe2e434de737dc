"""The main job, as `make demo` runs it (small)."""
import json
import subprocess
import sys

from conftest import REPO


def test_run_all_writes_parts_data_models_and_samples(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "jobs" / "run_all.py"), "--out", str(tmp_path), "--n", "6",
                        "--profile", "tiny", "--max-steps", "0", "--samples", "3"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    parts = tmp_path / "parts"
    summary = json.loads((parts / "summary.json").read_text())
    assert summary["written"] == 6 and len(list(parts.glob("*.step"))) == 6
    assert len(summary["families"]) == 6  # one part from each of the first six families
    assert "eglMakeCurrent" not in r.stderr  # the renderer must not leave its GL context current
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert manifest["counts"]["records"] == 6 and manifest["counts"]["failed"] == 0
    # the run folder that `img2cadseq generate --checkpoint` reads
    for level in ("eb", "sp", "cc"):
        assert (tmp_path / "vqvae" / level / "model.pt").is_file()
    assert (tmp_path / "tokens" / "tokens.npz").is_file() and (tmp_path / "diffusion" / "model.pt").is_file()
    samples = json.loads((tmp_path / "samples" / "summary.json").read_text())
    assert samples["n"] == 3 and (tmp_path / "samples" / "contact_sheet.png").is_file()


def test_run_all_rejects_bad_n(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "jobs" / "run_all.py"), "--out", str(tmp_path), "--n", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
