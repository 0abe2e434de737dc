"""The shipped model's recipe, trained into one run folder: the data mix (generated
families, the broad random generator, the training half of the real cadprompt parts),
every stage of a profile, and the flat-codebook baseline on the same data and steps.

    python jobs/train_shipped.py --out runs/shipped/cpu [--datasets DIR] [--n 1500] [--seed 0]
        [--cadprompt ../shared/data/cadprompt | --no-real] [--profile cpu] [--max-len auto]
        [--stage-steps vqvae=1000,image2points_base=800,image2points=120,align=300,diffusion=2500]
        [--diffusion-batch-size 16] [--no-baselines]

DIR (default OUT/datasets) gets families/, random/, cadprompt/ (each prepared on Ray Data;
a rerun resumes), mix/ (the training mix) and gen/ (the generated parts alone, for the
generated held-out evaluation). The real parts' test half (img2cadseq/data/cadprompt_split.json)
is held out of every stage. --max-len auto leaves the longest 1% of programs out of the
tokens (docs/training.md says why). The default steps are the shipped model's (v3,
docs/shipped-model.md); v2's 300 diffusion steps left the sequences ungrammatical.
Evaluation, diagnosis and the comparison follow: `make shipped`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from img2cadseq.config import ConfigError, PrepareConfig
from img2cadseq.data.merge import merge_prepared
from img2cadseq.train.align_stage import train_alignment
from img2cadseq.train.baselines import train_baselines
from img2cadseq.train.condition_bank import build_condition_bank
from img2cadseq.train.config import (
    PROFILES,
    align_profile,
    apply_overrides,
    diffusion_profile,
    image2points_profile,
    stage_caps,
    vqvae_profile,
)
from img2cadseq.train.diffusion_stage import train_diffusion
from img2cadseq.train.image2points_stage import train_image2points
from img2cadseq.train.tokens_stage import encode_tokens, evaluate_autoencoding, parse_max_len
from img2cadseq.train.vqvae_stage import train_vqvae

REPO = Path(__file__).resolve().parents[1]
DEFAULT_STEPS = "vqvae=1000,image2points_base=800,image2points=120,align=300,diffusion=2500"


def prepare_mix(root: Path, n: int, seed: int, cadprompt: Path | None, log=print) -> tuple[Path, Path]:
    """Prepare the sources under root and merge them: (root/mix, root/gen)."""
    from img2cadseq.data.prepare import prepare  # OCC: loaded only where it is needed
    sources = {"families": PrepareConfig(source="synth", synth_n=n, synth_seed=seed, output=str(root / "families")),
               "random": PrepareConfig(source="synth", synth_n=n, synth_seed=seed, synth_generator="random",
                                       output=str(root / "random"))}
    if cadprompt is not None:
        sources["cadprompt"] = PrepareConfig(source="deepcad", input=str(cadprompt), split_file="cadprompt",
                                             output=str(root / "cadprompt"))
    for name, cfg in sources.items():
        log(f"data: {name} -> {cfg.output}")
        prepare(cfg)
    mix, gen = root / "mix", root / "gen"
    for out, names in ((mix, list(sources)), (gen, ["families", "random"])):
        if not (out / "manifest.json").is_file():
            merge_prepared([root / name for name in names], out)
    return mix, gen


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the run folder")
    ap.add_argument("--datasets", help="where the prepared sources go (default OUT/datasets)")
    ap.add_argument("--n", type=int, default=1500, help="parts of each generator (default 1500)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cadprompt", default=str(REPO.parent / "shared" / "data" / "cadprompt"),
                    help="the real cadprompt parts (default ../shared/data/cadprompt)")
    ap.add_argument("--no-real", action="store_true", help="train on the generated parts only")
    ap.add_argument("--profile", default="cpu", choices=PROFILES)
    ap.add_argument("--max-len", default="auto",
                    help="programs longer than this many tokens are left out of the tokens: auto (the 99th "
                         "percentile), N, or 0 (none)")
    ap.add_argument("--stage-steps", default=DEFAULT_STEPS, metavar="STAGE=N,...",
                    help=f"per-stage step caps, 0 keeps the profile's (default {DEFAULT_STEPS})")
    ap.add_argument("--diffusion-batch-size", type=int, default=16,
                    help="per worker, the model's and the baseline's (default 16: more steps for the same samples)")
    ap.add_argument("--no-baselines", action="store_true", help="skip the flat-codebook baseline")
    args = ap.parse_args(argv)
    try:
        caps = stage_caps(0, args.stage_steps)
        if args.n < 1 or args.diffusion_batch_size < 1:
            raise ValueError("--n and --diffusion-batch-size must be at least 1")
        try:
            max_len = parse_max_len(args.max_len)
        except ValueError as e:
            raise ValueError(f"--max-len: {e}") from None
        cadprompt = None if args.no_real else Path(args.cadprompt)
        if cadprompt is not None and not cadprompt.is_dir():
            raise ValueError(f"--cadprompt: {cadprompt} is not a folder (give the real parts, or --no-real)")
    except ValueError as e:
        print(f"train_shipped: error: {e}", file=sys.stderr)
        return 2
    t_start = time.time()
    run = Path(args.out)
    run.mkdir(parents=True, exist_ok=True)
    seconds = {}

    def timed(name, fn, *a, **k):
        print(f"\n== [{time.time() - t_start:5.0f} s] {name}", flush=True)
        t = time.time()
        out = fn(*a, **k)
        seconds[name] = round(time.time() - t, 1)
        return out

    def steps(name: str) -> dict:
        return {"schedule": {"max_steps": caps[name]}} if caps[name] else {}
    try:
        mix, _ = timed("data", prepare_mix, Path(args.datasets or run / "datasets"), args.n, args.seed, cadprompt)
        common = {"run": str(run), "data": str(mix)}
        timed("vqvae", train_vqvae, [apply_overrides(vqvae_profile(args.profile, level), {**common, **steps("vqvae")})
                                     for level in ("eb", "sp", "cc")])
        evaluate_autoencoding(run, mix)
        tokens = encode_tokens(run, mix, max_len=max_len)
        for mode, stage in (("base", "image2points_base"), ("lora", "image2points")):
            timed(stage, train_image2points,
                  apply_overrides(image2points_profile(args.profile, mode), {**common, **steps(stage)}))
        align = apply_overrides(align_profile(args.profile), {**common, **steps("align")})
        timed("align", train_alignment, align)
        timed("condition_bank", build_condition_bank, run, mix, draws=align.bank_draws, resources=align.bank)
        batch = {"batch_size": args.diffusion_batch_size}
        timed("diffusion", train_diffusion, apply_overrides(
            diffusion_profile(args.profile),
            {"run": str(run), "schedule": {**steps("diffusion").get("schedule", {}), **batch}}))
        if not args.no_baselines:
            timed("flat_codebook", train_baselines, run, mix, args.profile,
                  {k: caps[k] for k in ("vqvae", "diffusion")}, names=["flat_codebook"], diffusion_schedule=batch)
    except ConfigError as e:
        print(f"train_shipped: error: {e}", file=sys.stderr)
        return 2
    (run / "run.json").write_text(json.dumps({
        "job": "train_shipped", "profile": args.profile, "stage_steps": caps,
        "diffusion_batch_size": args.diffusion_batch_size, "n": args.n, "seed": args.seed,
        "data": {"mix": ["families", "random"] + ([] if cadprompt is None else ["cadprompt (train half)"]),
                 "programs": tokens["programs"], "max_len": tokens["max_len"], "left_out_long": tokens["left_out_long"]},
        "seconds": seconds, "command": "python jobs/train_shipped.py " + " ".join(argv or sys.argv[1:])}, indent=1))
    print(f"trained in {time.time() - t_start:.0f} s into {run}; evaluate, diagnose and export: "
          f"docs/shipped-model.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
