"""Loading a run's trained stages for inference, through `RunLayout`: each model's own
loader (next to the model) reads the file; this module knows where the files are."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from img2cadseq.config import ConfigError
from img2cadseq.encoding.tokens import TokenLayout
from img2cadseq.models.diffusion import DiffusionConfig, load_diffusion, pack_condition
from img2cadseq.models.image2points import load_checkpoint
from img2cadseq.models.tokenizer import HierarchicalTokenizer
from img2cadseq.plainfile import load_plain
from img2cadseq.runs.layout import RunLayout


def load_tokenizer(run: str | Path, seq_len: int = 0, device: str | torch.device = "cpu"):
    """The run's three codebooks as a `HierarchicalTokenizer`."""
    layout = RunLayout(run)
    if not layout.vqvae.is_dir():
        raise ConfigError(f"{run}: no vqvae/ folder (train the codebooks with jobs/train_vqvae.py --level all)")
    return HierarchicalTokenizer.load(layout.vqvae, seq_len=seq_len, device=device)


def load_tokens(run: str | Path):
    """(npz arrays {"ids", "splits", "tokens"}, TokenLayout) of a run's tokens folder."""
    layout = RunLayout(run)
    if not layout.tokens_npz.is_file():
        raise FileNotFoundError(f"{layout.tokens}: no tokens.npz (run jobs/encode_tokens.py or train the VQ-VAEs first)")
    meta = json.loads((layout.tokens / "layout.json").read_text())
    with np.load(layout.tokens_npz) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, TokenLayout(**meta["layout"])


def load_image2points(run: str | Path, device: str | torch.device = "cpu", required: bool = True):
    """The run's latest image -> points model in eval mode on `device` (None when the run
    has none and not `required`)."""
    path = RunLayout(run).latest_image2points()
    if path is None:
        if required:
            raise ConfigError(f"{run}: no image -> points model (train jobs/train_image2points.py)")
        return None
    return load_checkpoint(path)[0].eval().to(device)


def load_generator(run: str | Path, device: str | torch.device = "cpu"):
    """(diffusion model on device, its tokenizer, the export's metadata): what samples
    token sequences and decodes them to programs."""
    layout = RunLayout(run)
    if not layout.diffusion_model.is_file():
        raise ConfigError(f"{run}: no diffusion/model.pt (train the stages first: jobs/run_all.py)")
    diffusion, meta = load_diffusion(layout.diffusion_model)
    tokenizer = load_tokenizer(run, seq_len=meta["layout"]["seq_len"], device=device)
    return diffusion.to(device), tokenizer, meta


def describe(run: str | Path) -> dict:
    """Each trained stage's metadata (no weights) and the run's profile, as plain data."""
    layout = RunLayout(run)
    out: dict = {"run": str(layout.root.resolve()), "stages": {}}
    for name, path in (("diffusion", layout.diffusion_model), ("align", layout.align_model)):
        if path.is_file():
            state = load_plain(path)
            state.pop("state_dict", None)
            out["stages"][name] = state
    i2p = layout.latest_image2points()
    if i2p is not None:
        ckpt = load_plain(i2p)
        out["stages"]["image2points"] = {"path": str(i2p), "config": ckpt.get("config"), "lora": ckpt.get("lora")}
    metrics = layout.root / "run.json"
    if metrics.is_file():
        out["job"] = json.loads(metrics.read_text())
    if layout.tokens.joinpath("layout.json").is_file():
        out["tokens"] = json.loads(layout.tokens.joinpath("layout.json").read_text())
    baselines = layout.root / "baselines"
    out["baselines"] = sorted(p.name for p in baselines.iterdir() if p.is_dir()) if baselines.is_dir() else []
    return out


def no_bank_points(bank_path: str | Path, model_cfg: DiffusionConfig) -> ConfigError:
    """The error of a bank without the resampled clouds a point-token layout reads."""
    return ConfigError(f"{bank_path}: no resampled clouds for the point-token condition (cond_layout "
                       f"{model_cfg.cond_layout!r}; the bank predates it): rebuild it with "
                       f"jobs/train_align.py --bank-only")


def condition_rows(bank_path: str | Path, ids: list[str], model_cfg: DiffusionConfig
                   ) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """(cond (len(ids), A, cond_width) float: each bank slot packed in the model's layout,
    has (len(ids),) bool, the A slots' sources) from a condition bank; rows of ids missing
    from the bank are zero and has=False."""
    with np.load(bank_path) as b:
        index = {m: i for i, m in enumerate(b["ids"].tolist())}
        rows = [index[m] for m in ids if m in index]
        z = torch.from_numpy(b["z"][rows].astype(np.float32))
        sources = b["sources"].tolist() if "sources" in b.files else ["points"] * z.shape[1]
        if model_cfg.uses_points and "points" not in b.files:
            raise no_bank_points(bank_path, model_cfg)
        points = torch.from_numpy(b["points"][rows].astype(np.float32)) if model_cfg.uses_points else None
    has = torch.tensor([m in index for m in ids], dtype=torch.bool)
    packed = pack_condition(model_cfg, z, points)
    out = torch.zeros(len(ids), *packed.shape[1:])
    out[has] = packed
    return out, has, sources
