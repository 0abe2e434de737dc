"""Train the VQ-Diffusion model on a run's token sequences with Ray Train (DDP).

`train_diffusion(cfg)` (driver): encodes the tokens first when `<run>/tokens` is missing,
sizes the model to the token layout, runs `train_loop_per_worker` on a TorchTrainer and
writes `<run>/diffusion/model.pt`.

With condition "points" (the default once <run>/align/condition_bank.npz exists) each
sequence is trained with one of its model's bank slots (a ground-truth draw or a
predicted view): its point embedding z_P, its resampled cloud as point tokens, or both,
as the model's `cond_layout` says (`models.diffusion.pack_condition`), and a share
cond_drop_prob of rows with the learned null condition, so the one model samples
image-, point- and unconditionally. With "none" every row uses the null condition. A bank
holding a `condition` entry names what its embeddings are, and the export records it
(the no-bridge baseline's bank holds image features: `eval.baselines`).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

from img2cadseq.config import ConfigError
from img2cadseq.models.diffusion import DiffusionConfig, VQDiffusion
from img2cadseq.plainfile import load_plain, save_plain
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.stages import condition_rows, load_tokens, no_bank_points
from img2cadseq.train.common import StageLog, fit_module, fit_stage, worker_setup
from img2cadseq.train.config import DiffusionStageConfig
from img2cadseq.train.tokens_stage import encode_tokens


class DiffusionLoss(torch.nn.Module):
    """Routes `VQDiffusion.training_loss` through forward so that DDP synchronises its
    gradients. x0 (B, L) long, cond (B, Lc, D) or None -> {"loss", "vlb", "aux"}."""

    def __init__(self, model: VQDiffusion):
        super().__init__()
        self.model = model

    def forward(self, x0, cond=None):
        return self.model.training_loss(x0, cond)


def train_loop_per_worker(config: dict) -> None:
    import ray.train.torch  # Ray: loaded only where it is needed
    rank, world, device = worker_setup(config)
    log = StageLog(config["stage_dir"], rank == 0)
    sched = config["schedule"]
    with np.load(config["tokens"]) as z:
        keep = z["splits"] == "train"
        train = torch.from_numpy(z["tokens"][keep].astype(np.int64))
        ids = z["ids"][keep].tolist()
    model = VQDiffusion(DiffusionConfig(**config["model"]))
    bank = None
    if config["condition"] == "points":
        bank, has, sources = condition_rows(config["bank"], ids, model.cfg)
        train, bank = train[has], bank[has]
        truth = torch.tensor([s == "points" for s in sources])
        share = config.get("truth_share")
        if share is not None and not (truth.any() and (~truth).any()):
            share = None  # a bank of one kind only: nothing to weigh
        truth_cols, other_cols = truth.nonzero()[:, 0], (~truth).nonzero()[:, 0]
    rows = torch.arange(len(train))
    loader = DataLoader(TensorDataset(train, rows), batch_size=sched["batch_size"], shuffle=True,
                        drop_last=len(train) >= 2 * sched["batch_size"] * world)
    loader = ray.train.torch.prepare_data_loader(loader, move_to_device=False)

    def loss_fn(net, batch):
        x0, row = batch[0].to(device, non_blocking=True), batch[1]
        cond = None
        if bank is not None:
            # one of the model's bank embeddings (ground-truth draws or predicted views) at random
            if share is None:
                pick = torch.randint(bank.shape[1], (len(row),))
            else:
                from_truth = torch.rand(len(row)) < share
                pick = torch.where(from_truth, truth_cols[torch.randint(len(truth_cols), (len(row),))],
                                   other_cols[torch.randint(len(other_cols), (len(row),))])
            cond = bank[row, pick].to(device, non_blocking=True)
        return net(x0, cond), len(x0)

    if config["init_from"]:  # a resumed run's checkpoint replaces these weights in fit_module
        model.load_state_dict(load_plain(config["init_from"])["state_dict"])
    freeze_unreached(model, conditional=bank is not None)
    fit_module(config, DiffusionLoss(model), loader, loss_fn, rank=rank, world=world, device=device, log=log)


def freeze_unreached(model: VQDiffusion, conditional: bool) -> list[str]:
    """Stop training the parameters no batch of this run reaches; returns their names.

    Unconditional training never uses the condition projection (nor its token positions),
    and conditional training without condition dropout never uses the null condition. A
    trainable parameter that gets no gradient would make DDP wait for it forever unless
    find_unused_parameters searched the graph on every step; frozen, DDP ignores it.
    """
    d = model.denoiser
    unreached = {"cond_proj": d.cond_proj, "cond_pos": d.cond_pos, "point_tokens": d.point_tokens} \
        if not conditional else \
        ({"null_cond": d.null_cond} if model.cfg.cond_drop_prob == 0 else {})
    names = []
    for name, part in unreached.items():
        for p in ([part] if isinstance(part, torch.nn.Parameter) else part.parameters() if part is not None else []):
            p.requires_grad_(False)
            names.append(name)
    return sorted(set(names))


def export_diffusion(model: VQDiffusion, layout, metrics: dict, condition: str = "none") -> dict:
    return {"kind": "diffusion", "condition": condition, "config": dataclasses.asdict(model.cfg),
            "layout": layout.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "metrics": metrics}


def resolve_condition(cfg: DiffusionStageConfig, run: Path) -> tuple[str, Path | None]:
    bank = RunLayout(run).condition_bank
    if cfg.condition not in ("auto", "points", "none"):
        raise ConfigError(f"condition must be auto, points or none, not {cfg.condition!r}")
    if cfg.condition == "none" or (cfg.condition == "auto" and not bank.is_file()):
        return "none", None
    if not bank.is_file():
        raise ConfigError(f"{bank}: no condition bank (train the alignment first: jobs/train_align.py --run {run})")
    return "points", bank


def check_init(path: str, model_cfg: DiffusionConfig) -> str:
    """The absolute path of a diffusion export whose weights fit `model_cfg` (else ConfigError)."""
    state = load_plain(path) if Path(path).is_file() else None
    if not isinstance(state, dict) or state.get("kind") != "diffusion":
        raise ConfigError(f"init_from {path}: not a diffusion export (a <run>/diffusion/model.pt)")
    # an export written before a field existed has that field's default
    theirs, ours = dataclasses.asdict(DiffusionConfig(**state["config"])), dataclasses.asdict(model_cfg)
    differ = sorted(k for k in ours if theirs.get(k) != ours[k])
    if differ:
        raise ConfigError(f"init_from {path}: its model differs in {', '.join(f'{k} ({theirs.get(k)} != {ours[k]})' for k in differ)}")
    return str(Path(path).resolve())


def train_diffusion(cfg: DiffusionStageConfig, log=print) -> dict:
    run = Path(cfg.run).resolve()
    paths = RunLayout(run)
    if not paths.tokens_npz.is_file():
        if not paths.vqvae.is_dir():
            raise ConfigError(f"{run}: no tokens and no trained VQ-VAEs (run jobs/train_vqvae.py --level all first)")
        encode_tokens(run, cfg.data, log)
    arrays, layout = load_tokens(run)
    n_train = int((arrays["splits"] == "train").sum())
    if n_train == 0:
        raise ConfigError(f"{run}/tokens: no training sequences")
    condition, bank = resolve_condition(cfg, run)
    model_cfg = dataclasses.replace(cfg.model, vocab_size=layout.vocab_size, seq_len=layout.seq_len)
    if condition == "none" and model_cfg.uses_points:
        raise ConfigError(f"cond_layout {model_cfg.cond_layout!r} conditions on the bank's clouds, and this run "
                          f"trains unconditionally (no condition bank, or --condition none): use cond_layout z")
    label = condition
    if bank is not None:
        with np.load(bank) as b:
            model_cfg = dataclasses.replace(model_cfg, cond_dim=int(b["z"].shape[-1]))
            if model_cfg.uses_points:
                if "points" not in b.files:
                    raise no_bank_points(bank, model_cfg)
                model_cfg = dataclasses.replace(model_cfg, cond_points=int(b["points"].shape[2]))
            # a bank may say what its embeddings are (the no-bridge baseline's are image features)
            label = str(b["condition"]) if "condition" in b.files else condition
    init_from = check_init(cfg.init_from, model_cfg) if cfg.init_from else ""
    stage_dir = paths.diffusion
    loop_config = {"tokens": str(paths.tokens_npz), "stage_dir": str(stage_dir), "init_from": init_from,
                   "condition": condition, "bank": str(bank) if bank else None, "truth_share": cfg.truth_share,
                   "model": dataclasses.asdict(model_cfg), "schedule": dataclasses.asdict(cfg.schedule),
                   "resources": dataclasses.asdict(cfg.resources), "amp": cfg.amp}
    log(f"diffusion: {n_train} training sequences of {layout.seq_len} tokens (vocab {layout.vocab_size}), "
        f"condition {condition}, {cfg.resources.num_workers} worker(s), stage folder {stage_dir}")
    t0 = time.time()
    state, result = fit_stage(train_loop_per_worker, loop_config, stage_dir, cfg.resources)
    model = VQDiffusion(model_cfg)
    DiffusionLoss(model).load_state_dict(state["model"])
    metrics = {"steps": state["step"], "train_seconds": round(time.time() - t0, 1), "condition": label,
               **{k: v for k, v in result.metrics.items() if k in ("loss", "vlb", "aux", "samples_per_s")}}
    save_plain(export_diffusion(model, layout, metrics, label), paths.diffusion_model)
    log(f"diffusion: done, {metrics}")
    return metrics
