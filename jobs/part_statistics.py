"""Statistics of generated parts beside real DeepCAD programs, as one markdown table (+ JSON).

    python jobs/part_statistics.py --generated random:300:0 --generated families:300:0 \
        --deepcad ../shared/data/cadprompt --json stats.json

--generated GENERATOR:N:SEED (repeatable) generates a batch (`synth.generators.generate`,
near-duplicates dropped); --deepcad DIR (repeatable) reads every DeepCAD cad_json file in
a folder (a file that fails to read counts against the validity rate). Every part is
compiled to count its faces. Each column is described in `cad.part_stats`.
"""
import argparse
import json
import sys
import time
from pathlib import Path

from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.part_stats import markdown_table, program_stats
from img2cadseq.synth.generators import GENERATORS, generate


def _generated(spec: str) -> tuple[str, dict]:
    try:
        generator, n, seed = spec.split(":")
        n, seed = int(n), int(seed)
    except ValueError:
        raise SystemExit(f"part_statistics: error: --generated wants GENERATOR:N:SEED, got {spec!r}") from None
    if generator not in GENERATORS or n < 1 or seed < 0:
        raise SystemExit(f"part_statistics: error: bad --generated {spec!r} "
                         f"(generator one of {', '.join(GENERATORS)}, N >= 1, SEED >= 0)")
    t0 = time.perf_counter()
    kept, dropped = generate(n, seed, generator)
    stats = program_stats(kept)
    stats.update(generated=n, near_duplicates_dropped=len(dropped), seconds=round(time.perf_counter() - t0, 1))
    return f"{generator} (n={n}, seed={seed})", stats


def _deepcad(folder: str) -> tuple[str, dict]:
    root = Path(folder)
    files = sorted(p for p in root.glob("*.json") if p.name != "train_val_test_split.json")
    if not files:
        raise SystemExit(f"part_statistics: error: no DeepCAD .json files in {root}")
    programs, unreadable = [], 0
    for path in files:
        try:
            programs.append(read_deepcad_json(path))
        except (CADError, ValueError, KeyError):
            unreadable += 1
    return f"{root.name} (DeepCAD)", program_stats(programs, unreadable)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generated", action="append", default=[], metavar="GENERATOR:N:SEED")
    ap.add_argument("--deepcad", action="append", default=[], metavar="DIR")
    ap.add_argument("--json", help="also write every report to this JSON file")
    args = ap.parse_args(argv)
    if not args.generated and not args.deepcad:
        ap.error("give at least one --generated or --deepcad")
    reports = dict([_generated(s) for s in args.generated] + [_deepcad(d) for d in args.deepcad])
    print(markdown_table(reports))
    if args.json:
        Path(args.json).write_text(json.dumps(reports, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
