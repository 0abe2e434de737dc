"""The main job, end to end on whatever machine it runs on. So far:

1. parts: generate --n procedural parts; STEP, DeepCAD JSON and summary.json in OUT/parts;
2. data: prepare the same parts on Ray Data (points, labels, renders, features) into
   OUT/data (parquet shards + manifest.json; a rerun resumes).

Later stages (training, reconstruction) are added here as they land.

    python jobs/run_all.py --out runs/demo [--n 48] [--seed 0]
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
