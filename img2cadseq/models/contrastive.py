"""Contrastive alignment of CAD token sequences with point clouds (section 3.3).

`CADSequenceEncoder` is a causal Transformer over the hierarchical token sequence
(`encoding.tokens`: PAD=0, END=1, then the EB / SP / CC code ranges; (B, L) long,
PAD-filled after END) with learned positional embeddings; the global CAD embedding z_S is
a projection of the hidden state at the END token, where a causal model has read the whole
program. Any point encoder mapping (B, M, 3) to (B, embed_dim) (or to a dict with "z")
gives z_P.

Objective (`info_nce`), the symmetric NT-Xent / SimCLR form of the paper's InfoNCE: the
2B embeddings {z_S,i} U {z_P,i} are compared by cosine similarity over a learnable
temperature tau; each of them is an anchor whose positive is its pair and whose
denominator holds the 2B-1 others (its positive and the 2(B-1) negatives), i.e.

    L = -1/(2B) sum_{a=1..2B} log exp(sim(a, pos(a))/tau) / sum_{k != a} exp(sim(a, k)/tau),

the mean of the paper's L_NCE with z_S as anchors and with z_P as anchors.

Across DDP ranks (`gather_rows`) the batch is the global one: every rank compares its
pairs with all ranks' embeddings (2(WB-1) negatives for W ranks of B pairs, as in the
paper's global batch), and gradients reach each rank's embeddings through its own rows.

Training bootstraps each cloud: a fresh random subset of `bootstrap_points` points per
forward pass (2,048 of the dense 4,096 in the paper).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.models.blocks import MLP, SelfAttention, init_weights


@dataclass
class ContrastiveConfig:
    vocab_size: int               # token ids 0..vocab_size-1
    seq_len: int                  # longest sequence the positional embedding covers
    width: int = 256
    depth: int = 4
    heads: int = 4
    embed_dim: int = 256          # size of z_S; must equal the point encoder's output size
    dropout: float = 0.0
    init_temperature: float = 0.07
    min_temperature: float = 0.01
    learnable_temperature: bool = True  # False: tau stays at init_temperature
    bootstrap_points: int = 2048  # training: points drawn from each cloud per forward pass
    pad_id: int = 0
    end_id: int = 1

    def __post_init__(self):
        # vocab_size = seq_len = 0 is a stage config whose token layout is filled in later
        sized = self.vocab_size != 0 or self.seq_len != 0
        checks = [
            (self.vocab_size >= 2 or not sized, "vocab_size must be >= 2"),
            (self.seq_len >= 1 or not sized, "seq_len must be >= 1"),
            (self.width >= 1 and self.heads >= 1 and self.width % self.heads == 0,
             "width must be a positive multiple of heads"),
            (self.depth >= 1, "depth must be >= 1"),
            (self.embed_dim >= 1, "embed_dim must be >= 1"),
            (0.0 <= self.dropout < 1.0, "dropout must be in [0, 1)"),
            (0.0 < self.min_temperature <= self.init_temperature,
             "temperatures must satisfy 0 < min_temperature <= init_temperature"),
            (self.bootstrap_points >= 1, "bootstrap_points must be >= 1"),
            ((0 <= self.pad_id < self.vocab_size and 0 <= self.end_id < self.vocab_size or not sized)
             and self.pad_id != self.end_id, "pad_id and end_id must be distinct ids in the vocabulary"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"{msg}: {self}")


class Block(nn.Module):
    """Pre-norm causal self-attention + MLP, (B, L, C) -> (B, L, C)."""

    def __init__(self, cfg: ContrastiveConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.width)
        # No padding mask: PAD only ever follows END, so under the causal mask a real token
        # (at or before END) never attends to padding; the PAD positions' own outputs are
        # never read (pooling happens at END).
        self.attn = SelfAttention(cfg.width, cfg.heads, cfg.dropout, causal=True)
        self.ln2 = nn.LayerNorm(cfg.width)
        self.mlp = MLP(cfg.width, cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


def summary_positions(tokens: torch.Tensor, pad_id: int = 0, end_id: int = 1) -> torch.Tensor:
    """tokens (B, L) long -> (B,) long: where each row's summary is read.

    The first END of the row; without END the last non-PAD position; 0 for an all-PAD
    row. For a well-formed sequence (PAD only after END) the first END is the last non-PAD
    token; taking the first END also makes z_S blind to whatever follows END.
    """
    L = tokens.shape[1]
    pos = torch.arange(L, device=tokens.device).expand_as(tokens)
    is_end = tokens == end_id
    first_end = torch.where(is_end, pos, L).amin(dim=1)
    last_real = torch.where(tokens != pad_id, pos, 0).amax(dim=1)
    return torch.where(is_end.any(dim=1), first_end, last_real)


class CADSequenceEncoder(nn.Module):
    """tokens (B, L) long, L <= seq_len -> z_S (B, embed_dim).

    Token + learned positional embeddings, `depth` causal pre-norm blocks, a final
    LayerNorm and a linear projection of the hidden state at `summary_positions` (END).
    """

    def __init__(self, cfg: ContrastiveConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.width
        self.tok_emb = nn.Embedding(cfg.vocab_size, C)
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.seq_len, C))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.depth)])
        self.ln_f = nn.LayerNorm(C)
        self.head = nn.Linear(C, cfg.embed_dim)
        self.apply(init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        B, L = tokens.shape
        if L > self.cfg.seq_len:
            raise ValueError(f"sequence length {L} > seq_len {self.cfg.seq_len}")
        x = self.drop(self.tok_emb(tokens) + self.pos_emb[:, :L])
        for block in self.blocks:
            x = block(x)
        at = summary_positions(tokens, self.cfg.pad_id, self.cfg.end_id)
        h = self.ln_f(x[torch.arange(B, device=tokens.device), at])
        return self.head(h)


class LearnableTemperature(nn.Module):
    """forward() -> tau, a scalar tensor >= min_temperature.

    Holds log(1/tau) (CLIP's logit scale) as the parameter `log_scale`; tau is clamped at
    min_temperature, where its gradient is zero. learnable=False freezes it at `init`
    (the parameter stays, so exports keep one layout).
    """

    def __init__(self, init: float = 0.07, min: float = 0.01, learnable: bool = True):
        super().__init__()
        if not 0.0 < min <= init:
            raise ValueError(f"need 0 < min <= init, got init={init}, min={min}")
        self.max_log_scale = math.log(1.0 / min)
        self.log_scale = nn.Parameter(torch.tensor(math.log(1.0 / init)), requires_grad=learnable)

    def forward(self) -> torch.Tensor:
        return torch.exp(-self.log_scale.clamp(max=self.max_log_scale))


def info_nce(z_s: torch.Tensor, z_p: torch.Tensor, tau: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric InfoNCE over the 2B embeddings (module docstring), in float32.

    z_s, z_p (B, D), row i of each a positive pair; tau scalar (tensor or float) ->
    (loss scalar, logits (B, B) with logits[i, j] = cos(z_S,i, z_P,j) / tau).
    """
    if z_s.shape != z_p.shape or z_s.dim() != 2:
        raise ValueError(f"z_s and z_p must both be (B, D), got {tuple(z_s.shape)} and {tuple(z_p.shape)}")
    B = z_s.shape[0]
    if B < 2:
        raise ValueError("info_nce needs a batch of at least 2 pairs")
    z = F.normalize(torch.cat([z_s, z_p]).float(), dim=-1)
    tau = torch.as_tensor(tau, dtype=torch.float32, device=z.device)
    sim = z @ z.T / tau                                               # (2B, 2B)
    eye = torch.eye(2 * B, dtype=torch.bool, device=z.device)
    log_p = F.log_softmax(sim.masked_fill(eye, float("-inf")), dim=-1)
    idx = torch.arange(2 * B, device=z.device)
    pos = (idx + B) % (2 * B)                                         # S_i <-> P_i
    loss = -log_p[idx, pos].mean()
    return loss, sim[:B, B:]


class _GatherRows(torch.autograd.Function):
    """all_gather along dim 0. Backward returns world x the gradient of this rank's own
    rows: every rank computes the same loss on the gathered batch, so the sum over ranks
    of each rank's gradient of its own rows is world x dL/d(own rows), and DDP's gradient
    averaging (/ world) then leaves exactly the single-process gradient."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.world, ctx.rank, ctx.n = dist.get_world_size(), dist.get_rank(), x.shape[0]
        parts = [torch.empty_like(x) for _ in range(ctx.world)]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad[ctx.rank * ctx.n:(ctx.rank + 1) * ctx.n] * ctx.world


def gather_rows(x: torch.Tensor) -> torch.Tensor:
    """x (B, D) on each of W DDP ranks -> (W*B, D), rank order, gradients to the own rows
    (see `_GatherRows`); x itself outside a process group of more than one rank. Every
    rank must hold the same B (DistributedSampler gives each rank equal shares)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return x
    return _GatherRows.apply(x)


@torch.no_grad()
def retrieval_accuracy(z_s: torch.Tensor, z_p: torch.Tensor) -> float:
    """Fraction of rows i of z_s (B, D) whose most cosine-similar row of z_p (B, D) is i."""
    cos = F.normalize(z_s.float(), dim=-1) @ F.normalize(z_p.float(), dim=-1).T
    return (cos.argmax(dim=1) == torch.arange(z_s.shape[0], device=cos.device)).float().mean().item()


def bootstrap(points: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """points (B, N, C) -> (B, n, C): n distinct points of each cloud, drawn independently per row.

    n >= N returns `points` itself. A generator must live on the points' device.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    B, N, C = points.shape
    if n >= N:
        return points
    idx = torch.rand(B, N, generator=generator, device=points.device).argsort(dim=1)[:, :n]
    return points.gather(1, idx[..., None].expand(B, n, C))


class ContrastiveAligner(nn.Module):
    """Sequence encoder + a given point encoder + learnable temperature.

    forward: tokens (B, L) long, points (B, N, 3) -> dict(loss scalar, logits (B, B)
    S-to-P cosine / tau, z_s (B, D), z_p (B, D) unnormalised, tau scalar). In training mode
    each cloud is first bootstrapped to cfg.bootstrap_points points. `point_encoder` maps
    (B, M, 3) to (B, embed_dim), or to a dict whose "z" is that.
    """

    def __init__(self, cfg: ContrastiveConfig, point_encoder: nn.Module):
        super().__init__()
        self.cfg = cfg
        self.sequence_encoder = CADSequenceEncoder(cfg)
        self.point_encoder = point_encoder
        self.temperature = LearnableTemperature(cfg.init_temperature, cfg.min_temperature,
                                                cfg.learnable_temperature)

    def encode_points(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, M, 3) -> z_P (B, embed_dim)."""
        out = self.point_encoder(points)
        return out["z"] if isinstance(out, dict) else out

    def forward(self, tokens: torch.Tensor, points: torch.Tensor,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        if self.training:
            points = bootstrap(points, self.cfg.bootstrap_points, generator)
        z_s = self.sequence_encoder(tokens)
        z_p = self.encode_points(points)
        tau = self.temperature()
        loss, logits = info_nce(z_s, z_p, tau)
        return dict(loss=loss, logits=logits, z_s=z_s, z_p=z_p, tau=tau)
