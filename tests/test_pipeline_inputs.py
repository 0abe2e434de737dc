"""The reconstructor's input handling, its snapping of a candidate, and the small helpers
of the image-side stages (no trained models needed)."""
import numpy as np
import pytest
import torch
from PIL import Image

from img2cadseq.models.image2points import ImageToPointsConfig, fuse_clouds
from img2cadseq.config import ConfigError, InputError
from img2cadseq.pipeline.candidates import SnapSettings
from img2cadseq.pipeline.inputs import load_image, load_points, normalize_points
from img2cadseq.geometry.framing import resize_square
from img2cadseq.models.alignment import bootstrap_indices
from img2cadseq.models.diffusion import DiffusionConfig
from img2cadseq.runs.stages import condition_rows
from img2cadseq.train.image2points_stage import subsample


def test_load_image_pads_to_a_square_with_the_border_colour(tmp_path):
    im = Image.new("RGB", (40, 20), (250, 250, 250))
    im.paste((10, 20, 30), (15, 5, 25, 15))
    im.save(tmp_path / "wide.png")
    arr = load_image(tmp_path / "wide.png")
    assert arr.shape == (40, 40, 3) and arr.dtype == np.uint8
    assert tuple(arr[0, 0]) == (250, 250, 250) and tuple(arr[20, 20]) == (10, 20, 30)  # centred
    assert load_image(tmp_path / "wide.png", 16).shape == (16, 16, 3)
    assert resize_square(arr, 8).shape == (8, 8, 3)


def test_load_image_reads_grey_and_rgba(tmp_path):
    Image.new("L", (30, 30), 128).save(tmp_path / "grey.png")
    Image.new("RGBA", (30, 30), (1, 2, 3, 255)).save(tmp_path / "rgba.png")
    assert load_image(tmp_path / "grey.png").shape == (30, 30, 3)
    assert tuple(load_image(tmp_path / "rgba.png")[5, 5]) == (1, 2, 3)
    Image.new("RGBA", (30, 30), (1, 2, 3, 0)).save(tmp_path / "clear.png")
    assert tuple(load_image(tmp_path / "clear.png")[5, 5]) == (255, 255, 255)  # transparent -> white


@pytest.mark.parametrize("make,message", [
    (lambda p: p.write_bytes(b"GIF89a broken"), "not a readable image"),
    (lambda p: p.write_bytes(b""), "not a readable image"),
    (lambda p: Image.new("RGB", (4, 300)).save(p), "too small"),
    # 41 million pixels (a 1-bit image keeps the file and the test small)
    (lambda p: Image.new("1", (6400, 6400)).save(p), "more than the 40,000,000"),
])
def test_bad_images_are_refused_with_a_reason(tmp_path, make, message):
    path = tmp_path / "x.png"
    make(path)
    with pytest.raises(InputError, match=message):
        load_image(path)


