"""Train the image -> coarse point cloud model on Ray Train (DDP), by Chamfer loss.

Two modes (section 3.2 of the paper):
- "base": every weight trains; this stands in for the pretrained backbone (Dens3R in the
  paper, which cannot be downloaded here). Writes <run>/image2points_base/model.pt.
- "lora": parameter-efficient fine-tuning of a base checkpoint given by path
  (`base_checkpoint`, default the run's own base): peft LoRA adapters on the backbone's
  attention q/v projections, the backbone's own weights frozen. Writes
  <run>/image2points/model.pt. A user with their own pretrained backbone saves it with
  `image2points.save_checkpoint` and points `base_checkpoint` at it.

The map decoders (dense, the default, and view: `ImageToPointsConfig.decoder`) train per
cell on the ray-cast layers of the prepared data (`data.augment.training_view`: repainted
like a photo, framed as every input is); the global one by Chamfer to the surface points.

Both measure the held-out Chamfer distance (val split, view 0, framed without
augmentation) of the model they start from and of the one they end with, into
metrics.json of the stage folder.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from img2cadseq.config import ConfigError
from img2cadseq.data.augment import AugmentConfig
from img2cadseq.data.datasets import DenseViewDataset, ImagePointDataset
from img2cadseq.models.image2points import (
    ImageToPoints,
    ImageToPointsConfig,
    LoRAConfig,
    MAP_DECODERS,
    dense_loss,
    load_base_for_finetune,
    load_checkpoint,
    point_loss,
    save_checkpoint,
    trainable_parameter_names,
    view_loss,
)
from img2cadseq.models.point_ops import batched_chamfer_distance
from img2cadseq.runs.layout import RunLayout, portable_paths
from img2cadseq.train.common import StageLog, fit_module, fit_stage, worker_setup
from img2cadseq.train.config import ImageToPointsStageConfig


def subsample(points: torch.Tensor, n: int) -> torch.Tensor:
    """(B, N, 3) -> (B, n, 3): a random subset per cloud (all of it when n >= N)."""
    if n >= points.shape[1]:
        return points
    idx = torch.rand(points.shape[:2], device=points.device).argsort(1)[:, :n]
    return points.gather(1, idx[..., None].expand(-1, -1, points.shape[-1]))


def build_model(config: dict) -> ImageToPoints:
    if config["mode"] == "base":
        return ImageToPoints(ImageToPointsConfig(**config["model"]))
    return load_base_for_finetune(config["base_checkpoint"], LoRAConfig(**config["lora"]))


def _dataset(model_cfg: ImageToPointsConfig, data, split: str, view="random", augment: AugmentConfig | None = None):
    if model_cfg.decoder in MAP_DECODERS:
        return DenseViewDataset(data, split, model_cfg.image_size, model_cfg.dense_size, view=view, augment=augment)
    return ImagePointDataset(data, split, view=view)


_BATCH_KEYS = {"dense": ("image", "hit", "targets", "known", "points"),
               "view": ("image", "hit", "targets", "rotation", "known", "points"), "global": ("image", "points")}


def _collate(decoder: str):
    keys = _BATCH_KEYS[decoder]
    return lambda rows: {k: torch.stack([r[k] for r in rows]) for k in keys}


def train_loop_per_worker(config: dict) -> None:
    import ray.train.torch  # Ray: loaded only where it is needed
    rank, world, device = worker_setup(config)
    log = StageLog(config["stage_dir"], rank == 0)
    sched = config["schedule"]
    model = build_model(config)
    decoder = model.cfg.decoder
    data = _dataset(model.cfg, config["data"], "train", augment=AugmentConfig(**config["augment"]))
    loader = DataLoader(data, batch_size=sched["batch_size"], shuffle=True,
                        drop_last=len(data) >= 2 * sched["batch_size"] * world, collate_fn=_collate(decoder))
    loader = ray.train.torch.prepare_data_loader(loader, move_to_device=False)
    target_points = config["target_points"]

    def loss_fn(net, batch):
        image = batch["image"].to(device, non_blocking=True)
        gt = subsample(batch["points"].to(device, non_blocking=True), target_points)
        if decoder == "dense":
            maps = net(image, maps=True)
            return dense_loss(maps, batch["hit"].to(device), batch["targets"].to(device), gt,
                              batch["known"].to(device)), len(image)
        if decoder == "view":
            maps = net(image, maps=True)
            return view_loss(maps, batch["hit"].to(device), batch["targets"].to(device), batch["rotation"].to(device),
                             gt, batch["known"].to(device)), len(image)
        return {"loss": point_loss(net(image).float(), gt)}, len(image)

    fit_module(config, model, loader, loss_fn, rank=rank, world=world, device=device, log=log)


@torch.no_grad()
def heldout_points_chamfer(model: ImageToPoints, data: str | Path, split: str = "val", batch_size: int = 32,
                    max_models: int = 256) -> float | None:
    """Mean Chamfer distance (squared, sum of the two means) between predicted and
    ground-truth points on view 0 of up to max_models models of `split` (framed, not
    augmented, for the dense model); None when the split is empty."""
    ds = _dataset(model.cfg, data, split, view=0)
    n = min(len(ds), max_models)
    if n == 0:
        return None
    model.eval()
    total = 0.0
    for a in range(0, n, batch_size):
        rows = [ds[i] for i in range(a, min(n, a + batch_size))]
        pred = model(torch.stack([r["image"] for r in rows]))
        total += float(batched_chamfer_distance(pred, torch.stack([r["points"] for r in rows])).sum())
    return total / n


def _start_model(cfg: ImageToPointsStageConfig) -> ImageToPoints:
    if cfg.mode == "base":
        return ImageToPoints(cfg.model)
    return load_checkpoint(cfg.base_checkpoint)[0]


def train_image2points(cfg: ImageToPointsStageConfig, log=print) -> dict:
    if cfg.mode not in ("base", "lora"):
        raise ConfigError(f"image2points mode must be base or lora, not {cfg.mode!r}")
    run = Path(cfg.run).resolve()
    if not (Path(cfg.data) / "manifest.json").is_file():
        raise ConfigError(f"{cfg.data}: no manifest.json (prepare the data first: img2cadseq data prepare)")
    if not len(ImagePointDataset(cfg.data, "train")):
        raise ConfigError(f"{cfg.data}: no training models")
    if cfg.mode == "lora":
        base = cfg.base_checkpoint or str(RunLayout(run).image2points_model("base"))
        if not Path(base).is_file():
            raise ConfigError(f"{base}: no base checkpoint (train mode base first, or give --base-checkpoint)")
        cfg = dataclasses.replace(cfg, base_checkpoint=str(Path(base).resolve()))
    stage_dir = RunLayout(run).image2points(cfg.mode)
    loop_config = {"mode": cfg.mode, "data": str(Path(cfg.data).resolve()), "stage_dir": str(stage_dir),
                   "base_checkpoint": cfg.base_checkpoint, "model": dataclasses.asdict(cfg.model),
                   "lora": dataclasses.asdict(cfg.lora), "target_points": cfg.target_points,
                   "schedule": dataclasses.asdict(cfg.schedule), "resources": dataclasses.asdict(cfg.resources),
                   "augment": dataclasses.asdict(cfg.augment), "amp": cfg.amp}
    start = _start_model(cfg)
    before = heldout_points_chamfer(start, cfg.data)
    log(f"image2points ({cfg.mode}): {len(ImagePointDataset(cfg.data, 'train'))} training models, "
        f"{cfg.resources.num_workers} worker(s), stage folder {stage_dir}; held-out Chamfer before {before}")
    t0 = time.time()
    state, result = fit_stage(train_loop_per_worker, loop_config, stage_dir, cfg.resources)
    model = build_model(loop_config)
    model.load_state_dict(state["model"])
    after = heldout_points_chamfer(model, cfg.data)
    model_cfg = model.cfg
    lora = LoRAConfig(**loop_config["lora"]) if cfg.mode == "lora" else None
    metrics = {"mode": cfg.mode, "steps": state["step"], "train_seconds": round(time.time() - t0, 1),
               "loss": result.metrics.get("loss"), "samples_per_s": result.metrics.get("samples_per_s"),
               "val_chamfer_before": before, "val_chamfer": after,
               "trainable_parameters": len(trainable_parameter_names(model)),
               "base_checkpoint": portable_paths(cfg.base_checkpoint, run) if cfg.base_checkpoint else None}
    save_checkpoint(RunLayout(run).image2points_model(cfg.mode), model, model_cfg, lora, extra={"metrics": metrics})
    (stage_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    log(f"image2points ({cfg.mode}): done, {metrics}")
    return metrics

