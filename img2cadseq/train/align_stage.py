"""Train the UA-DGCNN and the CAD sequence encoder together on Ray Train (DDP), then
build the condition bank the conditional diffusion model trains on.

Per batch (section 3.2-3.3 of the paper): each ground-truth cloud is bootstrapped (a
random `sequence.bootstrap_points` of its points), jittered, scored by the importance
net (BCE against exp(-(d/sigma)^2) of the stored sharp-edge distance d), resampled by
the saliency/coverage mixture and embedded to z_P; the token sequence goes through the
causal encoder to z_S; the loss is the symmetric InfoNCE (learnable temperature, the
other 2(B-1) in-batch embeddings as negatives) plus importance_weight x the BCE.
Negatives are per rank (no all-gather across DDP ranks).

`build_condition_bank(run, data)` then embeds, for every model with tokens, `bank_draws`
resamplings of its ground-truth cloud and, when the run has an image -> points model,
the predicted cloud of each of its views: <run>/align/condition_bank.npz
(ids, splits, z (n, A, D), sources (A,)). Training the diffusion model on the predicted
clouds too is what lets a photo's cloud, noisier than a sampled one, steer it.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..config import ConfigError
from ..data.datasets import ImagePointDataset, PointDataset, image_tensor
from ..models.contrastive import CADSequenceEncoder, ContrastiveConfig, LearnableTemperature, info_nce, retrieval_accuracy
from ..models.uadgcnn import UADGCNN, UADGCNNConfig, importance_loss, importance_target
from .common import StageLog, fit_module, fit_stage, worker_setup
from .config import AlignStageConfig
from .tokens_stage import encode_tokens, load_tokens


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


def bootstrap_indices(batch: int, n_points: int, n: int, device, generator=None) -> torch.Tensor:
    """(batch, min(n, n_points)) long: a random subset of point indices per cloud."""
    keys = torch.rand(batch, n_points, generator=generator, device=device)
    return keys.argsort(1)[:, :min(n, n_points)]


class AlignmentModel(torch.nn.Module):
    """UA-DGCNN + CAD sequence encoder + learnable temperature, one module for DDP.

    forward(tokens (B, L) long, points (B, N, 3), sharp (B, N)) -> {"loss", "nce",
    "importance", "tau", "retrieval"} (scalars).
    """

    def __init__(self, point_cfg: UADGCNNConfig, seq_cfg: ContrastiveConfig, importance_weight: float = 1.0,
                 jitter: float = 0.0):
        super().__init__()
        self.point = UADGCNN(point_cfg)
        self.sequence = CADSequenceEncoder(seq_cfg)
        self.temperature = LearnableTemperature(seq_cfg.init_temperature, seq_cfg.min_temperature)
        self.bootstrap_points = seq_cfg.bootstrap_points
        self.importance_weight = importance_weight
        self.jitter = jitter
        self.sigma = point_cfg.sigma

    def forward(self, tokens, points, sharp):
        idx = bootstrap_indices(points.shape[0], points.shape[1], self.bootstrap_points, points.device)
        points = points.gather(1, idx[..., None].expand(-1, -1, 3))
        sharp = sharp.gather(1, idx)
        if self.training and self.jitter:
            points = points + self.jitter * torch.randn_like(points)
        out = self.point(points)
        z_s = self.sequence(tokens)
        tau = self.temperature()
        nce, _ = info_nce(z_s.float(), out["z"].float(), tau)
        imp = importance_loss(out["logits"].float(), importance_target(sharp, self.sigma))
        with torch.no_grad():
            acc = torch.tensor(retrieval_accuracy(z_s.float(), out["z"].float()))
        return {"loss": nce + self.importance_weight * imp, "nce": nce.detach(), "importance": imp.detach(),
                "tau": tau.detach(), "retrieval": acc}


def _model(config: dict) -> AlignmentModel:
    return AlignmentModel(UADGCNNConfig(**config["point"]), ContrastiveConfig(**config["sequence"]),
                          config["importance_weight"], config["jitter"])


def train_loop_per_worker(config: dict) -> None:
    import ray.train.torch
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

    fit_module(config, _model(config), loader, loss_fn, rank=rank, world=world, device=device, log=log)


def export_alignment(model: AlignmentModel, config: dict, metrics: dict) -> dict:
    return {"kind": "align", "point_config": config["point"], "sequence_config": config["sequence"],
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "metrics": metrics}


def load_alignment(path: str | Path) -> tuple[AlignmentModel, dict]:
    """(model in eval mode, the exported dict without weights) from <run>/align/model.pt."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no alignment model (train it with jobs/train_align.py)")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("kind") != "align":
        raise ConfigError(f"{path}: not an alignment model export")
    model = AlignmentModel(UADGCNNConfig(**state["point_config"]), ContrastiveConfig(**state["sequence_config"]))
    model.load_state_dict(state.pop("state_dict"))
    return model.eval(), state


