"""The main job, end to end on whatever machine it runs on. So far:

1. parts: generate --n procedural parts; STEP, DeepCAD JSON and summary.json in OUT/parts;
2. data: prepare the same parts on Ray Data (points, labels, renders, features) into
   OUT/data (parquet shards + manifest.json; a rerun resumes);
3. codebooks: the three VQ-VAEs on Ray Train (OUT/vqvae), the held-out autoencoding
   check (OUT/vqvae/autoencode.json) and the token sequences (OUT/tokens);
4. image -> points: the base model (OUT/image2points_base), then LoRA on its attention
   q/v projections from that checkpoint (OUT/image2points);
5. alignment: UA-DGCNN + contrastive sequence encoder (OUT/align) and the condition bank;
6. diffusion: the VQ-Diffusion model on the tokens, conditioned on z_P (OUT/diffusion);
7. samples: unconditional generation into OUT/samples (STEP, JSON, contact sheet);
8. reconstructions: held-out renders -> STEP files and one PNG sheet each (input |
   predicted points | reconstruction | ground truth) in OUT/reconstructions, with the
   Chamfer distances against unconditional samples and a random training part;
9. baselines: the ablation's Model 1 (flat codebook: VQ-VAEs, tokens, diffusion again)
   and Model 3 (no point-cloud bridge: diffusion on image features) in OUT/baselines;
10. evaluation: the paper's metrics in the three settings on the held-out split, the
   baselines (and retrieval) beside the full model: OUT/eval/{metrics.json, report.md,
   grid.png, distributions.png} (`jobs/evaluate.py` alone does the same on any run).

OUT is then a run folder for `img2cadseq reconstruct IMAGE --checkpoint OUT -o X.step`
and `img2cadseq generate --checkpoint OUT`.

    python jobs/run_all.py --out runs/demo [--n 48] [--seed 0] [--profile cpu] [--max-steps 150]
        [--stage-steps align=500,diffusion=2500] [--baselines flat_codebook,no_bridge | --no-baselines]
        [--no-eval] [--eval-points 10000]

--stage-steps caps single stages (vqvae, image2points_base, image2points, align,
diffusion) and wins over --max-steps for those; the baselines' VQ-VAEs and diffusion
models get the same caps as the full model's.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from img2cadseq.config import PrepareConfig
from img2cadseq.eval.heldout import reconstruct_heldout
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.unconditional import generate
from img2cadseq.train.align_stage import train_alignment
from img2cadseq.train.baselines import TRAINED_BASELINES, train_baselines
from img2cadseq.train.condition_bank import build_condition_bank
from img2cadseq.train.config import (
    STAGES,
    align_profile,
    apply_overrides,
    diffusion_profile,
    image2points_profile,
    stage_caps,
    vqvae_profile,
)
from img2cadseq.train.diffusion_stage import train_diffusion
from img2cadseq.train.image2points_stage import train_image2points
from img2cadseq.train.tokens_stage import encode_tokens, evaluate_autoencoding
from img2cadseq.train.vqvae_stage import train_vqvae


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--n", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="cpu", choices=("paper", "cpu", "tiny"), help="training profile")
    ap.add_argument("--max-steps", type=int, default=150,
                    help="optimiser steps per stage (default 150: about 15 minutes on 2 CPUs; 0: the profile's)")
    ap.add_argument("--samples", type=int, default=16, help="generated samples")
    ap.add_argument("--examples", type=int, default=4, help="held-out renders to reconstruct")
    ap.add_argument("--candidates", type=int, default=8, help="candidates per reconstruction")
    ap.add_argument("--stage-steps", default="", metavar="STAGE=N,...",
                    help=f"per-stage step caps ({', '.join(STAGES)}); 0 keeps the profile's")
    ap.add_argument("--baselines", default=",".join(TRAINED_BASELINES),
                    help="trained baselines, comma-separated (default: all)")
    ap.add_argument("--no-baselines", action="store_true", help="skip training the ablation baselines")
    ap.add_argument("--no-eval", action="store_true", help="stop after training (evaluate later: jobs/evaluate.py)")
    ap.add_argument("--eval-points", type=int, default=10_000, help="surface points per shape in the evaluation")
    args = ap.parse_args(argv)
    if args.n < 1:
        print("run_all: error: --n must be at least 1", file=sys.stderr)
        return 2
    try:
        caps = stage_caps(args.max_steps, args.stage_steps)
        baselines = [] if args.no_baselines else [b for b in args.baselines.split(",") if b]
        unknown = [b for b in baselines if b not in TRAINED_BASELINES]
        if unknown:
            raise ValueError(f"--baselines: unknown {unknown[0]!r}; known: {', '.join(TRAINED_BASELINES)}")
    except ValueError as e:
        print(f"run_all: error: {e}", file=sys.stderr)
        return 2
    t_start = time.time()
    run = Path(args.out)
    run.mkdir(parents=True, exist_ok=True)
    # what the run was trained with, for `img2cadseq serve`'s /v1/model and anyone reading the folder
    (run / "run.json").write_text(json.dumps({"job": "run_all", "profile": args.profile, "max_steps": args.max_steps,
                                              "stage_steps": caps, "n": args.n, "seed": args.seed,
                                              "command": "python jobs/run_all.py " + " ".join(argv or sys.argv[1:])},
                                             indent=1))

    def stage(name):
        print(f"\n== [{time.time() - t_start:5.0f} s] {name}", flush=True)

    stage("parts")
    from img2cadseq.synth.batch import write_synth_batch  # OCC: loaded only where it is needed
    out = Path(args.out) / "parts"
    summary = write_synth_batch(args.n, args.seed, out)
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"}, indent=1))
    print(f"STEP files and summary.json in {out}")

    stage("data (Ray Data)")
    from img2cadseq.data.prepare import prepare  # OCC: loaded only where it is needed
    data = Path(args.out) / "data"
    manifest = prepare(PrepareConfig(source="synth", synth_n=args.n, synth_seed=args.seed, output=str(data)))
    print(json.dumps(manifest["counts"], indent=1))
    print(f"prepared shards and manifest.json in {data}")

    run = Path(args.out)

    def steps(name: str) -> dict:
        return {"schedule": {"max_steps": caps[name]}} if caps.get(name) else {}
    stage("VQ-VAEs (EB, SP, CC), tokens")
    train_vqvae([apply_overrides(vqvae_profile(args.profile, level), {"run": str(run), "data": str(data), **steps("vqvae")})
                 for level in ("eb", "sp", "cc")])
    evaluate_autoencoding(run, data)
    encode_tokens(run, data)
    stage("image -> points (base, then LoRA on q/v)")
    for mode in ("base", "lora"):
        train_image2points(apply_overrides(image2points_profile(args.profile, mode),
                                           {"run": str(run), "data": str(data),
                                            **steps("image2points_base" if mode == "base" else "image2points")}))
    stage("UA-DGCNN + contrastive alignment, condition bank")
    align = apply_overrides(align_profile(args.profile), {"run": str(run), "data": str(data), **steps("align")})
    train_alignment(align)
    build_condition_bank(run, data, draws=align.bank_draws, resources=align.bank)
    stage("conditional VQ-Diffusion")
    train_diffusion(apply_overrides(diffusion_profile(args.profile), {"run": str(run), **steps("diffusion")}))
    stage("unconditional samples")
    generate(run, args.samples, run / "samples", steps=50)
    stage("held-out reconstructions")
    summary = reconstruct_heldout(run, data, run / "reconstructions", n=args.examples, candidates=args.candidates)
    print(f"{summary['reconstructed']}/{summary['n']} held-out renders reconstructed into {run / 'reconstructions'}")
    from img2cadseq.eval.evaluate import evaluate_run  # OCC: loaded only where it is needed
    if baselines:
        stage("baselines: " + ", ".join(baselines))
        train_baselines(run, data, args.profile, {k: caps[k] for k in ("vqvae", "diffusion")}, names=baselines)
    if args.no_eval:
        print(f"trained in {time.time() - t_start:.0f} s; evaluate with "
              f"`python jobs/evaluate.py --run {run} --data {data}`")
        return 0
    stage("evaluation (image, points, unconditional; baselines beside the full model)")
    evaluate_run(run, data, candidates=args.candidates, samples=args.samples, n_points=args.eval_points,
                 baselines=("retrieval", *baselines), product=ReconstructOptions().retrieved)
    print(f"report: {run / 'eval' / 'report.md'} (in {time.time() - t_start:.0f} s)")
    print(f"run folder {run}: try `img2cadseq reconstruct IMAGE --checkpoint {run} -o out.step` "
          f"or `img2cadseq generate --checkpoint {run} --n 16 -o samples`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
