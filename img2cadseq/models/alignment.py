"""The alignment model of section 3.3: the UA-DGCNN point branch and the causal CAD
sequence encoder, trained together by a symmetric InfoNCE (`train/align_stage.py`), and
the way a cloud is embedded to z_P at inference (`embed_cloud`, used by the reconstructor,
the condition bank and the retrieval baseline).
"""
from __future__ import annotations

from pathlib import Path

import torch

from img2cadseq.models.contrastive import (
    CADSequenceEncoder,
    ContrastiveConfig,
    LearnableTemperature,
    gather_rows,
    info_nce,
    retrieval_accuracy,
)
from img2cadseq.models.uadgcnn import UADGCNN, UADGCNNConfig, importance_loss, importance_target
from img2cadseq.plainfile import load_export


def bootstrap_indices(batch: int, n_points: int, n: int, device, generator=None) -> torch.Tensor:
    """(batch, min(n, n_points)) long: a random subset of point indices per cloud."""
    keys = torch.rand(batch, n_points, generator=generator, device=device)
    return keys.argsort(1)[:, :min(n, n_points)]


class AlignmentModel(torch.nn.Module):
    """UA-DGCNN + CAD sequence encoder + temperature (learnable or fixed), one module for DDP.

    forward(tokens (B, L) long, points (B, N, 3), sharp (B, N)) -> {"loss", "nce",
    "importance", "tau", "retrieval"} (scalars). With global_negatives, under DDP the
    InfoNCE and the retrieval accuracy run over all ranks' pairs (`gather_rows`).
    """

    def __init__(self, point_cfg: UADGCNNConfig, seq_cfg: ContrastiveConfig, importance_weight: float = 1.0,
                 jitter: float = 0.0, global_negatives: bool = False):
        super().__init__()
        self.point = UADGCNN(point_cfg)
        self.sequence = CADSequenceEncoder(seq_cfg)
        self.temperature = LearnableTemperature(seq_cfg.init_temperature, seq_cfg.min_temperature,
                                                seq_cfg.learnable_temperature)
        self.bootstrap_points = seq_cfg.bootstrap_points
        self.importance_weight = importance_weight
        self.jitter = jitter
        self.sigma = point_cfg.sigma
        self.global_negatives = global_negatives

    def forward(self, tokens, points, sharp):
        idx = bootstrap_indices(points.shape[0], points.shape[1], self.bootstrap_points, points.device)
        points = points.gather(1, idx[..., None].expand(-1, -1, 3))
        sharp = sharp.gather(1, idx)
        if self.training and self.jitter:
            points = points + self.jitter * torch.randn_like(points)
        out = self.point(points)
        z_s = self.sequence(tokens)
        tau = self.temperature()
        z_s, z_p = z_s.float(), out["z"].float()
        if self.global_negatives:
            z_s, z_p = gather_rows(z_s), gather_rows(z_p)
        nce, _ = info_nce(z_s, z_p, tau)
        imp = importance_loss(out["logits"].float(), importance_target(sharp, self.sigma))
        with torch.no_grad():
            acc = torch.tensor(retrieval_accuracy(z_s, z_p))
        return {"loss": nce + self.importance_weight * imp, "nce": nce.detach(), "importance": imp.detach(),
                "tau": tau.detach(), "retrieval": acc}


def embed_points(model: AlignmentModel, clouds: torch.Tensor, generator=None) -> tuple[dict, torch.Tensor]:
    """(B, N, 3) clouds -> (the UA-DGCNN outputs for a bootstrap of each, as in training:
    "z" (B, D) is z_P, "scores", "refined"; the bootstrap's indices (B, M) long)."""
    idx = bootstrap_indices(len(clouds), clouds.shape[1], model.bootstrap_points, clouds.device, generator)
    return model.point(clouds.gather(1, idx[..., None].expand(-1, -1, 3)), generator=generator), idx


def embed_cloud(model: AlignmentModel, clouds: torch.Tensor, generator=None) -> torch.Tensor:
    """(B, N, 3) clouds -> z_P (B, D): bootstrap, importance, resample, encode."""
    return embed_points(model, clouds, generator)[0]["z"]


def load_alignment(path: str | Path):
    """(AlignmentModel in eval mode, the exported dict without weights) from <run>/align/model.pt."""
    state = load_export(Path(path), "align", "alignment model (train it with jobs/train_align.py)")
    model = AlignmentModel(UADGCNNConfig(**state["point_config"]), ContrastiveConfig(**state["sequence_config"]))
    model.load_state_dict(state.pop("state_dict"))
    return model.eval(), state
