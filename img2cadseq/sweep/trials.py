"""One sweep trial, run by Ray Tune as a function trainable.

A training trial is a real run of the alignment stage in its own run folder,
`RUN/sweep/<name>/trials/<trial id>/`, which links the base run's codebooks, tokens and
image -> points models and trains its own:
1. `align/`: the UA-DGCNN and sequence encoder with the trial's parameters, on a
   TorchTrainer whose reports (with the held-out retrieval, ASHA's signal) reach Tune
   through `TuneReportCallback`; then the condition bank;
2. `diffusion/`: the run's diffusion model adapted to the trial's embedding for
   `diffusion_steps` (a new alignment embeds clouds differently, so the run's model as it
   is would judge every trial by an embedding it was never trained on);
3. the held-out Chamfer through that chain, reported last with `final: 1`.

A sampler trial loads the run once and scores the held-out set with the trial's sampler
options; nothing is trained.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

from img2cadseq.models.diffusion import DiffusionConfig
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.plainfile import load_plain
from img2cadseq.runs.layout import RunLayout
from img2cadseq.sweep.objective import heldout_chamfer
from img2cadseq.sweep.space import align_overrides
from img2cadseq.train.align_stage import train_alignment
from img2cadseq.train.condition_bank import build_condition_bank
from img2cadseq.train.config import align_profile, apply_overrides, diffusion_profile
from img2cadseq.train.diffusion_stage import train_diffusion

LINKED = ("vqvae", "tokens", "image2points_base", "image2points")


@dataclass
class TrialContext:
    """What every trial of one sweep shares (passed with tune.with_parameters)."""
    run: str                       # the base run folder (absolute)
    data: str                      # the prepared data folder (absolute)
    trials_dir: str                # RUN/sweep/<name>/trials
    profile: str
    max_steps: int                 # 0: the profile's
    heldout_split: str
    clouds: list                   # the held-out ground-truth clouds, (N, 3) float32 each
    settings: dict                 # SweepSettings as a dict


def trial_folder(ctx: TrialContext) -> Path:
    from ray import tune  # Ray: loaded only where it is needed
    folder = Path(ctx.trials_dir) / tune.get_context().get_trial_id()
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def link_base_run(base: Path, trial: Path) -> None:
    """The trial's run folder shares the base run's fixed stages (symlinks)."""
    for name in LINKED:
        src, dst = base / name, trial / name
        if src.exists() and not dst.exists():
            dst.symlink_to(src.resolve(), target_is_directory=True)


def _log_start(folder: Path, config: dict) -> None:
    with open(folder / "starts.jsonl", "a") as f:
        f.write(json.dumps({"time": time.time(), "pid": os.getpid(), "config": config}) + "\n")


def _finish(folder: Path, metrics: dict) -> None:
    from ray import tune  # Ray: loaded only where it is needed
    (folder / "trial.json").write_text(json.dumps(metrics, indent=1, default=str))
    tune.report({**metrics, "final": 1})


def align_trial(config: dict, ctx: TrialContext) -> None:
    """Tune trainable: config = {lam, beta, temperature, ...} (the sampled parameters)."""
    from ray.tune.integration.ray_train import TuneReportCallback  # Ray: loaded only where it is needed

    t0 = time.time()
    s = ctx.settings
    folder = trial_folder(ctx)
    _log_start(folder, config)
    base = Path(ctx.run)
    link_base_run(base, folder)
    cfg = align_profile(ctx.profile)
    steps = ctx.max_steps or cfg.schedule.max_steps
    resources = {"num_workers": 1, "cpus_per_worker": s["cpus_per_worker"], "use_gpu": False, "max_failures": 0}
    cfg = apply_overrides(cfg, {
        "run": str(folder), "data": ctx.data, "heldout_split": ctx.heldout_split, "resources": resources,
        "schedule": {"max_steps": steps, "checkpoint_every": max(1, -(-steps // s["reports"]))},
        **align_overrides(config)})
    metrics = train_alignment(cfg, callbacks=[TuneReportCallback()])
    # one actor in the CPU share the trial's finished Train worker held: concurrent trials fit
    bank = replace(cfg.bank, workers=1, cpus_per_worker=s["cpus_per_worker"])
    build_condition_bank(folder, ctx.data, draws=cfg.bank_draws, resources=bank)
    adapt = diffusion_steps(s["diffusion_steps"], ctx.profile, ctx.max_steps)
    layout = RunLayout(folder)
    if adapt == 0:
        if not layout.diffusion.exists():
            layout.diffusion.symlink_to((base / "diffusion").resolve(), target_is_directory=True)
    else:
        base_model = RunLayout(base).diffusion_model
        model_cfg = DiffusionConfig(**load_plain(base_model)["config"])
        dcfg = diffusion_profile(ctx.profile)
        dcfg = apply_overrides(dcfg, {"run": str(folder), "model": model_cfg, "condition": "points",
                                      "init_from": str(base_model), "resources": resources,
                                      "schedule": {"max_steps": adapt, "checkpoint_every": adapt}})
        train_diffusion(dcfg)
    rec = Reconstructor(folder, device="cpu", steps=s["objective_steps"], snap=False, fit=False, retrieved=0)
    score = heldout_chamfer(rec, ctx.clouds, s["objective_candidates"], s["invalid_chamfer"], s["seed"],
                            s["objective_seeds"])
    _finish(folder, {"heldout_retrieval": metrics["heldout"].get("retrieval_accuracy", float("nan")),
                     "train_steps": metrics["steps"], "tau": metrics.get("tau"), "diffusion_steps": adapt,
                     **score, "trial_seconds": time.time() - t0})


def diffusion_steps(setting: int, profile: str, max_steps: int) -> int:
    """settings.diffusion_steps resolved: -1 is the profile's diffusion steps, capped by --max-steps."""
    if setting >= 0:
        return setting
    steps = diffusion_profile(profile).schedule.max_steps
    return min(steps, max_steps) if max_steps else steps


def sampler_trial(config: dict, ctx: TrialContext) -> None:
    """Tune trainable: config = {guidance, truncation, steps, candidates} (some of them)."""
    t0 = time.time()
    s = ctx.settings
    folder = trial_folder(ctx)
    _log_start(folder, config)
    opts = ReconstructOptions.build(config, "trial")
    rec = Reconstructor(ctx.run, opts, device="cpu", snap=False, fit=False, retrieved=0)  # the generator's own
    score = heldout_chamfer(rec, ctx.clouds, opts.candidates, s["invalid_chamfer"], s["seed"], s["objective_seeds"])
    _finish(folder, {**score, "trial_seconds": time.time() - t0})


TRAINABLES = {"align": align_trial, "sampler": sampler_trial}