def test_missing_image_is_refused(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_image(tmp_path / "nope.png")


def test_load_points_reads_text_npy_and_ply(tmp_path):
    import trimesh
    pts = np.random.default_rng(0).normal(size=(50, 3))
    np.savetxt(tmp_path / "a.xyz", pts)
    np.savetxt(tmp_path / "a.csv", np.c_[pts, np.ones(50)], delimiter=",")  # extra columns are ignored
    np.save(tmp_path / "a.npy", pts)
    trimesh.PointCloud(pts).export(tmp_path / "a.ply")
    for name in ("a.xyz", "a.csv", "a.npy", "a.ply"):
        np.testing.assert_allclose(load_points(tmp_path / name), pts, atol=1e-6)


@pytest.mark.parametrize("content,message", [
    ("0 0 0\n" + "1 nan 1\n" * 20, "NaN or infinite"),
    ("0 0 0\n1 inf 1\n" * 10, "NaN or infinite"),
    ("0 0 0\n1 1 1\n", "at least 16"),
    ("1 2 3\n" * 20, "every point is the same"),
    ("1 2\n3 4\n" * 10, "expected N x 3"),
    ("hello world\n", "not a readable point file"),
])
def test_bad_point_files_are_refused(tmp_path, content, message):
    (tmp_path / "c.xyz").write_text(content)
    with pytest.raises(InputError, match=message):
        load_points(tmp_path / "c.xyz")


def test_unknown_point_file_type_is_refused(tmp_path):
    (tmp_path / "c.docx").write_text("0 0 0")
    with pytest.raises(InputError, match="unknown point file type"):
        load_points(tmp_path / "c.docx")


def test_normalize_points_known_answer():
    pts = np.array([[0.0, 0, 0], [10, 0, 0], [10, 4, 2], [0, 4, 2]])
    out, scale, translate = normalize_points(pts)
    assert scale == pytest.approx(0.15)  # largest extent 10 -> half-extent 0.75
    np.testing.assert_allclose(out.min(0), [-0.75, -0.3, -0.15])
    np.testing.assert_allclose(out.max(0), [0.75, 0.3, 0.15])
    np.testing.assert_allclose(pts * scale + translate, out)


def test_bootstrap_indices_and_subsample_draw_distinct_points():
    gen = torch.Generator().manual_seed(0)
    idx = bootstrap_indices(3, 100, 40, "cpu", gen)
    assert idx.shape == (3, 40) and all(len(set(r.tolist())) == 40 for r in idx)
    assert not torch.equal(idx[0], idx[1])
    assert bootstrap_indices(2, 10, 50, "cpu").shape == (2, 10)
    pts = torch.randn(2, 30, 3)
    sub = subsample(pts, 12)
    assert sub.shape == (2, 12, 3)
    assert all((sub[b, :, None] == pts[b][None]).all(-1).any(-1).all() for b in range(2))
    assert subsample(pts, 64) is pts


def test_condition_rows_order_rows_by_id_flag_missing_ones_and_pack_the_layout(tmp_path):
    z = np.arange(3 * 2 * 4, dtype=np.float32).reshape(3, 2, 4)
    points = np.arange(3 * 2 * 5 * 3, dtype=np.float16).reshape(3, 2, 5, 3) / 100
    np.savez(tmp_path / "bank.npz", ids=np.array(["a", "b", "c"]), z=z, points=points)
    np.savez(tmp_path / "old.npz", ids=np.array(["a", "b", "c"]), z=z)
    only_z = DiffusionConfig(vocab_size=8, seq_len=4, cond_dim=4)
    both = DiffusionConfig(vocab_size=8, seq_len=4, cond_dim=4, cond_layout="points+z", cond_points=5)
    for bank in ("bank.npz", "old.npz"):  # a bank from before the point tokens still serves z_P
        out, has, _ = condition_rows(tmp_path / bank, ["c", "x", "a"], only_z)
        assert has.tolist() == [True, False, True]
        np.testing.assert_array_equal(out[0].numpy(), z[2])
        np.testing.assert_array_equal(out[2].numpy(), z[0])
        assert not out[1].any()
    out, has, _ = condition_rows(tmp_path / "bank.npz", ["c", "x", "a"], both)
    assert out.shape == (3, 2, 4 + 15)
    np.testing.assert_array_equal(out[0, :, :4].numpy(), z[2])
    np.testing.assert_array_equal(out[0, :, 4:].numpy(), points[2].reshape(2, 15).astype(np.float32))
    with pytest.raises(ConfigError, match="rebuild it"):
        condition_rows(tmp_path / "old.npz", ["a"], both)


def _reconstruction(kind="image", scale=1.0, translate=(0.0, 0.0, 0.0)):
    """A Reconstruction whose best candidate is a box of 0.04 x 0.03 x 0.01 (normalised frame)."""
    from img2cadseq.cad import kernel
    from img2cadseq.pipeline.candidates import Candidate, Reconstruction
    from shapes import box
    program = box()
    shape, info = kernel.compile_valid(program)
    cand = Candidate(0, 0, [1, 2], True, "", 0.01, info.faces, program, shape)
    return Reconstruction([cand], np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(4), kind, scale, np.asarray(translate))


def _box_mm(step):
    from img2cadseq.cad import kernel
    lo, hi = np.array(kernel.bounding_box(kernel.read_step(step))).reshape(2, 3)
    return sorted(hi - lo)


def test_every_output_keeps_the_whole_stem_given(tmp_path):
    from img2cadseq.pipeline.outputs import RESULT_FILES, write_result
    report = write_result(_reconstruction(), tmp_path / "part.v2", all_candidates=True)
    for name in [f"part.v2.{ext}" for ext in RESULT_FILES] + ["part.v2_candidates/candidate_00.step"]:
        assert (tmp_path / name).is_file(), name
    assert not (tmp_path / "part.step").exists() and report["best"]["files"]["step"] == "part.v2.step"
    # the report names its files relative to its folder: never this machine's path
    assert str(tmp_path) not in (tmp_path / "part.v2.report.json").read_text()
    assert report["candidates"][0]["files"]["step"] == "part.v2_candidates/candidate_00.step"
    assert report["best"]["variables"] and report["variable_unit"] == "mm (assumed scale)"
    # an image has no scale: 1 unit = 100 mm
    np.testing.assert_allclose(_box_mm(tmp_path / "part.v2.step"), [1.0, 3.0, 4.0], rtol=1e-6)


@pytest.mark.parametrize("kind, scale, translate, size_mm", [("image", 1.0, (0, 0, 0), None),
                                                            ("points", 2.0, (0.1, -0.3, 0.2), None),
                                                            ("points", 2.0, (0.1, 0, 0), 50.0),
                                                            ("image", 1.0, (0, 0, 0), 80.0)])
def test_the_cloud_is_written_in_the_steps_frame_and_units(tmp_path, kind, scale, translate, size_mm):
    """OUT.points.ply: the corners of the part's box given as the cloud come out on the
    corners of the STEP's box, whatever the input's frame and the size asked."""
    import trimesh

    from img2cadseq.cad import kernel
    from img2cadseq.pipeline.outputs import write_result
    rec = _reconstruction(kind, scale, translate)
    rec.coarse_points = np.array(kernel.bounding_box(rec.best.shape)).reshape(2, 3)
    report = write_result(rec, tmp_path / "p", size_mm=size_mm)
    assert report["best"]["files"]["points.ply"] == "p.points.ply"
    cloud = np.asarray(trimesh.load(tmp_path / "p.points.ply").vertices)
    step_box = np.array(kernel.bounding_box(kernel.read_step(tmp_path / "p.step"))).reshape(2, 3)
    np.testing.assert_allclose(cloud, step_box, atol=1e-6 * np.abs(step_box).max())


def test_size_mm_fixes_the_scale_of_every_file(tmp_path):
    import subprocess
    import sys
    from img2cadseq.pipeline.outputs import write_result
    report = write_result(_reconstruction(), tmp_path / "p", size_mm=80.0)
    assert report["units"].startswith("mm") and "80" in report["units"]
    np.testing.assert_allclose(_box_mm(tmp_path / "p.step"), [20.0, 60.0, 80.0], rtol=1e-6)
    # a point file's frame (scale 2, so its units are half the normalised ones), then 50 mm
    write_result(_reconstruction("points", 2.0, (0.1, 0, 0)), tmp_path / "q", size_mm=50.0)
    np.testing.assert_allclose(_box_mm(tmp_path / "q.step"), [12.5, 37.5, 50.0], rtol=1e-6)
    r = subprocess.run([sys.executable, "-c", "import runpy; b = runpy.run_path('p.py')['result'].val().BoundingBox();"
                        "print(b.xlen, b.ylen, b.zlen)"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr[-1000:]
    np.testing.assert_allclose(sorted(map(float, r.stdout.split())), [20.0, 60.0, 80.0], rtol=1e-4)


def test_fuse_clouds_averages_global_and_resamples_dense_views():
    global_cfg = ImageToPointsConfig(image_size=32, patch_size=8, n_points=10, n_queries=10, decoder="global")
    a, b, c = (np.full((10, 3), v, np.float32) for v in (1.0, 2.0, 6.0))
    one = np.arange(30, dtype=np.float32).reshape(10, 3)
    assert np.array_equal(fuse_clouds(global_cfg, [one]), one)
    fused = fuse_clouds(global_cfg, [a, b, c])
    assert fused.shape == (10, 3) and fused.dtype == np.float32 and np.allclose(fused, 3.0)
    with pytest.raises(ValueError, match="no clouds"):
        fuse_clouds(global_cfg, [])
    with pytest.raises(ValueError, match="different shapes"):
        fuse_clouds(global_cfg, [a, one[:5]])
    # dense: each view sees one face of a unit box; the union keeps both, thinned to N
    dense_cfg = ImageToPointsConfig(image_size=32, patch_size=8, dense_size=16, n_points=64, n_queries=16)
    rng = np.random.default_rng(0)
    front = np.c_[np.full(64, 0.5), rng.uniform(-0.5, 0.5, (64, 2))].astype(np.float32)
    back = front * np.array([-1, 1, 1], np.float32)
    fused = fuse_clouds(dense_cfg, [front, back])
    assert fused.shape == (64, 3)
    assert 24 <= (fused[:, 0] > 0).sum() <= 40  # an even share of each face, not one view's points


def _noisy_part(index: int):
    """A generated part with every length moved by up to 0.2 % (equal values alike), and a
    target cloud on its own surface."""
    from img2cadseq.cad import kernel
    from img2cadseq.cad.snap_measure import perturb_consistently
    from img2cadseq.synth.families import generate_part
    from img2cadseq.pipeline.candidates import ranking_points
    noisy = perturb_consistently(generate_part(index), lambda v, rng: v * (1 + rng.uniform(-2e-3, 2e-3)), seed=index)
    return noisy, ranking_points(kernel.compile_valid(noisy)[0], 1024, np.random.default_rng(1)).astype(np.float32)


def test_a_snapped_candidate_is_kept_valid_with_its_summary():
    from img2cadseq.isolated import process_worker
    from img2cadseq.pipeline.candidates import evaluate_candidate
    from img2cadseq.pipeline.chain import CandidateJob, compile_isolated
    noisy, target = _noisy_part(17)
    plain = evaluate_candidate(0, [], noisy, target, 0, 512)
    # in mm (the part's units are metres): an extent of 0.998 mm goes to 1 mm, a slanted pair becomes perpendicular;
    # in the isolated child, as the chain compiles every candidate
    job = CandidateJob(0, [], noisy, "", target, 0, 512, SnapSettings(mm_per_unit=1000.0))
    cand = compile_isolated(process_worker(), job, 120.0)
    valid, reason, chamfer, faces, program, snap = (cand.valid, cand.reason, cand.chamfer, cand.faces, cand.program,
                                                    cand.snap)
    assert cand.shape is None  # an OCC shape does not cross processes
    assert valid and reason == "" and faces > 0 and program != noisy and plain.snap is None
    assert snap["applied"] and snap["reverted"] is None and snap["snaps"] == len(snap["relations"]) >= 2
    assert {r["relation"] for r in snap["relations"]} >= {"parallel/perpendicular", "round extent"}
    assert snap["chamfer_before"] == plain.chamfer and snap["chamfer_after"] == chamfer
    assert chamfer <= 1.02 * plain.chamfer


def test_a_snap_that_moves_the_part_is_reverted_with_its_reason():
    from img2cadseq.pipeline.candidates import evaluate_candidate
    noisy, target = _noisy_part(15)
    # a tolerance of 20 % of the diagonal makes two distinct sketch planes one
    cand = evaluate_candidate(0, [], noisy, target, 0, 512, SnapSettings(tolerance=0.2))
    assert cand.valid and cand.program is noisy and not cand.snap["applied"] and cand.snap["snaps"] >= 1
    assert cand.snap["reverted"].startswith("chamfer +") and cand.snap["chamfer_after"] > 1.02 * cand.chamfer
    assert cand.chamfer == cand.snap["chamfer_before"] and cand.summary()["snap"] == cand.snap


def test_the_snap_option_of_reconstruct_and_its_config_file():
    from img2cadseq.config import ConfigError
    from img2cadseq.pipeline.options import ReconstructOptions
    assert ReconstructOptions().snap is True and ReconstructOptions.build({"snap": False}, "f").snap is False
    with pytest.raises(ConfigError, match="f: snap: expected true or false"):
        ReconstructOptions.build({"snap": 0}, "f")
