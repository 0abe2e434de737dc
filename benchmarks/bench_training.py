"""Training throughput per stage (samples/s and FLOPs per sample), and the DDP scaling
from 1 to 2 Ray Train workers, in one run: the measured inputs of docs/paper-scale-plan.md.

    python benchmarks/bench_training.py [--profiles cpu,paper] [--steps 3] [--batch 8]
        [--scaling RUN] [--scaling-steps 60] [--json FILE]

Per stage and profile (`train.config`'s model sizes), in this process, on CUDA when
present (bf16 autocast) or on the CPU (float32, all its threads): `--steps` timed
optimiser steps (forward, backward, AdamW) after one warm-up step, on a batch of
`--batch` samples of the stage's real input shapes: VQ-VAE rows of generated programs
(the paper's 128 positions), 224 px images and 4,096-point targets, 4,096-point clouds
bootstrapped to 2,048, token sequences of the run's length. FLOPs per sample are counted
by torch's FlopCounterMode over one forward + backward (matmuls and convolutions; the
k-NN search and gathers of the DGCNN are not FLOPs it counts, so its figure is a floor).

--scaling RUN: the diffusion and alignment stages of RUN (its tokens, condition bank,
data) on real Ray Train, `cpu` profile, 1 worker x 2 CPUs against 2 workers x 1 CPU,
same per-worker batch; samples/s is the stage's own steady figure (metrics.csv's last
row). Run on an idle machine.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from img2cadseq.cad.normalize import normalize
from img2cadseq.encoding.hierarchy import encode_program
from img2cadseq.encoding.tokens import TokenLayout
from img2cadseq.models.alignment import AlignmentModel
from img2cadseq.models.diffusion import VQDiffusion, pack_condition
from img2cadseq.models.image2points import ImageToPoints, point_loss
from img2cadseq.models.level_sequences import LevelDataset, collate_level, fit_codec
from img2cadseq.models.vqvae import LevelVQVAE, vqvae_loss
from img2cadseq.ray_session import ray_session
from img2cadseq.runs.layout import SHIPPED_RUN
from img2cadseq.synth.families import generate_part
from img2cadseq.train.align_stage import train_alignment
from img2cadseq.train.common import autocast
from img2cadseq.train.config import (
    CODEBOOK_SIZES,
    align_profile,
    apply_overrides,
    diffusion_profile,
    image2points_profile,
    vqvae_profile,
)
from img2cadseq.train.diffusion_stage import train_diffusion

STAGES = ("vqvae_cc", "image2points", "align", "diffusion")


def _device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _seq_len(default: int = 86) -> int:
    """The token length of the shipped run (86 on the cpu run's data), else `default`."""
    path = Path(SHIPPED_RUN) / "tokens" / "layout.json"
    return json.loads(path.read_text())["layout"]["seq_len"] if path.is_file() else default


def vqvae_case(profile: str, batch: int, device):
    programs = []
    for i in range(batch):
        f = encode_program(normalize(generate_part(i, 0))[0])
        programs.append({"eb": f.eb, "sp": f.sp, "sp_block": f.sp_block, "cc": f.cc, "cc_loop": f.cc_loop})
    cfg = vqvae_profile(profile, "cc").model
    codec = fit_codec("cc", programs)
    ds = LevelDataset("cc", programs, codec, cfg.max_len)
    b = {k: v.to(device) for k, v in collate_level([ds[i] for i in range(batch)]).items()}
    model = LevelVQVAE(cfg).to(device)

    def loss():
        out = model(b["x"], b["mask"], b["groups"])
        return vqvae_loss(model, out, b["cont"], b["cls"], b["mask"], codec, b["circle"])["loss"]
    return model, loss


def image2points_case(profile: str, batch: int, device):
    cfg = image2points_profile(profile, "base")
    model = ImageToPoints(cfg.model).to(device)
    image = torch.rand(batch, 3, cfg.model.image_size, cfg.model.image_size, device=device)
    gt = torch.rand(batch, cfg.target_points, 3, device=device)
    return model, lambda: point_loss(model(image).float(), gt)


def align_case(profile: str, batch: int, device):
    cfg = align_profile(profile)
    L = _seq_len()
    seq = dataclasses.replace(cfg.sequence, vocab_size=_vocab(profile), seq_len=L, embed_dim=cfg.point.out_dim)
    model = AlignmentModel(cfg.point, seq, cfg.importance_weight, cfg.jitter).to(device)
    tokens = _tokens(batch, L, seq.vocab_size, device)
    points, sharp = torch.rand(batch, 4096, 3, device=device), torch.rand(batch, 4096, device=device)
    return model, lambda: model(tokens, points, sharp)["loss"]


def diffusion_case(profile: str, batch: int, device, layout: str = "z"):
    """The denoiser conditioned as `layout` says (z_P, the UA-DGCNN's resampled cloud as
    point tokens, or both: `models.diffusion.pack_condition`)."""
    cfg = diffusion_profile(profile)
    L = _seq_len()
    point = align_profile(profile).point
    model_cfg = dataclasses.replace(cfg.model, vocab_size=_vocab(profile), seq_len=L, cond_dim=point.out_dim,
                                    cond_layout=layout, cond_points=point.n_out if layout != "z" else 0)
    model = VQDiffusion(model_cfg).to(device)
    x0 = _tokens(batch, L, _vocab(profile), device)
    cond = pack_condition(model_cfg, torch.randn(batch, point.out_dim, device=device),
                          torch.rand(batch, point.n_out, 3, device=device) - 0.5)
    return model, lambda: model.training_loss(x0, cond)["loss"]


def _vocab(profile: str) -> int:
    k = CODEBOOK_SIZES[profile]
    return TokenLayout(eb_size=k["eb"], sp_size=k["sp"], cc_size=k["cc"], seq_len=1).vocab_size


def _tokens(batch: int, L: int, vocab: int, device) -> torch.Tensor:
    t = torch.randint(2, vocab, (batch, L), device=device)
    t[:, L * 2 // 3] = 1  # END, then PAD
    t[:, L * 2 // 3 + 1:] = 0
    return t


CASES = {"vqvae_cc": vqvae_case, "image2points": image2points_case, "align": align_case, "diffusion": diffusion_case,
         # the other condition layouts (not in the default --stages)
         "diffusion_points": functools.partial(diffusion_case, layout="points"),
         "diffusion_points+z": functools.partial(diffusion_case, layout="points+z")}


def flops_per_sample(model, loss, batch: int) -> float:
    counter = FlopCounterMode(display=False)
    with counter:
        loss().backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops() / batch


def time_stage(stage: str, profile: str, batch: int, steps: int, device) -> dict:
    torch.manual_seed(0)
    model, loss = CASES[stage](profile, batch, device)
    model.train()
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    amp = device.type == "cuda"

    def step():
        opt.zero_grad(set_to_none=True)
        with autocast(device, amp):
            value = loss()
        value.backward()
        opt.step()

    step()  # warm-up: allocations, kernels
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    flops = flops_per_sample(model, loss, batch)
    return {"stage": stage, "profile": profile, "device": str(device), "batch": batch, "steps": steps,
            "params": params, "samples_per_s": round(batch * steps / seconds, 3),
            "gflops_per_sample": round(flops / 1e9, 3),
            "achieved_gflops_per_s": round(flops * batch * steps / seconds / 1e9, 1)}


# --- projection to the paper's sizes on 8xA100 (not measured) -----------------------------

A100_BF16_FLOPS = 312e12   # dense peak per GPU
DEEPCAD_TRAIN = 161_240    # DeepCAD's training split: the VQ-VAEs and the alignment train on it
CAD220K = 220_000          # the image -> points fine-tuning set (4 rendered views a model)
# assumed model FLOP utilisation: transformers reach 0.3-0.4 of peak at these widths; the
# DGCNN's k-NN graphs and gathers are memory-bound, so far less (and its FLOPs are a floor)
ASSUMED_MFU = {"vqvae_cc": 0.35, "image2points": 0.35, "align": 0.10, "diffusion": 0.35}
# samples each stage trains on at the paper's schedule (section 4.2; train.config `paper`)
PAPER_SAMPLES = {"vqvae_cc": 3 * 200 * DEEPCAD_TRAIN,      # three levels, 200 epochs (each level priced as CC)
                 "image2points": 100 * CAD220K,            # our profile's 100 epochs (the paper gives none)
                 "align": 300 * DEEPCAD_TRAIN,             # 300 epochs, global batch 512
                 "diffusion": 50_000 * 2048}               # 50,000 iterations x global batch 2,048


def project(rows: list[dict], gpus: int = 8) -> list[dict]:
    """Hours per stage on `gpus` A100s at the paper's sizes, from the measured FLOPs per
    sample of the `paper` profile and ASSUMED_MFU; beside it the hours this machine's
    measured samples/s would take."""
    out = []
    for r in rows:
        if r["profile"] != "paper" or r["stage"] not in PAPER_SAMPLES:
            continue
        samples = PAPER_SAMPLES[r["stage"]]
        gpu_s = samples * r["gflops_per_sample"] * 1e9 / (gpus * A100_BF16_FLOPS * ASSUMED_MFU[r["stage"]])
        out.append({"stage": r["stage"], "samples": samples, "gflops_per_sample": r["gflops_per_sample"],
                    "assumed_mfu": ASSUMED_MFU[r["stage"]], f"projected_hours_{gpus}xA100": round(gpu_s / 3600, 1),
                    "hours_at_measured_rate_here": round(samples / r["samples_per_s"] / 3600)})
    return out


# --- DDP scaling on Ray Train ------------------------------------------------------------

def _scaling_run(src: Path, stage: str, workers: int, cpus: float, steps: int, tmp: Path) -> float:
    run = tmp / f"{stage}_{workers}w"
    (run / "tokens").mkdir(parents=True)
    for name in ("tokens.npz", "layout.json"):
        shutil.copy(src / "tokens" / name, run / "tokens" / name)
    overrides = {"run": str(run), "schedule": {"max_steps": steps, "checkpoint_every": steps, "log_every": steps},
                 "resources": {"num_workers": workers, "cpus_per_worker": cpus, "use_gpu": False}}
    if stage == "diffusion":
        (run / "align").mkdir()
        shutil.copy(src / "align" / "condition_bank.npz", run / "align" / "condition_bank.npz")
        metrics = train_diffusion(apply_overrides(diffusion_profile("cpu"), overrides), log=lambda *a: None)
    else:
        overrides["data"] = json.loads((src / "run.json").read_text()).get("data", str(src / "data"))
        metrics = train_alignment(apply_overrides(align_profile("cpu"), overrides), log=lambda *a: None)
    return float(metrics["samples_per_s"])


def scaling(src: Path, steps: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as d, ray_session(num_cpus=2, dashboard=True):
        for stage in ("diffusion", "align"):
            one = _scaling_run(src, stage, 1, 2.0, steps, Path(d))
            two = _scaling_run(src, stage, 2, 1.0, steps, Path(d))
            rows.append({"stage": stage, "steps": steps, "1x2cpu_samples_per_s": round(one, 2),
                         "2x1cpu_samples_per_s": round(two, 2), "speedup": round(two / one, 3)})
            print(f"scaling {stage}: 1 worker x 2 CPUs {one:.1f} samples/s, 2 workers x 1 CPU {two:.1f}: "
                  f"{two / one:.2f}x", flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profiles", default="cpu,paper")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--scaling", help="a trained run folder (tokens, align/condition_bank.npz, run.json)")
    p.add_argument("--scaling-steps", type=int, default=60)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    device = _device()
    torch.set_num_threads(os.cpu_count() or 1)
    out = {"device": torch.cuda.get_device_name() if device.type == "cuda" else f"cpu x{os.cpu_count()}",
           "torch": torch.__version__, "stages": [], "scaling": []}
    for profile in args.profiles.split(","):
        for stage in args.stages.split(","):
            row = time_stage(stage, profile, args.batch, args.steps, device)
            out["stages"].append(row)
            print(json.dumps(row), flush=True)
    out["projection"] = project(out["stages"])
    for row in out["projection"]:
        print("projected:", json.dumps(row), flush=True)
    if args.scaling:
        out["scaling"] = scaling(Path(args.scaling), args.scaling_steps)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
