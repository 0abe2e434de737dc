"""The baselines the evaluation runs beside the full model, through the same metrics.

- `retrieval`: no generation at all. The query cloud (the image's predicted cloud, or the
  given cloud) is embedded by the run's own UA-DGCNN (z_P, as the reconstructor does) and
  the training part whose ground-truth embeddings in the condition bank are nearest by
  cosine is the prediction. What a model that only remembers its training set scores.
- `flat_codebook` (the paper's ablation Model 1, "Encoder with HNC-CAD"): the same
  pipeline with the flat sequence encoding (`encoding.flat`: loops in program order, no
  importance sort, absolute curve coordinates instead of the relative Frenet-frame ones).
  Its three VQ-VAEs, tokens and diffusion model are trained again on the same data and
  the same condition bank (the point branch does not depend on the tokens); the image ->
  points model and the alignment are the run's own (linked). Ranked like the full model.
- `no_bridge` (ablation Model 3, "w/o Point Cloud Bridge"): no point cloud and no
  alignment. The diffusion model is conditioned directly on ViT image features: the mean
  of the tokens of the run's image encoder (the image -> points backbone, frozen), one
  per rendered view. Without a cloud there is nothing to rank by, so its prediction is the
  first valid of its K samples. (The paper's Model 3 trains its ViT with the diffusion
  model; here the backbone is the run's, a choice that keeps the comparison to one
  variable: the bridge.)

Each trained baseline is a run folder of its own, <run>/baselines/<name>/, whose missing
parts are relative links into the run, so `Reconstructor(<run>/baselines/flat_codebook)`
and `img2cadseq reconstruct --checkpoint` work on it as on any run.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from ..config import ConfigError

BASELINES = ("retrieval", "flat_codebook", "no_bridge")
# the settings each baseline applies to (retrieval does not generate; no_bridge has no cloud input)
BASELINE_SETTINGS = {"retrieval": ("image", "points"), "flat_codebook": ("image", "points", "unconditional"),
                     "no_bridge": ("image", "unconditional")}
# what the paper calls them in its ablation
PAPER_NAMES = {"flat_codebook": "Model 1 (flat codebook, HNC-CAD-like)", "no_bridge": "Model 3 (w/o point cloud bridge)",
               "retrieval": "retrieval (nearest training part)"}
IMAGE_FEATURES = "image_features"


def baseline_dir(run: str | Path, name: str) -> Path:
    return Path(run) / "baselines" / name


def _link(run: Path, folder: Path, name: str) -> None:
    """folder/name -> run/name as a relative link (so the run folder can move)."""
    target, link = run / name, folder / name
    if not target.exists():
        return
    if link.is_symlink() or link.exists():
        if link.is_symlink():
            link.unlink()
        else:
            raise ConfigError(f"{link}: exists and is not a link into {run}")
    link.symlink_to(os.path.relpath(target, folder))


def is_trained(run: str | Path, name: str) -> bool:
    if name == "retrieval":
        return (Path(run) / "align" / "condition_bank.npz").is_file()
    return (baseline_dir(run, name) / "diffusion" / "model.pt").is_file()


# --- retrieval ---------------------------------------------------------------------------

class Retrieval:
    """Nearest training part by point embedding (module docstring). Uses the full model's
    `Reconstructor` for the embedding and the run's condition bank for the training side."""

    def __init__(self, reconstructor, programs: dict[str, str]):
        bank_path = reconstructor.run / "align" / "condition_bank.npz"
        if not bank_path.is_file():
            raise ConfigError(f"{bank_path}: no condition bank (jobs/train_align.py builds it)")
        with np.load(bank_path) as b:
            ids, splits, z, sources = b["ids"].tolist(), b["splits"], b["z"], b["sources"].tolist()
        truth = [j for j, s in enumerate(sources) if s == "points"] or list(range(len(sources)))
        keep = [i for i, (m, s) in enumerate(zip(ids, splits)) if s == "train" and m in programs]
        if not keep:
            raise ConfigError(f"{bank_path}: no training model with a program to retrieve")
        emb = torch.from_numpy(z[keep][:, truth].mean(1).astype(np.float32))
        self.ids = [ids[i] for i in keep]
        self.embeddings = torch.nn.functional.normalize(emb, dim=-1)  # (T, D)
        self.programs, self.reconstructor = programs, reconstructor

    def nearest(self, cloud: np.ndarray, seed: int) -> tuple[str, float]:
        """(id of the nearest training part, its cosine similarity) for a normalised cloud (N, 3)."""
        gen = torch.Generator(device=self.reconstructor.device).manual_seed(seed)
        out, _ = self.reconstructor.embed(cloud, gen)
        q = torch.nn.functional.normalize(out["z"].float().cpu(), dim=-1)[0]
        sim = self.embeddings @ q
        j = int(sim.argmax())
        return self.ids[j], float(sim[j])

    def predict(self, cloud: np.ndarray, seed: int) -> dict:
        model_id, cos = self.nearest(cloud, seed)
        return {"program": self.programs[model_id], "retrieved": model_id, "cos": cos}


