"""Real programs through a run's codebooks, with and without separating crossing loops.

    python benchmarks/bench_loop_repair.py --real DATA/cadprompt [--split test] [--run RUN] [--out OUT.json]
    python benchmarks/bench_loop_repair.py --generated 200 [--steps 100] [--seed 0] [--run RUN] [--out OUT.json]

Each program of the split (a prepared folder of real parts: the cadprompt folder prepared
with its split file keeps its held-out half in `test`) is encoded by the run's codebooks
(default the shipped model's) and decoded twice: with `encoding.tokens.LENIENT` as the
product decodes (crossing loops separated, `cad.loop_repair`) and with the separation off.
Both are compiled by OpenCascade and scored against the part like the evaluation
(`eval.tasks.pair_metrics_limited`, 10,000 points). Reported per decoding: the share that
compiles with its Wilson interval, the failures by kind, the mean and median CD x10^2 over
the parts both decodings compile (paired), and how many loops were separated.

With --generated N, the programs are instead N unconditional samples of the run's
diffusion model (truncation 0.8, as `generate`), each decoded both ways and compiled: the
share of valid solids (raw, before `generate`'s snap and redraws) and the failures by kind.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from img2cadseq.data.datasets import load_program_features
from img2cadseq.encoding.tokens import LENIENT
from img2cadseq.eval.diagnostics import CEILING_POINTS
from img2cadseq.eval.intervals import paired_row, wilson_interval
from img2cadseq.eval.tasks import pair_metrics_limited
from img2cadseq.reasons import kind_of, plain_reason
from img2cadseq.runs.layout import SHIPPED_RUN, resolve_run
from img2cadseq.runs.stages import load_tokenizer

SCALE = 100.0
DECODINGS = {"separated": LENIENT, "as_decoded": dataclasses.replace(LENIENT, separate_crossing=False)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--real", help="prepared folder of real parts")
    what.add_argument("--generated", type=int, help="this many unconditional samples of the run instead")
    ap.add_argument("--steps", type=int, default=100, help="--generated: sampling steps")
    ap.add_argument("--seed", type=int, default=0, help="--generated: sampling seed")
    ap.add_argument("--split", default="test")
    ap.add_argument("--run", default=None, help="run folder (default: the shipped model)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    run = resolve_run(args.run or SHIPPED_RUN)
    if args.generated:
        return generated(run, args, argv)
    features = [f for f in load_program_features(args.real, None) if f["split"] == args.split]
    if not features:
        print(f"{args.real}: no programs in split {args.split!r}", file=sys.stderr)
        return 2
    tokenizer = load_tokenizer(run)
    sequences = tokenizer.encode(features, pad=False)
    out = {"command": "python benchmarks/bench_loop_repair.py " + " ".join(argv or sys.argv[1:]),
           "run": str(args.run or "shipped"), "programs": len(features), "n_points": CEILING_POINTS}
    cds: dict[str, dict] = {}
    for name, cfg in DECODINGS.items():
        decoded = tokenizer.decode(sequences, name_prefix="real", cfg=cfg)
        fails, cds[name], separated = Counter(), {}, 0
        for i, (f, prog) in enumerate(zip(features, decoded)):
            if isinstance(prog, Exception):
                fails[kind_of(plain_reason(prog))] += 1
                continue
            separated += prog.meta.get("separated_loops", 0)
            r = pair_metrics_limited(prog, f["program_json"], CEILING_POINTS, i)
            if "metrics" in r:
                cds[name][f["id"]] = r["metrics"]["cd"] * SCALE
            else:
                fails[kind_of(r["error"])] += 1
        ok = len(cds[name])
        lo, hi = wilson_interval(ok, len(features))
        out[name] = {"compiled": round(ok / len(features), 4), "interval": [round(lo, 4), round(hi, 4)],
                     "failures": dict(fails.most_common()), "loops_separated": separated}
        print(f"{name}: {ok}/{len(features)} compile, failures {dict(fails)}", flush=True)
    both = sorted(set(cds["separated"]) & set(cds["as_decoded"]))
    for name in DECODINGS:
        vals = np.array([cds[name][m] for m in both])
        out[name]["cd_on_both"] = {"n": len(both), "mean": round(float(vals.mean()), 3) if len(both) else None,
                                   "median": round(float(np.median(vals)), 3) if len(both) else None}
        every = np.array(list(cds[name].values()))
        out[name]["cd_compiled"] = {"n": len(every), "mean": round(float(every.mean()), 3) if len(every) else None}
    out["separated_minus_as_decoded"] = paired_row(cds["separated"], cds["as_decoded"])
    return _report(out, args.out)


def generated(run, args, argv) -> int:
    """The --generated report: validity of the samples decoded both ways."""
    import torch

    from img2cadseq.eval.tasks import shape_cloud_limited
    from img2cadseq.pipeline.unconditional import sample_tokens
    from img2cadseq.runs.stages import load_generator
    torch.set_num_threads(2)
    model, tokenizer, _ = load_generator(run)
    tokens = sample_tokens(model, args.generated, 64, args.steps, 0.8, args.seed, torch.device("cpu"))
    out = {"command": "python benchmarks/bench_loop_repair.py " + " ".join(argv or sys.argv[1:]),
           "run": str(args.run or "shipped"), "samples": args.generated, "steps": args.steps}
    for name, cfg in DECODINGS.items():
        fails, valid, separated = Counter(), 0, 0
        for i, prog in enumerate(tokenizer.decode(tokens, name_prefix="sample", cfg=cfg)):
            if isinstance(prog, Exception):
                fails[kind_of(plain_reason(prog))] += 1
                continue
            separated += prog.meta.get("separated_loops", 0)
            r = shape_cloud_limited(prog, 0, i, cloud=False)
            if r["valid"]:
                valid += 1
            else:
                fails[kind_of(r["error"])] += 1
        lo, hi = wilson_interval(valid, args.generated)
        out[name] = {"valid": round(valid / args.generated, 4), "interval": [round(lo, 4), round(hi, 4)],
                     "failures": dict(fails.most_common()), "loops_separated": separated}
        print(f"{name}: {valid}/{args.generated} valid, failures {dict(fails)}", flush=True)
    return _report(out, args.out)


def _report(out: dict, path: str | None) -> int:
    text = json.dumps(out, indent=1)
    if path:
        Path(path).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
