"""Train the UA-DGCNN and the CAD sequence encoder together on Ray Train (DDP), then
build the condition bank the conditional diffusion model trains on.

Per batch (section 3.2-3.3 of the paper): each ground-truth cloud is bootstrapped (a
random `sequence.bootstrap_points` of its points), jittered, scored by the importance
net (BCE against exp(-(d/sigma)^2) of the stored sharp-edge distance d), resampled by
the saliency/coverage mixture and embedded to z_P; the token sequence goes through the
causal encoder to z_S; the loss is the symmetric InfoNCE (learnable temperature, the
other in-batch embeddings as negatives) plus importance_weight x the BCE. With
`global_negatives` (the default) the batch is the global one across DDP ranks: W ranks of
B pairs give each anchor 2(WB-1) negatives, as the paper's global batch does; gradient
accumulation does not add negatives (each micro-batch is its own InfoNCE).

`build_condition_bank(run, data)` (train/condition_bank.py, re-exported here) then embeds
every model with tokens into <run>/align/condition_bank.npz on a Ray Data actor pool:
`bank_draws` resamplings of its ground-truth cloud and, when the run has an image ->
points model, the predicted cloud of each of its views.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from img2cadseq.config import ConfigError
from img2cadseq.data.datasets import PointDataset
from img2cadseq.models.alignment import AlignmentModel, embed_cloud
from img2cadseq.models.contrastive import ContrastiveConfig, retrieval_accuracy
from img2cadseq.models.uadgcnn import UADGCNNConfig
from img2cadseq.plainfile import save_plain
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.stages import load_tokens
from img2cadseq.train.common import StageLog, fit_module, fit_stage, unwrap, worker_setup
from img2cadseq.train.config import AlignStageConfig
from img2cadseq.train.tokens_stage import encode_tokens


class PointTokenDataset(Dataset):
    """Models of one split that have both points and a token sequence:
    {"points" (N, 3), "sharp_distance" (N,), "tokens" (L,) long}."""

    def __init__(self, data: str | Path, split: str, tokens_npz: str | Path):
        with np.load(tokens_npz) as z:
            by_id = {i: t for i, t in zip(z["ids"].tolist(), z["tokens"])}
        self.points = PointDataset(data, split)
        self.rows = [(i, by_id[m]) for i, m in enumerate(self.points.ids) if m in by_id]

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        row, tokens = self.rows[i]
        r = self.points[row]
        return {"points": r["points"], "sharp_distance": r["sharp_distance"],
                "tokens": torch.from_numpy(tokens.astype(np.int64))}


def collate(rows: list[dict]) -> dict:
    return {k: torch.stack([r[k] for r in rows]) for k in rows[0]}


def _model(config: dict) -> AlignmentModel:
    return AlignmentModel(UADGCNNConfig(**config["point"]), ContrastiveConfig(**config["sequence"]),
                          config["importance_weight"], config["jitter"], config.get("global_negatives", False))


def train_loop_per_worker(config: dict) -> None:
    import ray.train.torch  # Ray: loaded only where it is needed
    rank, world, device = worker_setup(config)
    log = StageLog(config["stage_dir"], rank == 0)
    sched = config["schedule"]
    data = PointTokenDataset(config["data"], "train", config["tokens"])
    # InfoNCE needs at least two pairs per batch: drop a last batch of one
    loader = DataLoader(data, batch_size=sched["batch_size"], shuffle=True, collate_fn=collate,
                        drop_last=len(data) >= 2 * sched["batch_size"] * world)
    loader = ray.train.torch.prepare_data_loader(loader, move_to_device=False)

    def loss_fn(net, batch):
        b = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        return net(b["tokens"], b["points"], b["sharp_distance"]), len(b["tokens"])

    heldout = None
    if config["heldout_split"] and rank == 0:
        heldout = PointTokenDataset(config["data"], config["heldout_split"], config["tokens"])

    def heldout_metrics(net, step, total):
        # only at the steps that report (a barrier), so every report carries it
        if heldout is None or not (step % sched["checkpoint_every"] == 0 or step >= total):
            return {}
        r = heldout_retrieval(unwrap(net), dataset=heldout)
        return {"heldout_retrieval": r.get("retrieval_accuracy", float("nan"))}

    fit_module(config, _model(config), loader, loss_fn, rank=rank, world=world, device=device, log=log,
               after_step=heldout_metrics)


def export_alignment(model: AlignmentModel, config: dict, metrics: dict) -> dict:
    return {"kind": "align", "point_config": config["point"], "sequence_config": config["sequence"],
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "metrics": metrics}


@torch.no_grad()
def heldout_retrieval(model: AlignmentModel, data: str | Path | None = None, tokens_npz: Path | None = None,
                      split: str = "val", batch: int = 32, seed: int = 0,
                      dataset: PointTokenDataset | None = None) -> dict:
    """Retrieval accuracy of z_P among the z_S of `batch` held-out models (and back), and
    the mean cosine of matched against unmatched pairs; the chance level is 1/batch.
    The models are `dataset`, or the `split` of `data` with tokens from `tokens_npz`."""
    ds = dataset if dataset is not None else PointTokenDataset(data, split, tokens_npz)
    if len(ds) < 2:
        return {}
    device = next(model.parameters()).device
    gen = torch.Generator(device=device).manual_seed(seed)
    was_training = model.training
    model.eval()
    accs, matched, unmatched, n = [], [], [], 0
    for a in range(0, len(ds) - 1, batch):
        rows = {k: v.to(device) for k, v in collate([ds[i] for i in range(a, min(len(ds), a + batch))]).items()}
        if len(rows["tokens"]) < 2:
            break
        z_p = torch.nn.functional.normalize(embed_cloud(model, rows["points"], gen), dim=-1)
        z_s = torch.nn.functional.normalize(model.sequence(rows["tokens"]), dim=-1)
        sim = z_s @ z_p.T
        accs.append(retrieval_accuracy(z_s, z_p) * len(sim))
        matched.append(sim.diag().sum())
        unmatched.append((sim.sum() - sim.diag().sum()) / max(1, len(sim) - 1))
        n += len(sim)
    model.train(was_training)
    return {"split": split, "models": n, "batch": batch, "retrieval_accuracy": float(sum(accs) / n),
            "mean_cos_matched": float(sum(matched) / n), "mean_cos_unmatched": float(sum(unmatched) / n)}


def train_alignment(cfg: AlignStageConfig, log=print, callbacks=()) -> dict:
    """Train, export <run>/align/model.pt and metrics.json; returns the metrics. callbacks:
    Ray Train callbacks (a sweep trial forwards the reports to Tune)."""
    run = Path(cfg.run).resolve()
    if not (Path(cfg.data) / "manifest.json").is_file():
        raise ConfigError(f"{cfg.data}: no manifest.json (prepare the data first: img2cadseq data prepare)")
    paths = RunLayout(run)
    if not paths.tokens_npz.is_file():
        if not paths.vqvae.is_dir():
            raise ConfigError(f"{run}: no tokens and no trained VQ-VAEs (run jobs/train_vqvae.py --level all first)")
        encode_tokens(run, cfg.data, log)
    _, layout = load_tokens(run)
    tokens_npz = paths.tokens_npz
    n_train = len(PointTokenDataset(cfg.data, "train", tokens_npz))
    if n_train < 2:
        raise ConfigError(f"{cfg.data}: {n_train} training models with both points and tokens; InfoNCE needs 2")
    seq_cfg = dataclasses.replace(cfg.sequence, vocab_size=layout.vocab_size, seq_len=layout.seq_len,
                                  embed_dim=cfg.point.out_dim)
    stage_dir = paths.align
    loop_config = {"data": str(Path(cfg.data).resolve()), "tokens": str(tokens_npz), "stage_dir": str(stage_dir),
                   "point": dataclasses.asdict(cfg.point), "sequence": dataclasses.asdict(seq_cfg),
                   "importance_weight": cfg.importance_weight, "jitter": cfg.jitter,
                   "global_negatives": cfg.global_negatives,
                   "heldout_split": cfg.heldout_split,
                   "schedule": dataclasses.asdict(cfg.schedule), "resources": dataclasses.asdict(cfg.resources),
                   "amp": cfg.amp}
    log(f"align: {n_train} training pairs, {cfg.resources.num_workers} worker(s), stage folder {stage_dir}")
    t0 = time.time()
    state, result = fit_stage(train_loop_per_worker, loop_config, stage_dir, cfg.resources, callbacks=callbacks)
    model = _model(loop_config)
    model.load_state_dict(state["model"])
    metrics = {"steps": state["step"], "train_seconds": round(time.time() - t0, 1),
               **{k: result.metrics.get(k) for k in ("loss", "nce", "importance", "tau", "retrieval", "samples_per_s")},
               "heldout": heldout_retrieval(model, cfg.data, tokens_npz, cfg.heldout_split or "val")}
    save_plain(export_alignment(model, loop_config, metrics), paths.align_model)
    (stage_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    log(f"align: done, {metrics}")
    return metrics


# the bank is built on Ray Data in its own module; kept importable from here
from img2cadseq.train.condition_bank import build_condition_bank  # noqa: E402,F401