# --- Model 3: no point-cloud bridge ------------------------------------------------------

@torch.no_grad()
def image_features(image2points, images: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> (B, C): the mean of the image backbone's tokens."""
    return image2points.backbone(images).mean(1)


@torch.no_grad()
def build_image_feature_bank(run: str | Path, data: str | Path, out: str | Path, batch: int = 32,
                             log=print) -> Path:
    """Like `align_stage.build_condition_bank`, with the ViT features of every rendered
    view of every model with tokens instead of point embeddings: out (ids, splits,
    z (n, V, C), sources ["view0", ...], condition "image_features")."""
    from ..data.datasets import ImagePointDataset, image_tensor
    from ..models.image2points import load_checkpoint
    from ..train.image2points_stage import latest_image2points
    run = Path(run)
    i2p_path = latest_image2points(run)
    if i2p_path is None:
        raise ConfigError(f"{run}: no image -> points model, whose encoder gives the image features "
                          f"(jobs/train_image2points.py)")
    i2p = load_checkpoint(i2p_path)[0].eval()
    with np.load(run / "tokens" / "tokens.npz") as z:
        wanted = dict(zip(z["ids"].tolist(), z["splits"].tolist()))
    images = ImagePointDataset(data)
    rows = [i for i, m in enumerate(images.ids) if m in wanted]
    if not rows:
        raise ConfigError(f"{data}: no model with tokens has renders")
    n_views = int(images.row(rows[0])["view_mask"].shape[0])
    t0 = time.time()
    zs = []
    for a in range(0, len(rows), batch):
        views = [images.row(i) for i in rows[a:a + batch]]
        per_view = []
        for v in range(n_views):
            img = torch.stack([image_tensor(r["images"][v]) for r in views])
            per_view.append(image_features(i2p, img))
        feats = torch.stack(per_view, 1)  # (b, V, C)
        # a model without some view repeats its first real one there
        for k, r in enumerate(views):
            mask = np.asarray(r["view_mask"], bool)
            if mask.any() and not mask.all():
                feats[k, ~torch.from_numpy(mask)] = feats[k, int(np.flatnonzero(mask)[0])]
        zs.append(feats)
    ids = [images.ids[i] for i in rows]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, ids=np.array(ids), splits=np.array([wanted[m] for m in ids]),
             z=torch.cat(zs).numpy().astype(np.float32), sources=np.array([f"view{v}" for v in range(n_views)]),
             condition=np.array(IMAGE_FEATURES))
    log(f"image-feature bank: {len(ids)} models x {n_views} views in {time.time() - t0:.0f} s -> {out}")
    return out


