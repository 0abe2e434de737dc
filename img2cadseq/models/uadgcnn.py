"""Uncertainty-Aware DGCNN: importance-guided point resampling and the geometric encoder
(paper section 3.2).

Pipeline, for a cloud P of N points (B, N, 3) in the data's normalised units:

1. `ImportanceNet`: four EdgeConv layers -> per-point importance s_i in [0, 1]; high on
   sharp edges and corners. Trained by `importance_loss` against `importance_target`,
   exp(-(d_i / sigma)^2) of each point's distance d_i to the nearest sharp edge.
2. Heuristic-guided resampling (`resampling_probs`, `resample`):
       p(p_i) = lam * exp(beta s_i) / sum_k exp(beta s_k) + (1 - lam) / N
   a saliency term (Boltzmann, inverse temperature beta) plus a uniform coverage term;
   M distinct points drawn from p form the refined cloud P_ref.
3. `PointEncoder` E: z_P = E(P_ref) (B, out_dim).

Sampling is not differentiable: the indices come from detached scores, so the importance
net learns only from the importance loss and the encoder from whatever loss the caller
puts on z.

Every k-NN graph comes from `point_ops.knn` (chunked, no grad): no N x N matrix is kept
for the backward pass.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.models.point_ops import gather_neighbours, knn


@dataclass
class UADGCNNConfig:
    k: int = 20                                          # neighbours per EdgeConv graph (self included)
    edge_dims: tuple[int, ...] = (64, 64, 128, 256)      # the importance net's four EdgeConv layers
    embed_dim: int = 512                                 # global feature (encoder, and the importance net's context)
    out_dim: int = 256                                   # size of z_P
    encoder_edge_dims: tuple[int, ...] = (64, 64, 128, 256)
    n_out: int = 2048                                    # M, points of the refined cloud
    lam: float = 0.5                                     # lambda: saliency share of the sampling mass
    beta: float = 5.0                                    # inverse temperature of the saliency term
    sigma: float = 0.02   # importance target length scale; data units (largest half-extent 0.75)
    chunk: int = 1024                                    # query chunk of the k-NN search
    dropout: float = 0.0

    def __post_init__(self):
        self.edge_dims = tuple(self.edge_dims)
        self.encoder_edge_dims = tuple(self.encoder_edge_dims)
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam must be in [0, 1], got {self.lam}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if len(self.edge_dims) != 4:
            raise ValueError(f"the importance net has four EdgeConv layers, got edge_dims={self.edge_dims}")
        if not self.encoder_edge_dims:
            raise ValueError("encoder_edge_dims must name at least one EdgeConv layer")
        if min(self.edge_dims + self.encoder_edge_dims) < 1 or self.embed_dim < 1 or self.out_dim < 1:
            raise ValueError("layer widths must be >= 1")
        if self.n_out < 1:
            raise ValueError(f"n_out must be >= 1, got {self.n_out}")
        if self.sigma <= 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")


def _check_mixture(lam: float, beta: float) -> None:
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lam must be in [0, 1], got {lam}")
    if beta < 0:
        raise ValueError(f"beta must be >= 0, got {beta}")


# ---------------------------------------------------------------------------------------
# importance target, loss and resampling


def importance_target(sharp_distance: torch.Tensor, sigma: float) -> torch.Tensor:
    """exp(-(d / sigma)^2): 1 on a sharp edge, -> 0 far from one.

    sharp_distance (B, N) distance of each point to the nearest sharp edge -> (B, N) float
    in [0, 1]. inf (a part without sharp edges), nan and huge distances all give 0.
    """
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    d = sharp_distance.to(torch.promote_types(sharp_distance.dtype, torch.float32))
    d = torch.where(torch.isfinite(d), d, torch.full_like(d, float("inf")))
    # (d / sigma)^2 may overflow to inf: exp(-inf) = 0, which is the right answer
    return torch.exp(-(d / sigma).square())


def importance_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean binary cross-entropy with logits: logits (B, N), target (B, N) in [0, 1] -> scalar."""
    return F.binary_cross_entropy_with_logits(logits.float(), target.to(logits.device).float())


def resampling_probs(scores: torch.Tensor, lam: float, beta: float) -> torch.Tensor:
    """The paper's mixture p_i = lam * softmax(beta * s)_i + (1 - lam) / N.

    scores (B, N) in [0, 1] -> (B, N), each row sums to 1; float32 at least (float64 kept).
    """
    _check_mixture(lam, beta)
    s = scores.to(torch.promote_types(scores.dtype, torch.float32))
    N = s.shape[-1]
    return lam * torch.softmax(beta * s, dim=-1) + (1.0 - lam) / N


