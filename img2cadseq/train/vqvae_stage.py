"""Train one level's VQ-VAE on Ray Train (DDP), then evaluate and export it.

`train_vqvae(cfg)` (driver): fits the level's feature codec on the train split, runs
`train_loop_per_worker` on a TorchTrainer, measures DeepCAD's autoencoding accuracies on
the held-out split and writes `<run>/vqvae/<level>/model.pt`.

`VQVAEStageConfig.encoding` picks the row encoding ("hierarchical", or the ablation's
"flat", `encoding.flat`); each level's codec records it, so the workers, the exported
model.pt and the token stage read the same features without being told.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from img2cadseq.config import ConfigError
from img2cadseq.data.datasets import load_program_features
from img2cadseq.models.fidelity import accuracy_by_stages, fit_residuals
from img2cadseq.models.level_sequences import LevelDataset, collate_level, fit_codec, level_sequences
from img2cadseq.models.levels import FeatureCodec
from img2cadseq.models.vqvae import LevelVQVAE, VQVAEConfig, export_state, load_state, reconstruction_counts, vqvae_loss
from img2cadseq.plainfile import load_plain, save_plain
from img2cadseq.runs.layout import RunLayout
from img2cadseq.train.common import (
    StageLog,
    fit_stage,
    global_batch,
    loader_total_steps,
    optimise,
    resume_state,
    unwrap,
    worker_setup,
)
from img2cadseq.train.config import VQVAEStageConfig


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def train_loop_per_worker(config: dict) -> None:
    """Train config["levels"] one after the other in this worker group.

    The checkpoint holds the finished levels' weights and the current level's full
    state, so a restarted group resumes mid-level.
    """
    rank, world, device = worker_setup(config)
    log = StageLog(config["stage_dir"], rank == 0)
    state = resume_state(log)
    done = dict(state["done"]) if state is not None else {}
    if state is not None:
        log.event("resume", level=state["current"]["level"] if state["current"] else None,
                  step=state["current"]["step"] if state["current"] else None, world_size=world)
    for level_config in config["levels"]:
        level = level_config["model"]["level"]
        if level in done:
            continue
        current = state["current"] if state is not None and state["current"] and \
            state["current"]["level"] == level else None
        done[level] = _train_level(level_config, config, current, done, rank, world, device)


def _train_level(level_config: dict, config: dict, current: dict | None, done: dict, rank: int, world: int,
                 device) -> dict:
    import ray.train.torch  # Ray: loaded only where it is needed
    sched = config["schedule"]
    model_cfg = VQVAEConfig(**level_config["model"])
    log = StageLog(Path(config["stage_dir"]) / model_cfg.level, rank == 0)
    if rank == 0:
        log.dir.mkdir(parents=True, exist_ok=True)
    codec = FeatureCodec.from_state_dict(level_config["codec"])
    programs = load_program_features(config["data"], "train", codec.spec.encoding)
    dataset = LevelDataset(model_cfg.level, programs, codec, model_cfg.max_len)
    loader = DataLoader(dataset, batch_size=sched["batch_size"], shuffle=True, collate_fn=collate_level,
                        drop_last=len(dataset) >= 2 * sched["batch_size"] * world)
    loader = ray.train.torch.prepare_data_loader(loader, move_to_device=False)
    total = loader_total_steps(loader, sched)

    model = LevelVQVAE(model_cfg)
    step, epoch = 0, 0
    if current is not None:
        model.load_state_dict(current["model"])
        step, epoch = current["step"], current["epoch"]
        log.truncate_after(step)
    log.event("start" if current is None else "resume", step=step, world_size=world, total_steps=total,
              device=str(device), global_batch=global_batch(sched, world))
    model = ray.train.torch.prepare_model(model)
    opt = torch.optim.AdamW(model.parameters(), lr=sched["lr"], weight_decay=sched["weight_decay"])
    if current is not None:
        opt.load_state_dict(current["optimizer"])
    latest = {}

    def loss_fn(batch):
        batch = _to(batch, device)
        out = model(batch["x"], batch["mask"], batch["groups"])
        latest["z_e"] = out.z_e[batch["mask"]].detach()
        terms = vqvae_loss(model, out, batch["cont"], batch["cls"], batch["mask"], codec, batch["circle"])
        return terms, len(batch["x"])

    def after_step(step):
        quantizer = unwrap(model).quantizer
        restarted = quantizer.restart_dead_codes(latest["z_e"]) if step % config["restart_every"] == 0 else 0
        return {"perplexity": quantizer.perplexity(), "restarted": restarted}

    def checkpoint(step, epoch, last):
        weights = unwrap(model).state_dict()
        return {"done": {**done, model_cfg.level: weights} if last else done,
                "current": None if last else {"level": model_cfg.level, "model": weights,
                                              "optimizer": opt.state_dict(), "step": step, "epoch": epoch}}

    step = optimise(model, opt, loader, step=step, epoch=epoch, total=total, sched=sched, device=device,
                    amp=config["amp"], loss_fn=loss_fn, log=log, rank=rank, world=world, checkpoint=checkpoint,
                    after_step=after_step, tags={"level": model_cfg.level})
    log.event("end", step=step)
    return unwrap(model).state_dict()


def heldout_split(programs: list[dict]) -> str:
    splits = {p["split"] for p in programs}
    return "val" if "val" in splits else "test"


def evaluate_level(model: LevelVQVAE, codec: FeatureCodec, programs: list[dict], batch_size: int = 256) -> dict:
    """DeepCAD's autoencoding accuracies of one level on `programs` (eval mode: codes only)."""
    ds = LevelDataset(model.cfg.level, programs, codec, model.cfg.max_len)
    totals: dict[str, int] = {}
    model.eval()
    with torch.no_grad():
        for batch in DataLoader(ds, batch_size=batch_size, collate_fn=collate_level):
            out = model(batch["x"], batch["mask"], batch["groups"])
            for k, v in reconstruction_counts(out, batch["cont"], batch["cls"], batch["mask"], codec).items():
                totals[k] = totals.get(k, 0) + v
    used = set()
    with torch.no_grad():
        for batch in DataLoader(ds, batch_size=batch_size, collate_fn=collate_level):
            codes = model.codes(batch["x"], batch["mask"], batch["groups"])
            used |= set(codes[batch["mask"]].tolist())
    if not totals.get("rows"):
        return {"sequences": 0, "rows": 0, "type_accuracy": None, "param_accuracy": None,
                "codes_used": 0, "codebook_size": model.cfg.codebook_size}
    return {"sequences": len(ds), "rows": totals["rows"],
            "type_accuracy": totals["class_correct"] / totals["rows"],
            "param_accuracy": totals["param_correct"] / max(1, totals["params"]),
            "codes_used": len(used), "codebook_size": model.cfg.codebook_size}


