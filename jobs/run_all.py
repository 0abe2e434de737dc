"""The main job, end to end on whatever machine it runs on (`make demo`):

1. parts: generate --n procedural parts of a few families (--families; the demo's are short
   programs a few minutes of training can learn); STEP, DeepCAD JSON, summary.json in OUT/parts;
2. data: prepare the same parts on Ray Data (points, labels, renders, features) into
   OUT/data (parquet shards + manifest.json; a rerun resumes);
3. codebooks: the three VQ-VAEs on Ray Train (OUT/vqvae), the held-out autoencoding
   check (OUT/vqvae/autoencode.json) and the token sequences (OUT/tokens);
4. image -> points: the base model (OUT/image2points_base), then LoRA on its attention
   q/v projections from that checkpoint (OUT/image2points);
5. alignment: UA-DGCNN + contrastive sequence encoder (OUT/align) and the condition bank;
6. diffusion: the VQ-Diffusion model on the tokens, conditioned on z_P (OUT/diffusion);
7. samples: unconditional generation into OUT/samples (STEP, JSON, contact sheet);
8. reconstructions: held-out renders -> STEP files in OUT/reconstructions, each beside the
   shipped model's reconstruction of the same render (--no-shipped leaves it out): one row
   per render (input | predicted points | this run | shipped model | ground truth) in
   OUT/reconstructions/sheet.png, and the Chamfer distances in summary.json;
9. baselines (--ablation, or --baselines NAME,...): the ablation's Model 1 (flat codebook:
   VQ-VAEs, tokens, diffusion again) and Model 3 (no point-cloud bridge) in OUT/baselines;
10. evaluation: the paper's metrics in the three settings on --eval-models held-out models,
   retrieval (and any baselines) beside the full model: OUT/eval/{metrics.json, report.md,
   grid.png, distributions.png} (`jobs/evaluate.py` alone does the same on any run).

It ends with OUT/report.md: how many held-out renders and samples came out valid, the
Chamfer distances beside the shipped model's, the stage times. Each stage prints a
`== [seconds] k/n stage · about M min left` line as it starts. At the defaults it took
711 s on 2 CPUs, 13 min 41 s with the install from a fresh clone (docs/demo.md).

OUT is then a run folder for `img2cadseq reconstruct IMAGE --checkpoint OUT -o X.step`
and `img2cadseq generate --checkpoint OUT`.

    python jobs/run_all.py --out runs/demo [--n 48] [--seed 0] [--families ring_washer,... | all]
        [--profile cpu] [--max-steps 150] [--stage-steps align=500,diffusion=2500]
        [--ablation | --baselines flat_codebook,no_bridge] [--no-shipped] [--no-eval]
        [--eval-models 8] [--eval-points 10000]

--max-steps caps every stage (default: the demo's steps, DEMO_STEPS), --stage-steps single
stages over that (vqvae, image2points_base, image2points, align, diffusion); the
baselines' VQ-VAEs and diffusion models get the same caps as the full model's.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from img2cadseq.cad.errors import InvalidInputError
from img2cadseq.config import PrepareConfig
from img2cadseq.eval.heldout import reconstruct_heldout
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.unconditional import generate
from img2cadseq.runs.layout import SHIPPED_RUN
from img2cadseq.runs.progress import StageClock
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

# short programs of few kinds: what a few minutes of training on 2 CPUs learns to draw
DEMO_FAMILIES = ("ring_washer", "stepped_shaft", "l_bracket")
# the demo's optimiser steps per stage (see DEMO_SECONDS)
DEMO_STEPS = "vqvae=150,image2points_base=60,image2points=20,align=80,diffusion=600"
# each stage's seconds at the defaults on the 2-CPU machine (docs/demo.md): the progress
# lines' estimates, scaled by the run's own pace. "baselines" (--ablation) is a guess: 430 s
# were measured at the earlier demo's 150 diffusion steps, not at these 600
DEMO_SECONDS = {"parts": 1, "data": 17, "codebooks": 57, "image2points": 121, "align": 129, "diffusion": 261,
                "samples": 14, "reconstructions": 50, "baselines": 600, "evaluation": 60}


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="At the defaults it took 711 s on 2 CPUs, 13 min 41 s with the install from "
                                        "a fresh clone (`make demo`; docs/demo.md has each stage's time).")
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--n", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--families", default=",".join(DEMO_FAMILIES), metavar="NAME,...",
                    help=f"part families to generate (default {','.join(DEMO_FAMILIES)}; 'all': the 11)")
    ap.add_argument("--profile", default="cpu", choices=("paper", "cpu", "tiny"), help="training profile")
    ap.add_argument("--max-steps", type=int, default=None,
                    help=f"optimiser steps of every stage (0: the profile's; default: the demo's, {DEMO_STEPS})")
    ap.add_argument("--stage-steps", default="", metavar="STAGE=N,...",
                    help=f"per-stage step caps ({', '.join(STAGES)}) over those; 0 keeps the profile's")
    ap.add_argument("--samples", type=int, default=16, help="generated samples")
    ap.add_argument("--examples", type=int, default=4, help="held-out renders to reconstruct")
    ap.add_argument("--candidates", type=int, default=8, help="candidates per reconstruction")
    ap.add_argument("--baselines", default="", metavar="NAME,...",
                    help=f"ablation baselines to train and evaluate ({', '.join(TRAINED_BASELINES)}; default none)")
    ap.add_argument("--ablation", action="store_true", help="train and evaluate every ablation baseline "
                    "(minutes more: another VQ-VAE set and two diffusion models)")
    ap.add_argument("--no-shipped", action="store_true",
                    help="leave the shipped model's reconstructions out of the held-out sheet")
    ap.add_argument("--no-eval", action="store_true", help="stop after training (evaluate later: jobs/evaluate.py)")
    ap.add_argument("--eval-models", type=int, default=8, help="held-out models in the evaluation (0: the split)")
    ap.add_argument("--eval-points", type=int, default=10_000, help="surface points per shape in the evaluation")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.n < 1:
        print("run_all: error: --n must be at least 1", file=sys.stderr)
        return 2
    try:
        caps = (stage_caps(0, f"{DEMO_STEPS},{args.stage_steps}") if args.max_steps is None
                else stage_caps(args.max_steps, args.stage_steps))
        baselines = list(TRAINED_BASELINES) if args.ablation else [b for b in args.baselines.split(",") if b]
        from img2cadseq.synth.generators import check_families  # OCC: loaded only where it is needed
        family_names = () if args.families == "all" else check_families([f for f in args.families.split(",") if f])
        unknown = [b for b in baselines if b not in TRAINED_BASELINES]
        if unknown:
            raise ValueError(f"--baselines: unknown {unknown[0]!r}; known: {', '.join(TRAINED_BASELINES)}")
        if args.eval_models < 0:
            raise ValueError("--eval-models must not be negative")
    except (ValueError, InvalidInputError) as e:
        print(f"run_all: error: {e}", file=sys.stderr)
        return 2
    run = Path(args.out)
    run.mkdir(parents=True, exist_ok=True)
    # what the run was trained with, for `img2cadseq serve`'s /v1/model and anyone reading the folder
    (run / "run.json").write_text(json.dumps({"job": "run_all", "profile": args.profile,
                                              "stage_steps": caps, "n": args.n, "seed": args.seed,
                                              "families": list(family_names) or "all",
                                              "command": "python jobs/run_all.py " + " ".join(argv or sys.argv[1:])},
                                             indent=1))
    expected = {k: v for k, v in DEMO_SECONDS.items()
                if (k != "baselines" or baselines) and (k != "evaluation" or not args.no_eval)}
    clock = StageClock(expected)

    clock.start("parts", "parts")
    from img2cadseq.synth.batch import write_synth_batch  # OCC: loaded only where it is needed
    out = run / "parts"
    summary = write_synth_batch(args.n, args.seed, out, family_names=family_names)
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"}, indent=1))
    print(f"STEP files and summary.json in {out}")

    clock.start("data", "data (Ray Data)")
    from img2cadseq.data.prepare import prepare  # OCC: loaded only where it is needed
    data = run / "data"
    manifest = prepare(PrepareConfig(source="synth", synth_n=args.n, synth_seed=args.seed, synth_families=family_names,
                                     output=str(data)))
    print(json.dumps(manifest["counts"], indent=1))
    print(f"prepared shards and manifest.json in {data}")

    def steps(name: str) -> dict:
        return {"schedule": {"max_steps": caps[name]}} if caps.get(name) else {}
    clock.start("codebooks", "VQ-VAEs (EB, SP, CC), tokens")
    train_vqvae([apply_overrides(vqvae_profile(args.profile, level), {"run": str(run), "data": str(data), **steps("vqvae")})
                 for level in ("eb", "sp", "cc")])
    evaluate_autoencoding(run, data)
    encode_tokens(run, data)
    clock.start("image2points", "image -> points (base, then LoRA on q/v)")
    for mode in ("base", "lora"):
        train_image2points(apply_overrides(image2points_profile(args.profile, mode),
                                           {"run": str(run), "data": str(data),
                                            **steps("image2points_base" if mode == "base" else "image2points")}))
    clock.start("align", "UA-DGCNN + contrastive alignment, condition bank")
    align = apply_overrides(align_profile(args.profile), {"run": str(run), "data": str(data), **steps("align")})
    train_alignment(align)
    build_condition_bank(run, data, draws=align.bank_draws, resources=align.bank)
    clock.start("diffusion", "conditional VQ-Diffusion")
    train_diffusion(apply_overrides(diffusion_profile(args.profile), {"run": str(run), **steps("diffusion")}))
    clock.start("samples", "unconditional samples")
    samples = generate(run, args.samples, run / "samples", steps=50)
    clock.start("reconstructions", "held-out reconstructions" + ("" if args.no_shipped else ", the shipped model's beside"))
    # val and test together: a demo-sized set holds out a few parts in each (a tiny one may hold
    # out none: then "auto", which falls back to the training parts)
    by_split = manifest["counts"]["by_split"]
    split = "heldout" if by_split.get("val", 0) + by_split.get("test", 0) else "auto"
    held = reconstruct_heldout(run, data, run / "reconstructions", n=args.examples, candidates=args.candidates,
                               reference=None if args.no_shipped else SHIPPED_RUN, split=split)
    print(f"{held['reconstructed']}/{held['n']} held-out renders reconstructed into {run / 'reconstructions'}")
    from img2cadseq.eval.evaluate import evaluate_run  # OCC: loaded only where it is needed
    if baselines:
        clock.start("baselines", "baselines: " + ", ".join(baselines))
        train_baselines(run, data, args.profile, {k: caps[k] for k in ("vqvae", "diffusion")}, names=baselines)
    if not args.no_eval:
        clock.start("evaluation", "evaluation (image, points, unconditional" + (", baselines" if baselines else "") + ")")
        evaluate_run(run, data, candidates=args.candidates, samples=args.samples, n_points=args.eval_points,
                     max_models=args.eval_models, split=split, baselines=("retrieval", *baselines),
                     product=ReconstructOptions().retrieved)
    report = write_demo_report(run, data, samples, held, clock, evaluated=not args.no_eval)
    print("\n" + report.read_text())
    print(f"report: {report} (in {clock.elapsed():.0f} s)")
    print(f"run folder {run}: try `img2cadseq reconstruct IMAGE --checkpoint {run} -o out.step` "
          f"or `img2cadseq generate --checkpoint {run} --n 16 -o samples`")
    return 0


def _cd(value) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def write_demo_report(run: Path, data: Path, samples: dict, held: dict, clock: StageClock, evaluated: bool) -> Path:
    """OUT/report.json: what the run learned (valid parts, Chamfer beside the reference
    model's and a random training part's) and the stage times; OUT/report.md the same
    figures for a reader, with the sheet. Returns report.md's path."""
    ref = held.get("reference")
    figures = {
        "heldout": {"n": held["n"], "split": held["split"], "candidates": held["candidates"],
                    "valid": held["reconstructed"], "reference_valid": ref["reconstructed"] if ref else None,
                    "models": [{k: m.get(k) for k in ("id", "valid_candidates", "reconstruction", "reference",
                                                      "random_training_part")} for m in held["models"]]},
        "samples": {"n": samples["n"], "valid": samples["valid"]},
        "stage_seconds": {k: round(v, 1) for k, v in clock.durations().items()},
        "total_seconds": round(clock.elapsed(), 1)}
    (run / "report.json").write_text(json.dumps(figures, indent=1))
    n = held["n"]
    lines = ["# Demo run", "",
             f"Held-out renders with a valid part: **{held['reconstructed']}/{n}** from this run's model"
             + (f", {ref['reconstructed']}/{n} from the {ref['label']}" if ref else "")
             + f" ({held['candidates']} candidates each, generated only).",
             f"Unconditional samples that are valid solids: **{samples['valid']}/{samples['n']}** (raw draws, "
             "not snapped).", "",
             "Chamfer distance of each render's part to its ground truth (x10^2, unsquared; - where no candidate "
             "was valid):", "",
             "| held-out render | this run | " + (f"{ref['label']} | " if ref else "") + "random training part |",
             "|---|---|" + ("---|" if ref else "") + "---|"]
    for m in held["models"]:
        lines.append(f"| {m['id']} | {_cd(m['reconstruction'])} | " + (f"{_cd(m['reference'])} | " if ref else "")
                     + f"{_cd(m['random_training_part'])} |")
    lines += ["", "Each render's row (input, predicted points, this run, " + (f"the {ref['label']}, " if ref else "")
              + "ground truth): [reconstructions/sheet.png](reconstructions/sheet.png)."]
    lines.append("The paper's metrics on the held-out split: [eval/report.md](eval/report.md)." if evaluated else
                 f"Not evaluated (--no-eval): `python jobs/evaluate.py --run {run} --data {data}`.")
    lines += ["", "Stage times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in figures["stage_seconds"].items())
              + f"; total {figures['total_seconds']:.0f}.", ""]
    path = run / "report.md"
    path.write_text("\n".join(lines))
    return path


if __name__ == "__main__":
    sys.exit(main())
