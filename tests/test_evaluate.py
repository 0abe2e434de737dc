"""The evaluation job's pieces on shapes with known answers (img2cadseq/eval/tasks.py,
evaluate.py, report.py); the whole job on a trained run is in test_run_all.py."""
import json

import numpy as np
import pytest
import shapes

from img2cadseq.cad.deepcad_json import program_to_deepcad
from img2cadseq.cad.errors import OpenLoopError
from img2cadseq.eval import metrics as M
from img2cadseq.eval import tasks
from img2cadseq.eval.evaluate import _summarise_pairs
from img2cadseq.eval.report import report_markdown, setting_table


def test_a_prediction_equal_to_its_truth_scores_perfectly():
    truth = json.dumps(program_to_deepcad(shapes.plate_with_hole()))
    r = tasks.pair_metrics(shapes.plate_with_hole(), truth, n_points=4000, seed=0)
    m = r["metrics"]
    # two independent 4,000-point samples of the same surface: CD is the sampling noise only,
    # about 2 x 0.5 / sqrt(density) = 0.029 for the normalised plate's ~3.3 units of area
    assert m["cd"] < 0.04 and m["cd_squared"] < 1e-3
    assert m["hf"] == 0.0 and m["seg_acc"] > 0.97
    assert m["precision"] == 1.0 and m["recall"] == 1.0  # every face matched one to one


def test_a_box_against_a_cylinder_is_far_and_mislabelled():
    truth = json.dumps(program_to_deepcad(shapes.cylinder()))
    m = tasks.pair_metrics(shapes.box(), truth, n_points=2000, seed=0, render_size=32)
    assert m["pred_image"].shape == (32, 32, 3) and m["truth_image"].shape == (32, 32, 3)
    m = m["metrics"]
    assert m["cd"] > 0.1
    # a box has no cylindrical face: only its points that land near a cap keep the right label
    assert m["seg_acc"] < 0.7
    assert m["recall"] < 1.0


def test_a_failed_prediction_is_recorded_with_its_reason_not_raised():
    truth = json.dumps(program_to_deepcad(shapes.box()))
    assert tasks.pair_metrics(None, truth, 500, 0) == {"error": "no prediction: the method gave no program"}
    assert tasks.pair_metrics(OpenLoopError("loop 1 is open"), truth, 500, 0)["error"] == "open loop: loop 1 is open"
    # a Python error's own text goes to the log, the row says what kind of failure it was
    assert tasks.pair_metrics(ValueError("could not convert"), truth, 500, 0)["error"] == \
        "invalid geometry: the geometry cannot be measured or built"
    r = tasks.pair_metrics(shapes.box(), "{not json", 500, 0)
    assert r["error"].startswith("unreadable program: the ground truth: "), r["error"]


def test_shape_clouds_are_in_the_unconditional_frame_and_keyed_by_geometry():
    a = tasks.shape_cloud(shapes.box(), 2000, seed=0)
    b = tasks.shape_cloud(json.dumps(program_to_deepcad(shapes.box())), 2000, seed=1)
    c = tasks.shape_cloud(shapes.cylinder(), 2000, seed=0)
    assert a["valid"] and a["cloud"].shape == (2000, 3)
    assert np.abs(a["cloud"]).max() == pytest.approx(1.0, abs=1e-6)
    assert np.allclose(a["cloud"].mean(0), 0, atol=1e-6)
    assert a["key"] == b["key"] != c["key"]  # the same solid, however it came
    bad = tasks.shape_cloud(OpenLoopError("no curve"), 2000, 0)
    assert bad == {"valid": False, "error": "open loop: no curve", "key": None, "cloud": None}


def test_pair_summary_averages_scored_pairs_and_counts_failures():
    rows = [{"metrics": {k: v for k in ("cd", "cd_squared", "hf", "seg_acc", "acc_err", "comp_err", "precision",
                                        "recall")}} for v in (0.1, 0.3)]
    rows += [{"error": "no valid candidate (3 self-intersecting profile)"},
             {"error": "no prediction: the method gave no program"}]
    s = _summarise_pairs(rows, n_models=4)
    assert s["cd"] == pytest.approx(0.2) and s["median"]["seg_acc"] == pytest.approx(0.2)
    assert (s["models"], s["scored"], s["failed"]) == (4, 2, 2)
    assert s["failures"] == {"no valid candidate": 1, "no prediction": 1}


def test_report_prints_this_run_scaled_as_the_paper_prints_it():
    metrics = {"image": {"cd": 0.0121, "hf": 0.022, "seg_acc": 0.972, "models": 5, "scored": 4},
               "baselines": {"retrieval": {"image": {"cd": 0.05, "hf": 0.0, "seg_acc": 0.5, "models": 5, "scored": 5}},
                             "no_bridge": {"image": {"missing": "not trained"}}}}
    table = setting_table(metrics, "image").splitlines()
    ours = next(line for line in table if line.startswith("| this run: full model"))
    assert ours == "| this run: full model | 1.21 | 2.20 | 97.20 | 4/5 scored |"
    paper = next(line for line in table if "paper: Img2CADSeq" in line)
    assert "| 1.21 | 2.20 | 97.20 |" in paper
    assert any(line.startswith("| this run: retrieval") and "| 5.00 |" in line for line in table)
    assert any("Model 3" in line and "not trained" in line for line in table)
    full = {"run": "r", "data": "d", "split": "test", "models": 5, "candidates": 8, "steps": 50,
            "points_per_shape": 10000, "seed": 0, "seconds": 1.0, **metrics}
    full["image"]["median"] = {"cd": 0.01}
    text = report_markdown(full)
    assert "## Image-conditioned" in text and "## Unconditional" not in text


def test_pairwise_chamfer_on_ray_equals_the_single_process_matrix():
    from img2cadseq.ray_session import ray_session, run_chunks
    rng = np.random.default_rng(0)
    gen = [rng.normal(size=(200, 3)) for _ in range(5)]
    ref = [rng.normal(size=(150, 3)) for _ in range(3)]
    with ray_session(num_cpus=2):
        d = tasks.pairwise_chamfer_on_ray(gen, ref, rows_per_task=2)
        clouds = run_chunks(tasks.cloud_chunk, [(shapes.box(), 0), (ValueError("x"), 0)], 1, 100, True)
    assert np.allclose(d, M.pairwise_chamfer(gen, ref))
    assert [c["valid"] for c in clouds] == [True, False]
