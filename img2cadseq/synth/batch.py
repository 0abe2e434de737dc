"""Write a batch of generated parts: <name>.json (DeepCAD) + <name>.step (mm) each,
and summary.json. A part that fails is recorded with its reason; the batch goes on.
With the random generator (or mix), a random part that repeats an earlier one
(`random_parts.signature`) is not written and is listed under "duplicates"."""
from __future__ import annotations

import json
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import write_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.synth.generators import DEFAULT_GENERATOR, check_families, check_generator, generate_part, part_name


def write_synth_batch(n: int, seed: int, out: Path, progress: bool = True,
                      generator: str = DEFAULT_GENERATOR, family_names: Sequence[str] = ()) -> dict:
    check_generator(generator)
    family_names = check_families(family_names) or None
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    failures, duplicates, families, valid_single, seen = [], [], Counter(), 0, {}
    for i in range(n):
        name = part_name(i, seed, generator, family_names)
        try:
            program = generate_part(i, seed, generator, family_names)
            families[program.meta.get("family", program.meta.get("generator", "unknown"))] += 1
            sig = program.meta.get("signature")
            if sig is not None and sig in seen:
                duplicates.append({"name": name, "duplicate_of": seen[sig]})
                continue
            if sig is not None:
                seen[sig] = name
            shape = kernel.compile_program(program)
            info = kernel.solid_info(shape)
            bbox_mm = [[v * kernel.METRES_TO_MM for v in c] for c in info.bbox]
            write_deepcad_json(program, out / f"{program.name}.json", info.bbox)
            kernel.export_step(shape, out / f"{program.name}.step")
            valid_single += info.valid and info.solids == 1
            if not (info.valid and info.solids == 1):
                failures.append({"name": program.name, "reason": f"valid={info.valid}, solids={info.solids}",
                                 "bbox_mm": bbox_mm})
        except CADError as e:
            failures.append({"name": name, "reason": f"{type(e).__name__}: {e}"})
        done = i + 1
        if progress and (done % 25 == 0 or done == n):
            print(f"  synth: {done}/{n} parts, {len(failures)} failed, {len(duplicates)} duplicates, "
                  f"{time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    written = n - len(duplicates) - sum("bbox_mm" not in f for f in failures)
    summary = {"n": n, "seed": seed, "generator": generator, "written": written,
               "valid_single_solid": valid_single, "failed": len(failures),
               "families": dict(families), "seconds": round(time.perf_counter() - t0, 2),
               "failures": failures}
    if generator != DEFAULT_GENERATOR:
        summary["duplicates"] = duplicates
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
