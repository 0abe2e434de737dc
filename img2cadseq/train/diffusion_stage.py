"""Train the VQ-Diffusion model on a run's token sequences with Ray Train (DDP).

`train_diffusion(cfg)` (driver): encodes the tokens first when `<run>/tokens` is missing,
sizes the model to the token layout, runs `train_loop_per_worker` on a TorchTrainer and
writes `<run>/diffusion/model.pt`. Unconditional here: every sequence is trained with the
learned null condition (the point-cloud condition comes with the image stage).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

from ..config import ConfigError
from ..models.diffusion import DiffusionConfig, VQDiffusion
from ..ray_session import ray_session
from .common import (StageLog, loader_total_steps, optimise, result_state, resume_state, run_trainer, unwrap,
                     worker_setup)
from .config import DiffusionStageConfig
from .tokens_stage import encode_tokens, load_tokens


class DiffusionLoss(torch.nn.Module):
    """Routes `VQDiffusion.training_loss` through forward so that DDP synchronises its
    gradients. x0 (B, L) long, cond (B, Lc, D) or None -> {"loss", "vlb", "aux"}."""

    def __init__(self, model: VQDiffusion):
        super().__init__()
        self.model = model

    def forward(self, x0, cond=None):
        return self.model.training_loss(x0, cond)


def train_loop_per_worker(config: dict) -> None:
    import ray.train.torch
    rank, world, device = worker_setup(config)
    log = StageLog(config["stage_dir"], rank == 0)
    sched = config["schedule"]
    with np.load(config["tokens"]) as z:
        train = torch.from_numpy(z["tokens"][z["splits"] == "train"].astype(np.int64))
    loader = DataLoader(TensorDataset(train), batch_size=sched["batch_size"], shuffle=True,
                        drop_last=len(train) >= 2 * sched["batch_size"] * world)
    loader = ray.train.torch.prepare_data_loader(loader, move_to_device=False)
    total = loader_total_steps(loader, sched)

    model = VQDiffusion(DiffusionConfig(**config["model"]))
    state = resume_state()
    step, epoch = 0, 0
    if state is not None:
        model.load_state_dict(state["model"])
        step, epoch = state["step"], state["epoch"]
        log.truncate_after(step)
        log.event("resume", step=step, epoch=epoch, world_size=world)
    else:
        log.event("start", world_size=world, total_steps=total, device=str(device))
    # the condition projection gets no gradient in a batch trained only with the null condition
    net = ray.train.torch.prepare_model(DiffusionLoss(model), parallel_strategy_kwargs={"find_unused_parameters": True})
    opt = torch.optim.AdamW(net.parameters(), lr=sched["lr"], weight_decay=sched["weight_decay"])
    if state is not None:
        opt.load_state_dict(state["optimizer"])

    def loss_fn(batch):
        x0 = batch[0].to(device, non_blocking=True)
        return net(x0), len(x0)

    def checkpoint(step, epoch, last):
        return {"model": unwrap(net).model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                "epoch": epoch + (1 if last else 0)}

    step = optimise(net, opt, loader, step=step, epoch=epoch, total=total, sched=sched, device=device,
                    amp=config["amp"], loss_fn=loss_fn, log=log, rank=rank, world=world, checkpoint=checkpoint)
    log.event("end", step=step)


def export_diffusion(model: VQDiffusion, layout, metrics: dict) -> dict:
    return {"kind": "diffusion", "config": dataclasses.asdict(model.cfg), "layout": layout.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "metrics": metrics}


def load_diffusion(path: str | Path) -> tuple[VQDiffusion, dict]:
    """(model in eval mode, the exported dict without weights) from a model.pt."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("kind") != "diffusion":
        raise ConfigError(f"{path}: not a diffusion model export")
    model = VQDiffusion(DiffusionConfig(**state["config"]))
    model.load_state_dict(state.pop("state_dict"))
    return model.eval(), state


def train_diffusion(cfg: DiffusionStageConfig, log=print) -> dict:
    run = Path(cfg.run).resolve()
    if not (run / "tokens" / "tokens.npz").is_file():
        if not (run / "vqvae").is_dir():
            raise ConfigError(f"{run}: no tokens and no trained VQ-VAEs (run jobs/train_vqvae.py --level all first)")
        encode_tokens(run, cfg.data, log)
    arrays, layout = load_tokens(run)
    n_train = int((arrays["splits"] == "train").sum())
    if n_train == 0:
        raise ConfigError(f"{run}/tokens: no training sequences")
    model_cfg = dataclasses.replace(cfg.model, vocab_size=layout.vocab_size, seq_len=layout.seq_len)
    stage_dir = run / "diffusion"
    loop_config = {"tokens": str(run / "tokens" / "tokens.npz"), "stage_dir": str(stage_dir),
                   "model": dataclasses.asdict(model_cfg), "schedule": dataclasses.asdict(cfg.schedule),
                   "resources": dataclasses.asdict(cfg.resources), "amp": cfg.amp}
    log(f"diffusion: {n_train} training sequences of {layout.seq_len} tokens (vocab {layout.vocab_size}), "
        f"{cfg.resources.num_workers} worker(s), stage folder {stage_dir}")
    t0 = time.time()
    with ray_session(dashboard=True):
        result = run_trainer(train_loop_per_worker, loop_config, stage_dir, cfg.resources)
    state = result_state(result)
    model = VQDiffusion(model_cfg)
    model.load_state_dict(state["model"])
    metrics = {"steps": state["step"], "train_seconds": round(time.time() - t0, 1),
               **{k: v for k, v in result.metrics.items() if k in ("loss", "vlb", "aux", "samples_per_s")}}
    torch.save(export_diffusion(model, layout, metrics), stage_dir / "model.pt")
    log(f"diffusion: done, {metrics}")
    return metrics
