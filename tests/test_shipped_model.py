"""The trained model shipped in img2cadseq/pretrained/cpu: complete, plain, and what
`img2cadseq reconstruct` uses when no --checkpoint is given."""
import hashlib
import json
import subprocess
import sys

import pytest

from img2cadseq.runs import SHIPPED_FILES, SHIPPED_RUN, load_plain, resolve_run


def test_the_shipped_model_is_complete_plain_and_matches_its_manifest():
    manifest = json.loads((SHIPPED_RUN / "MANIFEST.json").read_text())
    assert set(SHIPPED_FILES) <= set(manifest["files"])
    for name, entry in manifest["files"].items():
        path = SHIPPED_RUN / name
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"], name
        if name.endswith(".pt"):
            assert not {"optimizer", "scheduler"} & set(load_plain(path)), name
    assert manifest["total_bytes"] < 60e6
    assert (SHIPPED_RUN / "eval" / "report.md").is_file() and (SHIPPED_RUN / "eval" / "grid.png").is_file()
    assert resolve_run(None) == SHIPPED_RUN and resolve_run("elsewhere").name == "elsewhere"


@pytest.mark.slow
def test_reconstruct_without_a_checkpoint_uses_the_shipped_model(tmp_path):
    from PIL import Image

    from img2cadseq.cad import kernel
    from img2cadseq.cad.synth import generate_part
    from img2cadseq.compile_check import render_shape
    shape, _ = kernel.compile_valid(generate_part(3, seed=123))
    Image.fromarray(render_shape(shape, 256)).save(tmp_path / "part.png")
    r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "reconstruct", str(tmp_path / "part.png"),
                        "-o", str(tmp_path / "out.step"), "--candidates", "4", "--steps", "10"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert kernel.solid_info(kernel.read_step(tmp_path / "out.step")).valid
    report = json.loads((tmp_path / "out.report.json").read_text())
    assert report["best"] is not None
