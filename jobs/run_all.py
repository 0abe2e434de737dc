"""The main job. For now: generate a batch of procedural parts and write their STEP
files, DeepCAD JSON and a summary under --out. Later stages (data, training,
reconstruction) are added here as they land.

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
    return 0


if __name__ == "__main__":
    sys.exit(main())
