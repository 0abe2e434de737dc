"""`img2cadseq train vqvae|tokens|image2points|align|diffusion` and `img2cadseq generate`,
also behind jobs/train_*.py and jobs/encode_tokens.py.

A stage config is built from a profile (`--profile paper|cpu|tiny`; default `paper`
when CUDA is present, `cpu` otherwise), then a config file (`--config`, JSON or YAML
with the stage config's nested keys), then the options given on the command line.
"""
from __future__ import annotations

import argparse

import torch

from img2cadseq.commands.common import GROUP_HELP
from img2cadseq.config import ConfigError, read_config_file
from img2cadseq.encoding.flat import ENCODINGS
from img2cadseq.models.diffusion import COND_LAYOUTS
from img2cadseq.pipeline.unconditional import MAX_DRAWS_PER_PART, generate
from img2cadseq.runs.layout import resolve_run
from img2cadseq.train.align_stage import train_alignment
from img2cadseq.train.condition_bank import build_condition_bank
from img2cadseq.train.config import (
    PLACEMENT_STRATEGIES,
    PROFILES,
    align_profile,
    apply_overrides,
    diffusion_profile,
    image2points_profile,
    vqvae_profile,
)
from img2cadseq.train.diffusion_stage import train_diffusion
from img2cadseq.train.image2points_stage import train_image2points
from img2cadseq.train.tokens_stage import encode_tokens, evaluate_autoencoding, parse_max_len
from img2cadseq.train.vqvae_stage import refit_residuals, train_vqvae

LEVELS = ("eb", "sp", "cc")


def _default_profile() -> str:
    return "paper" if torch.cuda.is_available() else "cpu"


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run folder (e.g. runs/demo); stages write under it")
    p.add_argument("--profile", choices=PROFILES, help="paper | cpu | tiny (default: paper with CUDA, else cpu)")
    p.add_argument("--config", help="JSON or YAML file with the stage config's keys")
    p.add_argument("--max-steps", type=int, help="stop after this many optimiser steps")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int, help="per worker and micro-batch")
    p.add_argument("--accumulate", type=int, help="micro-batches per optimiser step (global batch = "
                                                  "batch size x workers x accumulate)")
    p.add_argument("--lr", type=float)
    p.add_argument("--checkpoint-every", type=int, help="steps between checkpoints")
    p.add_argument("--workers", type=int, help="Ray Train workers (DDP ranks)")
    p.add_argument("--cpus-per-worker", type=float)
    p.add_argument("--max-failures", type=int, help="worker-group restarts from the last checkpoint")
    p.add_argument("--storage", help="root for Ray Train's checkpoints: an s3:// URI or a path every node mounts "
                                     "(default: $IMG2CADSEQ_STORAGE, else <run>/<stage>/ray)")
    p.add_argument("--placement-strategy", choices=PLACEMENT_STRATEGIES,
                   help="the worker group's placement: PACK (default: fewest nodes) or SPREAD (one worker a node)")
    device = p.add_mutually_exclusive_group()
    device.add_argument("--gpu", dest="use_gpu", action="store_true", default=None, help="one GPU per worker")
    device.add_argument("--cpu", dest="use_gpu", action="store_false", help="CPU workers (gloo)")


def _overrides(args) -> dict:
    sched = {k: getattr(args, a) for k, a in (("max_steps", "max_steps"), ("epochs", "epochs"),
                                              ("batch_size", "batch_size"), ("lr", "lr"),
                                              ("checkpoint_every", "checkpoint_every"), ("accumulate", "accumulate"))}
    res = {k: getattr(args, a) for k, a in (("num_workers", "workers"), ("cpus_per_worker", "cpus_per_worker"),
                                            ("max_failures", "max_failures"), ("use_gpu", "use_gpu"),
                                            ("storage_path", "storage"), ("placement_strategy", "placement_strategy"))}
    out = {"schedule": {k: v for k, v in sched.items() if v is not None},
           "resources": {k: v for k, v in res.items() if v is not None}, "run": args.run}
    if getattr(args, "data", None):
        out["data"] = args.data
    return out


def _file_overrides(args) -> dict:
    if not args.config:
        return {}
    data = read_config_file(args.config)
    if not isinstance(data, dict):
        raise ConfigError(f"{args.config}: expected a mapping at the top level")
    return data


def run_vqvae(args) -> int:
    levels = LEVELS if args.level == "all" else (args.level,)
    profile = args.profile or _default_profile()
    extra = {"encoding": args.encoding} if args.encoding else {}
    cfgs = []
    for level in levels:
        cfg = vqvae_profile(profile, level)
        cfg = apply_overrides(cfg, _file_overrides(args), args.config or "config")
        cfgs.append(apply_overrides(cfg, {**_overrides(args), **extra, "level": level}))
    if args.refit_residuals:
        refit_residuals(cfgs)
    else:
        train_vqvae(cfgs)
    if args.level == "all":
        evaluate_autoencoding(args.run, args.data)
        encode_tokens(args.run, args.data)
    return 0


def run_diffusion(args) -> int:
    cfg = diffusion_profile(args.profile or _default_profile())
    cfg = apply_overrides(cfg, _file_overrides(args), args.config or "config")
    extra = {"condition": args.condition} if args.condition else {}
    if args.cond_layout:
        extra["model"] = {"cond_layout": args.cond_layout}
    train_diffusion(apply_overrides(cfg, {**_overrides(args), **extra}))
    return 0


