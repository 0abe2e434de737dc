"""The reconstructor: one image (or views, or a point cloud) in, ranked candidates out, by
the chain's steps run in order in this process (`pipeline.chain`):

    image -> coarse points (image2points, LoRA-tuned) -> UA-DGCNN importance, resampling
    and z_P -> K token sequences (VQ-Diffusion conditioned on z_P) -> programs (the
    VQ-VAE decoders), and with `retrieved` r > 0 the r nearest training parts -> solids
    (OpenCascade, each in an isolated child) -> ranked -> the best fitted ->
    `outputs.write_result`

Candidates are ranked valid first, then by the Chamfer distance between points sampled
on the candidate's surface and the cloud the condition came from (the predicted cloud
for an image, the given one for a point file). With snapping on (the default), each
decoded program is snapped (`cad.snap.snap_program`: near-relations made exact) and the
snapped one kept when its solid is valid and its Chamfer is at most
`candidates.SNAP_CHAMFER_GUARD` times the unsnapped one's.

Everything lives in the normalised frame of the training data (centred, largest
half-extent 0.75): a point file is normalised on the way in and its STEP file is written
back in the file's own units (taken as mm); an image has no scale, so its STEP is written
at 1 unit = 100 mm like generated samples.

The same input with the same seed gives the same candidates (every random draw comes
from one seeded generator, and the models run in eval mode).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from img2cadseq.config import ConfigError
from img2cadseq.models.alignment import load_alignment
from img2cadseq.pipeline.candidates import Reconstruction
from img2cadseq.pipeline.chain import (CandidateSampler, PreparedCloud, SampleRequest, embed, job_picture,
                                       predict_clouds, prepare_cloud, sample)
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.retrieval import RetrievalLibrary, load_retrieval_library
from img2cadseq.runs.stages import load_image2points


class Reconstructor:
    """The trained stages of a run folder, loaded once, and the chain's options
    (`ReconstructOptions`, its defaults the product's; `**overrides` replace fields of it:
    `Reconstructor(run, steps=3, fit=False)`). image2points=False skips the image model
    (a point-cloud-only user). library: the retrieved candidates' source in place of the
    run's own (`runs.retrieval`; the evaluation builds one from the bank and its data)."""

    def __init__(self, run: str | Path, options: ReconstructOptions | None = None, device: str | torch.device | None = None,
                 image2points: bool = True, library: RetrievalLibrary | None = None, **overrides):
        run = Path(run)
        self.run = run
        layout = RunLayout(run)
        self.options = replace(options or ReconstructOptions(), **overrides)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.sampler, self.meta = CandidateSampler.load(run, self.device, self.options)
        if self.meta.get("condition") != "points":
            raise ConfigError(f"{layout.diffusion_model}: trained without the point condition "
                              f"(retrain it after jobs/train_align.py)")
        self.diffusion, self.tokenizer = self.sampler.diffusion, self.sampler.tokenizer
        self.align, _ = load_alignment(layout.align_model)
        self.align.to(self.device)
        self.image2points = load_image2points(run, self.device, required=False) if image2points else None
        # the retrieved candidates' source; a run without one reconstructs from generated candidates only
        if library is None and self.options.retrieved:
            library = load_retrieval_library(run)
        self.library = library if self.options.retrieved else None

    def _require_image2points(self):
        if self.image2points is None:
            raise ConfigError(f"{self.run}: no image -> points model (train jobs/train_image2points.py)")
        return self.image2points

    @property
    def image_size(self) -> int:
        return self._require_image2points().cfg.image_size

    def reconstruct_image(self, image: np.ndarray, candidates: int | None = None, seed: int = 0,
                          size_mm: float | None = None) -> Reconstruction:
        """image: (H, W, 3) uint8 (`load_image`); framed (or resized) for the model (`prepare_image`).
        size_mm: the part's longest side, when known (snapping rounds to whole mm)."""
        return self.reconstruct_views([image], candidates, seed, size_mm)

    def prepare_views(self, images: list[np.ndarray]) -> PreparedCloud:
        """prepare_cloud for several photos of one part, each (H_i, W_i, 3) uint8."""
        model = self._require_image2points()
        return prepare_cloud(predicted=predict_clouds(model, images), image2points_config=model.cfg)

    def reconstruct_views(self, images: list[np.ndarray], candidates: int | None = None, seed: int = 0,
                          size_mm: float | None = None) -> Reconstruction:
        """One part from one or several photos (views); ranked against the fused cloud."""
        return self.run_chain(self.prepare_views(images), candidates, seed, size_mm)

    def reconstruct_points(self, points: np.ndarray, candidates: int | None = None, seed: int = 0,
                           size_mm: float | None = None) -> Reconstruction:
        """points: (N, 3) in mm, any frame (normalised here, and written back in it)."""
        return self.run_chain(prepare_cloud(points=points), candidates, seed, size_mm)

    def reconstruct_cloud(self, coarse: np.ndarray, k: int | None = None, seed: int = 0, conditional: bool = True,
                          kind: str = "image", mm_per_unit: float | None = None,
                          size_mm: float | None = None) -> Reconstruction:
        """Candidates for a cloud (N, 3) already in the normalised frame; conditional=False
        samples with the null condition (a baseline) but ranks the same way. mm_per_unit,
        size_mm: the part's scale for snapping (`SnapSettings`)."""
        prepared = PreparedCloud(np.asarray(coarse, np.float32), kind)
        return self.run_chain(prepared, k, seed, size_mm, conditional, mm_per_unit)

    def embed(self, cloud: np.ndarray, generator: torch.Generator) -> tuple[dict, np.ndarray]:
        """`chain.embed` with this run's alignment model: (UA-DGCNN outputs, importance (N,))."""
        return embed(self.align, cloud, generator)

    @torch.no_grad()
    def run_chain(self, prepared: PreparedCloud, k: int | None = None, seed: int = 0, size_mm: float | None = None,
                  conditional: bool = True, mm_per_unit: float | None = None) -> Reconstruction:
        """sample -> compile_and_rank -> fit_best on a prepared cloud (k: the options'
        candidates by default)."""
        k = self.options.candidates if k is None else k
        if k < 1:
            raise ConfigError("--candidates must be at least 1")
        cloud = prepared.cloud
        request = SampleRequest(cloud, k, seed, self.options.steps, conditional, self.options.retrieved)
        sampled = sample(self.sampler, self.align, [request], self.library)[0]
        mm_per_unit = mm_per_unit if mm_per_unit is not None else prepared.mm_per_unit
        ranked = self.sampler.compile_and_rank(sampled, cloud, seed, mm_per_unit, size_mm, prepared.picture)
        ranked = self.sampler.fit_ranked(ranked, cloud, seed, mm_per_unit, size_mm, picture=prepared.picture)
        notes = {}
        if self.options.retrieved and self.library is None:
            notes["retrieved"] = ("none: this model has no retrieval library (align/retrieval.npz: `img2cadseq "
                                  "train align --bank-only` writes it); generated candidates only")
        return Reconstruction(ranked, cloud, sampled.refined, sampled.scores, prepared.kind, prepared.scale,
                              prepared.translate, prepared.framing, notes,
                              picture=job_picture(self.options, prepared.picture))
