"""The trained model shipped in img2cadseq/pretrained/cpu: complete, plain, and what
`img2cadseq reconstruct` uses when no --checkpoint is given."""
import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

from img2cadseq.runs.layout import SHIPPED_FILES, SHIPPED_RUN, resolve_run
from img2cadseq.plainfile import load_plain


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
    from img2cadseq.synth.families import generate_part
    from img2cadseq.pipeline.compile_check import render_shape
    shape, _ = kernel.compile_valid(generate_part(3, seed=123))
    Image.fromarray(render_shape(shape, 256)).save(tmp_path / "part.png")
    r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "reconstruct", str(tmp_path / "part.png"),
                        "-o", str(tmp_path / "out.step"), "--candidates", "4", "--steps", "10"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert kernel.solid_info(kernel.read_step(tmp_path / "out.step")).valid
    report = json.loads((tmp_path / "out.report.json").read_text())
    assert report["best"] is not None
    # the picture: the best part's camera in the render, its silhouette's cover and outline there
    (view,) = report["picture"]["views"]
    assert view["picture_size"] == [256, 256]
    assert 0.5 < view["iou"] <= 1.0 and report["picture"]["iou"] == view["iou"]
    seg = np.array(view["segments"])
    assert len(seg) > 20 and seg.min() >= 0 and seg.max() <= 256
    assert set(view["camera"]) == {"azimuth_deg", "elevation_deg", "roll_deg", "scale", "cx", "cy"}
    # ranked by the cloud (the weights off), so only the best was measured against the picture
    assert "picture" in report["candidates"][0]
    assert not any("picture" in c for c in report["candidates"][1:])
    assert "IoU" in r.stdout


@pytest.mark.slow
def test_a_scan_reconstructs_with_its_fit_recorded_and_no_fit_compares(tmp_path):
    """A generated part's mesh in mm: the scan is cleaned and sampled, the two best
    candidates are fitted (the report says what each fit did), the STEP is in the scan's mm,
    and --no-fit gives the same candidates unfitted, none closer than the fitted best."""
    import numpy as np

    from img2cadseq.cad import kernel
    from img2cadseq.synth.families import generate_part
    shape, _ = kernel.compile_valid(generate_part(0, seed=123))
    tess = kernel.tessellate(shape)
    import trimesh
    trimesh.Trimesh(tess.vertices * 1000.0, tess.triangles).export(tmp_path / "scan.stl")  # metres -> mm

    def run(*extra):
        r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "reconstruct", str(tmp_path / "scan.stl"),
                            "-o", str(tmp_path / f"out{len(extra)}.step"), "--candidates", "8", "--steps", "10",
                            *extra], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        return json.loads((tmp_path / f"out{len(extra)}.report.json").read_text())
    fitted, plain = run(), run("--no-fit")
    assert fitted["scan"]["triangles"] == len(tess.triangles) and fitted["scan"]["n_points"] == 4096
    # a known answer: the shipped model reconstructs this clean generated part (3 to 6 of the 8
    # candidates valid over --seed 0..4, measured), so two are fitted and there is a best
    valid = [c for c in fitted["candidates"] if c["valid"]]
    assert len(valid) >= 2 and fitted["best"] is not None and plain["best"] is not None
    fits = [c for c in fitted["candidates"] if "fit" in c]
    assert len(fits) == 2
    for c in fits:
        f = c["fit"]
        assert {"applied", "chamfer_before", "chamfer_after", "seconds", "reverted"} <= set(f)
        assert c["chamfer"] == (f["chamfer_after"] if f["applied"] else f["chamfer_before"])
    assert not any("fit" in c for c in plain["candidates"])
    assert sorted(c["sample"] for c in plain["candidates"]) == sorted(c["sample"] for c in fitted["candidates"])
    assert fitted["best"]["chamfer"] <= min(c["chamfer"] for c in plain["candidates"] if c["valid"]) + 1e-12
    lo, hi = np.array(kernel.bounding_box(kernel.read_step(tmp_path / "out0.step"))).reshape(2, 3)
    true_lo, true_hi = tess.vertices.min(0) * 1000.0, tess.vertices.max(0) * 1000.0
    assert (hi - lo).max() == pytest.approx((true_hi - true_lo).max(), rel=0.5)  # mm, the scan's scale


@pytest.mark.slow
def test_generate_without_a_checkpoint_uses_the_shipped_model(tmp_path):
    """`img2cadseq generate` falls back to the shipped model as `reconstruct` and the server do,
    and hands back the n valid parts asked for: it draws until it has them (at most 4 n
    draws), snapped as `reconstruct` snaps, and says how many it drew."""
    from img2cadseq.cad import kernel
    r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "generate", "--n", "16", "--steps", "10",
                        "-o", str(tmp_path / "samples")], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "generated 16 valid parts of the 16 asked for" in r.stdout, r.stdout
    summary = json.loads((tmp_path / "samples" / "summary.json").read_text())
    assert summary["n"] == 16 and summary["run"] == str(SHIPPED_RUN) and summary["valid_only"]
    assert 16 <= summary["drawn"] <= 64 and summary["valid"] >= 16 and len(summary["parts"]) == 16
    steps = sorted((tmp_path / "samples").glob("*.step"))
    assert [p.stem for p in steps] == sorted(summary["parts"])
    for step in steps[:3]:  # each a valid solid (three read back: reading is the slow part)
        assert kernel.solid_info(kernel.read_step(step)).valid
    samples = json.loads((tmp_path / "samples" / "samples.json").read_text())
    assert len(samples) == summary["drawn"] and all(len(s["tokens"]) > 0 for s in samples)
    assert summary["invalid_rate"] == pytest.approx(1 - sum(s["valid"] for s in samples) / len(samples))
    assert all(s["valid"] or s["reason"] for s in samples) and all("snap" in s for s in samples)