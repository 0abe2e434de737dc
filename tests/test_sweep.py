"""`img2cadseq sweep`: the config checks (no Ray), then real tiny sweeps on Ray Tune over the
tiny demo run: training trials on Ray Train, an errored trial, the sampler sweep, and a
resume after a real interruption (SIGINT to a running sweep)."""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import main_in_process, script_in_process
from img2cadseq.cli import main as cli_main
from img2cadseq.config import ConfigError, read_config_file
from img2cadseq.sweep.space import align_overrides, load_space

REPO = Path(__file__).resolve().parents[1]
TINY_SETTINGS = {"max_concurrent_trials": 2, "reports": 2, "heldout_models": 2, "objective_candidates": 2,
                 "objective_seeds": 1,
                 "objective_steps": 4}


def write_config(path: Path, settings: dict | None = None, **sections) -> str:
    path.write_text(json.dumps({"settings": {**TINY_SETTINGS, **(settings or {})}, **sections}))
    return str(path)


# --- the search space and settings -------------------------------------------------

def test_default_space_holds_the_paper_parameters():
    space = load_space("align")
    assert list(space.params) == ["lam", "beta", "temperature", "learnable_temperature", "importance_weight"]
    assert space.params["beta"].log_scale and space.params["lam"].values == (0.2, 0.9)
    sampler = load_space("sampler")
    assert set(sampler.params) == {"guidance", "truncation", "steps", "candidates"}


