"""`run_sweep(request)`: a Ray Tune sweep over a trained run, into RUN/sweep/<name>/.

- `--stage align`: each trial is a real run of the alignment stage (`trials.align_trial`);
  ASHA stops the weaker trials early on the held-out retrieval they report during
  training; the completed ones also report the held-out Chamfer.
- `--stage sampler`: each trial scores the run's sampler with other options.

Trials are ranked by `--objective` (chamfer, the default, or retrieval) among those that
completed. Tune's own experiment folder is RUN/sweep/<name>/tune; `resume=True` finishes
a stopped sweep from it (the request is read back from sweep.json) without rerunning the
trials that completed.

Resources: every trial reserves `trial_cpus`, and a training trial's one Ray Train worker
`cpus_per_worker`; `max_concurrent_trials` times their sum must fit the cluster's CPUs
(beyond it a trial's worker waits forever, so that is refused up front).
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from img2cadseq.config import ConfigError
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.plainfile import load_plain
from img2cadseq.ray_session import ray_session
from img2cadseq.runs.layout import RunLayout
from img2cadseq.sweep.objective import heldout_set
from img2cadseq.sweep.outputs import OBJECTIVES, saved_statuses, trial_rows, write_outputs
from img2cadseq.sweep.space import SweepSpace, load_space
from img2cadseq.sweep.trials import TRAINABLES, TrialContext
from img2cadseq.train.config import PROFILES, align_profile


@dataclass
class SweepRequest:
    run: str
    data: str
    num_samples: int = 8
    stage: str = "align"
    profile: str = ""              # "": the run's own (its run.json), else cpu
    max_steps: int = 0             # 0: the profile's steps per training trial
    config: str | None = None      # a config file over default.yaml
    name: str = ""                 # default: the stage
    objective: str = "chamfer"
    resume: bool = False


def sweep_dir(req: SweepRequest) -> Path:
    return Path(req.run).resolve() / "sweep" / (req.name or req.stage)


def check_request(req: SweepRequest) -> SweepSpace:
    run = RunLayout(req.run)
    if not run.root.is_dir():
        raise ConfigError(f"{req.run}: no such run folder")
    run.require_trained()
    if not (Path(req.data) / "manifest.json").is_file():
        raise ConfigError(f"{req.data}: not a prepared data folder (no manifest.json)")
    if req.objective not in OBJECTIVES:
        raise ConfigError(f"--objective must be one of {', '.join(OBJECTIVES)}, not {req.objective!r}")
    if req.stage == "sampler" and req.objective != "chamfer":
        raise ConfigError("--stage sampler trains nothing, so it has no retrieval: use --objective chamfer")
    if req.profile not in PROFILES:
        raise ConfigError(f"unknown profile {req.profile!r}; known: {', '.join(PROFILES)}")
    if req.stage == "align":
        check_warm_start(run, req.profile)
    if req.num_samples < 1:
        raise ConfigError("--num-samples must be at least 1")
    if req.max_steps < 0:
        raise ConfigError("--max-steps must be positive (0: the profile's)")
    if req.stage == "align" and not run.tokens_npz.is_file():
        raise ConfigError(f"{req.run}: no tokens/tokens.npz to train the alignment on")
    return load_space(req.stage, req.config)


def with_profile(req: SweepRequest) -> SweepRequest:
    """The request with its profile resolved: the one given, else the run's own (run.json), else cpu."""
    return dataclasses.replace(req, profile=req.profile or RunLayout(req.run).recorded_profile() or "cpu")


def check_warm_start(run: RunLayout, profile: str) -> None:
    """An alignment trial's embeddings condition the run's diffusion model (fine-tuned from
    it, or used as it is): the profile's embedding size must be the size that model takes."""
    if not run.diffusion_model.is_file():
        return
    cond_dim = load_plain(run.diffusion_model).get("config", {}).get("cond_dim")
    out_dim = align_profile(profile).point.out_dim
    if cond_dim is not None and cond_dim != out_dim:
        recorded = run.recorded_profile()
        hint = (f"the run was trained with --profile {recorded}: give that, or leave --profile out"
                if recorded and recorded != profile else "give the profile the run was trained with")
        raise ConfigError(f"--profile {profile}: its alignment embeds in {out_dim} dimensions, but the run's diffusion "
                          f"model is conditioned on {cond_dim}, so no trial could warm-start from it ({hint})")


def default_point(space: SweepSpace, profile: str) -> dict | None:
    """The profile's (or the reconstructor's) values of the swept parameters: the baseline trial."""
    if not space.settings.include_default or space.has_grid:
        return None
    if space.stage == "align":
        cfg = align_profile(profile)
        values = {"lam": cfg.point.lam, "beta": cfg.point.beta, "temperature": cfg.sequence.init_temperature,
                  "learnable_temperature": cfg.sequence.learnable_temperature,
                  "importance_weight": cfg.importance_weight}
    else:
        values = dataclasses.asdict(ReconstructOptions())
    return {k: values[k] for k in space.params}


def _stored_request(out: Path, req: SweepRequest, log) -> SweepRequest:
    """On --resume: the request the sweep started with (its config file copied beside it)."""
    stored = json.loads((out / "sweep.json").read_text())["request"]
    given = dataclasses.asdict(req)
    changed = [k for k in ("stage", "profile", "max_steps", "objective", "num_samples")
               if given[k] != stored[k] and given[k] != SweepRequest.__dataclass_fields__[k].default]
    if changed:
        log(f"sweep: --resume keeps the sweep's own {', '.join(changed)} (from {out / 'sweep.json'})")
    return dataclasses.replace(SweepRequest(**stored), resume=True)


