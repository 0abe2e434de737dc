"""The baselines the evaluation runs beside the full model, through the same metrics.

- `retrieval`: no generation at all. The query cloud (the image's predicted cloud, or the
  given cloud) is embedded by the run's own UA-DGCNN (z_P, in the chain itself: its
  retrieved candidates, `pipeline.chain.add_retrieved`) and the training part whose
  ground-truth embeddings in the condition bank are nearest by cosine
  (`runs.retrieval.RetrievalLibrary`) is the prediction. What a model that only remembers
  its training set scores.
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

from pathlib import Path

import numpy as np
import torch

from img2cadseq.config import ConfigError
from img2cadseq.models.image2points import image_batch, image_features, prepare_image
from img2cadseq.pipeline.chain import CandidateSampler
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.runs.layout import IMAGE_FEATURES, RunLayout
from img2cadseq.runs.stages import load_image2points

BASELINES = ("retrieval", "flat_codebook", "no_bridge")
# the settings each baseline applies to (retrieval does not generate; no_bridge has no cloud input)
BASELINE_SETTINGS = {"retrieval": ("image", "points"), "flat_codebook": ("image", "points", "unconditional"),
                     "no_bridge": ("image", "unconditional")}
# what the paper calls them in its ablation
PAPER_NAMES = {"flat_codebook": "Model 1 (flat codebook, HNC-CAD-like)", "no_bridge": "Model 3 (w/o point cloud bridge)",
               "retrieval": "retrieval (nearest training part)"}


def baseline_dir(run: str | Path, name: str) -> Path:
    return RunLayout(run).baseline(name).root


def is_trained(run: str | Path, name: str) -> bool:
    if name == "retrieval":
        return RunLayout(run).condition_bank.is_file()
    return RunLayout(run).baseline(name).diffusion_model.is_file()


# --- Model 3: no point-cloud bridge ------------------------------------------------------

class NoBridgeReconstructor:
    """Image -> ViT features -> K sequences -> the first valid candidate (module docstring)."""

    def __init__(self, run: str | Path, device: torch.device | str | None = None, steps: int = ReconstructOptions.steps,
                 truncation: float = 0.8, guidance_scale: float = 1.0):
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        folder = baseline_dir(run, "no_bridge")
        options = ReconstructOptions(steps=steps, truncation=truncation, guidance=guidance_scale, snap=False, fit=False)
        self.sampler, meta = CandidateSampler.load(folder, self.device, options)
        if meta.get("condition") != IMAGE_FEATURES:
            raise ConfigError(f"{folder}/diffusion/model.pt: not conditioned on image features")
        self.image2points = load_image2points(run, self.device)

    @torch.no_grad()
    def reconstruct_image(self, image: np.ndarray, k: int = 8, seed: int = 0) -> list:
        """(H, W, 3) uint8 -> candidates, valid first in sampling order (`candidates.Candidate`)."""
        gen = torch.Generator(device=self.device).manual_seed(seed)
        x = image_batch([prepare_image(self.image2points.cfg, image)[0]], self.device)
        return self.sampler.candidates(image_features(self.image2points, x).float(), k, gen, seed)