@torch.no_grad()
def heldout_retrieval(model: AlignmentModel, data: str | Path, tokens_npz: Path, split: str = "val",
                      batch: int = 32, seed: int = 0) -> dict:
    """Retrieval accuracy of z_P among the z_S of `batch` held-out models (and back), and
    the mean cosine of matched against unmatched pairs; the chance level is 1/batch."""
    ds = PointTokenDataset(data, split, tokens_npz)
    if len(ds) < 2:
        return {}
    gen = torch.Generator().manual_seed(seed)
    model.eval()
    accs, matched, unmatched, n = [], [], [], 0
    for a in range(0, len(ds) - 1, batch):
        rows = collate([ds[i] for i in range(a, min(len(ds), a + batch))])
        if len(rows["tokens"]) < 2:
            break
        z_p = torch.nn.functional.normalize(embed_cloud(model, rows["points"], gen), dim=-1)
        z_s = torch.nn.functional.normalize(model.sequence(rows["tokens"]), dim=-1)
        sim = z_s @ z_p.T
        accs.append(retrieval_accuracy(z_s, z_p) * len(sim))
        matched.append(sim.diag().sum())
        unmatched.append((sim.sum() - sim.diag().sum()) / max(1, len(sim) - 1))
        n += len(sim)
    return {"split": split, "models": n, "batch": batch, "retrieval_accuracy": float(sum(accs) / n),
            "mean_cos_matched": float(sum(matched) / n), "mean_cos_unmatched": float(sum(unmatched) / n)}


