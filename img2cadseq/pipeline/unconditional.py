"""Unconditional generation from a trained run: sample token sequences with the diffusion
model, decode them through the VQ-VAEs, compile them with OpenCascade (on Ray tasks) and
write what a person inspects.

Output folder:
- `<name>.step` (1 unit = 100 mm) and `<name>.json` (DeepCAD) for every valid sample;
- `samples.json`: per sample its tokens, validity, the reason when invalid, whether it
  reads as a program without leaving tokens out (`strict_grammar`), and whether its
  token sequence is a copy of a training sequence;
- `summary.json`: invalid rate (decoded leniently: tokens that belong to nothing, such
  as a loop with no curve, are left out) and the same with the strict grammar, copy
  share, sampling settings;
- `contact_sheet.png`: a shaded render of each sample (grey with a cross when invalid).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from img2cadseq.config import ConfigError
from img2cadseq.encoding.tokens import TokenError, parse
from img2cadseq.geometry.sheets import contact_sheet
from img2cadseq.pipeline.compile_check import check_programs
from img2cadseq.ray_session import ray_session
from img2cadseq.runs.stages import load_generator, load_tokens


def _reads_strictly(seq, layout) -> bool:
    """Whether a sequence is a program without leaving any token out."""
    try:
        parse(seq, layout, strict=True)
        return True
    except TokenError:
        return False


def sample_tokens(model, n: int, batch_size: int, steps: int | None, truncation: float, seed: int,
                  device: torch.device) -> np.ndarray:
    gen = torch.Generator(device=device).manual_seed(seed)
    out = []
    for a in range(0, n, batch_size):
        out.append(model.sample(min(batch_size, n - a), steps=steps, truncation=truncation, generator=gen).cpu())
    return torch.cat(out).numpy()



def generate(run: str | Path, n: int, out: str | Path, steps: int | None = None, truncation: float = 0.8,
             seed: int = 0, batch_size: int = 64, render_size: int = 128, log=print) -> dict:
    """Sample n programs from a run; returns the summary (also written to out/summary.json)."""
    if n < 1:
        raise ConfigError("--n must be at least 1")
    if not 0 < truncation <= 1:
        raise ConfigError("--truncation must be in (0, 1]")
    run, out = Path(run), Path(out)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model, tokenizer, _ = load_generator(run, device)
    t0 = time.time()
    tokens = sample_tokens(model, n, batch_size, steps, truncation, seed, device)
    t_sample = time.time() - t0
    programs = tokenizer.decode(tokens, name_prefix="sample")
    out.mkdir(parents=True, exist_ok=True)
    with ray_session():
        checks = check_programs(programs, out_dir=out, render_size=render_size)
    train_set = set()
    try:
        arrays, _ = load_tokens(run)
        train_set = {tuple(t) for t in arrays["tokens"][arrays["splits"] == "train"].tolist()}
    except FileNotFoundError:
        pass
    samples = []
    for i, (seq, c) in enumerate(zip(tokens.tolist(), checks)):
        samples.append({"name": f"sample_{i:05d}", "valid": c["valid"], "reason": c["reason"],
                        "faces": c["faces"], "strict_grammar": _reads_strictly(seq, tokenizer.layout),
                        "training_copy": tuple(seq) in train_set, "tokens": seq})
    valid = sum(s["valid"] for s in samples)
    strict_valid = sum(s["valid"] and s["strict_grammar"] for s in samples)
    summary = {"run": str(run), "n": n, "valid": valid, "invalid_rate": 1 - valid / n,
               "invalid_rate_strict_grammar": 1 - strict_valid / n,
               "training_copies": sum(s["training_copy"] for s in samples) / n,
               "unique_sequences": len({tuple(s["tokens"]) for s in samples}) / n,
               "steps": steps or model.cfg.num_timesteps, "truncation": truncation, "seed": seed,
               "sampling_seconds": round(t_sample, 2), "device": str(device)}
    (out / "samples.json").write_text(json.dumps(samples))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    contact_sheet([c["image"] for c in checks], [s["name"][-5:] for s in samples], render_size).save(
        out / "contact_sheet.png")
    log(f"generated {n} samples into {out}: {valid} valid, invalid rate {100 * summary['invalid_rate']:.1f}%, "
        f"{100 * summary['training_copies']:.1f}% copies of training sequences")
    return summary
