"""`img2cadseq sweep` (= `python jobs/sweep.py`): see `sweep.driver`."""
from __future__ import annotations

from img2cadseq.commands.common import GROUP_HELP
from img2cadseq.sweep.driver import SweepRequest, run_sweep
from img2cadseq.sweep.outputs import OBJECTIVES
from img2cadseq.sweep.space import STAGES
from img2cadseq.train.config import PROFILES


def register(top) -> None:
    p = top.add_parser("sweep", help=GROUP_HELP["sweep"])
    p.add_argument("--run", required=True, help="a trained run folder (its codebooks, tokens, diffusion model)")
    p.add_argument("--data", required=True, help="its prepared data folder")
    p.add_argument("--num-samples", type=int, default=8, help="trials (times each grid value; default 8)")
    p.add_argument("--stage", choices=STAGES, default="align",
                   help="align (default): train a trial per sample | sampler: inference only")
    p.add_argument("--profile", choices=PROFILES, default="",
                   help="training profile of the trials (default: the run's own, from its run.json; else cpu)")
    p.add_argument("--max-steps", type=int, default=0, help="optimiser steps per training trial (default: the profile's)")
    p.add_argument("--config", help="JSON/YAML over the defaults (img2cadseq/sweep/default.yaml): ranges and settings")
    p.add_argument("--name", default="", help="the sweep's folder under RUN/sweep (default: the stage)")
    p.add_argument("--objective", choices=tuple(OBJECTIVES), default="chamfer",
                   help="what ranks the trials: chamfer (default; held-out, point-conditioned) | retrieval")
    p.add_argument("--resume", action="store_true", help="finish a stopped sweep (the trials that completed stay)")
    p.set_defaults(func=run_sweep_command)


def run_sweep_command(args) -> int:
    summary = run_sweep(SweepRequest(run=args.run, data=args.data, num_samples=args.num_samples, stage=args.stage,
                                     profile=args.profile, max_steps=args.max_steps, config=args.config,
                                     name=args.name, objective=args.objective, resume=args.resume))
    if summary["unfinished"]:
        return 130  # interrupted (Ctrl-C): --resume finishes it
    return 0 if summary["best"] is not None else 1
