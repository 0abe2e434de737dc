"""Encode every program of a prepared dataset into token sequences with a run's trained
VQ-VAEs (`<run>/tokens/`), and measure how well the codebooks autoencode held-out
programs (`<run>/vqvae/autoencode.json`).

`<run>/tokens/tokens.npz`: ids (N,), splits (N,), tokens (N, seq_len) int32, padded with
PAD after END; `<run>/tokens/layout.json`: the `TokenLayout` plus where the data came from
and the encoding. Both stages read the program features in the encoding the run's
VQ-VAEs were trained on (recorded in `<run>/vqvae/*/model.pt`).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from img2cadseq.config import ConfigError
from img2cadseq.data.datasets import load_program_features
from img2cadseq.encoding.tokens import assemble, parse
from img2cadseq.models.tokenizer import HierarchicalTokenizer
from img2cadseq.pipeline.compile_check import check_programs
from img2cadseq.plainfile import load_plain
from img2cadseq.ray_session import ray_session
from img2cadseq.runs.layout import RunLayout
from img2cadseq.train.vqvae_stage import heldout_split


def auto_max_len(lengths) -> int:
    """The 99th percentile of the programs' token lengths, rounded up to a multiple of 8."""
    return int(math.ceil(float(np.percentile(lengths, 99)) / 8) * 8)


def parse_max_len(text: str) -> int | str:
    """A --max-len value: "auto", or a token count (0: no cap); ValueError names it otherwise."""
    if text == "auto":
        return text
    if not text.isdigit():
        raise ValueError(f"{text!r} is not auto or a token count")
    return int(text)


def encode_tokens(run: str | Path, data: str | Path, log=print, *, max_len: int | str = 0) -> dict:
    """Encode every program of `data`; with `max_len`, the programs whose sequence is longer
    are left out of tokens.npz (so out of the alignment's and the diffusion model's training)
    and counted in layout.json's `left_out_long`, and seq_len is at most `max_len`.
    max_len "auto" caps at `auto_max_len` of these programs (the longest 1% left out)."""
    if max_len != "auto" and (not isinstance(max_len, int) or max_len < 0):
        raise ConfigError(f"--max-len must be auto, 0 (no cap) or positive, got {max_len!r}")
    run, data = Path(run).resolve(), Path(data).resolve()
    tokenizer = HierarchicalTokenizer.load(RunLayout(run).vqvae)
    programs = load_program_features(data, encoding=tokenizer.encoding)
    splits = [p["split"] for p in programs]
    codes = tokenizer.encode_codes(programs)
    unpadded = [assemble(c, tokenizer.layout, pad=False) for c in codes]
    all_lengths = np.array([len(s) for s in unpadded])
    if max_len == "auto":
        max_len = auto_max_len(all_lengths)
    if max_len:
        keep = [i for i, s in enumerate(unpadded) if len(s) <= max_len]
        if not keep:
            raise ConfigError(f"--max-len {max_len}: every program is longer (shortest {all_lengths.min()} tokens)")
        programs, unpadded = [programs[i] for i in keep], [unpadded[i] for i in keep]
    tokenizer.fit_length(unpadded)
    layout = tokenizer.layout
    tokens = np.array([s + [0] * (layout.seq_len - len(s)) for s in unpadded], np.int32)
    out = RunLayout(run).tokens
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "tokens.npz", ids=np.array([p["id"] for p in programs]),
                        splits=np.array([p["split"] for p in programs]), tokens=tokens)
    lengths = np.array([len(s) for s in unpadded])
    summary = {"layout": layout.to_dict(), "vocab_size": layout.vocab_size, "data": str(data),
               "encoding": tokenizer.encoding, "programs": len(programs), "length_mean": float(lengths.mean()),
               "length_max": int(lengths.max()), "max_len": max_len,
               "left_out_long": {split: int(((all_lengths > max_len) & (np.array(splits) == split)).sum())
                                 for split in sorted(set(splits))} if max_len else {},
               "length_percentiles": {str(q): float(np.percentile(all_lengths, q)) for q in (50, 90, 95, 99, 100)}}
    (out / "layout.json").write_text(json.dumps(summary, indent=1))
    left = f", {sum(summary['left_out_long'].values())} longer than {max_len} left out" if max_len else ""
    log(f"tokens: {len(programs)} programs{left}, seq_len {layout.seq_len}, vocab {layout.vocab_size}, in {out}")
    return summary


def evaluate_autoencoding(run: str | Path, data: str | Path, log=print) -> dict:
    """Held-out programs -> tokens -> programs -> OpenCascade: the share that compiles,
    and how many come back with the same structure (blocks, loops, curves per loop)."""
    run, data = Path(run).resolve(), Path(data).resolve()
    tokenizer = HierarchicalTokenizer.load(RunLayout(run).vqvae)
    programs = load_program_features(data, encoding=tokenizer.encoding)
    split = heldout_split(programs)
    held = [p for p in programs if p["split"] == split]
    if not held:
        log("autoencoding: no held-out programs (val and test are empty); nothing measured")
        return {"split": split, "programs": 0, "compile_rate": None, "same_structure": None, "failures": {}}
    t0 = time.time()
    seqs = tokenizer.encode(held, pad=False)
    codes = [parse(s, tokenizer.layout) for s in seqs]  # every encoded program must read back strictly
    decoded = tokenizer.decode(seqs, name_prefix="heldout")
    same_structure = 0
    for p, f in zip(held, tokenizer.decode_features(codes)):
        same_structure += (len(f.eb) == len(p["eb"]) and len(f.sp) == len(p["sp"])
                           and np.array_equal(np.bincount(f.cc_loop[f.cc[:, 7] < 0.5], minlength=len(p["sp"])),
                                              np.bincount(np.asarray(p["cc_loop"])[np.asarray(p["cc"])[:, 7] < 0.5],
                                                          minlength=len(p["sp"]))))
    with ray_session():
        checks = check_programs(decoded)
    valid = sum(c["valid"] for c in checks)
    reasons: dict[str, int] = {}
    for c in checks:
        if not c["valid"]:
            key = c["reason"].split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    result = {"split": split, "programs": len(held), "compile_rate": valid / max(1, len(held)),
              "same_structure": same_structure / max(1, len(held)), "failures": reasons,
              "seconds": round(time.time() - t0, 1),
              "levels": {lv: _level_metrics(run, lv) for lv in ("eb", "sp", "cc")}}
    (RunLayout(run).vqvae / "autoencode.json").write_text(json.dumps(result, indent=1))
    log(f"autoencoding on {split}: {valid}/{len(held)} compile ({100 * result['compile_rate']:.1f}%), "
        f"same structure {100 * result['same_structure']:.1f}%, failures {reasons}")
    return result


def _level_metrics(run: Path, level: str) -> dict:
    return load_plain(RunLayout(run).vqvae_model(level))["metrics"]
