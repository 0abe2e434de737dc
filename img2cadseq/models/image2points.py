"""Single image -> coarse point cloud (the paper's image-lifting stage, section 3.1).

The paper lifts the image with a pretrained Dens3R backbone fine-tuned by LoRA on the
attention Query and Value projections. No pretrained backbone ships with this project, so
`ImageToPoints` has two halves:

  - `backbone`: any module mapping images (B, 3, H, W) in [0, 1] to tokens (B, T, D).
    The built-in `ImageEncoder` is a small pre-norm ViT whose attention uses separate
    `q_proj` / `k_proj` / `v_proj` / `out_proj` Linears, so peft's LoRA can target the
    Query and Value projections by name; a user's pretrained backbone is passed in instead
    (cfg.backbone_dim = D) and should name its projections the same way, or be given
    other `LoRAConfig.target_modules`.
  - `decoder`, one of two kinds (`cfg.decoder`):
    - "dense" (`DenseDecoder`, the default): a DPT/UNet-style convolutional decoder over
      the patch tokens, with the image itself as a skip at every scale, predicting for
      each cell of a dense_size x dense_size grid a foreground logit and the part-frame
      coordinates of the first (front) and last (back) surface hit along its ray
      (NOCS-style: the frame of the codebooks and the alignment). The cloud is the union
      of the foreground cells' layers, farthest-point resampled to n_points. Trained
      against ray-cast targets (`geometry.raycast`, stored by `data prepare`): the
      foreground and the layers per cell (in the best of the part's symmetric poses),
      and the layers as a set against the surface (`dense_loss`).
    - "view" (`ViewDecoder`): the same convolutional decoder, but each cell's layers are
      predicted in the camera's axes, centred on the part (viewer-centred: a cell's x, y
      follow its pixel, only its depth along the ray is inferred), plus one rotation per
      image (a 6-D head on the pooled tokens) that turns them into the part frame. A
      symmetric part's pose ambiguity then sits in one rotation, not in every cell.
      Trained by `view_loss`.
    - "global" (`PointDecoder`, the earlier model, kept for comparison): learned point
      queries that self-attend and cross-attend to the tokens, each query emitting
      n_points // n_queries unconstrained xyz points, trained by Chamfer.
    No decoder has a Linear called q_proj / v_proj, and adapters are only ever
    injected into `model.backbone`, so LoRA never lands in the decoder.

LoRA itself is the real peft library (`peft.inject_adapter_in_model` on the backbone):
`add_lora` injects fresh adapters and freezes everything of the backbone but them,
`merge_lora` folds them into the base weights and removes the wrappers, so a merged model
is a plain base model again (same state-dict keys as one that never had LoRA).

Checkpoints are plain torch files {"config", "lora", "model", "extra"}; loading one with
LoRA re-injects the adapters first so the state-dict keys (`...q_proj.base_layer.weight`,
`...q_proj.lora_A.default.weight`) match.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.config import ConfigError
from img2cadseq.geometry.framing import Framing, frame_image, resize_square, to_tensor
from img2cadseq.geometry.raycast import N_LAYERS
from img2cadseq.models.blocks import MLP, CrossAttention, SelfAttention, init_weights
from img2cadseq.models.point_ops import batched_chamfer_distance, farthest_point_sample
from img2cadseq.plainfile import save_plain

# images in [0, 1] are mapped to roughly [-2, 2]: (x - 0.5) / 0.25
PIXEL_MEAN = 0.5
PIXEL_STD = 0.25
DECODERS = ("dense", "view", "global")
MAP_DECODERS = ("dense", "view")  # the decoders that predict per-cell maps, trained on ray-cast layers


@dataclass
class ImageToPointsConfig:
    image_size: int = 224      # the built-in encoder's input side; other sizes are resized to it
    patch_size: int = 16
    width: int = 384           # encoder and decoder width
    depth: int = 6             # encoder blocks
    heads: int = 6
    n_points: int = 2048       # points out
    n_queries: int = 256       # decoder point queries, n_points // n_queries points each
    decoder_depth: int = 2     # global decoder blocks
    dropout: float = 0.0
    backbone_dim: int = 0      # 0: the built-in encoder's width; else a user backbone's token size
    decoder: str = "dense"     # dense (per-cell part-frame layers) | view (viewer-centred layers + a rotation) | global (point queries); a checkpoint without it is global
    dense_size: int = 56       # dense: the output grid's side, image_size // patch_size times a power of 2
    dense_channels: int = 64   # dense: channels at the finest scale (doubling towards the tokens, up to width)
    framing: bool = True       # inputs are framed to the part (`geometry.framing`); False for global checkpoints

    def __post_init__(self):
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, not {self.decoder!r}")
        if self.decoder in MAP_DECODERS:
            ratio = self.dense_size / max(1, self.image_size // self.patch_size)
            if ratio < 1 or ratio != int(ratio) or int(ratio) & (int(ratio) - 1):
                raise ValueError(f"dense_size {self.dense_size} must be the token grid's side "
                                 f"({self.image_size // self.patch_size}) times a power of 2")
            if self.dense_channels < 8:
                raise ValueError(f"dense_channels must be at least 8, got {self.dense_channels}")
        if self.image_size % self.patch_size != 0:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.heads != 0:
            raise ValueError(f"width {self.width} is not divisible by heads {self.heads}")
        if self.n_queries < 1 or self.n_points % self.n_queries != 0:
            raise ValueError(f"n_points {self.n_points} must be a positive multiple of n_queries {self.n_queries} "
                             f"(each query emits n_points // n_queries points)")
        if self.backbone_dim < 0:
            raise ValueError(f"backbone_dim must be >= 0, got {self.backbone_dim}")

    @property
    def points_per_query(self) -> int:
        return self.n_points // self.n_queries

    @property
    def token_dim(self) -> int:
        """Size of the backbone's tokens: backbone_dim, or the width for the built-in encoder."""
        return self.backbone_dim or self.width


