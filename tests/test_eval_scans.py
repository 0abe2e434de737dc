"""The scans evaluation's bookkeeping (eval/scans.py, jobs/eval_scans.py): the held-out
meshes it picks, its summary and table (known answers), and its one-line bad input."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

from img2cadseq.data.splits import NAMED_SPLITS
from img2cadseq.eval.scans import heldout_meshes, mesh_points, per_part_table, summarise

REPO = Path(__file__).resolve().parents[1]


def _row(i, cd, cd_fit, fitted=True):
    return {"id": f"p{i}", "scan": {"triangles": 12}, "seconds": 1.0, "fit_s": 0.5 + i,
            "full": {"valid": cd is not None, "cd": cd, "valid_candidates": 3},
            "full_fit": {"valid": cd_fit is not None, "cd": cd_fit, "fitted": fitted}}


def test_heldout_meshes_are_the_test_half_of_the_split(tmp_path):
    split = json.loads(NAMED_SPLITS["cadprompt"].read_text())
    for model_id in split["test"][:2] + split["train"][:2]:
        trimesh.creation.box((1, 2, 3)).export(tmp_path / f"{model_id}.stl")
    assert [p.stem for p in heldout_meshes(tmp_path)] == [m for m in split["test"] if m in split["test"][:2]]


def test_summary_and_table_known_answers():
    rows = [_row(0, 0.2, 0.1), _row(1, 0.4, 0.2), _row(2, None, 0.3, fitted=False), {"id": "bad", "error": "x: empty"}]
    s = summarise(rows)
    assert s["parts"] == 4 and s["unreadable"] == 1
    assert s["full"]["valid"] == 2 and s["full"]["valid_rate"] == 0.5 and s["full"]["cd"] == pytest.approx(0.3)
    assert s["full_fit"]["valid"] == 3 and s["full_fit"]["cd"] == pytest.approx(0.2)
    assert s["fit_minus_full"]["n"] == 2 and s["fit_minus_full"]["mean"] == pytest.approx(-0.15)
    assert s["fit_ratio"] == pytest.approx(0.15 / 0.3) and s["fit_seconds_max"] == pytest.approx(2.5)
    table = per_part_table(rows).splitlines()
    assert table[2] == "| p0 | 12 | 3 | 20.00 | 10.00 | yes | 1.0 |"
    assert table[4].startswith("| p2 | 12 | 3 | no valid STEP | 30.00 | no |") and "unreadable: x: empty" in table[5]


def test_mesh_points_are_in_the_metrics_frame(tmp_path):
    trimesh.creation.box((40.0, 20.0, 10.0)).apply_translation((100, 5, 0)).export(tmp_path / "b.stl")
    pts = mesh_points(tmp_path / "b.stl", 2000, 0)
    assert pts.shape == (2000, 3) and abs(pts.max(0) - pts.min(0)).max() == pytest.approx(1.5, rel=1e-3)
    assert abs(0.5 * (pts.max(0) + pts.min(0))).max() < 1e-2


def test_eval_scans_bad_input_is_one_line_exit_2(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "jobs" / "eval_scans.py"), "--input", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "none of the held-out cadprompt ids" in r.stderr
