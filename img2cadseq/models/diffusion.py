"""VQ-Diffusion over CAD token sequences with an absorbing [MASK] state (section 3.4).

Tokens are ids 0..K-1 (K = `vocab_size`; special tokens such as PAD are ordinary ids
here); the mask id is K, which the network reads but never predicts.

Forward process (`AbsorbingSchedule`): every token is replaced by [MASK] independently,
and stays masked, so q(x_t | x_0) keeps x_0 with probability alpha_bar(t) and masks it
otherwise. Linear schedule alpha_bar(t) = 1 - t/T: x_T is all mask, so the prior term
KL(q(x_T | x_0) || p(x_T)) of the bound is exactly 0.

Reverse process: the network predicts p_theta(x_0 | x_t, c) and
    p_theta(x_s | x_t, c) = sum_{x_0} q(x_s | x_t, x_0) p_theta(x_0 | x_t, c),  s < t
(`AbsorbingSchedule.posterior_log_probs`), with s = t - 1 in training and any s < t when
sampling with fewer steps.

Objective (`VQDiffusion.training_loss`), the paper's L_gen = L_vlb + lambda_aux * CE:
  - vlb = T * mean_b KL_t(b): the Monte-Carlo estimate of the whole bound with t uniform
    in 1..T, where KL_t(b) is the per-position KL(q(x_{t-1}|x_t,x_0) || p_theta(x_{t-1}|x_t))
    averaged over all L positions (0 at unmasked positions; -log p_theta(x_0|x_1) at
    masked ones when t = 1), i.e. nats per token;
  - aux = mean over the masked positions of the batch of -log p_theta(x_0 | x_t)
    (0 when none is masked).

Condition layouts (`DiffusionConfig.cond_layout`): "z" is the paper's one aligned point
embedding z_P (B, cond_dim); "points" is a set of `cond_points` point tokens, the
UA-DGCNN's resampled points (B, P, 3) through Fourier features and one linear layer
(`PointTokens`); "points+z" is both. Whatever the layout, a condition travels as ONE flat
row (B, cond_width), z_P first then the points' xyz (`pack_condition`), so the bank, the
batching of requests and guidance handle every layout alike.

Classifier-free guidance: a learned null condition replaces the condition with
probability `cond_drop_prob` in training; sampling mixes the two predictions.

Mixed precision is left to the caller (torch.autocast); log-softmax and everything in the
schedule run in float32 (the sampler's CDF over the classes in float64).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.models.blocks import MLP, CrossAttention, SelfAttention, init_weights
from img2cadseq.plainfile import load_export

# log(0) is clamped to this: exp(-70) ~ 4e-31 is still a normal float32, and differences
# of clamped logs stay far from overflow, so KLs and logsumexps never produce inf/NaN.
LOG_ZERO = -70.0


@dataclass
class DiffusionConfig:
    vocab_size: int            # K: real token ids 0..K-1; the mask id is K (never predicted)
    seq_len: int               # L
    num_timesteps: int = 100   # T, linear schedule
    width: int = 512
    depth: int = 8
    heads: int = 8
    cond_dim: int = 512        # feature size of the condition
    dropout: float = 0.0
    lambda_aux: float = 1.0    # weight of the auxiliary x0 cross-entropy
    cond_drop_prob: float = 0.1  # training: P(null condition) per row, for classifier-free guidance
    # how the condition reaches the denoiser: one condition vector becomes `cond_tokens`
    # cross-attention tokens (attending to a single token is only a per-layer bias, the
    # same at every position), and with cond_adaln it also shifts the timestep embedding
    # that drives every block's adaptive LayerNorm (DiT's adaLN conditioning). The defaults
    # are the layout of exports written before these options existed.
    cond_tokens: int = 1
    cond_adaln: bool = False
    # "z" (z_P only, the paper's), "points" (point tokens only) or "points+z" (module docstring)
    cond_layout: str = "z"
    cond_points: int = 0       # P: point tokens per condition (the UA-DGCNN's resampled points)
    point_frequencies: int = 6  # Fourier octaves of each coordinate: sin/cos(2^k pi x), k < this

    def __post_init__(self):
        if self.cond_tokens < 1:
            raise ValueError(f"cond_tokens must be at least 1, got {self.cond_tokens}")
        if self.cond_layout not in COND_LAYOUTS:
            raise ValueError(f"cond_layout must be one of {', '.join(COND_LAYOUTS)}, got {self.cond_layout!r}")

    @property
    def uses_z(self) -> bool:
        return "z" in self.cond_layout.split("+")

    @property
    def uses_points(self) -> bool:
        return "points" in self.cond_layout.split("+")

    @property
    def cond_width(self) -> int:
        """Features of one packed condition row: cond_dim (z_P, when used) + 3 * cond_points."""
        return (self.cond_dim if self.uses_z else 0) + (3 * self.cond_points if self.uses_points else 0)


COND_LAYOUTS = ("z", "points", "points+z")


def pack_condition(cfg: DiffusionConfig, z: torch.Tensor, points: torch.Tensor | None) -> torch.Tensor:
    """z (..., cond_dim) z_P and points (..., P, 3) (None for layout "z") -> (..., cond_width):
    the one flat condition row of `cfg`'s layout."""
    parts = [z] if cfg.uses_z else []
    if cfg.uses_points:
        if points is None or points.shape[-2:] != (cfg.cond_points, 3):
            got = None if points is None else tuple(points.shape)
            raise ValueError(f"layout {cfg.cond_layout!r} takes ({cfg.cond_points}, 3) points per condition, got {got}")
        parts.append(points.flatten(-2).to(z.dtype))
    return torch.cat(parts, dim=-1)


