"""`img2cadseq evaluate` / `python jobs/evaluate.py`: a trained run on its held-out split."""
from __future__ import annotations

import argparse

from img2cadseq.commands.common import GROUP_HELP
from img2cadseq.config import ConfigError
from img2cadseq.eval.baselines import BASELINES, is_trained
from img2cadseq.eval.dataset import EVAL_SPLITS
from img2cadseq.eval.evaluate import SETTINGS
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.runs.layout import RunLayout
from img2cadseq.train.baselines import train_baselines


def register(top) -> None:
    p = top.add_parser("evaluate", help=GROUP_HELP["evaluate"])
    p.add_argument("--run", required=True, help="a trained run folder (jobs/run_all.py makes one)")
    p.add_argument("--data", help="the prepared data (default RUN/data)")
    p.add_argument("--setting", default="all",
                   help=f"all (default), or one or more of {', '.join(SETTINGS)}, comma-separated")
    p.add_argument("--split", default="auto", choices=EVAL_SPLITS,
                   help="models evaluated: auto (test, else val, else train), one split, heldout (val + test) or all")
    p.add_argument("-o", "--output", help="output folder (default RUN/eval)")
    p.add_argument("--candidates", type=int, default=8, help="samples per input, best kept (default 8)")
    p.add_argument("--samples", type=int, default=0,
                   help="unconditional samples per method (default 3 x the held-out models)")
    p.add_argument("--max-models", type=int, default=0, help="evaluate this many held-out models (0: all)")
    p.add_argument("--points", type=int, default=10_000, help="surface points per shape (default 10,000)")
    p.add_argument("--steps", type=int, default=50, help="diffusion sampling steps (default 50)")
    p.add_argument("--guidance", type=float, default=1.0,
                   help="classifier-free guidance scale of every generative method (default 1 = none)")
    p.add_argument("--repeats", type=int, default=10, help="reference subsets drawn for MMD/COV/JSD (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fit", type=int, default=2,
                   help="also score full + fit and retrieval + fit: the K best candidates (and the retrieved part) "
                        "fitted to the cloud (default 2, as reconstruct; 0: off)")
    p.add_argument("--product", type=int, default=ReconstructOptions().retrieved,
                   help="also score the product: the full model's candidates ranked with the R training parts "
                        "nearest by z_P (reconstruct --retrieved R), and with --fit its best fitted (default "
                        f"{ReconstructOptions().retrieved}, as reconstruct; 0: off; needs the retrieval baseline)")
    p.add_argument("--baselines", default=",".join(BASELINES),
                   help=f"comma-separated, or none (default {','.join(BASELINES)})")
    p.add_argument("--train-baselines", action="store_true",
                   help="train the missing generative baselines first (flat_codebook, no_bridge)")
    p.add_argument("--profile", default="cpu", choices=("paper", "cpu", "tiny"),
                   help="training profile for --train-baselines")
    p.add_argument("--max-steps", type=int, default=0, help="optimiser steps per baseline stage (0: the profile's)")
    p.set_defaults(func=run_evaluate)


def run_evaluate(args: argparse.Namespace) -> int:
    from img2cadseq.eval.evaluate import evaluate_run  # OCC: loaded only where it is needed
    names = [] if args.baselines == "none" else [b.strip() for b in args.baselines.split(",") if b.strip()]
    unknown = [b for b in names if b not in BASELINES]
    if unknown:
        raise ConfigError(f"--baselines: unknown {unknown[0]!r}; known: {', '.join(BASELINES)}, none")
    settings = SETTINGS if args.setting == "all" else tuple(s.strip() for s in args.setting.split(",") if s.strip())
    bad = [s for s in settings if s not in SETTINGS]
    if bad or not settings:
        raise ConfigError(f"--setting: unknown setting {bad[0] if bad else args.setting!r}; known: "
                          f"{', '.join(SETTINGS)}, all")
    RunLayout(args.run).require_trained()
    data = args.data or str(RunLayout(args.run).root / "data")
    if args.train_baselines:
        todo = [b for b in names if b != "retrieval" and not is_trained(args.run, b)]
        if todo:
            train_baselines(args.run, data, args.profile, args.max_steps or None, todo)
    evaluate_run(args.run, data, settings, args.output, candidates=args.candidates, samples=args.samples,
                 max_models=args.max_models, seed=args.seed, steps=args.steps, n_points=args.points,
                 baselines=names, repeats=args.repeats, split=args.split,
                 guidance=args.guidance, fit=args.fit, product=args.product)
    return 0