def _check_fits(space: SweepSpace, cluster_cpus: float) -> None:
    s = space.settings
    per_trial = s.trial_cpus + s.cpus_per_worker
    if s.max_concurrent_trials * per_trial > cluster_cpus + 1e-9:
        raise ConfigError(f"settings: {s.max_concurrent_trials} concurrent trials x (trial_cpus {s.trial_cpus:g} + "
                          f"cpus_per_worker {s.cpus_per_worker:g}) need {s.max_concurrent_trials * per_trial:g} CPUs; "
                          f"the Ray cluster has {cluster_cpus:g} (lower max_concurrent_trials or cpus_per_worker)")


def run_sweep(req: SweepRequest, log=print) -> dict:
    """Run (or with req.resume, finish) a sweep; returns the summary (summary.json)."""
    out = sweep_dir(req)
    tune_dir = out / "tune"
    if req.resume:
        if not (out / "sweep.json").is_file() or not tune_dir.is_dir():
            raise ConfigError(f"{out}: no sweep to resume (start one without --resume)")
        req = _stored_request(out, req, log)
    elif tune_dir.exists():
        raise ConfigError(f"{out}: already holds a sweep; --resume finishes it, or give another --name")
    req = with_profile(req)
    space = check_request(req)
    split, ids, clouds = heldout_set(req.data, space.settings.heldout_split, space.settings.heldout_models)
    default = default_point(space, req.profile)
    if not req.resume:
        out.mkdir(parents=True, exist_ok=True)
        stored = dataclasses.replace(req, run=str(Path(req.run).resolve()), data=str(Path(req.data).resolve()))
        if req.config:  # the sweep keeps its own copy, so a resume reads the same space
            copy = out / ("config" + Path(req.config).suffix)
            shutil.copyfile(req.config, copy)
            stored = dataclasses.replace(stored, config=str(copy))
        (out / "sweep.json").write_text(json.dumps({"request": dataclasses.asdict(stored), "heldout_split": split,
                                                    "heldout_ids": ids, "default": default}, indent=1))
    log(f"sweep {space.stage}: {req.num_samples} sample(s) of {', '.join(space.params)}; held-out set: {len(ids)} "
        f"{split} models; objective {req.objective}; into {out}")
    t0 = time.time()
    with ray_session(dashboard=True):
        import ray  # Ray: loaded only where it is needed
        _check_fits(space, ray.cluster_resources().get("CPU", 0))
        results = _fit(req, space, out, split, clouds, default)
    rows = trial_rows(results, space, default, saved_statuses(tune_dir))
    summary = write_outputs(out, rows, space, req.objective,
                            {"heldout_split": split, "heldout_models": len(ids), "seconds": round(time.time() - t0, 1),
                             "profile": req.profile, "max_steps": req.max_steps}, expected=space.trials(req.num_samples))
    best = summary["best"]
    key = summary["objective_key"]
    if summary["unfinished"]:
        log(f"sweep: interrupted with {summary['unfinished']} trial(s) unfinished; finish it with the same command "
            f"and --resume (the outputs so far are in {out})")
    log(f"sweep: {summary['completed']} completed, {summary['stopped_early']} stopped early, {summary['error']} "
        f"errored of {summary['trials']} in {summary['seconds']:.0f} s; "
        + (f"best {key} {best[key]:.4g} (trial {best['trial']})" if best else "no trial completed")
        + (f" against the default's {summary['best_vs_default']['default']:.4g}" if "best_vs_default" in summary else "")
        + f"; {out / 'results.csv'}")
    return summary


def _fit(req: SweepRequest, space: SweepSpace, out: Path, split: str, clouds: list, default: dict | None):
    from ray import tune  # Ray: loaded only where it is needed
    from ray.tune.schedulers import ASHAScheduler  # Ray: loaded only where it is needed
    from ray.tune.search.basic_variant import BasicVariantGenerator  # Ray: loaded only where it is needed

    s = space.settings
    ctx = TrialContext(run=str(Path(req.run).resolve()), data=str(Path(req.data).resolve()),
                       trials_dir=str(out / "trials"), profile=req.profile, max_steps=req.max_steps,
                       heldout_split=split, clouds=clouds, settings=dataclasses.asdict(s))
    cpus = s.trial_cpus if space.stage == "align" else s.trial_cpus + s.cpus_per_worker
    trainable = tune.with_resources(tune.with_parameters(TRAINABLES[space.stage], ctx=ctx), {"cpu": cpus})
    if req.resume:
        return tune.Tuner.restore(str(out / "tune"), trainable, resume_unfinished=True, resume_errored=False,
                                  restart_errored=False).fit()
    scheduler = None
    if space.stage == "align":
        # iterations are reports: `reports` during training, then the final one
        scheduler = ASHAScheduler(metric="heldout_retrieval", mode="max", time_attr="training_iteration",
                                  max_t=s.reports + 1, grace_period=s.grace_period, reduction_factor=s.reduction_factor)
    # the generator's own max_concurrent: TuneConfig's max_concurrent_trials is ignored beside a search_alg
    search = BasicVariantGenerator(points_to_evaluate=[default] if default else None, random_state=s.seed,
                                   max_concurrent=s.max_concurrent_trials)
    tuner = tune.Tuner(trainable, param_space=space.param_space(),
                       tune_config=tune.TuneConfig(num_samples=req.num_samples, scheduler=scheduler, search_alg=search),
                       run_config=tune.RunConfig(name="tune", storage_path=str(out),
                                                 failure_config=tune.FailureConfig(max_failures=0), verbose=1))
    return tuner.fit()