def _log(x: torch.Tensor) -> torch.Tensor:
    return torch.log(x.clamp(min=math.exp(LOG_ZERO)))


def _one_hot_log(x: torch.Tensor, num_classes: int) -> torch.Tensor:
    """(...,) long -> (..., num_classes) float32 log of the one-hot (0 / LOG_ZERO)."""
    hot = F.one_hot(x, num_classes).bool()
    return torch.where(hot, 0.0, LOG_ZERO).float()


def _uniform(shape: torch.Size, generator, device) -> torch.Tensor:
    """U[0, 1) of `shape`. generator: a torch.Generator (or None), or [(generator, rows), ...]
    drawing each group of leading rows from its own stream, so that rows batched from
    several requests get exactly the draws each would get alone."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.rand(shape, generator=generator, device=device, dtype=torch.float32)
    if sum(rows for _, rows in generator) != shape[0]:
        raise ValueError(f"generator groups cover {sum(r for _, r in generator)} rows, expected {shape[0]}")
    return torch.cat([torch.rand((rows, *shape[1:]), generator=g, device=device, dtype=torch.float32)
                      for g, rows in generator])


def _masked_groups(generator, masked: torch.Tensor):
    """The generator groups of `_uniform` over rows (B,), as groups over the masked positions
    of those rows (masked (B, L) bool, taken in row-major order); a single generator as is."""
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    counts = masked.sum(-1).tolist()
    if sum(rows for _, rows in generator) != len(counts):
        raise ValueError(f"generator groups cover {sum(r for _, r in generator)} rows, expected {len(counts)}")
    out, a = [], 0
    for g, rows in generator:
        out.append((g, int(sum(counts[a:a + rows]))))
        a += rows
    return out


def _keep_top_mass(rows: torch.Tensor, k: int, r: float) -> tuple[torch.Tensor, torch.Tensor]:
    """rows (M, K) log-probabilities -> (keep (M, K) bool: the classes among each row's top
    k before whose rank the mass is still short of r, covered (M,): the top k held mass r,
    so that the answer is the same as over all K)."""
    top, order = rows.topk(k, dim=-1)
    p_top = top.exp()
    mass_before = p_top.cumsum(-1) - p_top
    keep_sorted = mass_before < r
    keep_sorted[..., 0] = True
    keep = torch.zeros(rows.shape, dtype=torch.bool, device=rows.device).scatter(-1, order, keep_sorted)
    return keep, mass_before[..., -1] + p_top[..., -1] >= r


def truncate_log_probs(log_p: torch.Tensor, r: float) -> torch.Tensor:
    """Keep the most probable classes whose cumulative probability reaches r, renormalised.

    log_p (..., K) log-probabilities -> (..., K); r in (0, 1]; the top class is always
    kept, r = 1 keeps everything. Dropped classes get LOG_ZERO.
    """
    if not 0.0 < r <= 1.0:
        raise ValueError(f"truncation must be in (0, 1], got {r}")
    log_p = log_p.float()
    if r >= 1.0:
        return log_p
    shape, K = log_p.shape, log_p.shape[-1]
    flat = log_p.reshape(-1, K)
    # the top 64 classes hold mass r in most rows of a trained model, and then no class below
    # them is kept: a wider top-k, then sorting all K classes (the sampler's costliest step at
    # large K), is left to the rows they do not cover
    keep, covered = _keep_top_mass(flat, min(K, 64), r)
    for k in (512, K):
        if bool(covered.all()):
            break
        rest = ~covered
        keep[rest], covered[rest] = _keep_top_mass(flat[rest], min(K, k), r)
    keep = keep.reshape(shape)
    return F.log_softmax(torch.where(keep, log_p, LOG_ZERO), dim=-1)


def guided_log_probs(log_p_cond: torch.Tensor, log_p_uncond: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: log_softmax(log p_u + w * (log p_c - log p_u)), (..., K)."""
    log_p_cond, log_p_uncond = log_p_cond.float(), log_p_uncond.float()
    return F.log_softmax(log_p_uncond + scale * (log_p_cond - log_p_uncond), dim=-1)