@dataclass
class LoRAConfig:
    r: int = 8
    alpha: int = 16
    dropout: float = 0.0
    target_modules: tuple[str, ...] = ("q_proj", "v_proj")  # names of backbone Linears to adapt
    train_decoder: bool = True  # the point decoder (and adapter) also train; the backbone never does

    def __post_init__(self):
        self.target_modules = tuple(self.target_modules)
        if self.r < 1:
            raise ValueError(f"LoRA rank r must be >= 1, got {self.r}")
        if not self.target_modules:
            raise ValueError("LoRA target_modules is empty")


# ---------------------------------------------------------------------------------------
# image encoder (the built-in backbone)


class Attention(nn.Module):
    """Multi-head self-attention with separate projections, (B, T, C) -> (B, T, C).

    q_proj / k_proj / v_proj / out_proj are separate Linears so LoRA can target them by name.
    """

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        C = cfg.width
        self.heads = cfg.heads
        self.dropout = cfg.dropout
        self.q_proj = nn.Linear(C, C)
        self.k_proj = nn.Linear(C, C)
        self.v_proj = nn.Linear(C, C)
        self.out_proj = nn.Linear(C, C)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        h = self.heads
        q, k, v = (z.view(B, T, h, C // h).transpose(1, 2) for z in (self.q_proj(x), self.k_proj(x), self.v_proj(x)))
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.resid_drop(self.out_proj(y.transpose(1, 2).reshape(B, T, C)))


class EncoderBlock(nn.Module):
    """Pre-norm ViT block, (B, T, C) -> (B, T, C)."""

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.width)
        self.attn = Attention(cfg)
        self.ln2 = nn.LayerNorm(cfg.width)
        self.mlp = MLP(cfg.width, cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class ImageEncoder(nn.Module):
    """ViT encoder: images (B, 3, H, W) float in [0, 1] -> tokens (B, T, width).

    T = (image_size // patch_size) ** 2; inputs of another size are resized (bilinear,
    antialiased) to image_size x image_size first, aspect ratio not kept.
    """

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        self.cfg = cfg
        n_tokens = (cfg.image_size // cfg.patch_size) ** 2
        self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos_emb = nn.Parameter(torch.zeros(1, n_tokens, cfg.width))
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([EncoderBlock(cfg) for _ in range(cfg.depth)])
        self.ln_f = nn.LayerNorm(cfg.width)
        self.apply(init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"expected images (B, 3, H, W), got {tuple(image.shape)}")
        S = self.cfg.image_size
        x = image.float()
        if x.shape[-2:] != (S, S):
            x = F.interpolate(x, size=(S, S), mode="bilinear", antialias=True, align_corners=False)
        x = (x - PIXEL_MEAN) / PIXEL_STD
        x = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B, T, C)
        x = self.drop(x + self.pos_emb)
        for block in self.blocks:
            x = block(x)
        return self.ln_f(x)


# ---------------------------------------------------------------------------------------
# point decoder (never receives LoRA: none of its Linears is named q_proj / v_proj)


class DecoderBlock(nn.Module):
    """Pre-norm self-attention, cross-attention to the tokens, MLP: x (B, Q, C), tokens (B, T, C) -> (B, Q, C)."""

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.width)
        self.attn = SelfAttention(cfg.width, cfg.heads, cfg.dropout)
        self.ln2 = nn.LayerNorm(cfg.width)
        self.xattn = CrossAttention(cfg.width, cfg.heads, cfg.dropout)
        self.ln3 = nn.LayerNorm(cfg.width)
        self.mlp = MLP(cfg.width, cfg.dropout)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        x = x + self.xattn(self.ln2(x), tokens)
        return x + self.mlp(self.ln3(x))


class PointDecoder(nn.Module):
    """Image tokens (B, T, width) -> points (B, n_points, 3), unconstrained coordinates.

    Query i emits points [i * P, (i + 1) * P) with P = n_points // n_queries.
    """

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        self.cfg = cfg
        self.queries = nn.Parameter(torch.zeros(1, cfg.n_queries, cfg.width))
        self.ln_tokens = nn.LayerNorm(cfg.width)
        self.blocks = nn.ModuleList([DecoderBlock(cfg) for _ in range(cfg.decoder_depth)])
        self.ln_f = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, cfg.points_per_query * 3)
        self.apply(init_weights)
        # distinct queries are what separates the points: at zero they would all coincide
        nn.init.normal_(self.queries, std=1.0)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        B = tokens.shape[0]
        tokens = self.ln_tokens(tokens)
        x = self.queries.to(tokens.dtype).expand(B, -1, -1)
        for block in self.blocks:
            x = block(x, tokens)
        return self.head(self.ln_f(x)).reshape(B, self.cfg.n_points, 3)


