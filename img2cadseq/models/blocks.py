"""Transformer pieces the sequence and point models share: self-attention (optionally
causal), cross-attention and the MLP, all (B, L, C) channels-last, built from a width,
a head count and a dropout rate.

The ViT image encoder keeps its own attention (`image2points.Attention`): its separate
q_proj / v_proj Linears are what LoRA targets by name. Nothing here is named so.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def _heads(x: torch.Tensor, h: int) -> torch.Tensor:
    """(B, L, C) -> (B, h, L, C // h)."""
    B, L, C = x.shape
    return x.view(B, L, h, C // h).transpose(1, 2)


class SelfAttention(nn.Module):
    """Multi-head self-attention, fused qkv: (B, L, C) -> (B, L, C); causal=True masks the future."""

    def __init__(self, width: int, heads: int, dropout: float = 0.0, causal: bool = False):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not a multiple of heads {heads}")
        self.heads, self.dropout, self.causal = heads, dropout, causal
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        q, k, v = (_heads(z, self.heads) for z in self.qkv(x).split(C, dim=2))
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0,
                                           is_causal=self.causal)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, L, C)))


class CrossAttention(nn.Module):
    """Multi-head attention from x to a context: x (B, L, C), c (B, Lc, C) -> (B, L, C)."""

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not a multiple of heads {heads}")
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.proj = nn.Linear(width, width)
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        q = _heads(self.q(x), self.heads)
        k, v = (_heads(z, self.heads) for z in self.kv(c).split(C, dim=2))
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, L, C)))


class MLP(nn.Module):
    """(B, L, C) -> (B, L, C), 4x GELU expansion."""

    def __init__(self, width: int, dropout: float = 0.0):
        super().__init__()
        self.fc = nn.Linear(width, 4 * width)
        self.proj = nn.Linear(4 * width, width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(F.gelu(self.fc(x))))


def init_weights(module: nn.Module) -> None:
    """GPT-2 style init, for `model.apply`: Linear and Embedding weights N(0, 0.02), biases 0."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)