def level_model_config(cfg: VQVAEStageConfig, longest: int) -> VQVAEConfig:
    """The level's network config: max_len covers the longest sequence; the flat CC level
    has no loop-closure loss (it reads relative rows, see `encoding.flat`)."""
    closure = {"lambda_closure": 0.0} if cfg.encoding != "hierarchical" and cfg.level == "cc" else {}
    return dataclasses.replace(cfg.model, level=cfg.level, max_len=max(cfg.model.max_len, longest), **closure)


def train_vqvae(cfgs: list[VQVAEStageConfig], log=print) -> dict:
    """Train the given levels (one worker group, one after the other), then evaluate
    each on the held-out split and export `<run>/vqvae/<level>/model.pt`.

    Schedule, resources and encoding come from the first config (they must agree); the
    Ray run is named after the levels (and a non-default encoding), so rerunning the
    same levels into the same run folder resumes an interrupted run.
    """
    first = cfgs[0]
    for cfg in cfgs:
        if cfg.level not in ("eb", "sp", "cc"):
            raise ConfigError(f"unknown level {cfg.level!r}; known: eb, sp, cc")
        if (cfg.run, cfg.data, cfg.resources, cfg.schedule, cfg.encoding) != \
                (first.run, first.data, first.resources, first.schedule, first.encoding):
            raise ConfigError("levels trained together need the same run, data, schedule, resources and encoding")
    data, run = Path(first.data).resolve(), Path(first.run).resolve()
    programs = load_program_features(data, encoding=first.encoding)
    train = [p for p in programs if p["split"] == "train"]
    if not train:
        raise ConfigError(f"{data}: no training programs (prepare a dataset with programs first)")
    stage_dir = RunLayout(run).vqvae
    levels, codecs = [], {}
    for cfg in cfgs:
        codecs[cfg.level] = fit_codec(cfg.level, train, cfg.encoding)
        longest = max(len(r) for r in level_sequences(cfg.level, programs)[0])
        model_cfg = level_model_config(cfg, longest)
        levels.append({"model": dataclasses.asdict(model_cfg), "codec": codecs[cfg.level].state_dict()})
        log(f"vqvae {cfg.level}: {len(train)} training programs, longest sequence {longest}"
            + (f", {cfg.encoding} encoding" if cfg.encoding != "hierarchical" else ""))
    loop_config = {"data": str(data), "stage_dir": str(stage_dir), "levels": levels,
                   "schedule": dataclasses.asdict(first.schedule), "resources": dataclasses.asdict(first.resources),
                   "restart_every": first.restart_every, "amp": first.amp}
    log(f"vqvae: {first.resources.num_workers} worker(s), stage folder {stage_dir}")
    t0 = time.time()
    suffix = "" if first.encoding == "hierarchical" else f"_{first.encoding}"
    state, _ = fit_stage(train_loop_per_worker, loop_config, stage_dir, first.resources,
                         name="train_" + "_".join(cfg.level for cfg in cfgs) + suffix)
    split = heldout_split(programs)
    held = [p for p in programs if p["split"] == split]
    all_metrics = {}
    by_level = {cfg.level: cfg for cfg in cfgs}
    for level_config in levels:
        model_cfg = VQVAEConfig(**level_config["model"])
        model = LevelVQVAE(model_cfg)
        model.load_state_dict(state["done"][model_cfg.level])
        metrics = export_level(model, codecs[model_cfg.level], by_level[model_cfg.level], train, held, split,
                               round(time.time() - t0, 1), run)
        log(f"vqvae {model_cfg.level}: " + ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                                                   for k, v in metrics.items()))
        all_metrics[model_cfg.level] = metrics
    return all_metrics


