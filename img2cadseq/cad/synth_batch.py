"""Write a batch of generated parts: <name>.json (DeepCAD) + <name>.step (mm) each,
and summary.json. A part that fails is recorded with its reason; the batch goes on."""
from __future__ import annotations

import json
import sys
import time
from collections import Counter
from pathlib import Path

from . import kernel
from .deepcad_json import write_deepcad_json
from .errors import CADError
from .synth import generate


def write_synth_batch(n: int, seed: int, out: Path, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    failures, families, valid_single = [], Counter(), 0
    programs = generate(n, seed)
    for i, program in enumerate(programs, 1):
        families[program.meta.get("family", "unknown")] += 1
        try:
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
            failures.append({"name": program.name, "reason": f"{type(e).__name__}: {e}"})
        if progress and (i % 25 == 0 or i == n):
            print(f"  synth: {i}/{n} parts, {len(failures)} failed, {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr, flush=True)
    summary = {"n": n, "seed": seed, "written": n - sum("bbox_mm" not in f for f in failures),
               "valid_single_solid": valid_single, "failed": len(failures),
               "families": dict(families), "seconds": round(time.perf_counter() - t0, 2),
               "failures": failures}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
