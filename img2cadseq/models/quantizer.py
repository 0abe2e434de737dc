"""Vector quantizer with the paper's loss and dead-code restarts.

L_vq = ||sg[z_e] - z_q||^2 + commitment * ||z_e - sg[z_q]||^2 (commitment 0.25), with the
straight-through estimator passing the decoder's gradient to the encoder.

Codebook collapse guard: the codebook is initialised from encoder outputs on the first
batch, and `restart_dead_codes` replaces codes whose usage (an exponential moving
average of their assignment counts) has fallen below a threshold by encoder outputs drawn
from the current batch. Under torch.distributed (DDP) the counts are summed over ranks and
rank 0's codebook is broadcast after a restart, so every rank keeps the same codebook.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class QuantizerConfig:
    codebook_size: int = 512
    code_dim: int = 64
    commitment: float = 0.25
    usage_decay: float = 0.99        # EMA of per-code assignment counts
    dead_threshold: float = 0.03     # codes used less than this (EMA count per batch) are restarted


def _distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class VectorQuantizer(nn.Module):
    """z_e (M, D) -> z_q (M, D) straight-through, codes (M,) long, loss (scalar).

    Nearest code by Euclidean distance over a (K, D) learnable codebook.
    """

    def __init__(self, cfg: QuantizerConfig):
        super().__init__()
        self.cfg = cfg
        self.codebook = nn.Parameter(torch.randn(cfg.codebook_size, cfg.code_dim) / cfg.code_dim ** 0.5)
        self.register_buffer("usage", torch.ones(cfg.codebook_size))
        self.register_buffer("initialised", torch.tensor(False))

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """(M, D) -> (M,) index of the nearest code."""
        cb = self.codebook.float()
        z = z.float()
        d = z.pow(2).sum(1, keepdim=True) - 2 * z @ cb.t() + cb.pow(2).sum(1)[None]
        return d.argmin(1)

    def lookup(self, codes: torch.Tensor) -> torch.Tensor:
        """codes (...,) long -> (..., D) code vectors."""
        return F.embedding(codes, self.codebook)

    def forward(self, z_e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.training and not bool(self.initialised):
            self._init_from(z_e.detach())
        codes = self.nearest(z_e.detach())
        z_q = self.lookup(codes).to(z_e.dtype)
        loss = F.mse_loss(z_q, z_e.detach()) + self.cfg.commitment * F.mse_loss(z_e, z_q.detach())
        if self.training:
            self._count(codes)
        return z_e + (z_q - z_e).detach(), codes, loss

    @torch.no_grad()
    def _init_from(self, z: torch.Tensor) -> None:
        pick = torch.randint(len(z), (self.cfg.codebook_size,), device=z.device)
        self.codebook.data.copy_(z[pick].float() + 0.01 * torch.randn_like(self.codebook) * z.std())
        if _distributed():
            dist.broadcast(self.codebook.data, 0)
        self.initialised.fill_(True)

    @torch.no_grad()
    def _count(self, codes: torch.Tensor) -> None:
        counts = torch.bincount(codes, minlength=self.cfg.codebook_size).float()
        if _distributed():
            dist.all_reduce(counts)
        self.usage.mul_(self.cfg.usage_decay).add_(counts, alpha=1 - self.cfg.usage_decay)

    @torch.no_grad()
    def restart_dead_codes(self, z_e: torch.Tensor) -> int:
        """Move codes used less than `dead_threshold` onto random rows of z_e (M, D).

        Call it on every rank at the same step (it is a collective under DDP); returns
        how many codes were restarted.
        """
        dead = self.usage < self.cfg.dead_threshold
        n = int(dead.sum())
        if n == 0:
            return 0
        pick = torch.randint(len(z_e), (n,), device=z_e.device)
        noise = 0.01 * torch.randn(n, self.cfg.code_dim, device=z_e.device) * z_e.float().std()
        self.codebook.data[dead] = z_e[pick].float() + noise
        if _distributed():
            dist.broadcast(self.codebook.data, 0)
        self.usage[dead] = 1.0  # give a restarted code time to attract assignments
        return n

    def perplexity(self) -> float:
        """exp(entropy) of the usage distribution: the effective number of codes in use."""
        p = self.usage / self.usage.sum().clamp_min(1e-12)
        return float(torch.exp(-(p * p.clamp_min(1e-12).log()).sum()))
