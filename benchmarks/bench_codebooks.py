"""Codebook fidelity against training steps, per level, in one process (no Ray):

    python benchmarks/bench_codebooks.py --data DATA [--real REAL] [--levels eb,sp,cc]
        [--steps 3000] [--eval-every 500] [--profile cpu] [--out bench.json]

trains each level's VQ-VAE with the profile's model and schedule (batch, lr, warm-up;
max_steps replaced by --steps), and at every --eval-every steps fits the residual
codebooks on the training rows and measures DeepCAD's parameter accuracy (3 of 256
levels) with 0..R residual stages on:
- gen: the held-out generated parts of DATA (val + test whose id is a generated part's);
- heldout: every held-out model of DATA (val + test);
- real: the test split of REAL (e.g. the cadprompt folder prepared with its split file).

Prints a line per evaluation and per level: training samples (sequences) per second, and
the minutes to reach 0.95 on gen and 0.90 on real at the full number of stages.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from img2cadseq.data.datasets import load_program_features
from img2cadseq.models.fidelity import accuracy_by_stages, fit_residuals
from img2cadseq.models.level_sequences import LevelDataset, collate_level, fit_codec, level_sequences
from img2cadseq.models.vqvae import LevelVQVAE, train_step
from img2cadseq.synth.generators import generator_of
from img2cadseq.train.config import vqvae_profile
from img2cadseq.train.vqvae_stage import level_model_config

GOALS = {"gen": 0.95, "real": 0.90}


def bench_level(level: str, train: list, sets: dict, steps: int, every: int, profile: str, log) -> dict:
    cfg = vqvae_profile(profile, level)
    sched = cfg.schedule
    codec = fit_codec(level, train)
    longest = max(len(r) for r in level_sequences(level, train)[0])
    model = LevelVQVAE(level_model_config(cfg, longest))
    ds = LevelDataset(level, train, codec, model.cfg.max_len)
    loader = DataLoader(ds, batch_size=sched.batch_size, shuffle=True, collate_fn=collate_level, drop_last=True)
    opt = torch.optim.AdamW(model.parameters(), lr=sched.lr, weight_decay=sched.weight_decay)
    warm = max(1, sched.warmup_steps)
    lr_at = lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + np.cos(np.pi * min(1.0, s / steps)))  # noqa: E731
    scheduler = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    step, train_s, curve, seen = 0, 0.0, [], 0
    while step < steps:
        for batch in loader:
            t0 = time.perf_counter()
            out, _ = train_step(model, opt, batch, codec)
            scheduler.step()
            step += 1
            seen += len(batch["x"])
            if step % cfg.restart_every == 0:
                model.quantizer.restart_dead_codes(out.z_e[batch["mask"]].detach())
            train_s += time.perf_counter() - t0
            if step % every == 0 or step == steps:
                t1 = time.perf_counter()
                residual = fit_residuals(model, codec, train, cfg.residual_stages, cfg.residual_size,
                                         base=cfg.residual_base)
                point = {"step": step, "train_minutes": round(train_s / 60, 2),
                         "fit_seconds": round(time.perf_counter() - t1, 1)}
                for name, programs in sets.items():
                    point[name] = [round(a, 4) for a in accuracy_by_stages(model, codec, residual, programs)]
                curve.append(point)
                log(f"{level} step {step:5d} {point['train_minutes']:5.1f} min  " +
                    "  ".join(f"{k} {v}" for k, v in point.items() if k in sets))
            if step >= steps:
                break
    reach = {}
    for name, goal in GOALS.items():
        hit = next((p for p in curve if p.get(name) and p[name][-1] >= goal), None)
        reach[name] = None if hit is None else hit["train_minutes"]
    return {"level": level, "stages": cfg.residual_stages, "residual_size": cfg.residual_size,
            "samples_per_s": round(seen / max(train_s, 1e-9), 1), "curve": curve, "minutes_to_goal": reach}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="prepared folder to train on (its train split)")
    ap.add_argument("--real", help="prepared folder of real parts: its test split is measured")
    ap.add_argument("--levels", default="eb,sp,cc")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    programs = load_program_features(args.data)
    train = [p for p in programs if p["split"] == "train"]
    held = [p for p in programs if p["split"] != "train"]
    sets = {"gen": [p for p in held if generator_of(p["id"]) is not None], "heldout": held}
    if args.real:
        sets["real"] = [p for p in load_program_features(args.real) if p["split"] == "test"]
    sets = {k: v for k, v in sets.items() if v}
    print(f"train {len(train)} programs; " + ", ".join(f"{k} {len(v)}" for k, v in sets.items()), flush=True)
    results = [bench_level(level, train, sets, args.steps, args.eval_every, args.profile,
                           lambda m: print(m, flush=True)) for level in args.levels.split(",")]
    for r in results:
        print(f"{r['level']}: {r['samples_per_s']} sequences/s, {r['stages']} residual stages of {r['residual_size']}; "
              f"minutes to 0.95 gen: {r['minutes_to_goal']['gen']}, to 0.90 real: {r['minutes_to_goal']['real']}")
    if args.out:
        Path(args.out).write_text(json.dumps({"data": args.data, "real": args.real, "sets": {k: len(v) for k, v in sets.items()},
                                              "levels": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
