"""One VQ-VAE per level of the hierarchy (paper section 3.1): Extrude-Block, Sketch-Patch,
Curve-Cluster.

Each level's model reads a sequence of feature rows (`levels.FeatureCodec` turns raw
rows into standardised continuous values plus a class one-hot):

- EB: the extrudes of one program; SP: the loops of one program (with the index of the
  block each loop belongs to); CC: the curves of one loop, ended by its EOS row.

Architecture: a level-specific MLP projects the rows into a shared width, a Transformer
encoder contextualises them, each position is quantized to one code (one token per
extrude, per loop, per curve), and a symmetric Transformer decoder reconstructs the rows
from the codes.

Masked skip connection: in training, each position's decoder input is the unquantized
encoder output z_e with probability `skip_keep` and the quantized z_q otherwise; in eval
mode (and whenever decoding tokens) the skip is masked everywhere, so the decoder sees
codes only. The skip lets reconstruction gradients reach the encoder directly early on,
while most positions force the decoder to rely on the codebook.

Loss: L = alpha * MSE(continuous) + beta * CE(classes) + L_vq + lambda_closure *
L_closure (CC only), alpha=1.0, beta=0.5, lambda_closure=1.0 as in the paper.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.models.levels import CC_ARC_CLASS, CC_EOS_CLASS, LEVELS, FeatureCodec
from img2cadseq.models.quantizer import QuantizerConfig, VectorQuantizer


@dataclass
class VQVAEConfig:
    level: str = "cc"           # eb | sp | cc
    width: int = 512            # the paper's shared latent width (e^eb in R^512)
    depth: int = 4              # encoder layers; the decoder has as many
    heads: int = 8
    dropout: float = 0.1
    max_len: int = 128          # longest row sequence (positions)
    max_groups: int = 64        # SP: most blocks per program
    codebook_size: int = 512
    code_dim: int = 64
    commitment: float = 0.25
    skip_keep: float = 0.1      # training-time share of positions fed z_e instead of z_q
    alpha: float = 1.0          # weight of the MSE on continuous parameters
    beta: float = 0.5           # weight of the cross-entropy on categorical indicators
    lambda_closure: float = 1.0  # CC only

    def quantizer(self) -> QuantizerConfig:
        return QuantizerConfig(self.codebook_size, self.code_dim, self.commitment)


def _transformer(cfg: VQVAEConfig) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.width, cfg.heads, 4 * cfg.width, cfg.dropout,
                                       activation="gelu", batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, cfg.depth, norm=nn.LayerNorm(cfg.width), enable_nested_tensor=False)


class VQVAEOutput(dict):
    """cont (B,N,n_cont), logits (B,N,C) or None, codes (B,N) (-1 on padding), z_e (B,N,D), vq_loss ()."""
    __getattr__ = dict.__getitem__


class LevelVQVAE(nn.Module):
    """x (B, N, input_dim), mask (B, N) bool (True = real row), groups (B, N) long (SP only)
    -> VQVAEOutput.

    input_dim = n_continuous + n_classes of the level (`levels.LEVELS`).
    """

    def __init__(self, cfg: VQVAEConfig):
        super().__init__()
        self.cfg = cfg
        self.spec = spec = LEVELS[cfg.level]
        w = cfg.width
        self.embed = nn.Sequential(nn.Linear(spec.input_dim, w), nn.GELU(), nn.Linear(w, w))
        self.enc_pos = nn.Embedding(cfg.max_len, w)
        self.dec_pos = nn.Embedding(cfg.max_len, w)
        self.enc_group = nn.Embedding(cfg.max_groups, w) if spec.group_ids else None
        self.dec_group = nn.Embedding(cfg.max_groups, w) if spec.group_ids else None
        self.encoder = _transformer(cfg)
        self.pre_quant = nn.Linear(w, cfg.code_dim)
        self.quantizer = VectorQuantizer(cfg.quantizer())
        self.post_quant = nn.Linear(cfg.code_dim, w)
        self.decoder = _transformer(cfg)
        self.head_cont = nn.Linear(w, len(spec.continuous))
        self.head_cls = nn.Linear(w, spec.n_classes) if spec.n_classes else None

    def _positions(self, table: nn.Embedding, group_table, mask, groups):
        n = mask.shape[1]
        if n > self.cfg.max_len:
            raise ValueError(f"{self.spec.name}: {n} rows exceed max_len {self.cfg.max_len}")
        h = table(torch.arange(n, device=mask.device))[None]
        if group_table is not None:
            if groups is None:
                raise ValueError(f"{self.spec.name}: group ids are required")
            h = h + group_table(groups.clamp(0, self.cfg.max_groups - 1))
        return h

    def encode(self, x, mask, groups=None) -> torch.Tensor:
        """-> z_e (B, N, code_dim)."""
        h = self.embed(x) + self._positions(self.enc_pos, self.enc_group, mask, groups)
        h = self.encoder(h, src_key_padding_mask=~mask)
        return self.pre_quant(h)

    def decode(self, z, mask, groups=None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Code vectors z (B, N, code_dim) -> cont (B, N, n_cont), logits (B, N, C) or None."""
        h = self.post_quant(z) + self._positions(self.dec_pos, self.dec_group, mask, groups)
        h = self.decoder(h, src_key_padding_mask=~mask)
        return self.head_cont(h), (self.head_cls(h) if self.head_cls is not None else None)

    def forward(self, x, mask, groups=None) -> VQVAEOutput:
        z_e = self.encode(x, mask, groups)
        z_q_flat, codes_flat, vq_loss = self.quantizer(z_e[mask])
        z_q = torch.zeros_like(z_e)
        z_q[mask] = z_q_flat.to(z_q.dtype)
        if self.training and self.cfg.skip_keep > 0:
            keep = (torch.rand(mask.shape, device=mask.device) < self.cfg.skip_keep) & mask
            z_q = torch.where(keep[..., None], z_e, z_q)
        cont, logits = self.decode(z_q, mask, groups)
        codes = torch.full(mask.shape, -1, dtype=torch.long, device=mask.device)
        codes[mask] = codes_flat
        return VQVAEOutput(cont=cont, logits=logits, codes=codes, z_e=z_e, vq_loss=vq_loss)

    @torch.no_grad()
    def codes(self, x, mask, groups=None) -> torch.Tensor:
        """(B, N) code per real row, -1 on padding."""
        codes = torch.full(mask.shape, -1, dtype=torch.long, device=mask.device)
        codes[mask] = self.quantizer.nearest(self.encode(x, mask, groups)[mask])
        return codes

    @torch.no_grad()
    def decode_codes(self, codes, mask, groups=None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """codes (B, N) long (any value on padding) -> cont, logits as in `decode`."""
        z = self.quantizer.lookup(codes.clamp_min(0))
        return self.decode(z, mask, groups)


# --- losses ---------------------------------------------------------------------------

def loop_closure_loss(cont_raw: torch.Tensor, classes: torch.Tensor, mask: torch.Tensor,
                      circle: torch.Tensor) -> torch.Tensor:
    """Mean over loops of ||sum T(l_i, dtheta_i)||^2: the squared distance between a loop's
    start and the end of its decoded relative path.

    cont_raw (B, N, 5) raw [l, dtheta, kappa, dx, dy] per curve of B loops; classes (B, N)
    the ground-truth types (the path is read up to EOS); circle (B, N) bool marks full
    circles, whose sweep is not defined by their (zero) chord. Same maths as
    `encoding.hierarchy.loop_closure_residual`, made safe for autograd at zero chords.
    """
    valid = (mask & (classes != CC_EOS_CLASS)).to(cont_raw.dtype)
    dtheta, dx, dy = cont_raw[..., 1], cont_raw[..., 3], cont_raw[..., 4]
    arc = (classes == CC_ARC_CLASS) & ~circle & mask
    safe_dx, safe_dy = torch.where(arc, dx, torch.ones_like(dx)), torch.where(arc, dy, torch.zeros_like(dy))
    sweep = torch.where(arc, 2 * torch.atan2(safe_dy, safe_dx), torch.zeros_like(dx))
    heading = torch.cumsum(dtheta * valid, -1) + torch.cumsum(sweep, -1) - sweep
    c, s = torch.cos(heading), torch.sin(heading)
    res = torch.stack([((c * dx - s * dy) * valid).sum(-1), ((s * dx + c * dy) * valid).sum(-1)], -1)
    return res.pow(2).sum(-1).mean()


def vqvae_loss(model: LevelVQVAE, out: VQVAEOutput, target: torch.Tensor, classes: torch.Tensor,
               mask: torch.Tensor, codec: FeatureCodec, circle: torch.Tensor | None = None) -> dict:
    """Terms of the level's loss; target (B, N, n_cont) standardised, classes (B, N)."""
    cfg = model.cfg if not hasattr(model, "module") else model.module.cfg
    mse = (out.cont - target).pow(2).mean(-1)[mask].mean()
    terms = {"mse": mse, "vq": out.vq_loss}
    loss = cfg.alpha * mse + out.vq_loss
    if out.logits is not None:
        ce = F.cross_entropy(out.logits[mask].float(), classes[mask])
        terms["ce"] = ce
        loss = loss + cfg.beta * ce
    if cfg.level == "cc" and cfg.lambda_closure > 0:
        closure = loop_closure_loss(codec.to_raw_continuous(out.cont.float()), classes, mask, circle)
        terms["closure"] = closure
        loss = loss + cfg.lambda_closure * closure
    terms["loss"] = loss
    return terms


def train_step(model: LevelVQVAE, opt: torch.optim.Optimizer, batch: dict, codec: FeatureCodec) -> tuple:
    """One optimiser step on a `collate_level` batch, outside Ray (tests, benchmarks):
    -> (VQVAEOutput, loss terms)."""
    model.train()
    out = model(batch["x"], batch["mask"], batch["groups"])
    terms = vqvae_loss(model, out, batch["cont"], batch["cls"], batch["mask"], codec, batch["circle"])
    opt.zero_grad()
    terms["loss"].backward()
    opt.step()
    return out, terms


@torch.no_grad()
def reconstruction_counts(out: VQVAEOutput, target: torch.Tensor, classes: torch.Tensor,
                          mask: torch.Tensor, codec: FeatureCodec) -> dict:
    """Counts for DeepCAD's autoencoding accuracies (sum them over batches, then divide):
    class_correct / rows (type accuracy; for EB the boolean operation), param_correct /
    params (continuous parameters within `codec.tolerance()` of the truth, in raw units;
    CC EOS rows carry no parameters and are left out)."""
    ok = codec.within_tolerance(out.cont.float().cpu().numpy(), target.float().cpu().numpy())
    m = mask.cpu().numpy()
    cls = classes.cpu().numpy()
    rows = m & (cls != CC_EOS_CLASS) if codec.spec.name == "cc" else m
    counts = {"params": int(rows.sum()) * ok.shape[-1], "param_correct": int(ok[rows].sum()),
              "rows": int(m.sum()), "class_correct": int(m.sum())}
    if out.logits is not None:
        counts["class_correct"] = int((out.logits.argmax(-1).cpu().numpy() == cls)[m].sum())
    return counts


def export_state(model: LevelVQVAE, codec: FeatureCodec, metrics: dict | None = None, residual=None) -> dict:
    """What `model.pt` holds: enough to rebuild the model without the training code, and
    the level's residual codebooks (`residual_codebooks.ResidualCodebooks`) when it has them."""
    state = {"kind": "vqvae", "config": asdict(model.cfg), "codec": codec.state_dict(),
             "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
             "metrics": metrics or {}}
    if residual is not None and residual.stages:
        state["residual"] = residual.state_dict()
    return state


def load_state(state: dict) -> tuple[LevelVQVAE, FeatureCodec]:
    model = LevelVQVAE(VQVAEConfig(**state["config"]))
    model.load_state_dict(state["state_dict"])
    return model.eval(), FeatureCodec.from_state_dict(state["codec"])