@pytest.mark.parametrize("section, message", [
    ({"align": {"lamda": {"uniform": [0.1, 0.9]}}}, "align.lamda: unknown parameter; known: lam, beta"),
    ({"align": {"lam": {"uniform": [0.5, 0.5]}}}, "empty range [0.5, 0.5]"),
    ({"align": {"beta": {"loguniform": [20, 1]}}}, "inverted range [20.0, 1.0]"),
    ({"align": {"beta": {"loguniform": [0, 1]}}}, "low must be positive"),
    ({"align": {"lam": {"choice": []}}}, "empty list of values"),
    ({"align": {"lam": {"normal": [0, 1]}}}, "unknown kind 'normal'"),
    ({"align": {"lam": [0.1, 0.9]}}, "expected one of"),
    ({"align": {"learnable_temperature": {"uniform": [0, 1]}}}, "takes choice or grid"),
    ({"sampler": {"steps": {"uniform": [5, 50]}}}, "takes integers"),
    ({"settings": {"max_concurent_trials": 2}}, "settings.max_concurent_trials: unknown key"),
    ({"settings": {"heldout_models": "8"}}, "settings.heldout_models: expected int"),
    ({"settings": {"reports": 0}}, "settings.reports: must be at least 1"),
    ({"tuning": {}}, "unknown section(s) tuning"),
])
def test_bad_space_is_one_line_naming_the_key(tmp_path, section, message):
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps(section))
    stage = "sampler" if "sampler" in section else "align"
    with pytest.raises(ConfigError) as e:
        load_space(stage, path)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_config_replaces_a_stage_space_and_overrides_settings(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("align:\n  lam: {grid: [0.3, 0.6]}\nsettings:\n  reports: 3\n")
    space = load_space("align", path)
    assert list(space.params) == ["lam"] and space.has_grid
    assert space.settings.reports == 3 and space.settings.heldout_models == 8


def test_best_config_nests_as_the_stage_config():
    from img2cadseq.train.config import align_profile, apply_overrides
    over = align_overrides({"lam": 0.3, "beta": 2.0, "temperature": 0.005, "learnable_temperature": False,
                            "importance_weight": 0.5})
    cfg = apply_overrides(align_profile("tiny"), over)
    assert (cfg.point.lam, cfg.point.beta, cfg.importance_weight) == (0.3, 2.0, 0.5)
    assert cfg.sequence.init_temperature == 0.005 and cfg.sequence.min_temperature == 0.005
    assert cfg.sequence.learnable_temperature is False


def _sweep_in_process(capsys, *args):
    """jobs/sweep.py ARGS in this process (a Python start costs 3-7 s; the resume test interrupts it as a user
    does, in a process of its own)."""
    return script_in_process(REPO / "jobs" / "sweep.py", list(args), capsys)


def test_missing_run_or_data_exits_2(tmp_path, capsys):
    r = _sweep_in_process(capsys, "--run", str(tmp_path / "nope"), "--data", str(tmp_path), "--num-samples", "2")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "no such run folder" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("config, options, message", [
    ({"candidate": 3}, [], "unknown key 'candidate'; known: candidates, retrieved, steps, truncation, guidance"),
    ({"steps": 2.5}, [], "steps: expected an integer"),
    ({"truncation": 0.9}, ["--candidates", "0"], "--candidates must be at least 1"),
    ({}, ["--truncation", "1.5"], "--truncation must be in (0, 1]"),
])
def test_reconstruct_config_is_checked_before_anything_loads(tmp_path, config, options, message, capsys):
    path = tmp_path / "best.json"
    path.write_text(json.dumps(config))
    args = ["reconstruct", "--points", str(tmp_path / "x.ply"), "-o", str(tmp_path / "x.step"), "--config", str(path),
            *options]
    if config == {"candidate": 3}:  # the first as a user runs it
        r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", *args], capture_output=True, text=True, timeout=120)
    else:  # the others the same main() in this process (a Python start costs 3-7 s)
        r = main_in_process(cli_main, args, capsys)
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr


# --- real sweeps on the tiny demo run ----------------------------------------------

@pytest.fixture(scope="module")
def tiny_run(demo_run):
    return demo_run[0]


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_unknown_parameter_on_the_command_line_exits_2(tiny_run, tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("align:\n  gamma: {uniform: [0, 1]}\n")
    r = _sweep_in_process(capsys, "--run", str(tiny_run), "--data", str(tiny_run / "data"), "--num-samples", "2",
                          "--config", str(cfg))
    assert r.returncode == 2 and "align.gamma: unknown parameter" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_the_profile_defaults_to_the_runs_own(tiny_run):
    from img2cadseq.runs.layout import RunLayout
    from img2cadseq.sweep.driver import SweepRequest, with_profile
    assert RunLayout(tiny_run).recorded_profile() == "tiny"
    assert with_profile(SweepRequest(run=str(tiny_run), data=str(tiny_run / "data"))).profile == "tiny"
    assert with_profile(SweepRequest(run=str(tiny_run), data="", profile="cpu")).profile == "cpu"


@pytest.mark.slow
def test_a_profile_that_cannot_warm_start_is_refused_before_any_trial(tiny_run, capsys):
    r = _sweep_in_process(capsys, "--run", str(tiny_run), "--data", str(tiny_run / "data"), "--num-samples", "4",
                          "--profile", "cpu", "--name", "wrong-profile")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "--profile cpu: its alignment embeds in 128 dimensions" in r.stderr
    assert "conditioned on 32" in r.stderr and "--profile tiny" in r.stderr and "Traceback" not in r.stderr
    assert not (tiny_run / "sweep" / "wrong-profile").exists()


@pytest.mark.slow
def test_four_trial_align_sweep(tiny_run, tmp_path, ray_local):
    from img2cadseq.sweep.driver import SweepRequest, run_sweep
    from img2cadseq.train.config import align_profile, apply_overrides
    # the base run's diffusion model as it is (the impossible-value sweep below adapts it to its trial)
    cfg = write_config(tmp_path / "s.json", {"diffusion_steps": 0})
    summary = run_sweep(SweepRequest(run=str(tiny_run), data=str(tiny_run / "data"), num_samples=4, profile="tiny",
                                     max_steps=6, config=cfg, name="four"))
    out = tiny_run / "sweep" / "four"
    rows = _rows(out / "results.csv")
    assert len(rows) == 4 and summary["error"] == 0
    assert {"lam", "beta", "temperature", "learnable_temperature", "importance_weight", "heldout_retrieval",
            "chamfer", "status", "seconds"} <= set(rows[0])
    assert all(r["status"] in ("completed", "stopped early") for r in rows)
    # the first trial is the profile's defaults, and it is never stopped (first at every rung)
    default = [r for r in rows if r["default"] == "True"]
    assert len(default) == 1 and float(default[0]["lam"]) == align_profile("tiny").point.lam
    done = [r for r in rows if r["status"] == "completed"]
    # a tiny model rarely compiles: a held-out model without a valid candidate counts as invalid_chamfer (1)
    assert done and all(0 < float(r["chamfer"]) <= 1 and 0 <= float(r["valid_rate"]) <= 1 for r in done)
    assert all(r["diffusion_steps"] == "0" for r in done)
    best = read_config_file(out / "best.json")
    cfg = apply_overrides(align_profile("tiny"), best)
    winner = min(done, key=lambda r: float(r["chamfer"]))
    assert cfg.point.lam == pytest.approx(float(winner["lam"]))
    assert (out / "objective.png").stat().st_size > 5000 and (out / "tune").is_dir()
    # each trial is a run folder of its own: the base run's codebooks and diffusion model linked, its own
    # alignment trained
    trial = out / "trials" / winner["trial"]
    assert (trial / "vqvae").is_symlink() and (trial / "align" / "model.pt").is_file()
    assert not (trial / "align").is_symlink() and (trial / "diffusion").is_symlink()


@pytest.mark.slow
def test_an_impossible_value_errors_one_trial_and_the_sweep_finishes(tiny_run, tmp_path, ray_local):
    from img2cadseq.sweep.driver import SweepRequest, run_sweep
    # diffusion_steps -1: the profile's, capped by max_steps (4)
    cfg = write_config(tmp_path / "s.json", {"diffusion_steps": -1}, align={"lam": {"grid": [0.5, 1.5]}})
    summary = run_sweep(SweepRequest(run=str(tiny_run), data=str(tiny_run / "data"), num_samples=1, profile="tiny",
                                     max_steps=4, config=cfg, name="impossible"))
    rows = {float(r["lam"]): r for r in _rows(tiny_run / "sweep" / "impossible" / "results.csv")}
    assert summary["error"] == 1 and rows[1.5]["status"] == "error"
    assert "lam must be in [0, 1]" in rows[1.5]["error"]
    assert rows[0.5]["status"] == "completed" and float(rows[0.5]["chamfer"]) > 0
    # the run's diffusion model adapted to the trial's alignment: a model of the trial's own
    assert rows[0.5]["diffusion_steps"] == "4"
    trial = tiny_run / "sweep" / "impossible" / "trials" / rows[0.5]["trial"]
    assert not (trial / "diffusion").is_symlink() and (trial / "diffusion" / "model.pt").is_file()
    assert read_config_file(tiny_run / "sweep" / "impossible" / "best.json") == {"point": {"lam": 0.5}}


@pytest.mark.slow
def test_sampler_sweep_writes_a_reconstruct_config(tiny_run, tmp_path, ray_local):
    from img2cadseq.sweep.driver import SweepRequest, run_sweep
    # values at which the shipped model reconstructs the cloud below whichever trial wins (the
    # product's defaults, the first trial, included): see the reconstruction at the end
    cfg = write_config(tmp_path / "s.json", sampler={"steps": {"choice": [4, 10]}, "candidates": {"choice": [6, 8]},
                                                   "truncation": {"uniform": [0.7, 0.9]}})
    summary = run_sweep(SweepRequest(run=str(tiny_run), data=str(tiny_run / "data"), num_samples=3, stage="sampler",
                                     profile="tiny", config=cfg, name="sampler"))
    out = tiny_run / "sweep" / "sampler"
    rows = _rows(out / "results.csv")
    assert len(rows) == 3 and summary["error"] == 0 and all(r["status"] == "completed" for r in rows)
    best = read_config_file(out / "best.json")
    assert set(best) == {"steps", "candidates", "truncation"}
    # the reconstructor takes it as it is: a known answer, the shipped model on the run's ring
    # washer (valid candidates at every seed 0..5 for each of the trials' values, measured; the
    # tiny run's own models rarely compile anything)
    cloud = tmp_path / "cloud.npy"
    import numpy as np
    from img2cadseq.eval.dataset import EvalData
    from img2cadseq.runs.layout import SHIPPED_RUN
    ds = EvalData(tiny_run / "data")
    points = next(item["points"] for item in map(ds.item, ds.rows("train")) if item["id"].startswith("ring_washer_"))
    np.save(cloud, points)
    r = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "reconstruct", "--points", str(cloud), "-o",
                        str(tmp_path / "p.step"), "--checkpoint", str(SHIPPED_RUN), "--config", str(out / "best.json"),
                        "--no-fit"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    # "best of K candidates": K from best.json
    assert re.search(rf"best of {best['candidates']} candidates", r.stdout), r.stdout + r.stderr
    report = json.loads((tmp_path / "p.report.json").read_text())
    assert len(report["candidates"]) == best["candidates"] and report["best"] is not None


@pytest.mark.slow
def test_resume_after_an_interruption_runs_only_the_remaining_trials(tiny_run, tmp_path, ray_local, capsys):
    cfg = write_config(tmp_path / "s.json", {"max_concurrent_trials": 1, "diffusion_steps": 0})
    out = tiny_run / "sweep" / "resume"
    trials = out / "trials"
    proc = subprocess.Popen([sys.executable, str(REPO / "jobs" / "sweep.py"), "--run", str(tiny_run), "--data",
                             str(tiny_run / "data"), "--num-samples", "2", "--profile", "tiny", "--max-steps", "4",
                             "--config", cfg, "--name", "resume"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    def running_after_a_finished_one() -> bool:
        # interrupt while a trial runs: one has finished (trial.json) and another has started
        started = {p.parent for p in trials.glob("*/starts.jsonl")}
        finished = {p.parent for p in trials.glob("*/trial.json")}
        return bool(finished) and bool(started - finished)

    deadline = time.time() + 600
    while time.time() < deadline and not running_after_a_finished_one():
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGINT)  # what Ctrl-C sends: Tune saves its state and stops the trials
    log, _ = proc.communicate(timeout=300)
    finished_before = {p.parent.name for p in trials.glob("*/trial.json")}
    assert proc.returncode == 130 and "--resume" in log, log[-3000:]
    before = _rows(out / "results.csv")
    assert len(finished_before) == 1 and any(r["status"] == "unfinished" for r in before)
    # the resume in this process (the interrupted sweep ran as a user runs it, above)
    r = _sweep_in_process(capsys, "--run", str(tiny_run), "--data", str(tiny_run / "data"), "--name", "resume",
                          "--resume")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rows = _rows(out / "results.csv")
    assert len(rows) == 2 and all(r["status"] in ("completed", "stopped early") for r in rows)
    for name in finished_before:  # started once: the resume did not rerun them
        assert len((trials / name / "starts.jsonl").read_text().splitlines()) == 1
    # the other trial: started before the interruption, then once more by the resume
    assert sum(len((trials / r["trial"] / "starts.jsonl").read_text().splitlines()) for r in rows) == 3
