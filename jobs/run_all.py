"""The main job, end to end on whatever machine it runs on. So far:

1. parts: generate --n procedural parts; STEP, DeepCAD JSON and summary.json in OUT/parts;
2. data: prepare the same parts on Ray Data (points, labels, renders, features) into
   OUT/data (parquet shards + manifest.json; a rerun resumes);
3. codebooks: the three VQ-VAEs on Ray Train (OUT/vqvae), the held-out autoencoding
   check (OUT/vqvae/autoencode.json) and the token sequences (OUT/tokens);
4. diffusion: the VQ-Diffusion model on those tokens (OUT/diffusion);
5. samples: unconditional generation into OUT/samples (STEP, JSON, contact sheet).

OUT is then a run folder for `img2cadseq generate --checkpoint OUT`. The image stage is
added here as it lands.

    python jobs/run_all.py --out runs/demo [--n 48] [--seed 0] [--profile cpu] [--max-steps 300]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable from a clone without install


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/demo")
    ap.add_argument("--n", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="cpu", choices=("paper", "cpu", "tiny"), help="training profile")
    ap.add_argument("--max-steps", type=int, default=300, help="optimiser steps per stage (0: the profile's)")
    ap.add_argument("--samples", type=int, default=16, help="generated samples")
    args = ap.parse_args(argv)
    if args.n < 1:
        print("run_all: error: --n must be at least 1", file=sys.stderr)
        return 2
    from img2cadseq.cad.synth_batch import write_synth_batch
    out = Path(args.out) / "parts"
    summary = write_synth_batch(args.n, args.seed, out)
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"}, indent=1))
    print(f"STEP files and summary.json in {out}")

    from img2cadseq.config import PrepareConfig
    from img2cadseq.data.prepare import prepare
    data = Path(args.out) / "data"
    manifest = prepare(PrepareConfig(source="synth", synth_n=args.n, synth_seed=args.seed, output=str(data)))
    print(json.dumps(manifest["counts"], indent=1))
    print(f"prepared shards and manifest.json in {data}")

    from img2cadseq.generation import generate
    from img2cadseq.train.config import apply_overrides, diffusion_profile, vqvae_profile
    from img2cadseq.train.diffusion_stage import train_diffusion
    from img2cadseq.train.tokens_stage import encode_tokens, evaluate_autoencoding
    from img2cadseq.train.vqvae_stage import train_vqvae
    run = Path(args.out)
    steps = {"schedule": {"max_steps": args.max_steps}} if args.max_steps else {}
    train_vqvae([apply_overrides(vqvae_profile(args.profile, level), {"run": str(run), "data": str(data), **steps})
                 for level in ("eb", "sp", "cc")])
    evaluate_autoencoding(run, data)
    encode_tokens(run, data)
    train_diffusion(apply_overrides(diffusion_profile(args.profile), {"run": str(run), **steps}))
    generate(run, args.samples, run / "samples", steps=50)
    print(f"run folder {run}: try `img2cadseq generate --checkpoint {run} --n 16 -o samples`")
    return 0


if __name__ == "__main__":
    sys.exit(main())
