"""The reconstructor: one image (or point cloud) in, a STEP file and its program out.

    image -> coarse points (image2points, LoRA-tuned) -> UA-DGCNN importance, resampling
    and z_P -> K token sequences (VQ-Diffusion conditioned on z_P) -> programs (the
    VQ-VAE decoders) -> solids (OpenCascade)

Candidates are ranked valid first, then by the Chamfer distance between points sampled
on the candidate's surface and the cloud the condition came from (the predicted cloud
for an image, the given one for a point file). With snapping on (`SnapSettings`, the
default of the reconstructor), each decoded program is snapped (`cad.snap.snap_program`:
near-relations made exact) and the snapped one kept when its solid is valid and its
Chamfer is at most `SNAP_CHAMFER_GUARD` times the unsnapped one's (`snap_candidate`).

Everything lives in the normalised frame of the training data (centred, largest
half-extent 0.75): a point file is normalised on the way in and its STEP file is written
back in the file's own units (taken as mm); an image has no scale, so its STEP is written
at 1 unit = 100 mm like generated samples.

The same input with the same seed gives the same candidates (every random draw comes
from one seeded generator, and the models run in eval mode).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from img2cadseq.cad.fit import FitSettings
from img2cadseq.config import ConfigError
from img2cadseq.models.alignment import embed_points, load_alignment
from img2cadseq.models.image2points import fuse_clouds, predict_images
from img2cadseq.pipeline.candidates import COMPILE_TIMEOUT_S, Candidate, CandidateSampler, SnapSettings
from img2cadseq.pipeline.inputs import normalize_points
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.stages import load_image2points


@dataclass
class Reconstruction:
    candidates: list[Candidate]             # ranked: valid first, then by Chamfer
    coarse_points: np.ndarray               # (N, 3) the predicted (or given, normalised) cloud
    refined_points: np.ndarray              # (M, 3) after the importance resampling
    scores: np.ndarray                      # (N,) importance of each coarse point
    input_kind: str                         # "image" | "points"
    scale: float = 1.0                      # normalised = scale * input + translate (points)
    translate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    framing: list[dict] = field(default_factory=list)  # images: how each was framed (`Framing.to_dict`)
    notes: dict = field(default_factory=dict)          # more facts for the report (a scan's cleaning)

    @property
    def candidates_in_order(self) -> list[Candidate]:
        return sorted(self.candidates, key=lambda c: c.sample)

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates and self.candidates[0].valid else None


class Reconstructor:
    """The trained stages of a run folder, loaded once; see the module docstring. `snap`
    and `snap_tolerance`: see `CandidateSampler` (on by default, as in `reconstruct`);
    `fit`: the number of best candidates fitted to the cloud (`CandidateSampler`; 0 here,
    2 in `reconstruct` and the server)."""

    def __init__(self, run: str | Path, device: str | torch.device | None = None, steps: int | None = 50,
                 truncation: float = 0.8, guidance_scale: float = 1.0, rank_points: int = 2048,
                 image2points: bool = True, compile_timeout_s: float | None = COMPILE_TIMEOUT_S,
                 snap: bool = True, snap_tolerance: float = SnapSettings.tolerance, fit: int = 0,
                 fit_settings: FitSettings = FitSettings()):
        run = Path(run)
        self.run = run
        layout = RunLayout(run)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.sampler, self.meta = CandidateSampler.load(run, self.device, steps=steps, truncation=truncation,
                                                        guidance_scale=guidance_scale, rank_points=rank_points,
                                                        compile_timeout_s=compile_timeout_s, snap=snap,
                                                        snap_tolerance=snap_tolerance, fit=fit,
                                                        fit_settings=fit_settings)
        if self.meta.get("condition") != "points":
            raise ConfigError(f"{layout.diffusion_model}: trained without the point condition "
                              f"(retrain it after jobs/train_align.py)")
        self.diffusion, self.tokenizer = self.sampler.diffusion, self.sampler.tokenizer
        self.align, _ = load_alignment(layout.align_model)
        self.align.to(self.device)
        self.image2points = load_image2points(run, self.device, required=False) if image2points else None

    @property
    def image_size(self) -> int:
        if self.image2points is None:
            raise ConfigError(f"{self.run}: no image -> points model (train jobs/train_image2points.py)")
        return self.image2points.cfg.image_size

    def reconstruct_image(self, image: np.ndarray, candidates: int = 8, seed: int = 0,
                          size_mm: float | None = None) -> Reconstruction:
        """image: (H, W, 3) uint8 (`load_image`); framed (or resized) for the model (`prepare_image`).
        size_mm: the part's longest side, when known (snapping rounds to whole mm)."""
        return self.reconstruct_views([image], candidates, seed, size_mm)

    def predict_views(self, images: list[np.ndarray]) -> tuple[np.ndarray, list[dict]]:
        """Several photos of one part, each (H_i, W_i, 3) uint8 -> (one fused (N, 3) cloud
        (`fuse_clouds`), how each photo was framed); one image gives its own cloud."""
        if self.image2points is None:
            raise ConfigError(f"{self.run}: no image -> points model (train jobs/train_image2points.py)")
        clouds, framings = predict_images(self.image2points, images)
        return fuse_clouds(self.image2points.cfg, list(clouds)), [f.to_dict() for f in framings]

    def reconstruct_views(self, images: list[np.ndarray], candidates: int = 8, seed: int = 0,
                          size_mm: float | None = None) -> Reconstruction:
        """One part from one or several photos (views); ranked against the fused cloud."""
        cloud, framings = self.predict_views(images)
        rec = self.reconstruct_cloud(cloud, candidates, seed, size_mm=size_mm)
        rec.framing = framings
        return rec

    def reconstruct_points(self, points: np.ndarray, candidates: int = 8, seed: int = 0,
                           size_mm: float | None = None) -> Reconstruction:
        """points: (N, 3) in mm, any frame (normalised here, and written back in it)."""
        normalised, scale, translate = normalize_points(np.asarray(points, np.float64))
        rec = self.reconstruct_cloud(normalised.astype(np.float32), candidates, seed, kind="points",
                                     mm_per_unit=1.0 / scale, size_mm=size_mm)
        rec.scale, rec.translate = scale, translate
        return rec

    @torch.no_grad()
    def embed(self, coarse: np.ndarray, generator: torch.Generator) -> tuple[dict, torch.Tensor]:
        """(N, 3) normalised cloud -> (UA-DGCNN outputs for a bootstrap of it, the bootstrap's
        indices (1, M)), as in training; out["z"] (1, D) is z_P."""
        cloud = torch.from_numpy(np.asarray(coarse, np.float32)).to(self.device)[None]
        return embed_points(self.align, cloud, generator)

    @staticmethod
    def importance(coarse: np.ndarray, out: dict, idx: torch.Tensor) -> np.ndarray:
        """(N,) importance of each coarse point (0 where the bootstrap left it out)."""
        scores = np.zeros(len(coarse), np.float32)
        scores[idx[0].cpu().numpy()] = out["scores"][0].float().cpu().numpy()
        return scores

    @torch.no_grad()
    def reconstruct_cloud(self, coarse: np.ndarray, k: int, seed: int = 0, conditional: bool = True,
                          kind: str = "image", mm_per_unit: float | None = None,
                          size_mm: float | None = None) -> Reconstruction:
        """Candidates for a cloud (N, 3) in the normalised frame; conditional=False samples
        with the null condition (a baseline) but ranks the same way. mm_per_unit, size_mm:
        the part's scale for snapping (`SnapSettings`)."""
        if k < 1:
            raise ConfigError("--candidates must be at least 1")
        gen = torch.Generator(device=self.device).manual_seed(seed)
        out, idx = self.embed(coarse, gen)
        cands = self.sampler.candidates(out["z"].float() if conditional else None, k, gen, seed, coarse,
                                        mm_per_unit, size_mm)
        return Reconstruction(cands, coarse, out["refined"][0].float().cpu().numpy(),
                              self.importance(coarse, out, idx), kind)
