"""Rounding to the design grid on real DeepCAD files (cad snap):

    python benchmarks/bench_design_grid.py [--real ../shared/data/cadprompt] [--n 100] [--out bench.json]

For each real file (DeepCAD JSON, metres: its size is known):
- exact: the file as it is, through `snap_program` with its own size (what `cad snap`
  does by default): how many values move and by how much at most (an exact file must
  come back unchanged);
- perturbed: every distinct length times (1 +- u), u uniform in [0.15 %, 0.3 %] with a
  random sign, equal values alike (`perturb_consistently`), then snapped with and without
  rounding: the relative volume error against the original, the share of rounded values
  that land back on the original's value, and the design system detected.
Programs that do not compile are skipped and counted.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.snap import _roundable, part_size, snap_program
from img2cadseq.cad.snap_measure import perturb_consistently

ROUND_RELATIONS = ("round radius", "round extent", "round offset")


def _volume(program) -> float:
    return kernel.compile_valid(program)[1].volume


def _noise(value: float, rng) -> float:
    return value * (1.0 + rng.choice((-1.0, 1.0)) * rng.uniform(0.0015, 0.003))


def measure(path: Path, seed: int) -> dict:
    program = read_deepcad_json(path)
    v0 = _volume(program)
    size_mm = part_size(program)[1] * 1000.0
    exact, rep = snap_program(program, size_mm=size_mm, validate=False)
    moved = [r for r in rep["snaps"] if r["relation"] in ROUND_RELATIONS]
    max_move_mm = max((abs(np.asarray(r["before"], float) - r["after"]).max() * 1000.0 for r in moved), default=0.0)
    noisy = perturb_consistently(program, _noise, seed=seed)
    noisy_mm = part_size(noisy)[1] * 1000.0     # what `cad snap` reads from the noisy file
    plain, _ = snap_program(noisy, size_mm=noisy_mm, validate=False, round_values=False)
    rounded, rep_r = snap_program(noisy, size_mm=noisy_mm, validate=False)
    truth = {round(v, 9) for v in _roundable(program)}
    after = [round(r["after"], 9) for r in rep_r["snaps"] if r["group"] in ("radii", "extents", "planes")]
    return {"id": path.stem, "units": rep["units"], "exact_values_moved": len(moved), "exact_max_move_mm": max_move_mm,
            "exact_changed_volume": abs(_volume(exact) - v0) / v0 if moved else 0.0,
            "noisy_volume_error": abs(_volume(noisy) - v0) / v0,
            "snapped_volume_error": abs(_volume(plain) - v0) / v0,
            "rounded_volume_error": abs(_volume(rounded) - v0) / v0,
            "rounded_values": len(after), "restored_values": sum(a in truth for a in after),
            "roundable_values": len(truth)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "cadprompt"))
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    files = sorted(Path(args.real).glob("*.json"))[:args.n]
    if not files:
        print(f"bench_design_grid: no DeepCAD JSON under {args.real}", file=sys.stderr)
        return 2
    t0, rows, skipped = time.time(), [], 0
    for i, f in enumerate(files):
        try:
            rows.append(measure(f, args.seed + i))
        except (CADError, ValueError, ArithmeticError):
            skipped += 1
    def mean(k):
        return float(np.mean([r[k] for r in rows]))

    def median(k):
        return float(np.median([r[k] for r in rows]))
    summary = {"files": len(files), "measured": len(rows), "skipped": skipped,
               "units": {u: sum(r["units"] == u for r in rows) for u in sorted({r["units"] for r in rows})},
               "exact_files_changed": sum(r["exact_values_moved"] > 0 for r in rows),
               "exact_max_move_mm": max(r["exact_max_move_mm"] for r in rows),
               "exact_max_volume_change": max(r["exact_changed_volume"] for r in rows),
               **{f"{k}_mean": mean(k) for k in ("noisy_volume_error", "snapped_volume_error", "rounded_volume_error")},
               **{f"{k}_median": median(k) for k in ("noisy_volume_error", "snapped_volume_error",
                                                     "rounded_volume_error")},
               "rounded_values": sum(r["rounded_values"] for r in rows),
               "restored_values": sum(r["restored_values"] for r in rows),
               "roundable_values": sum(r["roundable_values"] for r in rows),
               "seconds": round(time.time() - t0, 1)}
    print(json.dumps(summary, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