def resample(points: torch.Tensor, scores: torch.Tensor, m: int, lam: float, beta: float,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw min(m, N) distinct points per cloud from `resampling_probs`, in draw order.

    points (B, N, C), scores (B, N) -> idx (B, M) long, refined (B, M, C) = points[idx],
    M = min(m, N): when m >= N every point is returned, in a random, probability-weighted
    order. Deterministic for a seeded generator (on the points' device).
    Differentiable in `points` only.
    """
    if m < 1:
        raise ValueError(f"m must be >= 1, got {m}")
    B, N, C = points.shape
    # float64: with lam = 1 and a large beta, float32 softmax underflows to exact zeros
    # sooner, and zero-probability points would then come out in a fixed, not random, order
    probs = resampling_probs(scores.detach().double(), lam, beta)
    idx = torch.multinomial(probs, min(m, N), replacement=False, generator=generator)
    refined = points.gather(1, idx[..., None].expand(-1, -1, C))
    return idx, refined


# ---------------------------------------------------------------------------------------
# networks


class EdgeConv(nn.Module):
    """DGCNN edge convolution on a dynamic k-NN graph, channels last.

    x (B, N, c_in) -> (B, N, c_out): h_i = max_j LeakyReLU(LN(W [x_i, x_j - x_i] + b)) over
    the k nearest neighbours j of i in the space of x itself (xyz for a first layer).
    """

    def __init__(self, c_in: int, c_out: int, k: int, chunk: int = 1024):
        super().__init__()
        self.c_in, self.k, self.chunk = c_in, k, chunk
        self.lin = nn.Linear(2 * c_in, c_out)
        self.norm = nn.LayerNorm(c_out)

    def graph(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, c_in) -> (B, N, min(k, N)) long neighbour indices, no grad."""
        return knn(x, self.k, self.chunk)

    def forward(self, x: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        if idx is None:
            idx = self.graph(x)
        # W [x_i, x_j - x_i] = (W_a - W_b) x_i + W_b x_j: project the N points first and
        # gather the projections, so the (B, N, k, 2 c_in) edge features never exist
        w_a, w_b = self.lin.weight[:, :self.c_in], self.lin.weight[:, self.c_in:]
        centre = F.linear(x, w_a - w_b, self.lin.bias)  # (B, N, c_out)
        h = centre[:, :, None] + gather_neighbours(F.linear(x, w_b), idx)  # (B, N, k, c_out)
        return F.leaky_relu(self.norm(h), 0.2).amax(dim=2)


def _mlp_layer(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out), nn.LayerNorm(c_out), nn.LeakyReLU(0.2))


def _edge_stack(dims: tuple[int, ...], k: int, chunk: int) -> nn.ModuleList:
    ins = (3,) + tuple(dims[:-1])
    return nn.ModuleList(EdgeConv(a, b, k, chunk) for a, b in zip(ins, dims))


def _multi_scale(convs: nn.ModuleList, points: torch.Tensor) -> torch.Tensor:
    """points (B, N, 3) -> (B, N, sum of the layer widths): every layer's output, concatenated."""
    feats, x = [], points
    for conv in convs:
        x = conv(x)
        feats.append(x)
    return torch.cat(feats, dim=-1)


class ImportanceNet(nn.Module):
    """points (B, N, 3) -> importance scores (B, N) in [0, 1] (`logits` gives the pre-sigmoid).

    Segmentation-style DGCNN: four EdgeConv layers, their concatenated features plus a
    global max-pooled context broadcast back to every point, then a per-point MLP head.
    """

    def __init__(self, cfg: UADGCNNConfig):
        super().__init__()
        self.convs = _edge_stack(cfg.edge_dims, cfg.k, cfg.chunk)
        c_local = sum(cfg.edge_dims)
        self.context = _mlp_layer(c_local, cfg.embed_dim)
        hidden = cfg.edge_dims[-1]
        self.head = nn.Sequential(
            _mlp_layer(c_local + cfg.embed_dim, hidden),
            nn.Dropout(cfg.dropout),
            _mlp_layer(hidden, max(hidden // 2, 1)),
            nn.Linear(max(hidden // 2, 1), 1),
        )

    def logits(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3) -> logits (B, N)."""
        local = _multi_scale(self.convs, points)
        glob = self.context(local).amax(dim=1, keepdim=True)  # (B, 1, embed_dim)
        h = torch.cat([local, glob.expand(-1, local.shape[1], -1)], dim=-1)
        return self.head(h)[..., 0]

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(points))


class PointEncoder(nn.Module):
    """The geometric encoder E: points (B, M, 3) -> z_P (B, out_dim), permutation-invariant.

    EdgeConv layers, their concatenated features lifted to embed_dim, global max- and
    mean-pool concatenated, then an MLP.
    """

    def __init__(self, cfg: UADGCNNConfig):
        super().__init__()
        self.convs = _edge_stack(cfg.encoder_edge_dims, cfg.k, cfg.chunk)
        self.lift = _mlp_layer(sum(cfg.encoder_edge_dims), cfg.embed_dim)
        self.head = nn.Sequential(
            _mlp_layer(2 * cfg.embed_dim, cfg.embed_dim),
            nn.Dropout(cfg.dropout),
            nn.Linear(cfg.embed_dim, cfg.out_dim),
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        h = self.lift(_multi_scale(self.convs, points))  # (B, M, embed_dim)
        return self.head(torch.cat([h.amax(dim=1), h.mean(dim=1)], dim=-1))


class UADGCNN(nn.Module):
    """Importance net + resampling + encoder.

    forward: points (B, N, 3) -> dict(scores (B, N), logits (B, N), idx (B, M) long,
    refined (B, M, 3), z (B, out_dim)), M = min(m, N). m / lam / beta default to the
    config; they are per-call so a sweep can vary them without rebuilding the model.
    """

    def __init__(self, cfg: UADGCNNConfig):
        super().__init__()
        self.cfg = cfg
        self.importance = ImportanceNet(cfg)
        self.encoder = PointEncoder(cfg)

    def forward(self, points: torch.Tensor, generator: torch.Generator | None = None, m: int | None = None,
                lam: float | None = None, beta: float | None = None) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        logits = self.importance.logits(points)
        scores = torch.sigmoid(logits)
        idx, refined = resample(points, scores.detach(), cfg.n_out if m is None else m,
                                cfg.lam if lam is None else lam, cfg.beta if beta is None else beta, generator)
        z = self.encoder(refined)
        return dict(scores=scores, logits=logits, idx=idx, refined=refined, z=z)

    def embed(self, points: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """points (B, N, 3) -> z_P (B, out_dim) with the config's m / lam / beta."""
        return self(points, generator)["z"]


__all__ = ["UADGCNNConfig", "EdgeConv", "ImportanceNet", "PointEncoder", "UADGCNN",
           "importance_target", "importance_loss", "resampling_probs", "resample"]
