"""Compile throughput (programs/s, one warm process, one core) on generated parts and on
the real DeepCAD samples, and how the time splits between OpenCascade and this
package's own Python.

    python benchmarks/bench_compile.py [--n 300] [--repeat 20] [--deepcad ../shared/data/deepcad]

The split comes from cProfile: time inside OCP's native calls counts as OCC, time in
img2cadseq's Python functions as ours, the rest (numpy, stdlib) as other. cProfile
inflates Python-heavy code, so the wall-clock of `validate_program` (pure Python) is
printed beside it as a cross-check. Run it on an idle machine; compare ratios, not
absolute numbers, across machines.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import statistics
import sys
import time
from pathlib import Path

from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.synth.families import generate


def timed_compiles(programs, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        for p in programs:
            t = time.perf_counter()
            try:
                kernel.compile_program(p)
            except CADError:
                pass
            times.append(time.perf_counter() - t)
    return times


def split(programs) -> dict:
    prof = cProfile.Profile()
    prof.enable()
    for p in programs:
        try:
            kernel.compile_program(p)
        except CADError:
            pass
    prof.disable()
    stats = pstats.Stats(prof).stats
    occ = ours = other = 0.0
    for (filename, _, name), (_, _, tottime, _, _) in stats.items():
        if filename == "~" and "OCP" in name:
            occ += tottime
        elif "img2cadseq" in filename:
            ours += tottime
        else:
            other += tottime
    total = occ + ours + other
    return {"occ_share": occ / total, "img2cadseq_share": ours / total, "other_share": other / total}


def validate_share(programs, repeat: int) -> float:
    t = time.perf_counter()
    for _ in range(repeat):
        for p in programs:
            try:
                kernel.validate_program(p)
            except CADError:
                pass
    return time.perf_counter() - t


def report(label: str, programs, repeat: int) -> dict:
    kernel.compile_program(programs[0])  # warm-up
    times = timed_compiles(programs, repeat)
    total = sum(times)
    val = validate_share(programs, repeat)
    out = {"programs": len(programs), "repeat": repeat, "programs_per_s": len(times) / total,
           "median_ms": 1000 * statistics.median(times), "p95_ms": 1000 * sorted(times)[int(0.95 * len(times))],
           "validate_wall_share": val / total, **split(programs)}
    print(f"{label}: {out['programs_per_s']:.1f} programs/s (median {out['median_ms']:.2f} ms, "
          f"p95 {out['p95_ms']:.2f} ms); cProfile split: OCC {100 * out['occ_share']:.0f}%, "
          f"img2cadseq {100 * out['img2cadseq_share']:.0f}%, other {100 * out['other_share']:.0f}%; "
          f"validate_program wall share {100 * out['validate_wall_share']:.1f}%")
    return out


def main(argv=None) -> int:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="generated parts")
    ap.add_argument("--repeat", type=int, default=20, help="passes over the DeepCAD samples")
    ap.add_argument("--deepcad", default=str(here.parent / "shared" / "data" / "deepcad"))
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    results = {"synth": report("generated parts", generate(args.n, seed=1), 1)}
    files = sorted(Path(args.deepcad).glob("0*.json"))
    programs = []
    for f in files:
        try:
            programs.append(read_deepcad_json(f))
        except CADError:
            pass
    if programs:
        results["deepcad"] = report(f"DeepCAD samples ({len(programs)} files)", programs, args.repeat)
    else:
        print(f"no DeepCAD samples at {args.deepcad}; skipped", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
