"""The reconstruction chain, defined once: five named steps over plain data.

    prepare_cloud     images -> each one's predicted cloud (`predict_clouds`), fused; or a
                      point file's points normalised into the training frame
    sample            the cloud -> z_P (UA-DGCNN) -> k token sequences (VQ-Diffusion) ->
                      k programs, for several requests in one diffusion call; with
                      `retrieved` r > 0, the r training parts nearest by z_P (the run's
                      retrieval library, `runs.retrieval`) join them as candidates
    compile_and_rank  each program compiled in an isolated child under a time limit
                      (`compile_isolated`): valid or not and why, its Chamfer to the cloud,
                      snapped, for an image measured against the picture when the ranking
                      weighs it (`pipeline.picture`); then all ranked (`candidates.rank`)
    fit_best          the best valid candidates fitted to the cloud (`fit_isolated`), and all
                      ranked again (`apply_fits`)
    write_result      the best candidate's files and the report (`outputs.write_result`)

`Reconstructor` runs them in order in one process (`Reconstructor.run_chain`). The server
(serve/) hosts one step per deployment: PredictClouds runs `predict_clouds`, Sampler
`sample` (batched over requests), CompileRank `compile_isolated`, `fit_isolated` and
`write_result`; its ingress only fans out and gathers. What travels between them is plain
data (numpy arrays, lists, CADProgram, the dataclasses below), so a step's result crosses
Ray and the isolated child as it is, and the command line and the server write the same
files for the same input and seed.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.cad.fit import FitSettings
from img2cadseq.config import ConfigError
from img2cadseq.isolated import IsolatedWorker, process_worker
from img2cadseq.models.alignment import embed_points
from img2cadseq.models.diffusion import pack_condition
from img2cadseq.models.image2points import fuse_clouds, predict_framed, prepare_image
from img2cadseq.pipeline.candidates import (Candidate, SnapSettings, evaluate_candidate, fit_candidate, rank,
                                            score_picture)
from img2cadseq.pipeline.inputs import normalize_points
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.outputs import write_candidate_views
from img2cadseq.pipeline.picture import PictureView, PictureWeights, picture_view, with_cloud_cameras
from img2cadseq.reasons import plain_reason
from img2cadseq.runs.retrieval import RetrievalLibrary
from img2cadseq.runs.stages import load_generator

# IMG2CADSEQ_TEST_HANG_SEED=<seed> makes the compile of candidate 0 of every request with
# that seed hang for good: the test hook for the per-part time limit (a program that really
# hangs), never set in production
HANG_SEED_ENV = "IMG2CADSEQ_TEST_HANG_SEED"


# --- prepare_cloud ------------------------------------------------------------------------

@dataclass
class PreparedCloud:
    cloud: np.ndarray                       # (N, 3) float32 in the normalised training frame
    kind: str                               # "image" | "points"
    scale: float = 1.0                      # normalised = scale * input + translate (points)
    translate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    framing: list[dict] = field(default_factory=list)  # images: how each was framed
    picture: list[PictureView] | None = None           # images: each view's evidence (`pipeline.picture`)

    @property
    def mm_per_unit(self) -> float | None:
        """A point file's scale (its units are mm); None for an image (no scale)."""
        return 1.0 / self.scale if self.kind == "points" else None


def predict_clouds(image2points, images: list[np.ndarray]) -> list[tuple[np.ndarray, dict, PictureView]]:
    """Pictures (H_i, W_i, 3) uint8 -> [((N, 3) float32 predicted cloud, how it was framed
    (`Framing.to_dict`), the view's picture evidence (`picture.picture_view`))], one per picture."""
    prepared = [prepare_image(image2points.cfg, im) for im in images]
    clouds = predict_framed(image2points, [p for p, _ in prepared])
    return [(cloud, framing.to_dict(), picture_view(image, framed, framing))
            for cloud, (framed, framing), image in zip(clouds, prepared, images)]


