"""Statistics of a set of sketch-and-extrude programs, to compare generators with real data.

`program_stats(programs, failed_to_read)` gives extrudes per part (mean and the 1..8
distribution), loops per sketch, curves per loop and per sketch, the arc share (arcs and
full circles over all curves), faces per compiled solid, operation, extent and off-axis
plane shares, the largest box extent, and the validity rate (compiles to one valid solid;
programs that could not even be read count as invalid). `markdown_table` puts several
such reports side by side.
"""
from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from img2cadseq.cad import kernel
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.program import Arc, CADProgram, Circle

MAX_EXTRUDES = 8


def _mean(values) -> float | None:
    return round(float(np.mean(values)), 3) if len(values) else None


def _shares(counter: Counter, keys: Sequence[str]) -> dict:
    total = sum(counter.values()) or 1
    return {k: round(counter.get(k, 0) / total, 3) for k in keys}


def _off_axis(normal) -> bool:
    return float(np.max(np.abs(np.asarray(normal, dtype=float)))) < 1.0 - 1e-6


def program_stats(programs: Sequence[CADProgram], failed_to_read: int = 0, compile_parts: bool = True) -> dict:
    extrudes = [len(p.extrudes) for p in programs]
    loops, curves_loop, curves_sketch = [], [], []
    kinds, ops, extents, off = Counter(), Counter(), Counter(), 0
    for p in programs:
        for e in p.extrudes:
            ops[e.operation.value] += 1
            extents[e.extent.type.value] += 1
            off += _off_axis(e.plane.normal)
            loops.append(len(e.loops))
            curves_sketch.append(sum(len(lp.curves) for lp in e.loops))
            for lp in e.loops:
                curves_loop.append(len(lp.curves))
                for c in lp.curves:
                    kinds["arc" if isinstance(c, Arc) else "circle" if isinstance(c, Circle) else "line"] += 1
    faces, sizes, valid = [], [], 0
    if compile_parts:
        for p in programs:
            try:
                info = kernel.solid_info(kernel.compile_program(p))
            except CADError:
                continue
            if info.valid and info.solids == 1:
                valid += 1
                faces.append(info.faces)
                lo, hi = np.asarray(info.bbox[0]), np.asarray(info.bbox[1])
                sizes.append(float(np.max(hi - lo)))
    n_curves = sum(kinds.values()) or 1
    dist = Counter(min(k, MAX_EXTRUDES) for k in extrudes)
    total = len(programs) + failed_to_read
    return {
        "parts": len(programs), "unreadable": failed_to_read,
        "extrudes_mean": _mean(extrudes),
        "extrudes_dist": {k: round(dist.get(k, 0) / max(len(extrudes), 1), 3) for k in range(1, MAX_EXTRUDES + 1)},
        "loops_per_sketch": _mean(loops),
        "loops_dist": {k: round(sum(1 for v in loops if min(v, 6) == k) / max(len(loops), 1), 3) for k in range(1, 7)},
        "curves_per_loop": _mean(curves_loop), "curves_per_loop_max": max(curves_loop, default=None),
        "curves_per_sketch": _mean(curves_sketch),
        "arc_share": round((kinds["arc"] + kinds["circle"]) / n_curves, 3),
        "arc_only_share": round(kinds["arc"] / n_curves, 3), "circle_share": round(kinds["circle"] / n_curves, 3),
        "faces_mean": _mean(faces), "faces_median": float(np.median(faces)) if faces else None,
        "ops": _shares(ops, ("New", "Join", "Cut", "Intersect")),
        "extents": _shares(extents, ("OneSide", "Symmetric", "TwoSides")),
        "off_axis_share": round(off / max(sum(ops.values()), 1), 3),
        "size_median_m": round(float(np.median(sizes)), 4) if sizes else None,
        "validity_rate": round(valid / total, 3) if compile_parts and total else None,
    }


_ROWS = [
    ("parts", lambda s: f"{s['parts']}" + (f" (+{s['unreadable']} unreadable)" if s["unreadable"] else "")),
    ("extrudes per part (mean)", lambda s: s["extrudes_mean"]),
    *[(f"extrudes = {k}" + ("+" if k == MAX_EXTRUDES else ""), lambda s, k=k: s["extrudes_dist"][k])
      for k in range(1, MAX_EXTRUDES + 1)],
    ("loops per sketch (mean)", lambda s: s["loops_per_sketch"]),
    ("sketches with 1 / 2 / 3 / 4 / 5 / 6+ loops",
     lambda s: " / ".join(f"{s['loops_dist'][k]:.2f}" for k in range(1, 7))),
    ("curves per loop (mean / max)", lambda s: f"{s['curves_per_loop']} / {s['curves_per_loop_max']}"),
    ("curves per sketch (mean)", lambda s: s["curves_per_sketch"]),
    ("arc share (arcs + circles)", lambda s: f"{s['arc_share']} ({s['arc_only_share']} + {s['circle_share']})"),
    ("faces per solid (mean / median)", lambda s: f"{s['faces_mean']} / {s['faces_median']}"),
    ("ops New / Join / Cut / Intersect", lambda s: " / ".join(f"{v:.2f}" for v in s["ops"].values())),
    ("extents OneSide / Symmetric / TwoSides", lambda s: " / ".join(f"{v:.2f}" for v in s["extents"].values())),
    ("off-axis plane share", lambda s: s["off_axis_share"]),
    ("largest extent, median (m)", lambda s: s["size_median_m"]),
    ("validity rate (one valid solid)", lambda s: s["validity_rate"]),
]


def markdown_table(reports: dict[str, dict]) -> str:
    names = list(reports)
    lines = ["| statistic | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, cell in _ROWS:
        lines.append(f"| {label} | " + " | ".join(str(cell(reports[n])) for n in names) + " |")
    return "\n".join(lines)
