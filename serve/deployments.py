"""The chained deployments behind the ingress (serve/app.py):

    ImageToPoints  (S, S, 3) uint8 images -> (N, 3) coarse clouds, @serve.batch
    Sampler        cloud -> z_P (UA-DGCNN) -> k token sequences -> k programs, @serve.batch:
                   the candidates of several requests go through one diffusion call, each
                   request drawing from its own seeded stream (`VQDiffusion.sample`), so a
                   request gets the same candidates whatever it is batched with
    CompileRank    one candidate -> compiled, checked, Chamfer to the cloud, snapped
                   (`candidates.snap_candidate`, unless the request turned it off), preview; and
                   the best one's files. OpenCascade runs in a child process per replica,
                   killed and replaced when a part runs past its time limit

Each loads what it needs from the run folder through `img2cadseq.runs` / the pipeline.
"""
from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import torch
from ray import serve

from img2cadseq.cad.deepcad_json import program_to_deepcad
from img2cadseq.isolated import IsolatedWorker, WorkerCrashed, WorkerError, WorkerTimeout, failure_reason
from img2cadseq.models.image2points import predict_images
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.runs.stages import load_image2points


def _torch_threads(n: int) -> None:
    torch.set_num_threads(max(1, int(n)))


@serve.deployment
class ImageToPoints:
    def __init__(self, run: str, max_batch_size: int = 8, batch_wait_timeout_s: float = 0.02, torch_threads: int = 1):
        _torch_threads(torch_threads)
        self.model = load_image2points(run, "cpu", required=False)
        self.predict.set_max_batch_size(max(1, max_batch_size))
        self.predict.set_batch_wait_timeout_s(batch_wait_timeout_s)

    def config(self) -> dict | None:
        """The model's `ImageToPointsConfig` as a dict (None when the run has no image -> points model)."""
        return None if self.model is None else dataclasses.asdict(self.model.cfg)

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.02)
    async def predict(self, images: list[np.ndarray]) -> list[dict]:
        """Pictures (H, W, 3) uint8 -> {"cloud": (N, 3) float32 coarse cloud, "framing":
        what framing did (`Framing.to_dict`)} each."""
        clouds, framings = predict_images(self.model, images)
        return [{"cloud": c, "framing": f.to_dict()} for c, f in zip(clouds, framings)]


@serve.deployment
class Sampler:
    def __init__(self, run: str, steps: int = 20, truncation: float = 0.8, guidance: float = 1.0,
                 max_batch_size: int = 8, batch_wait_timeout_s: float = 0.05, torch_threads: int = 2):
        _torch_threads(torch_threads)
        self.rec = Reconstructor(run, device="cpu", steps=steps, truncation=truncation, guidance_scale=guidance,
                                 image2points=False)
        self.calls = 0
        self.sample.set_max_batch_size(max(1, max_batch_size))
        self.sample.set_batch_wait_timeout_s(batch_wait_timeout_s)

    def stats(self) -> dict:
        return {"sampler_calls": self.calls}

    @serve.batch(max_batch_size=8, batch_wait_timeout_s=0.05)
    async def sample(self, requests: list[dict]) -> list[dict]:
        """Each request: {"cloud" (N, 3) float32 normalised, "k", "seed", "steps"} ->
        {"tokens": k lists, "programs": k DeepCAD dicts (or {"error"}), "scores" (N,)}."""

        rec, out = self.rec, [None] * len(requests)
        embedded = []
        for r in requests:
            gen = torch.Generator().manual_seed(int(r["seed"]))
            z, idx = rec.embed(r["cloud"], gen)
            embedded.append((gen, z, rec.importance(r["cloud"], z, idx)))
        by_steps: dict[int, list[int]] = {}
        for i, r in enumerate(requests):
            by_steps.setdefault(int(r["steps"]), []).append(i)
        for steps, rows in by_steps.items():
            cond = torch.cat([embedded[i][1]["z"].float().expand(requests[i]["k"], -1) for i in rows])
            streams = [(embedded[i][0], int(requests[i]["k"])) for i in rows]
            tokens = rec.sampler.sample_tokens(cond, len(cond), streams, steps=steps)
            self.calls += 1
            programs = rec.sampler.decode(tokens)
            at = 0
            for i in rows:
                k = int(requests[i]["k"])
                progs = [_plain_program(p) for p in programs[at:at + k]]
                out[i] = {"tokens": tokens[at:at + k].tolist(), "programs": progs, "scores": embedded[i][2]}
                at += k
        return out


