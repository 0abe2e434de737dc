"""The unconditional protocol's ceiling: training parts scored as if a generator drew them.

    python benchmarks/cov_ceiling.py --data DATA [--samples 200] [--valid 151]
        [--split heldout] [--seed 0] [--json FILE]
    python benchmarks/cov_ceiling.py --metrics RUN/eval_unconditional/metrics.json [--json FILE]

(`--metrics`: the data, split, seed, samples and valid samples of that evaluation.)

`img2cadseq evaluate --setting unconditional` scores `--samples` sequences against draws of
`metrics.reference_subset_size(samples, held-out)` held-out shapes. COV and MMD depend on
those sizes as much as on the model, so this script scores `--valid` parts drawn from the
training split (a "generator" that samples real parts of the same mix) by the same
protocol, the same draws (seed) and the same point counts, against the same held-out split:
what a perfect sampler of the training distribution would score at these sizes. It also
gives the figures against the whole held-out split (the draw used before
`reference_subset_size`). Nothing is trained or sampled; the parts compile on Ray.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from img2cadseq.config import ConfigError
from img2cadseq.eval import metrics as M
from img2cadseq.eval.dataset import EVAL_SPLITS, EvalData
from img2cadseq.eval.evaluate import unconditional_clouds, unconditional_protocol
from img2cadseq.ray_session import ray_session


def ceiling(data: str, samples: int, valid: int, split: str, seed: int, repeats: int = 10) -> dict:
    ds = EvalData(data)
    split, rows = ds.heldout_rows(split)
    train = ds.ids("train")
    if valid < 1 or valid > len(train):
        raise ConfigError(f"--valid must be in 1..{len(train)} (the training parts)")
    pick = [train[i] for i in np.random.default_rng(seed + 1).permutation(len(train))]
    with ray_session():
        from img2cadseq.eval.tasks import pairwise_chamfer_on_ray  # Ray and OCC: loaded only where needed
        ref = unconditional_clouds([ds.programs[ds.images.ids[r]] for r in rows], seed)  # as the evaluation's
        gen = []  # the first `valid` training parts (in the shuffled order) that compile
        for start in range(0, len(pick), valid):
            gen += unconditional_clouds([ds.programs[m] for m in pick[start:start + valid]], seed + start)
            if len(gen) >= valid:
                break
        gen = gen[:valid]
        full = pairwise_chamfer_on_ray(gen, ref)
    out = {"data": str(data), "split": split, "references": len(ref), "generated": len(gen), "samples": samples,
           "draws": {}}
    for name, size in (("protocol", M.reference_subset_size(samples, len(ref))), ("all_references", len(ref))):
        p = unconditional_protocol(gen, ref, size, repeats, seed, full)
        out["draws"][name] = {"subset_size": size, "mean": p["mean"], "std": p["std"]}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--metrics", help="an unconditional metrics.json: its settings instead of the next five")
    ap.add_argument("--data", help="the prepared data the evaluation used")
    ap.add_argument("--samples", type=int, default=200, help="the evaluation's --samples (sets the reference draw)")
    ap.add_argument("--valid", type=int, default=151, help="training parts scored (the model's valid samples)")
    ap.add_argument("--split", default="heldout", choices=EVAL_SPLITS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    try:
        if args.metrics:
            m = json.loads(Path(args.metrics).read_text()) if Path(args.metrics).is_file() else None
            if not m or not m.get("unconditional"):
                raise ConfigError(f"--metrics: {args.metrics} is not an unconditional evaluation's metrics.json")
            args.data, args.split, args.seed = m["data"], m["split"], m["seed"]
            args.samples, args.valid = m["unconditional"]["samples"], m["unconditional"]["valid"]
        if not args.data:
            raise ConfigError("give --data or --metrics")
        if args.samples < 1:
            raise ConfigError("--samples must be at least 1")
        if not Path(args.data).is_dir():
            raise ConfigError(f"--data: no such folder {args.data}")
        out = ceiling(args.data, args.samples, args.valid, args.split, args.seed)
    except ConfigError as e:
        print(f"cov_ceiling: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