def export_level(model: LevelVQVAE, codec: FeatureCodec, cfg: VQVAEStageConfig, train: list[dict],
                 held: list[dict], split: str, train_seconds: float, run: Path) -> dict:
    """Fit the level's residual codebooks (when cfg has stages), measure it on `held` and
    write `<run>/vqvae/<level>/model.pt`; returns the metrics it holds."""
    t_res = time.time()
    residual = fit_residuals(model, codec, train, cfg.residual_stages, cfg.residual_size,
                             base=cfg.residual_base) if cfg.residual_stages else None
    metrics = {"level": model.cfg.level, "split": split, "train_seconds": train_seconds,
               **evaluate_level(model, codec, held)}
    by_stages = accuracy_by_stages(model, codec, residual, held) if residual is not None else []
    if by_stages:
        metrics.update(param_accuracy_vq=metrics["param_accuracy"], param_accuracy=by_stages[-1],
                       param_accuracy_by_stages=by_stages, residual_stages=residual.stages,
                       residual_size=residual.size, residual_base=residual.base,
                       residual_seconds=round(time.time() - t_res, 1))
    (RunLayout(run).vqvae / model.cfg.level).mkdir(parents=True, exist_ok=True)
    save_plain(export_state(model, codec, metrics, residual), RunLayout(run).vqvae_model(model.cfg.level))
    return metrics


def refit_residuals(cfgs: list[VQVAEStageConfig], log=print) -> dict:
    """Refit the residual codebooks of a run's trained levels with the configs' residual
    settings (stages, size, base), keeping the VQ-VAEs: seconds instead of a training."""
    first = cfgs[0]
    programs = load_program_features(Path(first.data).resolve(), encoding=first.encoding)
    train = [p for p in programs if p["split"] == "train"]
    split = heldout_split(programs)
    held = [p for p in programs if p["split"] == split]
    out = {}
    for cfg in cfgs:
        path = RunLayout(cfg.run).vqvae_model(cfg.level)
        if not path.is_file():
            raise ConfigError(f"{path}: no trained {cfg.level} VQ-VAE to refit")
        state = load_plain(path)
        model, codec = load_state(state)
        out[cfg.level] = export_level(model, codec, cfg, train, held, split,
                                      state.get("metrics", {}).get("train_seconds", 0.0), Path(cfg.run))
        log(f"vqvae {cfg.level}: residual codebooks refitted: param accuracy by stages "
            f"{[round(a, 4) for a in out[cfg.level].get('param_accuracy_by_stages', [])]}")
    return out