def prepare_cloud(points: np.ndarray | None = None, predicted: list[tuple] | None = None,
                  image2points_config=None) -> PreparedCloud:
    """The cloud the chain conditions on and ranks against: a point file's (N, 3) points in
    mm, normalised (and written back in their frame); or the clouds `predict_clouds` gave
    for the views of one part, fused (`fuse_clouds`, by the model's config), with each
    view's picture evidence."""
    if predicted is not None:
        cloud = fuse_clouds(image2points_config, [c for c, _, _ in predicted])
        return PreparedCloud(np.asarray(cloud, np.float32), "image", framing=[f for _, f, _ in predicted],
                             picture=[v for _, _, v in predicted])
    normalised, scale, translate = normalize_points(np.asarray(points, np.float64))
    return PreparedCloud(normalised.astype(np.float32), "points", scale, translate)


def snap_settings(options: ReconstructOptions, mm_per_unit: float | None = None,
                  size_mm: float | None = None) -> SnapSettings | None:
    """The candidates' `SnapSettings` for a part of that scale (a point file's mm_per_unit, or
    the size_mm a user gave); None when snapping is off."""
    return SnapSettings(options.snap_tolerance, mm_per_unit, size_mm) if options.snap else None


# --- sample ---------------------------------------------------------------------------------

