"""jobs/compare_reports.py: two evaluations' headline figures side by side."""
import json

from conftest import REPO, script_in_process

JOB = REPO / "jobs" / "compare_reports.py"


def _metrics(cd: float, ir: float, with_fit: bool) -> dict:
    m = {"run": "runs/x", "models": 3, "candidates": 4, "steps": 10, "paper_scale": {"cd": 100, "ir": 100},
         "image": {"cd": cd}, "unconditional": {"ir": ir},
         "baselines": {"retrieval": {"image": {"cd": cd + 0.01}}},
         "intervals": {"image": {"full": {"cd": [cd - 0.01, cd + 0.01]}}}}
    if with_fit:
        m["baselines"]["full_fit"] = {"image": {"cd": cd / 2}}
    return m


def test_compare_puts_each_method_and_metric_on_a_row_with_both_values(tmp_path, capsys):
    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(json.dumps(_metrics(0.25, 0.2, with_fit=False)))
    new.write_text(json.dumps(_metrics(0.10, 0.05, with_fit=True)))
    r = script_in_process(JOB, [old, new, "--labels", "v1,v2", "-o", tmp_path / "change.md"], capsys)
    assert r.returncode == 0, r.stderr
    rows = (tmp_path / "change.md").read_text().splitlines()
    assert "| setting | metric | method | v1 | v2 |" in rows
    assert "| image | cd (lower is better) | full | 25.00 [24.00, 26.00] | 10.00 [9.00, 11.00] |" in rows
    assert "| image | cd (lower is better) | full_fit | - | 5.00 |" in rows  # a method only the new one scored
    assert "| image | cd (lower is better) | retrieval | 26.00 | 11.00 |" in rows
    assert "| unconditional | ir (lower is better) | full | 20.00 | 5.00 |" in rows
    assert not any("flat_codebook" in row for row in rows)  # neither scored it


def test_compare_reports_a_missing_file_in_one_line(tmp_path, capsys):
    r = script_in_process(JOB, [tmp_path / "none.json", tmp_path / "none.json"], capsys)
    assert r.returncode == 2 and "compare_reports: error:" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_one_side_may_be_several_evaluations_of_one_run(tmp_path, capsys):
    old, conditioned, unconditional = tmp_path / "old.json", tmp_path / "a.json", tmp_path / "b.json"
    old.write_text(json.dumps(_metrics(0.25, 0.2, with_fit=False)))
    a = _metrics(0.10, 0.05, with_fit=False)
    del a["unconditional"]
    conditioned.write_text(json.dumps(a))
    unconditional.write_text(json.dumps({"run": "runs/x", "paper_scale": {"ir": 100}, "unconditional": {"ir": 0.07}}))
    r = script_in_process(JOB, [old, f"{conditioned},{unconditional}"], capsys)
    assert r.returncode == 0, r.stderr
    assert "| image | cd (lower is better) | full | 25.00 [24.00, 26.00] | 10.00 [9.00, 11.00] |" in r.stdout
    assert "| unconditional | ir (lower is better) | full | 20.00 | 7.00 |" in r.stdout


def test_models_both_sides_scored_get_a_paired_difference(tmp_path, capsys):
    for side, cds in (("old", {"a": 0.30, "b": 0.40, "c": 0.50, "x": 0.9}), ("new", {"a": 0.10, "b": 0.20, "c": 0.30})):
        (tmp_path / side).mkdir()
        (tmp_path / side / "metrics.json").write_text(json.dumps(_metrics(0.2, 0.1, with_fit=False)))
        (tmp_path / side / "per_model.json").write_text(json.dumps({"pairs": {"image": [
            {"id": i, "method": "full", "metrics": {"cd": v}} for i, v in cds.items()]}}))
    r = script_in_process(JOB, [tmp_path / "old" / "metrics.json", tmp_path / "new" / "metrics.json",
                                "--labels", "v1,v3"], capsys)
    assert r.returncode == 0, r.stderr
    # every shared model is 0.20 better: the interval is a point, wholly below 0
    assert "| image | cd (lower is better) | full | 3 | -20.00 | [-20.00, -20.00] | v3 better |" in r.stdout


def test_part_table_gives_each_model_a_row_with_its_cd_or_why_it_has_none(tmp_path, capsys):
    per_model = {"pairs": {"image": [
        {"id": "b", "method": "full", "metrics": {"cd": 0.1234}},
        {"id": "b", "method": "retrieval", "metrics": {"cd": 0.2}},
        {"id": "a", "method": "full", "reason": "no valid candidate (4 TokenError)", "error": "no prediction"},
        {"id": "a", "method": "retrieval", "metrics": {"cd": 0.05}}]}}
    path = tmp_path / "per_model.json"
    path.write_text(json.dumps(per_model))
    r = script_in_process(REPO / "jobs" / "part_table.py", [path], capsys)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "Valid STEP: full 1/2, retrieval 2/2." in lines[0]
    assert "| model | full | retrieval |" in lines
    assert lines[-2:] == ["| a | no valid STEP: no valid candidate (4 TokenError) | 5.00 |", "| b | 12.34 | 20.00 |"]
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    r = script_in_process(REPO / "jobs" / "part_table.py", [bad], capsys)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
