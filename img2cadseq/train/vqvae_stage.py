"""Train one level's VQ-VAE on Ray Train (DDP), then evaluate and export it.

`train_vqvae(cfg)` (driver): fits the level's feature codec on the train split, runs
`train_loop_per_worker` on a TorchTrainer, measures DeepCAD's autoencoding accuracies on
the held-out split and writes `<run>/vqvae/<level>/model.pt`.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path


import torch
from torch.utils.data import DataLoader

from ..config import ConfigError
from ..data.datasets import load_program_features
from ..data.level_datasets import LevelDataset, collate_level, fit_codec, level_sequences
from ..models.levels import FeatureCodec
from ..models.vqvae import LevelVQVAE, VQVAEConfig, export_state, reconstruction_counts, vqvae_loss
from ..ray_session import ray_session
from .common import (StageLog, autocast, lr_factor, report, result_state, resume_state, run_trainer, unwrap,
                     worker_setup)
from .config import VQVAEStageConfig


def _to(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def train_loop_per_worker(config: dict) -> None:
    import ray.train.torch
    rank, world, device = worker_setup(config)
    log = StageLog(config["stage_dir"], rank == 0)
    sched = config["schedule"]
    codec = FeatureCodec.from_state_dict(config["codec"])
    model_cfg = VQVAEConfig(**config["model"])
    dataset = LevelDataset(model_cfg.level, load_program_features(config["data"], "train"), codec, model_cfg.max_len)
    loader = DataLoader(dataset, batch_size=sched["batch_size"], shuffle=True, collate_fn=collate_level,
                        drop_last=len(dataset) >= 2 * sched["batch_size"] * world)
    loader = ray.train.torch.prepare_data_loader(loader, move_to_device=False)
    total = sched["max_steps"] or sched["epochs"] * len(loader)
    total = min(total, sched["epochs"] * len(loader))

    model = LevelVQVAE(model_cfg)
    state = resume_state()
    step, epoch = 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        step, epoch = state["step"], state["epoch"]
        log.truncate_after(step)
        log.event("resume", step=step, epoch=epoch, world_size=world)
    else:
        log.event("start", world_size=world, total_steps=total, device=str(device))
    model = ray.train.torch.prepare_model(model)
    opt = torch.optim.AdamW(model.parameters(), lr=sched["lr"], weight_decay=sched["weight_decay"])
    if state is not None:
        opt.load_state_dict(state["optimizer"])

    t0, seen = time.time(), 0
    while step < total:
        if hasattr(loader.sampler, "set_epoch"):
            loader.sampler.set_epoch(epoch)
        for batch in loader:
            batch = _to(batch, device)
            for g in opt.param_groups:
                g["lr"] = sched["lr"] * lr_factor(step, sched["warmup_steps"], total)
            model.train()
            with autocast(device, config["amp"]):
                out = model(batch["x"], batch["mask"], batch["groups"])
                terms = vqvae_loss(model, out, batch["cont"], batch["cls"], batch["mask"], codec, batch["circle"])
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), sched["grad_clip"])
            opt.step()
            step += 1
            seen += len(batch["x"]) * world
            restarted = 0
            if step % config["restart_every"] == 0:
                restarted = unwrap(model).quantizer.restart_dead_codes(out.z_e[batch["mask"]].detach())
            last = step >= total
            if step % sched["log_every"] == 0 or last or step % sched["checkpoint_every"] == 0:
                metrics = {"step": step, "epoch": epoch, "lr": opt.param_groups[0]["lr"],
                           **{k: float(v.detach()) for k, v in terms.items()},
                           "perplexity": unwrap(model).quantizer.perplexity(), "restarted": restarted,
                           "samples_per_s": seen / max(1e-9, time.time() - t0)}
                log.row(metrics)
                ckpt = None
                if step % sched["checkpoint_every"] == 0 or last:
                    ckpt = {"model": unwrap(model).state_dict(), "optimizer": opt.state_dict(),
                            "step": step, "epoch": epoch + (1 if last else 0)}
                report(metrics, ckpt, rank)
            if last:
                break
        epoch += 1
    log.event("end", step=step)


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
    return {"sequences": len(ds), "rows": totals.get("rows", 0),
            "type_accuracy": totals["class_correct"] / max(1, totals["rows"]),
            "param_accuracy": totals["param_correct"] / max(1, totals["params"]),
            "codes_used": len(used), "codebook_size": model.cfg.codebook_size}


def train_vqvae(cfg: VQVAEStageConfig, log=print) -> dict:
    """Train, evaluate and export one level; returns the held-out metrics."""
    if cfg.level not in ("eb", "sp", "cc"):
        raise ConfigError(f"unknown level {cfg.level!r}; known: eb, sp, cc")
    data, run = Path(cfg.data).resolve(), Path(cfg.run).resolve()
    programs = load_program_features(data)
    train = [p for p in programs if p["split"] == "train"]
    if not train:
        raise ConfigError(f"{data}: no training programs (prepare a dataset with programs first)")
    stage_dir = run / "vqvae" / cfg.level
    codec = fit_codec(cfg.level, train)
    longest = max(len(r) for r in level_sequences(cfg.level, programs)[0])
    model_cfg = dataclasses.replace(cfg.model, level=cfg.level, max_len=max(cfg.model.max_len, longest))
    loop_config = {"data": str(data), "stage_dir": str(stage_dir), "model": dataclasses.asdict(model_cfg),
                   "schedule": dataclasses.asdict(cfg.schedule), "resources": dataclasses.asdict(cfg.resources),
                   "codec": codec.state_dict(), "restart_every": cfg.restart_every, "amp": cfg.amp}
    log(f"vqvae {cfg.level}: {len(train)} training programs, longest sequence {longest}, "
        f"{cfg.resources.num_workers} worker(s), stage folder {stage_dir}")
    t0 = time.time()
    with ray_session():
        result = run_trainer(train_loop_per_worker, loop_config, stage_dir, cfg.resources)
    state = result_state(result)
    model = LevelVQVAE(model_cfg)
    model.load_state_dict(state["model"])
    split = heldout_split(programs)
    metrics = {"level": cfg.level, "split": split, "train_seconds": round(time.time() - t0, 1),
               "steps": state["step"], **evaluate_level(model, codec, [p for p in programs if p["split"] == split])}
    torch.save(export_state(model, codec, metrics), stage_dir / "model.pt")
    log(f"vqvae {cfg.level}: " + ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                                          for k, v in metrics.items()))
    return metrics


def heldout_programs(data: str | Path) -> list[dict]:
    programs = load_program_features(data)
    split = heldout_split(programs)
    return [p for p in programs if p["split"] == split]