class CandidateSampler:
    """A diffusion model and its tokenizer with the chain's options (`ReconstructOptions`):
    token sequences for a condition (`sample_tokens`), decoded (`decode_programs`), and
    the candidates' steps after it (`candidates`, `fit_ranked`). Used by the reconstructor,
    the evaluation and its baselines.

    Each candidate compiles in an isolated child (`isolated.IsolatedWorker`) under
    `options.compile_timeout_s`; one that OpenCascade never finishes is an invalid candidate
    with a "time limit" reason, and the child is replaced. `compile_timeout_s=None`
    compiles in this process, with no limit.
    """

    def __init__(self, diffusion, tokenizer, options: ReconstructOptions | None = None):
        self.diffusion, self.tokenizer = diffusion, tokenizer
        self.options = options or ReconstructOptions()
        self._worker = None

    @classmethod
    def load(cls, run: str | Path, device: torch.device, options: ReconstructOptions | None = None
             ) -> tuple["CandidateSampler", dict]:
        """From the run's diffusion export and codebooks; also returns the export's metadata."""
        diffusion, tokenizer, meta = load_generator(run, device)
        return cls(diffusion, tokenizer, options), meta

    @property
    def steps(self) -> int:
        return self.options.steps

    @property
    def worker(self) -> IsolatedWorker | None:
        """The isolated child the candidates compile in (None: in this process)."""
        if self.options.compile_timeout_s is None:
            return None
        if self._worker is None:
            self._worker = process_worker()
        return self._worker

    def snap_settings(self, mm_per_unit: float | None = None, size_mm: float | None = None) -> SnapSettings | None:
        return snap_settings(self.options, mm_per_unit, size_mm)

    @torch.no_grad()
    def sample_tokens(self, cond: torch.Tensor | None, k: int, generator, steps: int | None = None) -> np.ndarray:
        """(k, L) int tokens. cond: (1, W) packed condition rows (`request_condition`, repeated
        for the k samples), (k, W), or None
        for the null condition. generator: one torch.Generator, or [(generator, rows), ...]
        giving each group of rows its own stream (several requests in one call)."""
        if k < 1:
            raise ConfigError("--candidates must be at least 1")
        if cond is not None and cond.shape[0] == 1:
            cond = cond.expand(k, -1)
        return self.diffusion.sample(k, cond=cond, steps=steps or self.options.steps,
                                     truncation=self.options.truncation, guidance_scale=self.options.guidance,
                                     generator=generator).cpu().numpy()

    def decode_programs(self, tokens: np.ndarray) -> tuple[list, list[str]]:
        """(k, L) tokens -> (k programs: CADProgram, or None where it did not decode; k
        reasons: "" or why not, in plain words)."""
        decoded = self.tokenizer.decode(tokens, name_prefix="candidate")
        programs = [None if isinstance(p, Exception) else p for p in decoded]
        reasons = [plain_reason(p, f"candidate {i}") if isinstance(p, Exception) else ""
                   for i, p in enumerate(decoded)]
        return programs, reasons

    def evaluate(self, index: int, tokens: list[int], program, target: np.ndarray | None, seed: int,
                 mm_per_unit: float | None = None, size_mm: float | None = None,
                 picture: list[PictureView] | None = None) -> Candidate:
        """compile_and_rank's step for one program (CADProgram, or the Exception that stood in
        its way), in the isolated child."""
        failed = isinstance(program, Exception)
        job = CandidateJob(index, tokens, None if failed else program,
                           plain_reason(program, f"candidate {index}") if failed else "", target, seed,
                           self.options.rank_points, self.snap_settings(mm_per_unit, size_mm),
                           picture=job_picture(self.options, picture, target), weights=self.options.picture_weights)
        return compile_isolated(self.worker, job, self.options.compile_timeout_s)

    def fit_one(self, cand: Candidate, target: np.ndarray, seed: int, snap: SnapSettings | None,
                settings: FitSettings | None = None, picture: list[PictureView] | None = None) -> Candidate:
        """fit_best's step for one valid candidate, in the isolated child."""
        job = FitJob(replace(cand, shape=None), target, seed, self.options.rank_points,
                     settings or fit_settings(self.options), snap, picture=job_picture(self.options, picture),
                     weights=self.options.picture_weights)
        return fit_isolated(self.worker, job, self.options.compile_timeout_s)

    rank = staticmethod(rank)

    def candidates(self, cond: torch.Tensor | None, k: int, generator: torch.Generator, seed: int,
                   target: np.ndarray | None = None, mm_per_unit: float | None = None,
                   size_mm: float | None = None, picture: list[PictureView] | None = None) -> list[Candidate]:
        """sample -> compile_and_rank -> fit_best for a condition row (1, W)
        (`request_condition`; or None: the null condition), ranked against `target` (N, 3)
        (and the picture's views) when given."""
        tokens = self.sample_tokens(cond, k, generator)
        programs, reasons = self.decode_programs(tokens)
        sampled = Sampled(tokens.tolist(), programs, reasons, np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
        ranked = self.compile_and_rank(sampled, target, seed, mm_per_unit, size_mm, picture)
        return self.fit_ranked(ranked, target, seed, mm_per_unit, size_mm, picture=picture)

    def compile_and_rank(self, sampled: "Sampled", target: np.ndarray | None, seed: int,
                         mm_per_unit: float | None = None, size_mm: float | None = None,
                         picture: list[PictureView] | None = None) -> list[Candidate]:
        """compile_and_rank in one process: each sampled program in the isolated child, in turn, then ranked."""
        jobs = candidate_jobs(sampled, target, seed, self.options, self.snap_settings(mm_per_unit, size_mm),
                              picture=picture)
        return rank([compile_isolated(self.worker, job, self.options.compile_timeout_s) for job in jobs])

    def fit_ranked(self, ranked: list[Candidate], target: np.ndarray | None, seed: int,
                   mm_per_unit: float | None = None, size_mm: float | None = None,
                   k: int | None = None, settings: FitSettings | None = None,
                   picture: list[PictureView] | None = None) -> list[Candidate]:
        """fit_best: the first k (default: the options' fit_candidates when fit is on) valid
        candidates fitted to the target, and all ranked again; unchanged without a target
        or with k = 0."""
        k = (self.options.fit_candidates if self.options.fit else 0) if k is None else k
        if not k or target is None:
            return ranked
        jobs = fit_jobs(ranked, k, target, seed, self.options, self.snap_settings(mm_per_unit, size_mm),
                        settings=settings, picture=picture)
        return apply_fits(ranked, [fit_isolated(self.worker, job, self.options.compile_timeout_s) for job in jobs])


@dataclass
class SampleRequest:
    cloud: np.ndarray                # (N, 3) float32, normalised
    k: int                           # candidates
    seed: int
    steps: int                       # reverse diffusion steps
    conditional: bool = True         # False: the null condition (a baseline), ranked the same way
    retrieved: int = 0               # training parts nearest by z_P added as candidates (a library needed)


@dataclass
class Sampled:
    tokens: list[list[int]]          # k token sequences
    programs: list                   # k CADProgram, or None where it did not decode
    reasons: list[str]               # k: "" or why it did not decode (plain words)
    refined: np.ndarray              # (M, 3) the resampled cloud UA-DGCNN embedded
    scores: np.ndarray               # (N,) importance of each input point (0 where the bootstrap left it out)
    retrieved: list[str] = field(default_factory=list)  # per candidate: "" generated, else the training id


@torch.no_grad()
def embed(align, cloud: np.ndarray, generator: torch.Generator) -> tuple[dict, np.ndarray]:
    """A normalised cloud (N, 3) -> (the UA-DGCNN outputs for a bootstrap of it, as in
    training: "z" (1, D) is z_P, "refined" (1, M, 3); the importance (N,) of each point, 0
    where the bootstrap left it out)."""
    device = next(align.parameters()).device
    points = torch.from_numpy(np.asarray(cloud, np.float32)).to(device)[None]
    out, idx = embed_points(align, points, generator)
    scores = np.zeros(len(cloud), np.float32)
    scores[idx[0].cpu().numpy()] = out["scores"][0].float().cpu().numpy()
    return out, scores


def request_condition(cfg, embedded: dict) -> torch.Tensor:
    """(1, cond_width): `embed`'s outputs for one cloud as the diffusion model's condition
    row (z_P, the resampled cloud as point tokens, or both: `pack_condition`)."""
    refined = embedded["refined"].float()
    if cfg.uses_points and refined.shape[1] < cfg.cond_points:
        # a cloud of fewer points than the bank's resamples (a sparse point file): its points
        # repeated in order, as farthest-point sampling repeats a short cloud
        refined = refined[:, torch.arange(cfg.cond_points, device=refined.device) % refined.shape[1]]
    return pack_condition(cfg, embedded["z"].float(), refined)


@torch.no_grad()
def sample(sampler: CandidateSampler, align, requests: list[SampleRequest],
           library: RetrievalLibrary | None = None) -> list[Sampled]:
    """sample: each request's cloud embedded (z_P and the resampled cloud, from a bootstrap
    drawn with the request's own seeded generator), then the candidates of every request with the same steps in one
    diffusion call, each request drawing from its own stream, so that a request gets the
    same candidates whatever it is batched with; decoded to programs. A request's
    `retrieved` nearest training parts of `library` follow its generated candidates
    (none without a library)."""
    device = next(align.parameters()).device
    embedded = []
    for r in requests:
        gen = torch.Generator(device=device).manual_seed(int(r.seed))
        embedded.append((gen, *embed(align, r.cloud, gen)))
    results: list[Sampled | None] = [None] * len(requests)
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(requests):
        groups.setdefault((int(r.steps), bool(r.conditional)), []).append(i)
    for (steps, conditional), rows in groups.items():
        cond = torch.cat([request_condition(sampler.diffusion.cfg, embedded[i][1]).expand(int(requests[i].k), -1)
                          for i in rows]) if conditional else None
        streams = [(embedded[i][0], int(requests[i].k)) for i in rows]
        tokens = sampler.sample_tokens(cond, sum(int(requests[i].k) for i in rows), streams, steps=steps)
        programs, reasons = sampler.decode_programs(tokens)
        at = 0
        for i in rows:
            k = int(requests[i].k)
            results[i] = Sampled(tokens[at:at + k].tolist(), programs[at:at + k], reasons[at:at + k],
                                 embedded[i][1]["refined"][0].float().cpu().numpy(), embedded[i][2], [""] * k)
            at += k
    for r, out, (_, emb, _) in zip(requests, results, embedded):
        if library is not None and r.retrieved > 0 and r.conditional:
            add_retrieved(out, library, emb["z"], r.retrieved)
    return results


def add_retrieved(sampled: Sampled, library: RetrievalLibrary, z: torch.Tensor, n: int) -> Sampled:
    """The n training parts of the library nearest z_P (1, D) appended to the sampled
    candidates, with no tokens (their programs are the training parts' own)."""
    for row, _ in library.nearest(z, n):
        model_id = library.ids[row]
        try:
            program, reason = program_from_deepcad(json.loads(library.programs[row]), name=f"retrieved_{model_id}"), ""
        except (ValueError, KeyError, TypeError) as e:
            program, reason = None, plain_reason(e, f"retrieved part {model_id}")
        sampled.tokens.append([])
        sampled.programs.append(program)
        sampled.reasons.append(reason)
        sampled.retrieved.append(model_id)
    return sampled


# --- compile_and_rank -------------------------------------------------------------------------

@dataclass
class CandidateJob:
    index: int                       # sampling order
    tokens: list[int]
    program: object                  # CADProgram, or None when it did not decode
    reason: str                      # why it did not decode ("" when it did)
    target: np.ndarray | None        # (N, 3) the cloud it is ranked against
    seed: int
    rank_points: int
    snap: SnapSettings | None        # None: not snapped
    preview: str | None = None       # a PNG path: a valid one's render (and its 3D view beside it)
    picture: list[PictureView] | None = None  # an image's views: the candidate is also scored by them
    weights: PictureWeights = PictureWeights()
    retrieved: str = ""              # the training part's id when retrieved, not generated


def candidate_jobs(sampled: Sampled, target: np.ndarray | None, seed: int, options: ReconstructOptions,
                   snap: SnapSettings | None, previews: list[str] | None = None,
                   picture: list[PictureView] | None = None) -> list[CandidateJob]:
    """One `CandidateJob` per sampled program (previews: a PNG path per candidate, or None;
    picture: the input's views, for an image)."""
    picture = job_picture(options, picture, target)
    retrieved = sampled.retrieved or [""] * len(sampled.tokens)
    return [CandidateJob(i, sampled.tokens[i], sampled.programs[i], sampled.reasons[i], target, seed,
                         options.rank_points, snap, previews[i] if previews else None, picture,
                         options.picture_weights, retrieved[i])
            for i in range(len(sampled.tokens))]


def job_picture(options: ReconstructOptions, picture: list[PictureView] | None,
                cloud: np.ndarray | None = None) -> list[PictureView] | None:
    """The views the candidates are measured against: none with the picture off, and, given
    the predicted cloud, with its camera in each when they are scored at it."""
    if not options.picture or not picture:
        return None
    return with_cloud_cameras(picture, cloud) if options.picture_cloud_camera and cloud is not None else picture


def _hang_hook(job: CandidateJob) -> None:
    if job.index == 0 and os.environ.get(HANG_SEED_ENV) == str(job.seed):
        time.sleep(10 ** 6)


def compile_candidate(job: CandidateJob) -> Candidate:
    """One candidate compiled, measured and snapped (`candidates.evaluate_candidate`), and
    scored by the picture for an image (`candidates.score_picture`); a valid one's render
    goes to job.preview."""
    _hang_hook(job)
    if job.program is None:
        return Candidate(0, job.index, job.tokens, False, job.reason)
    cand = evaluate_candidate(job.index, job.tokens, job.program, job.target, job.seed, job.rank_points, job.snap)
    cand = score_picture(cand, job.picture, job.weights)
    if cand.valid and job.preview:
        write_candidate_views(cand.solid(), job.target, job.preview)
    return cand


def _shapeless(step, job) -> Candidate:
    """A step's candidate without its shape (an OCC shape does not cross processes)."""
    cand = step(job)
    cand.shape = None
    return cand


def _isolated(worker: IsolatedWorker | None, step, job, timeout_s: float | None, failed) -> Candidate:
    """step(job) in the worker's child under the time limit (here when worker is None);
    failed(exception) is the candidate when the child hangs, crashes or raises."""
    if worker is None:
        return step(job)
    try:
        return worker.call(_shapeless, step, job, timeout=timeout_s)
    except Exception as e:  # the time limit, a crashed child, or a fault of ours in it
        return failed(e)


def compile_isolated(worker: IsolatedWorker | None, job: CandidateJob, timeout_s: float | None) -> Candidate:
    """compile_candidate in the worker's child under the time limit (in this process when
    worker is None); a hang or a crash is an invalid candidate with its reason, never a
    failed request."""
    cand = _isolated(worker, compile_candidate, job, timeout_s, lambda e: Candidate(
        0, job.index, job.tokens, False, plain_reason(e, f"candidate {job.index}"), program=job.program))
    cand.retrieved = job.retrieved
    return cand


# --- fit_best -----------------------------------------------------------------------------------

@dataclass
class FitJob:
    candidate: Candidate             # valid, without its shape
    target: np.ndarray               # (N, 3)
    seed: int
    rank_points: int
    settings: FitSettings
    snap: SnapSettings | None
    preview: str | None = None       # redrawn when the fitted program is kept
    picture: list[PictureView] | None = None  # an image's views: the fit also pulls the part onto them
    weights: PictureWeights = PictureWeights()


def fit_settings(options: ReconstructOptions) -> FitSettings:
    """The fit's settings under the options' time budget per candidate."""
    return replace(FitSettings(), time_budget_s=float(options.fit_budget_s))


def fit_jobs(ranked: list[Candidate], n: int, target: np.ndarray, seed: int, options: ReconstructOptions,
             snap: SnapSettings | None, previews: dict[int, str] | None = None,
             settings: FitSettings | None = None, picture: list[PictureView] | None = None) -> list[FitJob]:
    """A `FitJob` for each of the first n valid candidates of a ranked list (previews: a PNG
    path per sample index; picture: the input's views, for an image)."""
    settings = settings or fit_settings(options)
    return [FitJob(replace(c, shape=None), target, seed, options.rank_points, settings, snap,
                   (previews or {}).get(c.sample), job_picture(options, picture), options.picture_weights)
            for c in [c for c in ranked if c.valid][:n]]


def fit_one(job: FitJob) -> Candidate:
    """The candidate fitted to the target (and an image's picture: `candidates.fit_candidate`),
    or as it was; its preview redrawn when the fitted program is kept."""
    cand = fit_candidate(job.candidate, job.target, job.seed, job.rank_points, job.settings, job.snap, job.picture,
                         job.weights)
    if cand.fit["applied"] and job.preview:
        write_candidate_views(cand.solid(), job.target, job.preview)
    return cand


def fit_isolated(worker: IsolatedWorker | None, job: FitJob, timeout_s: float | None) -> Candidate:
    """fit_one in the worker's child under the time limit plus the fit's budget (here when
    worker is None); a hang or a crash leaves the candidate as it was, saying why."""
    def failed(e: Exception) -> Candidate:
        cand = replace(job.candidate)
        cand.fit = {"applied": False, "chamfer_before": cand.chamfer, "chamfer_after": None,
                    "reverted": plain_reason(e, f"fitting candidate {cand.sample}; kept as it was")}
        return cand
    return _isolated(worker, fit_one, job, None if timeout_s is None else timeout_s + job.settings.time_budget_s,
                     failed)


def apply_fits(ranked: list[Candidate], fitted: list[Candidate]) -> list[Candidate]:
    """The ranked list with each fitted candidate in place of its unfitted self, ranked again."""
    by_sample = {c.sample: c for c in fitted}
    return rank([by_sample.get(c.sample, c) for c in ranked])