def train_alignment(cfg: AlignStageConfig, log=print) -> dict:
    run = Path(cfg.run).resolve()
    if not (Path(cfg.data) / "manifest.json").is_file():
        raise ConfigError(f"{cfg.data}: no manifest.json (prepare the data first: img2cadseq data prepare)")
    if not (run / "tokens" / "tokens.npz").is_file():
        if not (run / "vqvae").is_dir():
            raise ConfigError(f"{run}: no tokens and no trained VQ-VAEs (run jobs/train_vqvae.py --level all first)")
        encode_tokens(run, cfg.data, log)
    _, layout = load_tokens(run)
    tokens_npz = run / "tokens" / "tokens.npz"
    n_train = len(PointTokenDataset(cfg.data, "train", tokens_npz))
    if n_train < 2:
        raise ConfigError(f"{cfg.data}: {n_train} training models with both points and tokens; InfoNCE needs 2")
    seq_cfg = dataclasses.replace(cfg.sequence, vocab_size=layout.vocab_size, seq_len=layout.seq_len,
                                  embed_dim=cfg.point.out_dim)
    stage_dir = run / "align"
    loop_config = {"data": str(Path(cfg.data).resolve()), "tokens": str(tokens_npz), "stage_dir": str(stage_dir),
                   "point": dataclasses.asdict(cfg.point), "sequence": dataclasses.asdict(seq_cfg),
                   "importance_weight": cfg.importance_weight, "jitter": cfg.jitter,
                   "schedule": dataclasses.asdict(cfg.schedule), "resources": dataclasses.asdict(cfg.resources),
                   "amp": cfg.amp}
    log(f"align: {n_train} training pairs, {cfg.resources.num_workers} worker(s), stage folder {stage_dir}")
    t0 = time.time()
    state, result = fit_stage(train_loop_per_worker, loop_config, stage_dir, cfg.resources)
    model = _model(loop_config)
    model.load_state_dict(state["model"])
    metrics = {"steps": state["step"], "train_seconds": round(time.time() - t0, 1),
               **{k: result.metrics.get(k) for k in ("loss", "nce", "importance", "tau", "retrieval", "samples_per_s")},
               "heldout": heldout_retrieval(model, cfg.data, tokens_npz)}
    torch.save(export_alignment(model, loop_config, metrics), stage_dir / "model.pt")
    (stage_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    log(f"align: done, {metrics}")
    return metrics


def embed_cloud(model: AlignmentModel, clouds: torch.Tensor, generator=None) -> torch.Tensor:
    """(B, N, 3) clouds -> z_P (B, D) as in training: bootstrap, importance, resample, encode."""
    idx = bootstrap_indices(len(clouds), clouds.shape[1], model.bootstrap_points, clouds.device, generator)
    return model.point(clouds.gather(1, idx[..., None].expand(-1, -1, 3)), generator=generator)["z"]


@torch.no_grad()
def build_condition_bank(run: str | Path, data: str | Path, draws: int = 2, batch: int = 32, seed: int = 0,
                         log=print) -> Path:
    """Embed every model with tokens (all splits) into <run>/align/condition_bank.npz;
    see the module docstring. Returns the path."""
    from .image2points_stage import latest_image2points
    from ..models.image2points import load_checkpoint
    run = Path(run)
    model, _ = load_alignment(run / "align" / "model.pt")
    tokens_npz = run / "tokens" / "tokens.npz"
    with np.load(tokens_npz) as z:
        wanted = dict(zip(z["ids"].tolist(), z["splits"].tolist()))
    i2p_path = latest_image2points(run)
    i2p = load_checkpoint(i2p_path)[0].eval() if i2p_path else None
    images = ImagePointDataset(data) if i2p is not None else None
    points = PointDataset(data)
    rows = [i for i, m in enumerate(points.ids) if m in wanted]
    n_views = 0
    if images is not None and rows:
        first_mask = images.row(rows[0])["view_mask"]
        n_views = int(first_mask.shape[0]) if first_mask.any() else 0
    gen = torch.Generator().manual_seed(seed)
    t0 = time.time()
    zs = []
    for a in range(0, len(rows), batch):
        chunk = rows[a:a + batch]
        # one read per model: an image row carries its points too
        views = [images.row(i) for i in chunk] if n_views else []
        clouds = torch.stack([torch.from_numpy(np.array(r["points"], np.float32)) for r in views] if views
                             else [points[i]["points"] for i in chunk])
        per_model = [embed_cloud(model, clouds, gen) for _ in range(draws)]
        for v in range(n_views):
            img = torch.stack([image_tensor(r["images"][v]) for r in views])
            z = embed_cloud(model, i2p(img), gen)
            # a model without this view keeps a ground-truth draw in its place
            mask = torch.tensor([bool(r["view_mask"][v]) for r in views])
            per_model.append(torch.where(mask[:, None], z, per_model[0]))
        zs.append(torch.stack(per_model, 1))
    z = torch.cat(zs).numpy().astype(np.float32) if zs else np.zeros((0, draws + n_views, model.point.cfg.out_dim))
    ids = [points.ids[i] for i in rows]
    sources = ["points"] * draws + [f"view{v}" for v in range(n_views)]
    path = run / "align" / "condition_bank.npz"
    np.savez(path, ids=np.array(ids), splits=np.array([wanted[m] for m in ids]), z=z, sources=np.array(sources))
    log(f"condition bank: {len(ids)} models x {len(sources)} embeddings ({', '.join(sources)}) in "
        f"{time.time() - t0:.0f} s -> {path}")
    return path