# ---------------------------------------------------------------------------------------
# dense decoder (per-cell ray layers)


class ConvBlock(nn.Module):
    """Two 3x3 convolutions with GroupNorm and GELU, (B, c_in, H, W) -> (B, c_out, H, W)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        groups = max(1, min(8, c_out // 8))
        self.net = nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(groups, c_out), nn.GELU(),
                                 nn.Conv2d(c_out, c_out, 3, padding=1), nn.GroupNorm(groups, c_out), nn.GELU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class DenseDecoder(nn.Module):
    """Tokens (B, g*g, width) and the image (B, 3, H, W) -> per-cell maps on a G x G grid
    (G = cfg.dense_size, g = image_size // patch_size):
    {"logits": (B, G, G) foreground, "layers": (B, N_LAYERS, G, G, 3) front/back hits}.

    The token grid is upsampled by 2 per stage; each stage also sees the (normalised)
    image resized to its scale, which carries the silhouette's edges the tokens blur.
    """

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.image_size // cfg.patch_size
        n_up = (cfg.dense_size // self.grid).bit_length() - 1
        chans = [min(cfg.width, cfg.dense_channels * 2 ** (n_up - i)) for i in range(n_up + 1)]
        self.ln_tokens = nn.LayerNorm(cfg.width)
        self.stem = ConvBlock(cfg.width + 3, chans[0])
        self.stages = nn.ModuleList([ConvBlock(chans[i] + 3, chans[i + 1]) for i in range(n_up)])
        self.head = nn.Conv2d(chans[-1], 1 + 3 * N_LAYERS, 1)

    def forward(self, tokens: torch.Tensor, image: torch.Tensor) -> dict[str, torch.Tensor]:
        B, T, C = tokens.shape
        g = self.grid
        if T != g * g:
            raise ValueError(f"dense decoder expects {g * g} tokens (a {g}x{g} grid), got {T}")
        x = self.ln_tokens(tokens).transpose(1, 2).reshape(B, C, g, g)
        img = (image.float() - PIXEL_MEAN) / PIXEL_STD

        def skip(size):
            return F.interpolate(img, size=(size, size), mode="bilinear", antialias=True, align_corners=False)

        x = self.stem(torch.cat([x, skip(g)], 1))
        for stage in self.stages:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip(x.shape[-1])], 1))
        out = self.head(x)  # (B, 1 + 3L, G, G)
        G = out.shape[-1]
        layers = out[:, 1:].reshape(B, N_LAYERS, 3, G, G).permute(0, 1, 3, 4, 2)
        return {"logits": out[:, 0], "layers": layers}


@torch.no_grad()
def maps_to_points(maps: dict[str, torch.Tensor], n_points: int) -> torch.Tensor:
    """Dense maps (`DenseDecoder`) -> (B, n_points, 3): every layer of the cells whose
    foreground probability is over 1/2, farthest-point resampled. A map with fewer such
    cells than n_points / N_LAYERS takes its most probable cells up to that many, so that
    an unsure model still gives a cloud of distinct points, not a few repeated ones."""
    logits, layers = maps["logits"], maps["layers"]
    B, L = layers.shape[:2]
    flat = logits.flatten(1)
    fg = flat > 0
    least = min(flat.shape[1], -(-n_points // L))
    short = fg.sum(1) < least
    if short.any():
        top = flat[short].topk(least, dim=1).indices
        fg[short] = fg[short].scatter(1, top, True)
    pts = layers.reshape(B, -1, 3).float()
    valid = fg[:, None].expand(-1, L, -1).reshape(B, -1)
    idx = farthest_point_sample(pts, valid, n_points)
    return pts.gather(1, idx[..., None].expand(-1, -1, 3))


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3) rotations: the two 3-vectors Gram-Schmidt orthonormalised into
    the first two rows, the third their cross product (the continuous 6-D representation
    of Zhou et al., CVPR 2019)."""
    r1 = F.normalize(x[:, :3], dim=-1)
    b = x[:, 3:]
    r2 = F.normalize(b - (r1 * b).sum(-1, keepdim=True) * r1, dim=-1)
    return torch.stack([r1, r2, torch.linalg.cross(r1, r2, dim=-1)], dim=-2)


class ViewDecoder(nn.Module):
    """Tokens (B, g*g, width) and the image (B, 3, H, W) -> {"logits" (B, G, G),
    "view_layers" (B, N_LAYERS, G, G, 3) each cell's front/back hits in the camera's axes
    (OpenCV: x right, y down, z away), centred on the part, "rotation" (B, 3, 3) part ->
    camera axes, "layers" (B, N_LAYERS, G, G, 3) = rotation^T view_layers, the part frame}.

    The cell maps come from a `DenseDecoder` (the same trunk), the rotation from the
    mean token through a small MLP to the 6-D representation (`rotation_from_6d`).
    """

    def __init__(self, cfg: ImageToPointsConfig):
        super().__init__()
        self.cells = DenseDecoder(cfg)
        self.pose = nn.Sequential(nn.LayerNorm(cfg.width), nn.Linear(cfg.width, cfg.width), nn.GELU(),
                                  nn.Linear(cfg.width, 6))
        self.pose.apply(init_weights)

    def forward(self, tokens: torch.Tensor, image: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.cells(tokens, image)
        rotation = rotation_from_6d(self.pose(tokens.mean(1)).float())
        view_layers = out["layers"]
        layers = torch.einsum("bji,blhwj->blhwi", rotation.to(view_layers.dtype), view_layers)
        return {"logits": out["logits"], "view_layers": view_layers, "rotation": rotation, "layers": layers}


def _masked_chamfer(pred: torch.Tensor, valid: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """pred (B, P, 3) of which valid (B, P) count, gt (B, M, 3) -> (B,): the mean distance
    (not squared) from each valid predicted point to gt plus from each gt point to the
    nearest valid predicted one."""
    d = torch.cdist(pred, gt)  # (B, P, M)
    to_gt = (d.min(2).values * valid).sum(1) / valid.sum(1).clamp_min(1)
    to_pred = d.masked_fill(~valid[..., None], float("inf")).min(1).values.mean(1)
    return to_gt + to_pred


@functools.lru_cache(maxsize=4)
def part_symmetries(steps: int = 12) -> torch.Tensor:
    """(4 steps, 3, 3): rotations about the part's z axis by multiples of 360/steps degrees,
    each also mirrored in x, and in z: the poses a sketch-and-extrude part (its sketches in
    the xy plane, extruded along z) may be indistinguishable in, from one view."""
    mats = []
    for k in range(steps):
        a = 2 * math.pi * k / steps
        rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        for mx in (1.0, -1.0):
            for mz in (1.0, -1.0):
                mats.append(rot @ torch.diag(torch.tensor([mx, 1.0, mz])))
    return torch.stack(mats)


@functools.lru_cache(maxsize=4)
def proper_symmetries(steps: int = 12) -> torch.Tensor:
    """The rotations (determinant +1) among `part_symmetries`: the poses a rotation can reach."""
    mats = part_symmetries(steps)
    return mats[torch.linalg.det(mats) > 0]


def _cell_subset(valid: torch.Tensor, max_points: int, generator: torch.Generator | None) -> torch.Tensor | None:
    """valid (B, N) -> (B, max_points) indices of a random subset, the valid cells first;
    None when N is at most max_points (keep every cell)."""
    if valid.shape[1] <= max_points:
        return None
    noise = torch.rand(valid.shape, device=valid.device, generator=generator)
    return (noise - valid.float()).argsort(1)[:, :max_points]


def _take(keep: torch.Tensor | None, *tensors: torch.Tensor) -> list[torch.Tensor]:
    """Each (B, N, ...) tensor at the (B, K) indices keep (all of them when keep is None)."""
    if keep is None:
        return list(tensors)
    return [t.gather(1, keep.view(*keep.shape, *([1] * (t.dim() - 2))).expand(-1, -1, *t.shape[2:]))
            for t in tensors]


def dense_loss(maps: dict[str, torch.Tensor], hit: torch.Tensor, targets: torch.Tensor, points: torch.Tensor,
               known: torch.Tensor | None = None, max_points: int = 1024,
               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Loss of dense maps against ray-cast targets at the decoder's grid.

    maps: `DenseDecoder` output; hit (B, G, G) bool (a ray hit the part); targets
    (B, N_LAYERS, G, G, 3) part-frame points; points (B, M, 3) the part's surface
    samples; known (B,) bool: the rows that have targets (a photo without a camera has
    none). -> {"loss", "mask", "cells", "chamfer"}, loss = mask + cells + chamfer:
    - mask: binary cross-entropy of the foreground;
    - cells: the mean L1 distance (summed over xyz) of the hit cells' layers (up to
      max_points of them, at random) to their own targets, in the best of the poses of `part_symmetries` per row: one view cannot tell
      a flange's or a plate's symmetric poses apart, and a plain per-cell loss pulls such
      coordinates to their middle (measured: it stalled at the error of the centre);
    - chamfer: the same layers against the surface points, two-sided, unsquared: it picks, among those poses, the ones the
      part really has.
    """
    known = torch.ones(hit.shape[0], dtype=torch.bool, device=hit.device) if known is None else known
    zero = maps["logits"].sum() * 0.0
    if not known.any():
        return {"loss": zero, "mask": zero, "cells": zero, "chamfer": zero}
    logits, layers = maps["logits"][known].float(), maps["layers"][known].float()
    hit, targets, points = hit[known], targets[known], points[known].float()
    mask = F.binary_cross_entropy_with_logits(logits, hit.float())
    B, L = layers.shape[:2]
    on = hit[:, None].expand(-1, L, -1, -1)
    if not on.any():
        return {"loss": mask, "mask": mask, "cells": zero, "chamfer": zero}
    flat, valid, goal = layers.reshape(B, -1, 3), on.reshape(B, -1), targets.reshape(B, -1, 3)
    flat, valid, goal = _take(_cell_subset(valid, max_points, generator), flat, valid, goal)
    posed = torch.einsum("bnj,sij->bsni", goal, part_symmetries().to(layers))  # every target in every pose
    err = (flat[:, None] - posed).abs().sum(-1)  # (B, S, N)
    per_pose = (err * valid[:, None]).sum(-1) / valid.sum(-1, keepdim=True).clamp_min(1)
    rows = valid.any(1)
    cells = per_pose.min(1).values[rows].mean()
    chamfer = _masked_chamfer(flat[rows], valid[rows], points[rows]).mean()
    return {"loss": mask + cells + chamfer, "mask": mask, "cells": cells, "chamfer": chamfer}


def view_loss(maps: dict[str, torch.Tensor], hit: torch.Tensor, targets: torch.Tensor, rotation: torch.Tensor,
              points: torch.Tensor, known: torch.Tensor | None = None, max_points: int = 1024,
              generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Loss of `ViewDecoder` maps against ray-cast targets.

    hit, targets, points, known as `dense_loss`; rotation (B, 3, 3) each view's true part ->
    camera rotation (its extrinsic's). -> {"loss", "mask", "cells", "pose", "chamfer"},
    loss = mask + cells + pose + chamfer:
    - mask: binary cross-entropy of the foreground;
    - cells: the mean L1 distance (summed over xyz) of the hit cells' view layers to the
      targets turned into the camera's axes: viewer-centred targets are the same for
      every symmetric pose, so no pose search is needed per cell;
    - pose: the squared Frobenius distance of the predicted rotation to the nearest of
      the true one's symmetric poses (`proper_symmetries`), a third of it (0..4);
    - chamfer: the part-frame layers (rotation^T view layers, up to max_points hit cells)
      against the surface points, two-sided, unsquared: it picks, among the poses, the
      ones the part really has.
    """
    known = torch.ones(hit.shape[0], dtype=torch.bool, device=hit.device) if known is None else known
    zero = maps["logits"].sum() * 0.0
    if not known.any():
        return {"loss": zero, "mask": zero, "cells": zero, "pose": zero, "chamfer": zero}
    logits, view, layers = (maps[k][known].float() for k in ("logits", "view_layers", "layers"))
    pred_rot, true_rot = maps["rotation"][known].float(), rotation[known].float()
    hit, targets, points = hit[known], targets[known].float(), points[known].float()
    mask = F.binary_cross_entropy_with_logits(logits, hit.float())
    posed = torch.einsum("bij,sjk->bsik", true_rot, proper_symmetries().to(true_rot))
    pose = ((pred_rot[:, None] - posed) ** 2).sum((-1, -2)).min(1).values.mean() / 3.0
    B, L = layers.shape[:2]
    on = hit[:, None].expand(-1, L, -1, -1).reshape(B, -1)
    if not on.any():
        return {"loss": mask + pose, "mask": mask, "cells": zero, "pose": pose, "chamfer": zero}
    goal = torch.einsum("bij,bnj->bni", true_rot, targets.reshape(B, -1, 3))
    err = (view.reshape(B, -1, 3) - goal).abs().sum(-1)
    rows = on.any(1)
    cells = ((err * on).sum(1) / on.sum(1).clamp_min(1))[rows].mean()
    flat, valid = _take(_cell_subset(on, max_points, generator), layers.reshape(B, -1, 3), on)
    chamfer = _masked_chamfer(flat[rows], valid[rows], points[rows]).mean()
    return {"loss": mask + cells + pose + chamfer, "mask": mask, "cells": cells, "pose": pose, "chamfer": chamfer}


class ImageToPoints(nn.Module):
    """images (B, 3, H, W) float in [0, 1] -> points (B, n_points, 3).

    backbone: None builds the built-in `ImageEncoder`; otherwise any module mapping
    (B, 3, H, W) -> (B, T, cfg.backbone_dim) tokens (it is not re-initialised). `adapter`
    maps the token size to the decoder width (identity when they are equal).
    """

    def __init__(self, cfg: ImageToPointsConfig, backbone: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        if backbone is None:
            if cfg.backbone_dim not in (0, cfg.width):
                raise ValueError(f"backbone_dim {cfg.backbone_dim} is set but no backbone was given "
                                 f"(the built-in encoder makes width {cfg.width} tokens)")
            backbone = ImageEncoder(cfg)
        self.backbone = backbone
        self.adapter = nn.Identity() if cfg.token_dim == cfg.width else nn.Linear(cfg.token_dim, cfg.width)
        self.adapter.apply(init_weights)
        decoders = {"dense": DenseDecoder, "view": ViewDecoder, "global": PointDecoder}
        self.decoder = decoders[cfg.decoder](cfg)

    @property
    def dense(self) -> bool:
        """The decoder predicts per-cell maps (dense or view), trained on ray-cast layers."""
        return self.cfg.decoder in MAP_DECODERS

    def forward(self, image: torch.Tensor, maps: bool = False):
        """-> points (B, n_points, 3); with maps=True (map decoders only) the per-cell
        maps of `DenseDecoder` / `ViewDecoder` instead, for the training loss."""
        tokens = self.backbone(image)
        if tokens.dim() != 3 or tokens.shape[-1] != self.cfg.token_dim:
            raise ValueError(f"backbone returned {tuple(tokens.shape)}, expected (B, T, {self.cfg.token_dim}) "
                             f"(set cfg.backbone_dim to the backbone's token size)")
        tokens = self.adapter(tokens)
        if not self.dense:
            if maps:
                raise ValueError("maps=True needs a map decoder (dense or view)")
            return self.decoder(tokens)
        out = self.decoder(tokens, image)
        return out if maps else maps_to_points(out, self.cfg.n_points)


def point_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """pred (B, N, 3), gt (B, M, 3) -> scalar: Chamfer distance, mean over the batch."""
    return batched_chamfer_distance(pred, gt).mean()


# ---------------------------------------------------------------------------------------
# LoRA (peft)


def _lora_layers(module: nn.Module) -> list[tuple[str, nn.Module]]:
    """(name, layer) of the peft LoRA layers in module. peft is imported only where
    adapters are made (it costs seconds at every start), so without it there are none."""
    lora = sys.modules.get("peft.tuners.lora")
    return [] if lora is None else [(n, m) for n, m in module.named_modules() if isinstance(m, lora.LoraLayer)]


def has_lora(model: ImageToPoints) -> bool:
    return bool(_lora_layers(model.backbone))


def add_lora(model: ImageToPoints, lora: LoRAConfig) -> ImageToPoints:
    """Inject fresh LoRA adapters into model.backbone's target Linears, in place; returns model.

    Afterwards only the adapters (and, with lora.train_decoder, the decoder and adapter)
    require grad. lora_B starts at zero, so the output is unchanged at injection.
    """
    if has_lora(model):
        raise ValueError("model already has LoRA adapters; merge_lora it first")
    targets = set(lora.target_modules)
    matched = [n for n, _ in model.backbone.named_modules() if n.rpartition(".")[2] in targets]
    if not matched:
        linears = sorted({n.rpartition(".")[2] for n, m in model.backbone.named_modules() if isinstance(m, nn.Linear)})
        raise ValueError(f"no backbone module matches LoRA target_modules {sorted(targets)}; "
                         f"the backbone's Linear names are {linears}")
    import peft  # peft: loaded only where it is needed
    peft_cfg = peft.LoraConfig(r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout,
                               target_modules=list(lora.target_modules))
    try:
        peft.inject_adapter_in_model(peft_cfg, model.backbone)
    except ValueError as e:  # e.g. a matched module of a type LoRA cannot wrap
        raise ValueError(f"LoRA injection into the backbone failed: {e}") from e
    for name, p in model.named_parameters():
        if name.startswith("backbone."):
            p.requires_grad_("lora_" in name)
        else:
            p.requires_grad_(lora.train_decoder)
    return model


def lora_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The LoRA tensors only, keyed by their names in model.state_dict()."""
    return {k: v for k, v in model.state_dict().items() if "lora_" in k}


def trainable_parameter_names(model: nn.Module) -> list[str]:
    return [n for n, p in model.named_parameters() if p.requires_grad]


def merge_lora(model: ImageToPoints) -> ImageToPoints:
    """Fold the adapters into the base weights and drop the peft wrappers, in place.

    The result is a plain base model (base state-dict keys, no `lora_` tensors) with the
    same output; requires_grad flags are left as they were. No-op without adapters.
    """
    for name, module in _lora_layers(model.backbone):
        module.merge()
        parent_name, _, child = name.rpartition(".")
        parent = model.backbone.get_submodule(parent_name) if parent_name else model.backbone
        setattr(parent, child, module.get_base_layer())
    # peft leaves its config on the module; a later injection would warn about "multiple adapters"
    if hasattr(model.backbone, "peft_config"):
        del model.backbone.peft_config
    return model


# ---------------------------------------------------------------------------------------
# checkpoints


def save_checkpoint(path: str | Path, model: ImageToPoints, cfg: ImageToPointsConfig,
                    lora: LoRAConfig | None = None, extra: dict | None = None) -> None:
    """Plain torch file {"config", "lora", "model", "extra"}; extra must be plain data
    (numbers, strings, lists, dicts, tensors) since loading uses weights_only."""
    if has_lora(model) != (lora is not None):
        raise ValueError("pass lora= exactly when the model has LoRA adapters (else the checkpoint cannot be rebuilt)")
    save_plain({"config": asdict(cfg), "lora": asdict(lora) if lora is not None else None,
                "model": model.state_dict(), "extra": extra or {}}, Path(path))


def _from_dict(cls, d, path, what):
    names = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(d, dict) or set(d) - names:
        raise ConfigError(f"{path}: bad {what} in checkpoint: {str(d)[:200]}")
    try:
        return cls(**d)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{path}: bad {what} in checkpoint: {e}") from e


def load_checkpoint(path: str | Path, map_location="cpu", backbone: nn.Module | None = None):
    """-> (ImageToPoints, ImageToPointsConfig, LoRAConfig | None, extra).

    backbone: a fresh instance of the user backbone the checkpoint was saved with (None:
    the built-in encoder). LoRA is re-injected before loading when the checkpoint has it.
    The model comes back in eval mode.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # unpickling garbage raises a zoo of types
        # torch's own message advises weights_only=False, which is wrong advice for garbage
        raise ConfigError(f"{path}: not a readable torch checkpoint (loaded with weights_only=True, so only "
                          f"tensors and plain data are accepted; retrain or re-export it)") from e
    keys = {"config", "lora", "model", "extra"}
    if not isinstance(ckpt, dict) or not keys <= set(ckpt):
        raise ConfigError(f"{path}: not an ImageToPoints checkpoint (needs keys {sorted(keys)})")
    config = dict(ckpt["config"]) if isinstance(ckpt["config"], dict) else ckpt["config"]
    if isinstance(config, dict) and "decoder" not in config:  # written before the dense decoder existed
        config.update(decoder="global", framing=False)
    cfg = _from_dict(ImageToPointsConfig, config, path, "config")
    lora = None if ckpt["lora"] is None else _from_dict(LoRAConfig, ckpt["lora"], path, "lora config")
    try:
        model = ImageToPoints(cfg, backbone)
        if lora is not None:
            add_lora(model, lora)
    except ValueError as e:
        raise ConfigError(f"{path}: cannot rebuild the model: {e}") from e
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        reason = " ".join(str(e).split())
        raise ConfigError(f"{path}: weights do not fit the model: {reason[:500]}") from e
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    return model.eval(), cfg, lora, ckpt["extra"]


# ---------------------------------------------------------------------------------------
# pictures in, clouds out (what every caller of a trained model goes through)


def prepare_image(cfg: ImageToPointsConfig, image: np.ndarray) -> tuple[np.ndarray, Framing]:
    """A picture (H, W, 3) uint8 -> (the model's input (S, S, 3) uint8 at cfg.image_size,
    what framing did): framed to the part (`geometry.framing.frame_image`) for a model
    trained on framed views, else padded to a square and resized, as it was trained."""
    if cfg.framing:
        return frame_image(image, cfg.image_size)
    return resize_square(image, cfg.image_size), Framing(False, warning=None)


def image_batch(images: list[np.ndarray], device) -> torch.Tensor:
    """Inputs (S, S, 3) uint8 -> (B, 3, S, S) float in [0, 1] on device."""
    return torch.stack([to_tensor(im) for im in images]).to(device)


@torch.no_grad()
def predict_framed(model: ImageToPoints, inputs: list[np.ndarray]) -> np.ndarray:
    """The model's inputs (`prepare_image`: (S, S, 3) uint8) -> (B, n_points, 3) float32
    clouds in the normalised part frame."""
    return model(image_batch(inputs, next(model.parameters()).device)).float().cpu().numpy()


def predict_images(model: ImageToPoints, images: list[np.ndarray]) -> tuple[np.ndarray, list[Framing]]:
    """Pictures of any size -> ((B, n_points, 3) float32 clouds in the normalised part
    frame, how each was framed)."""
    prepared = [prepare_image(model.cfg, im) for im in images]
    return predict_framed(model, [p for p, _ in prepared]), [f for _, f in prepared]


def fuse_clouds(cfg: ImageToPointsConfig, clouds: list[np.ndarray]) -> np.ndarray:
    """The clouds predicted from several views of one part, each (N, 3) -> one (N, 3)
    float32. A map model's (dense, view) clouds are surface samples: their union, farthest-point
    resampled to N. The global model's point i of every view comes from the same query:
    averaged point by point. One cloud comes back unchanged."""
    clouds = [np.asarray(c, np.float32) for c in clouds]
    if not clouds:
        raise ValueError("fuse_clouds: no clouds")
    if len({c.shape for c in clouds}) != 1:
        raise ValueError(f"fuse_clouds: clouds of different shapes {sorted({c.shape for c in clouds})}")
    if len(clouds) == 1:
        return clouds[0]
    if cfg.decoder not in MAP_DECODERS:
        return np.mean(clouds, axis=0).astype(np.float32)
    union = torch.from_numpy(np.concatenate(clouds))[None]
    idx = farthest_point_sample(union, torch.ones(union.shape[:2], dtype=torch.bool), len(clouds[0]))
    return union[0, idx[0]].numpy()


@torch.no_grad()
def image_features(image2points: ImageToPoints, images: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> (B, C): the mean of the image backbone's tokens (what the
    no-bridge baseline is conditioned on)."""
    return image2points.backbone(images).mean(1)


def load_base_for_finetune(path: str | Path, lora: LoRAConfig, backbone: nn.Module | None = None) -> ImageToPoints:
    """Load a base checkpoint and add fresh LoRA adapters (a LoRA checkpoint is merged first).

    The model comes back in train mode.
    """
    model, _, old_lora, _ = load_checkpoint(path, backbone=backbone)
    if old_lora is not None:
        merge_lora(model)
    return add_lora(model, lora).train()


__all__ = ["ImageToPointsConfig", "LoRAConfig", "ImageEncoder", "PointDecoder", "DenseDecoder", "ViewDecoder",
           "ImageToPoints", "point_loss", "dense_loss", "view_loss", "part_symmetries", "proper_symmetries",
           "rotation_from_6d", "maps_to_points", "DECODERS", "MAP_DECODERS", "N_LAYERS",
           "add_lora", "has_lora", "merge_lora", "lora_state_dict", "trainable_parameter_names",
           "save_checkpoint", "load_checkpoint", "load_base_for_finetune", "image_features", "prepare_image",
           "image_batch", "predict_framed", "predict_images", "fuse_clouds"]