def run_image2points(args) -> int:
    cfg = image2points_profile(args.profile or _default_profile(), args.mode)
    cfg = apply_overrides(cfg, _file_overrides(args), args.config or "config")
    extra = {"base_checkpoint": args.base_checkpoint} if args.base_checkpoint else {}
    train_image2points(apply_overrides(cfg, {**_overrides(args), **extra}))
    return 0


def run_align(args) -> int:
    cfg = align_profile(args.profile or _default_profile())
    cfg = apply_overrides(cfg, _file_overrides(args), args.config or "config")
    point = {k: v for k, v in (("lam", args.lam), ("beta", args.beta)) if v is not None}
    seq = {"init_temperature": args.temperature} if args.temperature is not None else {}
    cfg = apply_overrides(cfg, {**_overrides(args), "point": point, "sequence": seq})
    if not args.bank_only:
        train_alignment(cfg)
    build_condition_bank(cfg.run, cfg.data, draws=cfg.bank_draws, resources=cfg.bank)
    return 0


def _max_len(text: str) -> int | str:
    try:
        return parse_max_len(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def run_tokens(args) -> int:
    encode_tokens(args.run, args.data, max_len=args.max_len)
    if args.evaluate:
        evaluate_autoencoding(args.run, args.data)
    return 0


def run_generate(args) -> int:
    """0 when the n parts asked for were made (valid ones, unless --raw), 1 when the draws ran out first."""
    summary = generate(resolve_run(args.checkpoint), args.n, args.output, steps=args.steps,
                       truncation=args.truncation, seed=args.seed, batch_size=args.batch_size,
                       valid_only=not args.raw)
    return 0 if args.raw or summary["valid"] >= args.n else 1


def register(top) -> None:
    train = top.add_parser("train", help=GROUP_HELP["train"]).add_subparsers(dest="command", required=True)
    p = train.add_parser("vqvae", help="the three codebooks (then tokens and the autoencoding check with --level all)")
    p.add_argument("--level", choices=(*LEVELS, "all"), default="all")
    p.add_argument("--data", required=True, help="prepared data folder")
    p.add_argument("--encoding", choices=tuple(ENCODINGS),
                   help="hierarchical (default: the paper's) | flat (the ablation's HNC-CAD-like encoding)")
    p.add_argument("--refit-residuals", action="store_true",
                   help="keep the run's trained VQ-VAEs and refit only their residual codebooks (seconds)")
    add_common_arguments(p)
    p.set_defaults(func=run_vqvae)
    p = train.add_parser("diffusion", help="the VQ-Diffusion model on <run>/tokens (conditioned on z_P "
                                           "once <run>/align has a condition bank)")
    p.add_argument("--data", help="prepared data folder (only to encode tokens when <run>/tokens is missing)")
    p.add_argument("--condition", choices=("auto", "points", "none"),
                   help="auto (default): points when <run>/align/condition_bank.npz exists")
    p.add_argument("--cond-layout", choices=COND_LAYOUTS,
                   help="what of the bank conditions the model: z (z_P, the paper's), points (the "
                        "UA-DGCNN's resampled cloud as point tokens) or points+z (default: the profile's)")
    add_common_arguments(p)
    p.set_defaults(func=run_diffusion)
    p = train.add_parser("image2points", help="image -> coarse points: the base model, or LoRA on its q/v")
    p.add_argument("--mode", choices=("base", "lora"), default="base")
    p.add_argument("--base-checkpoint", help="lora: the base model (default <run>/image2points_base/model.pt)")
    p.add_argument("--data", required=True, help="prepared data folder with renders")
    add_common_arguments(p)
    p.set_defaults(func=run_image2points)
    p = train.add_parser("align", help="UA-DGCNN + contrastive alignment with the token sequences, "
                                       "then the condition bank for the diffusion model")
    p.add_argument("--data", required=True, help="prepared data folder")
    p.add_argument("--lam", type=float, help="resampling lambda (saliency share)")
    p.add_argument("--beta", type=float, help="resampling beta (saliency temperature)")
    p.add_argument("--temperature", type=float, help="initial InfoNCE temperature (learnable)")
    p.add_argument("--bank-only", action="store_true",
                   help="keep the run's trained alignment model and rebuild only its condition bank")
    add_common_arguments(p)
    p.set_defaults(func=run_align)
    p = train.add_parser("tokens", help="encode a prepared dataset with the run's codebooks")
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--evaluate", action="store_true", help="also measure held-out autoencoding (compile rate)")
    p.add_argument("--max-len", type=_max_len, default=0,
                   help="leave out of the tokens the programs longer than this many tokens (0: none; auto: "
                        "the 99th percentile); the diffusion model's cost grows with the longest sequence")
    p.set_defaults(func=run_tokens)

    p = top.add_parser("generate", help=GROUP_HELP["generate"])
    p.add_argument("--checkpoint", help="run folder, e.g. runs/demo (default: the model shipped in "
                                         "img2cadseq/pretrained/cpu)")
    p.add_argument("--n", type=int, default=16)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--steps", type=int, help="sampling steps (default: the training steps, 100)")
    p.add_argument("--truncation", type=float, default=0.8,
                   help="keep the most probable tokens up to this probability mass (default 0.8; 1 = none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--raw", action="store_true",
                   help="write the n draws as they came, invalid ones too, unsnapped (default: draw until n are "
                        f"valid solids, at most {MAX_DRAWS_PER_PART} draws a part, each snapped as reconstruct "
                        "snaps; the summary says how many it drew)")
    p.set_defaults(func=run_generate)
