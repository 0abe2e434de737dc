"""The deployments behind the ingress (serve/app.py), each hosting steps of the one chain
(`img2cadseq.pipeline.chain`); none of them chains anything:

    PredictClouds  prepare_cloud's model half: pictures -> predicted clouds
                   (`chain.predict_clouds`), @serve.batch
    Sampler        sample: clouds -> z_P -> k token sequences -> k programs
                   (`chain.sample`), @serve.batch: the candidates of several requests go
                   through one diffusion call, each request drawing from its own seeded
                   stream, so a request gets the same candidates whatever it is batched with
    CompileRank    compile_and_rank's and fit_best's per-candidate steps
                   (`chain.compile_isolated`, `chain.fit_isolated`) and write_result
                   (`outputs.write_result`), in a child process per replica that is killed
                   and replaced when a part runs past its time limit; and a result's edit

Each loads what it needs from the run folder through `img2cadseq.runs` / the pipeline.
"""
from __future__ import annotations

import asyncio
import dataclasses

import torch
from ray import serve

from img2cadseq.isolated import IsolatedWorker
from img2cadseq.pipeline.candidates import Candidate
from img2cadseq.pipeline.chain import (CandidateJob, FitJob, Sampled, SampleRequest, compile_isolated, fit_isolated,
                                       predict_clouds, sample)
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.outputs import write_result
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.reasons import plain_reason
from img2cadseq.runs.stages import load_image2points
from serve import work

# writing a result compiles the best part again, tessellates and renders it: a few times a
# compile at most, so twice the compile limit is only ever a hang
WRITE_TIMEOUT_FACTOR = 2.0


def _torch_threads(n: int) -> None:
    torch.set_num_threads(max(1, int(n)))


@serve.deployment
class PredictClouds:
    def __init__(self, run: str, max_batch_size: int = 8, batch_wait_timeout_s: float = 0.02, torch_threads: int = 1):
        _torch_threads(torch_threads)
        self.model = load_image2points(run, "cpu", required=False)
        self.predict.set_max_batch_size(max(1, max_batch_size))
        self.predict.set_batch_wait_timeout_s(batch_wait_timeout_s)

    def config(self) -> dict | None:
        """The model's `ImageToPointsConfig` as a dict (None when the run has no image -> points model)."""
        return None if self.model is None else dataclasses.asdict(self.model.cfg)

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.02)
    async def predict(self, images: list) -> list[tuple]:
        """Pictures (H, W, 3) uint8 -> ((N, 3) float32 cloud, how it was framed) each."""
        return predict_clouds(self.model, images)


@serve.deployment
class Sampler:
    def __init__(self, run: str, options: dict, max_batch_size: int = 8, batch_wait_timeout_s: float = 0.05,
                 torch_threads: int = 2):
        _torch_threads(torch_threads)
        self.rec = Reconstructor(run, ReconstructOptions(**options), device="cpu", image2points=False)
        self.calls = 0
        self.sample.set_max_batch_size(max(1, max_batch_size))
        self.sample.set_batch_wait_timeout_s(batch_wait_timeout_s)

    def stats(self) -> dict:
        return {"sampler_calls": self.calls}

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.05)
    async def sample(self, requests: list[SampleRequest]) -> list[Sampled]:
        self.calls += 1
        return sample(self.rec.sampler, self.rec.align, requests, self.rec.library)


@serve.deployment
class CompileRank:
    def __init__(self, compile_timeout_s: float = 20.0):
        self.timeout = compile_timeout_s
        # every import up front, so that no part's time limit pays for cadquery's or VTK's
        self.worker = IsolatedWorker(preload=("img2cadseq.pipeline.chain", "img2cadseq.pipeline.outputs",
                                              "img2cadseq.cad.kernel", "img2cadseq.geometry.render", "serve.work",
                                              "trimesh"))
        self.worker.warm_up()

    async def compile(self, job: CandidateJob) -> Candidate:
        """One candidate (`chain.compile_isolated`): a hang or a crash is an invalid
        candidate with its reason, never a failed request."""
        return await asyncio.to_thread(compile_isolated, self.worker, job, self.timeout)

    async def fit(self, job: FitJob) -> Candidate:
        """One valid candidate fitted (`chain.fit_isolated`); a hang or a crash leaves it as it was."""
        return await asyncio.to_thread(fit_isolated, self.worker, job, self.timeout)

    async def write_result(self, rec, base: str, size_mm: float | None, previews: dict) -> dict:
        """The result's files (`outputs.write_result`) -> its report, or {"error": reason}."""
        try:
            return await asyncio.to_thread(self.worker.call, write_result, rec, base, size_mm, False, previews,
                                           timeout=WRITE_TIMEOUT_FACTOR * self.timeout)
        except Exception as e:  # the time limit, a crashed child, or a fault of ours in it
            return {"error": plain_reason(e, "writing the result's files", "retry; the candidates are in the report")}

    async def edit(self, job: dict) -> dict:
        """A result's part with new values of its variables (`serve.work.edit`); {"error"}
        naming the variables when they make no valid solid or the compile passes the time limit."""
        names = ", ".join(f"{k} = {v:g}" for k, v in job["values"].items())
        try:
            return await asyncio.to_thread(self.worker.call, work.edit, job, timeout=WRITE_TIMEOUT_FACTOR * self.timeout)
        except Exception as e:  # the time limit, a crashed child, or a fault of ours in it
            return {"error": f"{names}: the part did not compile ({plain_reason(e)}); try other values"}

    def __del__(self):
        self.worker.close()
