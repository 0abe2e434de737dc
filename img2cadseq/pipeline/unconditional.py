"""Unconditional generation from a trained run: sample token sequences with the diffusion
model, decode them through the VQ-VAEs, compile them with OpenCascade (on Ray tasks) and
write what a person inspects.

Two modes. Raw (`valid_only=False`, `generate --raw`, and the evaluation's invalid rate):
n draws, each written as it came. Valid only (`valid_only=True`, the `generate` command's
default): draws in rounds until n are valid solids, at most `MAX_DRAWS_PER_PART` x n
draws, each snapped as `reconstruct` snaps a candidate (`compile_check.check_program`);
the summary says how many it drew, and the raw invalid rate over all of them.

Output folder:
- `<name>.step` (1 unit = 100 mm) and `<name>.json` (DeepCAD) for every valid sample;
- `samples.json`: per draw its tokens, validity, the reason when invalid (plain words),
  whether it reads as a program without leaving tokens out (`strict_grammar`), whether
  its token sequence is a copy of a training sequence, and (valid only) what snapping did;
- `summary.json`: invalid rate (decoded leniently: tokens that belong to nothing, such
  as a loop with no curve, are left out) and the same with the strict grammar, copy
  share, sampling settings, draws;
- `contact_sheet.png`: a shaded render of each sample (grey with a cross when invalid; valid
  only: the n valid ones).
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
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


# valid only: at most this many draws per part asked for (then what is valid is kept and the
# shortfall said)
MAX_DRAWS_PER_PART = 4


def sample_tokens(model, n: int, batch_size: int, steps: int | None, truncation: float, seed: int,
                  device: torch.device, generator: torch.Generator | None = None) -> np.ndarray:
    """(n, L) tokens drawn unconditionally in batches; from `generator` when given (a
    caller drawing in rounds keeps one stream), else from a fresh one seeded with seed."""
    gen = generator or torch.Generator(device=device).manual_seed(seed)
    out = []
    for a in range(0, n, batch_size):
        out.append(model.sample(min(batch_size, n - a), steps=steps, truncation=truncation, generator=gen).cpu())
    return torch.cat(out).numpy()



def _draw(model, tokenizer, k: int, batch_size: int, steps, truncation: float, seed: int, device, gen,
          out: Path, first: int, render_size: int, snap: bool) -> tuple[np.ndarray, list[dict]]:
    """k draws named sample_<first>... -> (tokens (k, L), their checks, STEP/JSON written for the valid)."""
    tokens = sample_tokens(model, k, batch_size, steps, truncation, seed, device, generator=gen)
    programs = tokenizer.decode(tokens, name_prefix="sample")
    for j, p in enumerate(programs):  # names by draw, across rounds
        if not isinstance(p, Exception):
            programs[j] = replace(p, name=f"sample_{first + j:05d}")
    return tokens, check_programs(programs, out_dir=out, render_size=render_size, snap=snap)


def generate(run: str | Path, n: int, out: str | Path, steps: int | None = None, truncation: float = 0.8,
             seed: int = 0, batch_size: int = 64, render_size: int = 128, log=print,
             valid_only: bool = False) -> dict:
    """Sample n programs from a run (valid_only: until n are valid; see the module
    docstring); returns the summary (also written to out/summary.json)."""
    if n < 1:
        raise ConfigError("--n must be at least 1")
    if not 0 < truncation <= 1:
        raise ConfigError("--truncation must be in (0, 1]")
    run, out = Path(run), Path(out)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model, tokenizer, _ = load_generator(run, device)
    gen = torch.Generator(device=device).manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    t0, t_sample = time.time(), 0.0
    tokens, checks = np.zeros((0, 0), np.int64), []
    with ray_session():
        while True:
            valid = sum(c["valid"] for c in checks)
            left = MAX_DRAWS_PER_PART * n - len(checks) if valid_only else n - len(checks)
            if left <= 0 or (valid_only and valid >= n):
                break
            # valid only: the shortfall, scaled by the valid share so far (one round, usually)
            want = n - valid if valid_only else n
            rate = max(valid / len(checks), 0.25) if checks else 1.0
            k = min(left, max(1, int(np.ceil(want / rate))))
            t1 = time.time()
            more, more_checks = _draw(model, tokenizer, k, batch_size, steps, truncation, seed, device, gen, out,
                                      len(checks), render_size, snap=valid_only)
            t_sample += time.time() - t1
            tokens = np.concatenate([tokens, more]) if len(tokens) else more  # (every draw is seq_len long)
            checks += more_checks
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
                        "training_copy": tuple(seq) in train_set, "tokens": seq,
                        **({"snap": c["snap"]} if "snap" in c else {})})
    drawn = len(samples)
    valid = sum(s["valid"] for s in samples)
    strict_valid = sum(s["valid"] and s["strict_grammar"] for s in samples)
    shown = [i for i, s in enumerate(samples) if s["valid"]][:n] if valid_only else list(range(drawn))
    summary = {"run": str(run), "n": n, "drawn": drawn, "valid": valid, "valid_only": valid_only,
               "invalid_rate": 1 - valid / drawn, "invalid_rate_strict_grammar": 1 - strict_valid / drawn,
               "training_copies": sum(s["training_copy"] for s in samples) / drawn,
               "unique_sequences": len({tuple(s["tokens"]) for s in samples}) / drawn,
               "steps": steps or model.cfg.num_timesteps, "truncation": truncation, "seed": seed,
               "sampling_seconds": round(t_sample, 2), "seconds": round(time.time() - t0, 2), "device": str(device)}
    if valid_only:
        summary["parts"] = [samples[i]["name"] for i in shown]
        for s in samples:  # a last round's valid draws past n: not asked for, not kept
            if s["valid"] and s["name"] not in summary["parts"]:
                s["kept"] = False
                for suffix in (".step", ".json"):
                    (out / f"{s['name']}{suffix}").unlink(missing_ok=True)
    (out / "samples.json").write_text(json.dumps(samples))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    contact_sheet([checks[i]["image"] for i in shown], [samples[i]["name"][-5:] for i in shown], render_size).save(
        out / "contact_sheet.png")
    if valid_only:
        got = min(valid, n)
        log(f"generated {got} valid parts of the {n} asked for into {out} from {drawn} draws (raw invalid rate "
            f"{100 * summary['invalid_rate']:.1f}%)" + ("" if got == n else
                                                       f"; stopped at {MAX_DRAWS_PER_PART} draws per part"))
    else:
        log(f"generated {n} samples into {out}: {valid} valid, invalid rate {100 * summary['invalid_rate']:.1f}%, "
            f"{100 * summary['training_copies']:.1f}% copies of training sequences")
    return summary