class AbsorbingSchedule:
    """Forward process q(x_t | x_0) with an absorbing mask state, no learnable parameters.

    Timesteps t are ints in 0..T (t = 0 is the data). The mask id must be K, the last id:
    distributions over x_t / x_s are (B, L, K+1) with the mask in the last column, and
    the network's x_0 distributions are (B, L, K).
    """

    def __init__(self, num_timesteps: int, mask_id: int):
        if num_timesteps < 1:
            raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
        self.num_timesteps = num_timesteps
        self.mask_id = mask_id
        self.timesteps: list[int] = list(range(num_timesteps, 0, -1))

    def alpha_bar(self, t: torch.Tensor) -> torch.Tensor:
        """Probability that a token is still unmasked after t steps: 1 - t/T (float32, t's shape)."""
        t = torch.as_tensor(t)
        return 1.0 - t.float() / self.num_timesteps

    def add_noise(self, x0: torch.Tensor, t: torch.Tensor,
                  generator: torch.Generator | None = None) -> torch.Tensor:
        """x0 (B, L) long, t (B,) long -> x_t (B, L): each token masked with prob 1 - alpha_bar(t)."""
        p_mask = 1.0 - self.alpha_bar(t.to(x0.device))
        u = torch.rand(x0.shape, generator=generator, device=x0.device)
        return torch.where(u < p_mask[:, None], self.mask_id, x0)

    def q_xt_given_x0_log_probs(self, x0: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x0 (B, L), t (B,) -> (B, L, K+1) log q(x_t | x_0)."""
        ab = self.alpha_bar(t.to(x0.device))[:, None, None]
        hot = F.one_hot(x0, self.mask_id + 1).bool()
        logs = torch.where(hot, _log(ab), LOG_ZERO)
        logs[..., self.mask_id] = _log(1.0 - ab)[..., 0]
        return logs

    def posterior_log_probs(self, log_p_x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor,
                            s: torch.Tensor) -> torch.Tensor:
        """log sum_{x0} q(x_s | x_t, x0) p(x0), for 0 <= s < t.

        log_p_x0 (B, L, K) log-probabilities, x_t (B, L) long in [0, K], t, s (B,) long
        -> (B, L, K+1) float32, every entry >= LOG_ZERO.
        An unmasked x_t stays put; a masked one becomes k with prob
        (alpha_bar(s) - alpha_bar(t)) / (1 - alpha_bar(t)) * p(x0 = k) and stays masked with
        prob (1 - alpha_bar(s)) / (1 - alpha_bar(t)).
        """
        K = log_p_x0.shape[-1]
        if K != self.mask_id:
            raise ValueError(f"log_p_x0 has {K} classes, the mask id is {self.mask_id}: they must match")
        log_p_x0 = log_p_x0.float().clamp(min=LOG_ZERO)
        ab_t = self.alpha_bar(t.to(x_t.device))[:, None, None]
        ab_s = self.alpha_bar(s.to(x_t.device))[:, None, None]
        log_denom = _log(1.0 - ab_t)
        log_unmask = _log(ab_s - ab_t) - log_denom
        log_stay = _log(1.0 - ab_s) - log_denom
        from_mask = torch.cat([log_p_x0 + log_unmask,
                               log_stay + torch.logsumexp(log_p_x0, dim=-1, keepdim=True)], dim=-1)
        from_token = _one_hot_log(x_t, K + 1)
        is_mask = (x_t == self.mask_id)[..., None]
        return torch.where(is_mask, from_mask, from_token).clamp(min=LOG_ZERO)

    def set_timesteps(self, num_inference_steps: int) -> list[int]:
        """Evenly spaced descending timesteps from T down to > 0 (1 <= n <= T), kept in self.timesteps."""
        T, n = self.num_timesteps, num_inference_steps
        if not 1 <= n <= T:
            raise ValueError(f"num_inference_steps must be in 1..{T}, got {n}")
        # round(T * (n - i) / n) in integers: distinct because the spacing T/n >= 1
        self.timesteps = [(T * (n - i) * 2 + n) // (2 * n) for i in range(n)]
        return self.timesteps

    def step(self, log_p_x0: torch.Tensor, t: int, s: int, x_t: torch.Tensor, generator=None) -> torch.Tensor:
        """One reverse step: draw x_s (B, L) from p(x_s | x_t); s = 0 unmasks every position.

        log_p_x0 (B, L, K); an unmasked position stays put, a masked one is drawn by
        `draw_masked` (generator: see `_uniform`, over the B rows).
        """
        return torch.where(x_t == self.mask_id, self.draw_masked(log_p_x0, t, s, generator), x_t)

    def draw_masked(self, log_p_x0: torch.Tensor, t: int, s: int, generator=None) -> torch.Tensor:
        """x_s of positions masked at t: log_p_x0 (..., K) -> (...,) long in [0, K] (K: still masked).

        A draw from `posterior_log_probs` of a masked position in two steps: first whether it
        is unmasked at s, with probability (alpha_bar(s) - alpha_bar(t)) / (1 - alpha_bar(t))
        (whatever the mass of log_p_x0: both branches scale with it), then, only where it
        is, its token from p(x0) by inverting its CDF. Two uniforms per position instead of
        a Gumbel over all K + 1 classes of every masked one (docs/serving.md); the same
        distribution (tests/test_diffusion.py's chi-square test). Classes below LOG_ZERO / 2
        (truncated away, or as good as impossible: e^-35) are never drawn. generator: see
        `_uniform`, over the leading dimension.
        """
        K = log_p_x0.shape[-1]
        if K != self.mask_id:
            raise ValueError(f"log_p_x0 has {K} classes, the mask id is {self.mask_id}: they must match")
        lead = log_p_x0.shape[:-1]
        u = _uniform((*lead, 2), generator, log_p_x0.device).reshape(-1, 2)
        p_unmask = 1.0 if s == 0 else (t - s) / t  # (ab_s - ab_t) / (1 - ab_t) of the linear schedule
        rows = (u[:, 0] < p_unmask).nonzero()[:, 0]
        out = torch.full((u.shape[0],), self.mask_id, dtype=torch.long, device=log_p_x0.device)
        if len(rows):
            chosen = log_p_x0.reshape(-1, K)[rows].double()
            top = chosen.max(-1, keepdim=True).values
            # truncate_log_probs leaves a dropped class a little above LOG_ZERO (its
            # renormalisation), hence the margin
            cdf = torch.where(chosen > LOG_ZERO / 2, (chosen - top).exp(), 0.0).cumsum(-1)
            # a target in (0, total] and the first class whose CDF reaches it: a class of
            # weight 0 is never the first (before the first weight, the CDF is 0 < target)
            target = ((1.0 - u[rows, 1].double()) * cdf[:, -1])[:, None]
            out[rows] = torch.searchsorted(cdf, target, right=False)[:, 0].clamp(max=K - 1)
        return out.reshape(lead)

    def vlb_loss(self, log_p_x0: torch.Tensor, x0: torch.Tensor, x_t: torch.Tensor,
                 t: torch.Tensor) -> torch.Tensor:
        """KL(q(x_{t-1} | x_t, x0) || p_theta(x_{t-1} | x_t)), mean over positions -> (B,).

        log_p_x0 (B, L, K) the network's prediction, x0 / x_t (B, L), t (B,) in 1..T.
        Both sides come from posterior_log_probs (q with the one-hot of x0), so at t = 1 this
        is -log p_theta(x0 | x_1) on masked positions and 0 on unmasked ones.
        """
        s = t - 1
        log_q = self.posterior_log_probs(_one_hot_log(x0, self.mask_id), x_t, t, s)
        log_p = self.posterior_log_probs(log_p_x0, x_t, t, s)
        kl = (log_q.exp() * (log_q - log_p)).sum(-1)
        return kl.mean(-1)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding, t (B,) -> (B, dim) float32."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class Block(nn.Module):
    """x (B, L, C), c (B, Lc, C), temb (B, C) -> (B, L, C).

    Pre-norm self-attention, cross-attention and MLP; each LayerNorm is modulated by a
    scale/shift computed from the timestep embedding (adaptive LayerNorm).
    """

    def __init__(self, cfg: DiffusionConfig):
        super().__init__()
        C = cfg.width
        self.ln1 = nn.LayerNorm(C, elementwise_affine=False)
        self.attn = SelfAttention(cfg.width, cfg.heads, cfg.dropout)
        self.ln2 = nn.LayerNorm(C, elementwise_affine=False)
        self.xattn = CrossAttention(cfg.width, cfg.heads, cfg.dropout)
        self.ln3 = nn.LayerNorm(C, elementwise_affine=False)
        self.mlp = MLP(cfg.width, cfg.dropout)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(C, 6 * C))

    def forward(self, x: torch.Tensor, c: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        sh1, sc1, sh2, sc2, sh3, sc3 = self.ada(temb).chunk(6, dim=-1)
        x = x + self.attn(_modulate(self.ln1(x), sh1, sc1))
        x = x + self.xattn(_modulate(self.ln2(x), sh2, sc2), c)
        x = x + self.mlp(_modulate(self.ln3(x), sh3, sc3))
        return x


class PointTokens(nn.Module):
    """Point tokens (B, P, 3) xyz in the normalised frame -> (B, P, C): each coordinate
    and its sin/cos(2^k pi x) for k < frequencies (CAD-Recode's Fourier features), through
    one linear layer. No positional embedding: the tokens are a set."""

    def __init__(self, frequencies: int, width: int):
        super().__init__()
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(frequencies, dtype=torch.float32),
                             persistent=False)
        self.proj = nn.Linear(3 + 6 * frequencies, width)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        args = xyz.float()[..., None] * self.freqs                        # (B, P, 3, F)
        feats = torch.cat([xyz.float(), args.sin().flatten(-2), args.cos().flatten(-2)], dim=-1)
        return self.proj(feats.to(self.proj.weight.dtype))


class DenoisingTransformer(nn.Module):
    """x_t (B, L) long in [0, K] (K = mask), t (B,) long, cond -> logits (B, L, K) over x_0.

    cond: (B, cond_width) one packed condition row (`pack_condition`: z_P split into
    cfg.cond_tokens tokens of width C, and/or cfg.cond_points point tokens), (B, Lc,
    cond_dim) condition tokens (layout "z" with one cond token), or None. None, or the rows of `drop` (B,) bool
    that are True, use the learned null condition (one token of width C) instead. With
    cfg.cond_adaln the mean condition token, projected, is added to the timestep embedding.
    The head has exactly K outputs: the mask is never predicted.
    """

    def __init__(self, cfg: DiffusionConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.width
        self.tok_emb = nn.Embedding(cfg.vocab_size + 1, C)
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.seq_len, C))
        self.time_mlp = nn.Sequential(nn.Linear(C, C), nn.SiLU(), nn.Linear(C, C))
        # layout "points" keeps no z_P projection: a parameter no batch reaches stalls DDP
        self.cond_proj = nn.Linear(cfg.cond_dim, C * cfg.cond_tokens) if cfg.uses_z else None
        self.cond_pos = nn.Parameter(torch.zeros(1, cfg.cond_tokens, C)) \
            if cfg.cond_tokens > 1 and cfg.uses_z else None
        self.point_tokens = PointTokens(cfg.point_frequencies, C) if cfg.uses_points else None
        self.null_cond = nn.Parameter(torch.zeros(1, 1, C))
        self.cond_to_temb = nn.Linear(C, C) if cfg.cond_adaln else None
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.depth)])
        self.ln_f = nn.LayerNorm(C)
        self.head = nn.Linear(C, cfg.vocab_size)
        self.apply(init_weights)
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.null_cond, std=0.02)
        if self.cond_pos is not None:
            nn.init.normal_(self.cond_pos, std=0.02)
        for block in self.blocks:
            # adaLN starts as the identity modulation: every block is a plain pre-norm block at init
            nn.init.zeros_(block.ada[-1].weight)
            nn.init.zeros_(block.ada[-1].bias)

    def condition(self, cond: torch.Tensor | None, drop: torch.Tensor | None, batch: int) -> torch.Tensor:
        """cond (B, cond_width) | (B, Lc, cond_dim) | None, drop (B,) bool | None -> (B, Lc, C)."""
        if cond is None:
            return self.null_cond.expand(batch, 1, -1)
        if cond.dim() == 3 and cond.shape[1] == 1:
            cond = cond[:, 0]  # one condition token is one condition vector
        if cond.dim() == 2:
            c = self.packed_condition(cond)
        else:
            if self.cfg.cond_tokens > 1:
                raise ValueError(f"cond_tokens {self.cfg.cond_tokens} splits one condition vector (B, "
                                 f"cond_dim); got condition tokens {tuple(cond.shape)}")
            if not self.cfg.uses_z:
                raise ValueError(f"layout {self.cfg.cond_layout!r} takes packed condition rows, got tokens")
            c = self.cond_proj(cond)
        if drop is not None:
            # Lc copies of the null token attend exactly like one
            c = torch.where(drop.to(c.device)[:, None, None], self.null_cond.to(c.dtype).expand_as(c), c)
        return c

    def packed_condition(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, cond_width) packed rows -> (B, Lc, C): the z_P tokens, then the point tokens."""
        cfg = self.cfg
        if cond.shape[-1] != cfg.cond_width:
            raise ValueError(f"condition rows have {cond.shape[-1]} features, layout {cfg.cond_layout!r} "
                             f"takes {cfg.cond_width}")
        tokens = []
        if cfg.uses_z:
            c = self.cond_proj(cond[:, :cfg.cond_dim]).unflatten(-1, (cfg.cond_tokens, cfg.width))
            tokens.append(c + self.cond_pos.to(c.dtype) if self.cond_pos is not None else c)
        if cfg.uses_points:
            xyz = cond[:, cfg.cond_width - 3 * cfg.cond_points:].unflatten(-1, (cfg.cond_points, 3))
            tokens.append(self.point_tokens(xyz).to(tokens[0].dtype if tokens else cond.dtype))
        return torch.cat(tokens, dim=1) if len(tokens) > 1 else tokens[0]

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                drop: torch.Tensor | None = None) -> torch.Tensor:
        return self.head(self.features(x_t, t, cond, drop))

    def features(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                 drop: torch.Tensor | None = None) -> torch.Tensor:
        """The final normalised hidden states (B, L, C), before the head (same arguments as forward)."""
        B, L = x_t.shape
        if L > self.cfg.seq_len:
            raise ValueError(f"sequence length {L} > seq_len {self.cfg.seq_len}")
        c = self.condition(cond, drop, B)
        temb = self.time_mlp(timestep_embedding(t, self.cfg.width))
        if self.cond_to_temb is not None:
            temb = temb + self.cond_to_temb(c.mean(1))
        x = self.drop(self.tok_emb(x_t) + self.pos_emb[:, :L])
        for block in self.blocks:
            x = block(x, c, temb)
        return self.ln_f(x)


class VQDiffusion(nn.Module):
    """Absorbing-state schedule + denoising transformer.

    training_loss: x0 (B, L) long in [0, K), cond (B, cond_width) packed rows
    (`pack_condition`) | (B, Lc, cond_dim) | None -> {loss, vlb, aux} scalars.
    sample: n, cond -> (n, L) long in [0, K).
    """

    def __init__(self, cfg: DiffusionConfig):
        super().__init__()
        self.cfg = cfg
        self.schedule = AbsorbingSchedule(cfg.num_timesteps, mask_id=cfg.vocab_size)
        self.denoiser = DenoisingTransformer(cfg)

    @property
    def mask_id(self) -> int:
        return self.cfg.vocab_size

    def log_p_x0(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None,
                 drop: torch.Tensor | None = None) -> torch.Tensor:
        """(B, L, K) float32 log p_theta(x0 | x_t, cond)."""
        return F.log_softmax(self.denoiser(x_t, t, cond, drop).float(), dim=-1)

    def training_loss(self, x0: torch.Tensor, cond: torch.Tensor | None = None, t: torch.Tensor | None = None,
                      generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """loss = vlb + lambda_aux * aux (see the module docstring for the normalisation).

        t (B,) in 1..T is drawn uniformly unless given; in training mode the condition of
        each row is replaced by the null one with probability cfg.cond_drop_prob.
        """
        B, T = x0.shape[0], self.cfg.num_timesteps
        device = x0.device
        if t is None:
            t = torch.randint(1, T + 1, (B,), generator=generator, device=device)
        t = t.to(device)
        x_t = self.schedule.add_noise(x0, t, generator)
        drop = None
        if cond is not None and self.training and self.cfg.cond_drop_prob > 0:
            drop = torch.rand(B, generator=generator, device=device) < self.cfg.cond_drop_prob
        # Both terms need -log p_theta(x0 | x_t) at the masked positions only: an unmasked
        # position's posterior is its own token on both sides of the KL (0), and a masked
        # one's KL(q(x_{t-1}|x_t,x0) || p_theta) is exactly -log p_theta(x0|x_t) / t (the
        # unmasking probability 1/t times the log-ratio at x0; the stay-masked mass is the
        # same on both sides). So the head and the softmax over K run on the masked
        # positions alone, and no (B, L, K+1) posterior is built: the same value as
        # `AbsorbingSchedule.vlb_loss` (tests/test_diffusion.py checks it), for a fraction
        # of the step's time.
        masked = x_t == self.mask_id
        hidden = self.denoiser.features(x_t, t, cond, drop)[masked]              # (M, C)
        log_p = F.log_softmax(self.denoiser.head(hidden).float(), dim=-1)        # (M, K)
        nll = -log_p.gather(-1, x0[masked][:, None])[:, 0].clamp(min=LOG_ZERO)   # (M,)
        row = masked.nonzero()[:, 0]
        per_row = torch.zeros(B, device=device).index_add(0, row, nll / t[row].float())
        vlb = T * per_row.mean() / x0.shape[1]
        aux = nll.sum() / masked.sum().clamp(min=1)
        return dict(loss=vlb + self.cfg.lambda_aux * aux, vlb=vlb, aux=aux)

    @torch.no_grad()
    def sample(self, n: int, cond: torch.Tensor | None = None, steps: int | None = None,
               truncation: float = 1.0, guidance_scale: float = 1.0, temperature: float = 1.0,
               generator=None) -> torch.Tensor:
        """Generate (n, L) long tokens in [0, K) from all-mask, on the parameters' device.

        cond: (n, ...) or (1, ...) (broadcast), or None (unconditional). steps: number of
        reverse steps (default T). With cond and guidance_scale != 1 the prediction is
        log p_u + w * (log p_c - log p_u), renormalised; then temperature divides the log-
        probabilities and truncation keeps the top classes reaching cumulative mass r.
        generator: one torch.Generator, or [(generator, rows), ...] giving each group of
        rows its own stream (see `_uniform`). A generator must live on the parameters'
        device. Call .eval() first when using dropout.
        """
        device = next(self.parameters()).device
        L, K = self.cfg.seq_len, self.cfg.vocab_size
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if cond is not None:
            cond = cond.to(device)
            if cond.shape[0] == 1 and n > 1:
                cond = cond.expand(n, *cond.shape[1:])
            if cond.shape[0] != n:
                raise ValueError(f"cond has batch {cond.shape[0]}, expected {n} or 1")
        guided = cond is not None and guidance_scale != 1.0
        if guided:
            cond2 = torch.cat([cond, cond])
            drop2 = torch.arange(2 * n, device=device) >= n
        x = torch.full((n, L), K, dtype=torch.long, device=device)
        timesteps = self.schedule.set_timesteps(steps if steps is not None else self.cfg.num_timesteps)
        for i, t in enumerate(timesteps):
            s = timesteps[i + 1] if i + 1 < len(timesteps) else 0
            # an unmasked position never changes again: the head, the softmax over K and the
            # draw run on the (M,) masked positions only, in row-major order
            masked = x == K
            if guided:
                tt = torch.full((2 * n,), t, dtype=torch.long, device=device)
                hidden = self.denoiser.features(torch.cat([x, x]), tt, cond2, drop2)[torch.cat([masked, masked])]
                log_p_c, log_p_u = F.log_softmax(self.denoiser.head(hidden).float(), dim=-1).chunk(2)
                log_p = guided_log_probs(log_p_c, log_p_u, guidance_scale)
            else:
                tt = torch.full((n,), t, dtype=torch.long, device=device)
                log_p = F.log_softmax(self.denoiser.head(self.denoiser.features(x, tt, cond)[masked]).float(),
                                      dim=-1)
            if temperature != 1.0:
                log_p = F.log_softmax(log_p / temperature, dim=-1)
            log_p = truncate_log_probs(log_p, truncation)
            x = x.masked_scatter(masked, self.schedule.draw_masked(log_p, t, s, _masked_groups(generator, masked)))
        return x


def load_diffusion(path: str | Path):
    """(VQDiffusion in eval mode, the exported dict without weights) from a model.pt."""
    state = load_export(Path(path), "diffusion", "diffusion model (train it with jobs/train_diffusion.py)")
    model = VQDiffusion(DiffusionConfig(**state["config"]))
    model.load_state_dict(state.pop("state_dict"))
    return model.eval(), state