class NoBridgeReconstructor:
    """Image -> ViT features -> K sequences -> the first valid candidate (module docstring)."""

    def __init__(self, run: str | Path, device: torch.device | str | None = None, steps: int | None = 50,
                 truncation: float = 0.8, guidance_scale: float = 1.0):
        from ..models.image2points import load_checkpoint
        from ..pipeline import CandidateSampler
        from ..train.image2points_stage import latest_image2points
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        folder = baseline_dir(run, "no_bridge")
        self.sampler, meta = CandidateSampler.load(folder, self.device, steps=steps, truncation=truncation,
                                                   guidance_scale=guidance_scale)
        if meta.get("condition") != IMAGE_FEATURES:
            raise ConfigError(f"{folder}/diffusion/model.pt: not conditioned on image features")
        i2p = latest_image2points(run)
        if i2p is None:
            raise ConfigError(f"{run}: no image -> points model (its encoder gives the image features)")
        self.image2points = load_checkpoint(i2p)[0].eval().to(self.device)

    @torch.no_grad()
    def reconstruct_image(self, image: np.ndarray, k: int = 8, seed: int = 0) -> list:
        """(S, S, 3) uint8 -> candidates, valid first in sampling order (`pipeline.Candidate`)."""
        from ..data.datasets import image_tensor
        from ..pipeline import resize_square
        gen = torch.Generator(device=self.device).manual_seed(seed)
        x = image_tensor(resize_square(image, self.image2points.cfg.image_size))[None].to(self.device)
        return self.sampler.candidates(image_features(self.image2points, x).float(), k, gen, seed)


# --- training ------------------------------------------------------------------------------

def train_no_bridge(run: Path, data: Path, profile: str, steps: dict, log=print) -> dict:
    from ..train.config import apply_overrides, diffusion_profile
    from ..train.diffusion_stage import train_diffusion
    folder = baseline_dir(run, "no_bridge")
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("tokens", "vqvae"):
        _link(run, folder, name)
    build_image_feature_bank(run, data, folder / "align" / "condition_bank.npz", log=log)
    return train_diffusion(apply_overrides(diffusion_profile(profile), {"run": str(folder), "data": str(data),
                                                                       "condition": "points", **steps}), log)


def train_flat_codebook(run: Path, data: Path, profile: str, steps: dict, log=print) -> dict:
    from ..train.config import apply_overrides, diffusion_profile, vqvae_profile
    from ..train.diffusion_stage import train_diffusion
    from ..train.tokens_stage import encode_tokens, evaluate_autoencoding
    from ..train.vqvae_stage import train_vqvae
    folder = baseline_dir(run, "flat_codebook")
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("align", "image2points", "image2points_base"):
        _link(run, folder, name)
    train_vqvae([apply_overrides(vqvae_profile(profile, level), {"run": str(folder), "data": str(data),
                                                                 "encoding": "flat", **steps})
                 for level in ("eb", "sp", "cc")], log)
    evaluate_autoencoding(folder, data, log)
    encode_tokens(folder, data, log)
    return train_diffusion(apply_overrides(diffusion_profile(profile), {"run": str(folder), "data": str(data),
                                                                       "condition": "points", **steps}), log)


def train_baselines(run: str | Path, data: str | Path, profile: str = "cpu", max_steps: int | None = None,
                    names=("flat_codebook", "no_bridge"), log=print) -> dict:
    """Train the generative baselines into <run>/baselines/ (retrieval needs no training).
    max_steps caps every stage's optimiser steps (None: the profile's)."""
    run, data = Path(run).resolve(), Path(data).resolve()
    for need in ("tokens/tokens.npz", "align/condition_bank.npz", "vqvae"):
        if not (run / need).exists():
            raise ConfigError(f"{run}: no {need} (train the full model first: jobs/run_all.py)")
    steps = {"schedule": {"max_steps": max_steps}} if max_steps else {}
    trainers = {"flat_codebook": train_flat_codebook, "no_bridge": train_no_bridge}
    results = {}
    for name in names:
        if name not in trainers:
            raise ConfigError(f"unknown trained baseline {name!r}; known: {', '.join(trainers)}")
        log(f"baseline {name}: training into {baseline_dir(run, name)}")
        results[name] = trainers[name](run, data, profile, steps, log)
    return results
