"""The main job, as `make demo` runs it (small), and `img2cadseq reconstruct` on its parts (with the shipped
model, whose answers are known: the run's tiny models rarely compile anything)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, compilable_deepcad_files, deepcad_files, main_in_process, needs_deepcad, script_in_process

CLI = [sys.executable, "-m", "img2cadseq.cli"]


@pytest.mark.slow
def test_run_all_writes_parts_data_models_samples_and_reconstructions(demo_run):
    out, r = demo_run
    parts = out / "parts"
    summary = json.loads((parts / "summary.json").read_text())
    assert summary["written"] == 6 and len(list(parts.glob("*.step"))) == 6
    assert len(summary["families"]) == 6  # one part from each of the first six families
    assert "eglMakeCurrent" not in r.stderr  # the renderer must not leave its GL context current
    manifest = json.loads((out / "data" / "manifest.json").read_text())
    assert manifest["counts"]["records"] == 6 and manifest["counts"]["failed"] == 0
    for level in ("eb", "sp", "cc"):
        assert (out / "vqvae" / level / "model.pt").is_file()
    assert (out / "tokens" / "tokens.npz").is_file()
    # every stage's checkpoint: image -> points base and LoRA, alignment, conditional diffusion
    base = json.loads((out / "image2points_base" / "metrics.json").read_text())
    lora = json.loads((out / "image2points" / "metrics.json").read_text())
    assert base["mode"] == "base" and lora["mode"] == "lora"
    assert lora["base_checkpoint"] == "image2points_base/model.pt"  # relative to the run: no machine path
    assert lora["trainable_parameters"] < base["trainable_parameters"]
    bank = np.load(out / "align" / "condition_bank.npz")
    assert bank["z"].shape[:2] == (6, 1 + 4)  # one ground-truth draw + the four views
    assert np.isfinite(bank["z"]).all()
    import torch
    assert torch.load(out / "diffusion" / "model.pt", weights_only=True)["condition"] == "points"
    samples = json.loads((out / "samples" / "summary.json").read_text())
    assert samples["n"] == 3 and (out / "samples" / "contact_sheet.png").is_file()
    # reconstructions: a sheet and a report per example, a STEP file for each one that compiled
    rec = json.loads((out / "reconstructions" / "summary.json").read_text())
    assert rec["n"] == 2 and set(rec["means"]) >= {"reconstruction", "unconditional", "random_training_part"}
    # the shipped model's reconstruction of each render beside the run's, scored the same way
    assert rec["reference"] == {"run": "img2cadseq/pretrained/cpu", "label": "shipped model",
                                "reconstructed": sum(m["reference"] is not None for m in rec["models"])}
    assert rec["reference"]["reconstructed"] >= 1  # the shipped model compiles the tiny run's parts
    from PIL import Image
    for model in rec["models"]:
        with Image.open(out / "reconstructions" / f"{model['id']}.png") as im:
            assert im.width == 5 * im.height - 5 * 14  # five tiles in a row, a label strip under them
            row_height = im.height
    with Image.open(out / "reconstructions" / "sheet.png") as sheet:  # every example's row, one under another
        assert sheet.height == 2 * row_height
    for model in rec["models"]:
        report = json.loads((out / "reconstructions" / f"{model['id']}.report.json").read_text())
        assert len(report["candidates"]) == 3
        assert (report["best"] is not None) == (out / "reconstructions" / f"{model['id']}.step").is_file()
        assert model["random_training_part"] > 0 and model["predicted_cloud"] > 0  # another part, never itself
    # the report a newcomer reads last: the valid counts beside the shipped model's, the stage times
    report = (out / "report.md").read_text()
    assert f"**{rec['reconstructed']}/2** from this run's model" in report
    assert f"{rec['reference']['reconstructed']}/2 from the shipped model" in report
    assert f"**{samples['valid']}/3**" in report and "reconstructions/sheet.png" in report
    figures = json.loads((out / "report.json").read_text())
    assert figures["heldout"]["valid"] == rec["reconstructed"] and figures["samples"] == {"n": 3,
                                                                                        "valid": samples["valid"]}
    assert list(figures["stage_seconds"])[0] == "parts" and len(figures["stage_seconds"]) == 10
    # a progress line per stage, numbered, with what is left: 10 stages with the ablation and the evaluation
    stage_lines = [line for line in r.stdout.splitlines() if line.startswith("== [")]
    assert len(stage_lines) == 10 and "1/10 parts" in stage_lines[0] and "10/10 evaluation" in stage_lines[-1]
    assert all(" left" in line or "nearly done" in line for line in stage_lines)


@pytest.mark.parametrize("args, message", [
    (["--n", "0"], "--n must be at least 1"),
    (["--stage-steps", "diffusion=100,decoder=5"], "unknown stage 'decoder'"),
    (["--stage-steps", "align=many"], "needs a step count"),
    (["--baselines", "flat_codebook,oracle"], "unknown 'oracle'"),
    (["--families", "ring_washer,gear"], "unknown part family 'gear'; known: plate_holes"),
    (["--eval-models", "-1"], "--eval-models must not be negative"),
])
def test_run_all_rejects_bad_options_in_one_line(tmp_path, args, message, capsys):
    argv = ["--out", str(tmp_path), *args]
    # the first as a user runs it; the others the same script in this process (a Python start costs 3-7 s)
    if args == ["--n", "0"]:
        r = subprocess.run([sys.executable, str(REPO / "jobs" / "run_all.py"), *argv], capture_output=True, text=True,
                           timeout=120)
    else:
        r = script_in_process(REPO / "jobs" / "run_all.py", argv, capsys)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_stage_caps():
    from img2cadseq.train.config import STAGES, stage_caps
    assert stage_caps(150, "") == {s: 150 for s in STAGES}
    caps = stage_caps(0, "align=400, diffusion=2000")
    assert caps["align"] == 400 and caps["diffusion"] == 2000 and caps["vqvae"] == 0


def _reconstruct(run, *args, timeout=300):
    return subprocess.run([*CLI, "reconstruct", *args, "--checkpoint", str(run)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def _a_render(run, tmp_path, family):
    """View 1 and the cloud of the run's one part of `family` (the demo run makes one of each
    of the first six families)."""
    from PIL import Image

    from img2cadseq.data.datasets import ImagePointDataset
    ds = ImagePointDataset(run / "data", view=1)
    item = next(ds[i] for i in range(len(ds)) if ds[i]["id"].startswith(family + "_"))
    path = tmp_path / "view.png"
    Image.fromarray((item["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)
    return path, item["points"].numpy()


@pytest.mark.slow
def test_reconstruct_an_image_is_ranked_reported_and_repeatable(demo_run, tmp_path):
    from img2cadseq.runs.layout import SHIPPED_RUN
    run, _ = demo_run
    image, _ = _a_render(run, tmp_path, "flange")
    reports = []
    for name in ("a", "b"):
        # a known answer: the demo run's tiny models rarely compile anything, the shipped model
        # reconstructs this render (3 to 5 of the 6 candidates valid over --seed 0..5, measured)
        r = _reconstruct(SHIPPED_RUN, str(image), "-o", str(tmp_path / f"{name}.step"), "--candidates", "6",
                         "--seed", "3", "--steps", "10")
        assert r.returncode == 0, r.stderr[-2000:]
        assert "Traceback" not in r.stderr
        reports.append(json.loads((tmp_path / f"{name}.report.json").read_text()))
    def untimed(cands):  # a fit records its seconds, the one thing a second run may change
        return [{**c, "fit": {k: v for k, v in c["fit"].items() if k != "seconds"}
                 | {"fit": {k: v for k, v in c["fit"].get("fit", {}).items() if k != "seconds"}}}
                if c.get("fit") else c for c in cands]
    assert untimed(reports[0]["candidates"]) == untimed(reports[1]["candidates"])  # same input, same seed: same output
    cands = reports[0]["candidates"]
    assert [c["rank"] for c in cands] == list(range(6)) and sorted(c["sample"] for c in cands) == list(range(6))
    valid = [c for c in cands if c["valid"]]
    assert valid and reports[0]["best"] is not None
    assert cands[:len(valid)] == valid  # valid first ...
    assert [c["chamfer"] for c in valid] == sorted(c["chamfer"] for c in valid)  # ... then by Chamfer
    assert all(c["reason"] for c in cands if not c["valid"])
    assert reports[0]["best"]["chamfer"] == valid[0]["chamfer"]
    from img2cadseq.cad import kernel
    shape = kernel.read_step(tmp_path / "a.step")
    assert kernel.solid_info(shape).valid
    assert (tmp_path / "a.json").is_file() and "cadquery" in (tmp_path / "a.py").read_text()


@pytest.mark.slow
def test_reconstruct_a_point_cloud_file(demo_run, tmp_path):
    from img2cadseq.runs.layout import SHIPPED_RUN
    run, _ = demo_run
    _, points = _a_render(run, tmp_path, "ring_washer")
    import trimesh
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(points * 40.0 + 5.0).export(cloud)  # arbitrary units and offset
    # a known answer: the shipped model reconstructs this cloud (2 to 4 of the 4 candidates valid
    # over --seed 0..5, measured); --no-fit in both runs, so that the two differ by the snap alone
    r = _reconstruct(SHIPPED_RUN, "--points", str(cloud), "-o", str(tmp_path / "p.step"), "--candidates", "4",
                     "--steps", "20", "--all-candidates", "--no-fit")
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads((tmp_path / "p.report.json").read_text())
    assert report["input"] == "points" and len(report["candidates"]) == 4 and report["best"] is not None
    # snapped by default; --no-snap gives the same candidates unsnapped, without snap records
    r = _reconstruct(SHIPPED_RUN, "--points", str(cloud), "-o", str(tmp_path / "raw.step"), "--candidates", "4",
                     "--steps", "20", "--no-snap", "--no-fit")
    assert r.returncode == 0, r.stderr[-2000:]
    raw = {c["sample"]: c for c in json.loads((tmp_path / "raw.report.json").read_text())["candidates"]}
    assert all("snap" not in c for c in raw.values())
    assert all("snap" in c for c in report["candidates"] if c["valid"])  # the others: not decoded, or Timeout
    snapped = [c for c in report["candidates"] if "snap" in c]
    assert snapped
    for c in snapped:
        assert c["snap"]["chamfer_before"] == raw[c["sample"]]["chamfer"]  # the same stream of surface points
        assert c["chamfer"] == (c["snap"]["chamfer_after"] if c["snap"]["applied"] else raw[c["sample"]]["chamfer"])
    from img2cadseq.cad import kernel
    lo, hi = np.array(kernel.bounding_box(kernel.read_step(tmp_path / "p.step"))).reshape(2, 3)
    # written back in the cloud's own frame: about 40 x the normalised size, centred near 5
    assert 10 < (hi - lo).max() < 150 and np.all(np.abs((lo + hi) / 2 - 5.0) < 40)
    # the CadQuery script builds the same solid, in the same frame
    r = subprocess.run([sys.executable, "-c", "import runpy, numpy as np; r = runpy.run_path('p.py')['result'];"
                        "b = r.val().BoundingBox(); print(b.xmin, b.ymin, b.zmin, b.xmax, b.ymax, b.zmax)"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    np.testing.assert_allclose(np.array(r.stdout.split(), float).reshape(2, 3), [lo, hi], atol=0.05 * (hi - lo).max())


@pytest.mark.slow
def test_reconstruct_ranks_retrieved_training_parts_beside_the_generated_ones(demo_run, tmp_path):
    from img2cadseq.runs.retrieval import load_retrieval_library
    run, _ = demo_run
    library = load_retrieval_library(run)  # the align stage wrote it beside the bank
    with np.load(run / "tokens" / "tokens.npz") as t:
        train = set(t["ids"][t["splits"] == "train"].tolist())
    assert library is not None and set(library.ids) <= train and len(library) >= 2
    _, points = _a_render(run, tmp_path, "ring_washer")
    np.save(tmp_path / "cloud.npy", points * 40.0)
    r = _reconstruct(run, "--points", str(tmp_path / "cloud.npy"), "-o", str(tmp_path / "r.step"), "--candidates",
                     "2", "--retrieved", "2", "--steps", "5", "--no-fit")
    assert r.returncode == 0, r.stderr[-2000:]
    cands = json.loads((tmp_path / "r.report.json").read_text())["candidates"]
    assert sorted(c["sample"] for c in cands) == [0, 1, 2, 3]
    retrieved = sorted((c for c in cands if c.get("retrieved")), key=lambda c: c["sample"])
    # the two after the generated ones, training parts of the library, with no tokens of their own;
    # a training part is a valid solid, so it is ranked by its Chamfer with the rest
    assert [c["sample"] for c in retrieved] == [2, 3] and all(c["tokens"] == [] for c in retrieved)
    assert {c["retrieved"] for c in retrieved} <= set(library.ids) and len({c["retrieved"] for c in retrieved}) == 2
    assert all(c["valid"] and c["chamfer"] is not None for c in retrieved)
    valid = [c for c in cands if c["valid"]]
    assert cands[:len(valid)] == valid and [c["chamfer"] for c in valid] == sorted(c["chamfer"] for c in valid)


RECONSTRUCT_BAD_INPUT = [
    (lambda p: p.write_bytes(b"not an image at all"), ["IMG"], "not a readable image"),
    (lambda p: p.write_bytes(b""), ["IMG"], "not a readable image"),
    (None, ["missing.png"], "no such file"),
    (lambda p: p.write_text("0 0 0\n1 nan 1\n" * 20), ["--points", "IMG"], "NaN"),
    (None, [], "give either IMAGE (one or several views of one part) or --points"),
]


@pytest.mark.parametrize("make,args,message", RECONSTRUCT_BAD_INPUT)
def test_reconstruct_bad_input_is_one_line_and_exit_2(tmp_path, make, args, message, capsys, monkeypatch):
    first = (make, args, message) == RECONSTRUCT_BAD_INPUT[0]
    path = tmp_path / ("cloud.xyz" if "--points" in args else "photo.png")
    if make:
        make(path)
    args = [str(path) if a == "IMG" else a for a in args]
    # no trained run is needed: the input is read and refused before any model is loaded
    argv = ["reconstruct", *args, "-o", str(tmp_path / "out.step"), "--checkpoint", str(tmp_path / "no-run")]
    if first:  # as a user runs it
        r = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    else:  # the same main() in this process (a Python start costs 3-7 s)
        monkeypatch.chdir(tmp_path)
        from img2cadseq.cli import main
        r = main_in_process(main, argv, capsys)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_reconstruct_without_a_trained_run_is_exit_2(tmp_path):
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(64, 3)))
    r = subprocess.run([*CLI, "reconstruct", "--points", str(cloud), "-o", str(tmp_path / "o.step"), "--checkpoint",
                        str(tmp_path / "no-run")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no diffusion/model.pt" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_run_all_evaluates_every_setting_with_the_baselines_beside_the_full_model(demo_run):
    out, _ = demo_run
    import torch
    assert torch.load(out / "baselines" / "no_bridge" / "diffusion" / "model.pt",
                      weights_only=True)["condition"] == "image_features"
    assert torch.load(out / "baselines" / "flat_codebook" / "vqvae" / "cc" / "model.pt",
                      weights_only=True)["codec"]["encoding"] == "flat"
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    expected = {"image": ("cd", "hf", "seg_acc"), "points": ("acc_err", "comp_err", "precision", "recall"),
                "unconditional": ("mmd", "cov", "jsd", "ir", "novelty", "uniqueness")}
    for setting, keys in expected.items():
        assert set(keys) <= set(metrics[setting]), setting  # None where no prediction was valid
    for name, settings in {"retrieval": ("image", "points"), "flat_codebook": ("image", "points", "unconditional"),
                           "no_bridge": ("image", "unconditional")}.items():
        for setting in settings:
            assert set(expected[setting]) <= set(metrics["baselines"][name][setting]), (name, setting)
    # retrieval returns a training part, which always compiles: every held-out model is scored
    retrieval = metrics["baselines"]["retrieval"]["image"]
    assert retrieval["scored"] == retrieval["models"] == metrics["models"] and 0 <= retrieval["seg_acc"] <= 1
    # the product (generated + 2 retrieved): never fewer parts scored than retrieval alone
    for setting in ("image", "points"):
        assert metrics["baselines"]["product"][setting]["scored"] == metrics["models"], setting
    assert 0 <= metrics["unconditional"]["ir"] <= 1
    report = (out / "eval" / "report.md").read_text()
    assert "## Image-conditioned" in report and "this run: Model 1" in report and "paper: Model 3" in report
    assert "this run: product (generated + retrieved)" in report
    for figure in ("grid.png", "distributions.png"):
        assert (out / "eval" / figure).stat().st_size > 1000


@pytest.mark.slow
def test_evaluate_job_alone_on_one_setting(demo_run, tmp_path):
    run, _ = demo_run
    r = subprocess.run([sys.executable, str(REPO / "jobs" / "evaluate.py"), "--run", str(run), "--setting", "points",
                        "--baselines", "retrieval", "--points", "1000", "--candidates", "2", "--steps", "10",
                        "-o", str(tmp_path / "ev")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["settings"] == ["points"] and "image" not in metrics and metrics["points_per_shape"] == 1000
    # --fit 2 and --product 2 by default
    assert set(metrics["baselines"]) == {"retrieval", "full_fit", "retrieval_fit", "product", "product_fit"}
    # the retrieved part really went through the fit (kept, or reverted with its reason)
    pairs = json.loads((tmp_path / "ev" / "per_model.json").read_text())["pairs"]["points"]
    fits = [p for p in pairs if p["method"] == "retrieval_fit" and p.get("valid_candidates")]
    assert fits and all(p["fitted"] or p["fit_reverted"] for p in fits), fits
    # the product's pick is one of its sources': where it is a generated candidate, it is the full model's
    by = {(p["id"], p["method"]): p for p in pairs}
    for p in (p for p in pairs if p["method"] == "product" and "metrics" in p):
        if not p["from_retrieved"]:
            assert p["metrics"]["cd"] == by[(p["id"], "full")]["metrics"]["cd"]


@pytest.mark.parametrize("args,message", [
    (["--run", "NO_RUN"], "not a trained run"),
    (["--run", "NO_RUN", "--setting", "sketches"], "--setting: unknown setting 'sketches'"),
    (["--run", "NO_RUN", "--setting", "image,sketches"], "--setting: unknown setting 'sketches'"),
    (["--run", "NO_RUN", "--baselines", "oracle"], "unknown 'oracle'"),
])
def test_evaluate_bad_input_is_one_line_and_exit_2(tmp_path, args, message, capsys):
    first = args == ["--run", "NO_RUN"]
    args = [str(tmp_path / "no-run") if a == "NO_RUN" else a for a in args]
    # the first as a user runs it; the others the same script in this process (a Python start costs 3-7 s)
    if first:
        r = subprocess.run([sys.executable, str(REPO / "jobs" / "evaluate.py"), *args], capture_output=True, text=True,
                           timeout=120)
    else:
        r = script_in_process(REPO / "jobs" / "evaluate.py", args, capsys)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@needs_deepcad
def test_real_parts_job_reports_every_part(demo_run, tmp_path):
    """jobs/eval_real_parts.py: the real DeepCAD samples rendered, reconstructed from view 0
    and from their clouds; every part is a row, the two with empty profiles say why."""
    run, _ = demo_run
    out = tmp_path / "real"
    r = subprocess.run([sys.executable, str(REPO / "jobs" / "eval_real_parts.py"), "--run", str(run), "--out", str(out),
                        "--candidates", "2", "--steps", "5"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    table = (out / "real_parts.md").read_text()
    assert "`/" not in table  # no absolute path of this machine: the table ships with the model
    rows = [line for line in table.splitlines() if line.startswith("| 0")]
    assert len(rows) == len(deepcad_files())
    assert sum("not prepared: EmptyProfileError" in line for line in rows) == len(deepcad_files()) - len(
        compilable_deepcad_files())
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["split"] == "all" and metrics["models"] == len(compilable_deepcad_files())