def _plain_program(program) -> dict:
    """A decoded program as DeepCAD JSON, or {"error": reason} when it did not decode or
    cannot be written (a degenerate curve: it would not compile either)."""
    if isinstance(program, Exception):
        return {"error": f"{type(program).__name__}: {program}"}
    try:
        return program_to_deepcad(program)
    except (ValueError, ArithmeticError) as e:
        return {"error": f"{type(e).__name__}: {e}"}


@serve.deployment
class CompileRank:
    def __init__(self, compile_timeout_s: float = 20.0, rank_points: int = 2048):
        self.timeout, self.rank_points = compile_timeout_s, rank_points
        # every import up front, so that no part's time limit pays for cadquery's or VTK's
        self.worker = IsolatedWorker(preload=("serve.work", "img2cadseq.pipeline", "img2cadseq.cad.kernel",
                                              "img2cadseq.eval.metrics", "img2cadseq.pipeline.compile_check",
                                              "img2cadseq.geometry.render", "img2cadseq.pipeline.unconditional", "trimesh"))
        self.worker.warm_up()

    async def _call(self, target: str, job: dict, extra_s: float = 0.0):
        return await asyncio.to_thread(self.worker.call, target, job, timeout=self.timeout + extra_s)

    async def evaluate(self, job: dict) -> dict:
        """One candidate (see `serve.work.evaluate`); a hang or a crash is an invalid
        candidate with reason Timeout / WorkerCrashed, never a failed request."""
        job = {**job, "rank_points": self.rank_points}
        try:
            return await self._call("serve.work:evaluate", job)
        except (WorkerTimeout, WorkerCrashed, WorkerError) as e:
            reason = failure_reason(e)
        return {"sample": job["index"], "valid": False, "reason": reason, "chamfer": None, "faces": 0, "snap": None}

    async def fit(self, job: dict) -> dict:
        """One valid candidate fitted to the cloud (see `serve.work.fit`), under the time
        limit plus the fit's budget; a hang or a crash leaves it as it was."""
        job = {**job, "rank_points": self.rank_points}
        try:
            return await self._call("serve.work:fit", job, extra_s=job["budget_s"])
        except (WorkerTimeout, WorkerCrashed, WorkerError) as e:
            return {"fit": {"applied": False, "chamfer_before": job["chamfer"], "chamfer_after": None,
                            "reverted": failure_reason(e)[:300]}}

    async def export(self, job: dict) -> dict:
        """The best candidate's files (see `serve.work.export`); {"error"} when it fails."""
        try:
            return await self._call("serve.work:export", job)
        except (WorkerTimeout, WorkerCrashed) as e:
            return {"error": f"{type(e).__name__}: {e}"}
        except WorkerError as e:
            return {"error": f"{e.type_name}: {e}"}

    async def edit(self, job: dict) -> dict:
        """A result's part with new values of its variables (see `serve.work.edit`); {"error"}
        naming the variables when they make no valid solid or the compile passes the time limit."""
        try:
            return await self._call("serve.work:edit", job)
        except (WorkerTimeout, WorkerCrashed) as e:
            names = ", ".join(f"{k} = {v:g}" for k, v in job["values"].items())
            return {"error": f"{names}: the part did not compile ({failure_reason(e)[:200]})"}
        except WorkerError as e:
            return {"error": f"{e.type_name}: {' '.join(str(e).split())[:300]}"}

    def __del__(self):
        self.worker.close()
