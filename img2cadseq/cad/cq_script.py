"""Export a program as a readable, editable CadQuery script.

The script rebuilds the same solid in millimetres and leaves it in `result`, as
CadQuery tools (CQ-editor, cq-cli) expect. Each extrude becomes one Workplane chain
per profile: its outer loop drawn first, then its holes, then `.extrude(depth)` from a
plane placed at the start of the extrude's swept interval.

`img2cadseq cad import-script` (script_import.py) reads such a script back, edits
included. For that the script carries what CadQuery itself does not:
- the header comment `# img2cadseq: 1 program unit = K mm` (K = `to_mm`), by which
  every length is divided on the way back;
- above each plane, the comment `# Extrude i (name): Operation, extent type, depth D mm
  starting S mm along the normal`: the operation (New and Join both become `union`),
  the extent type and, for a two-sided extrude, where the sketch plane lies in the swept
  interval (S);
- lengths written with the fewest digits (12 significant, more where needed) from which
  `float(text) / K` gives back the program's number to 2 units in its last place
  (exactly for an arc's mid point, from which its sweep is computed).
"""
from __future__ import annotations

import math

from . import geometry2d as g2
from .frames import block_in_frame
from .program import Arc, CADProgram, Circle, Line, Loop, Operation

_COMBINE = {Operation.NEW: "union", Operation.JOIN: "union", Operation.CUT: "cut",
            Operation.INTERSECT: "intersect"}


def _num(v: float) -> str:
    s = f"{v:.12g}"
    return "0" if s == "-0" else s


def _len(v: float, k: float, ulps: int = 2) -> str:
    """v * k with 12 significant digits, or more where needed for float(text) / k to give
    back v to `ulps` units in its last place: 25.4, not 25.400000000000002, for 0.0254 m."""
    v = float(v)
    for digits in range(12, 18):
        s = f"{v * k:.{digits}g}"
        if abs(float(s) / k - v) <= ulps * math.ulp(v):
            break
    else:
        s = repr(v * k)
    return "0" if s == "-0" else s


def _pt(p, k: float, ulps: int = 2) -> str:
    return f"{_len(p[0], k, ulps)}, {_len(p[1], k, ulps)}"


def _vec(v, k: float | None = None) -> str:
    """A direction (k None: 12 significant digits) or a point in mm (see `_len`)."""
    return "(" + ", ".join(_num(x) if k is None else _len(x, k) for x in v) + ")"


def _loop_calls(loop: Loop, k: float) -> list[str]:
    c0 = loop.curves[0]
    if isinstance(c0, Circle):
        return [f".moveTo({_pt(c0.center, k)}).circle({_len(c0.radius, k)})"]
    calls = [f".moveTo({_pt(c0.start, k)})"]
    for c in loop.curves:
        if isinstance(c, Line):
            calls.append(f".lineTo({_pt(c.end, k)})")
        elif isinstance(c, Arc):
            # An arc's sweep comes back from its three points: its mid point, computed
            # anyway, is written exactly.
            calls.append(f".threePointArc(({_pt(c.mid, k, 0)}), ({_pt(c.end, k)}))")
    calls.append(".close()")
    return calls


def program_to_cadquery_script(program: CADProgram, to_mm: float = 1000.0) -> str:
    """CadQuery source for the program; `to_mm` converts its units (metres: 1000)."""
    lines = [
        f'"""CadQuery script for {program.name or "a CAD program"}, written by img2cadseq.',
        "",
        "Units: millimetres. Edit the numbers and re-run; the solid is left in `result`.",
        '"""',
        f"# img2cadseq: 1 program unit = {_num(to_mm)} mm",
        "import cadquery as cq",
        "",
    ]
    for i, ext in enumerate(program.extrudes, 1):
        plane, loops, depth = block_in_frame(ext, ext.plane.x_axis)
        lo, _ = ext.extent.interval()
        ext_desc = {"OneSide": "one side", "Symmetric": "symmetric", "TwoSides": "two sides"}[ext.extent.type.value]
        lines.append(f"# Extrude {i} ({ext.name or 'unnamed'}): {ext.operation.value}, {ext_desc}, "
                     f"depth {_len(depth, to_mm)} mm starting {_len(lo, to_mm)} mm along the normal")
        lines.append(f"plane_{i} = cq.Plane(origin={_vec(plane.origin, to_mm)}, "
                     f"xDir={_vec(plane.x_axis)}, normal={_vec(plane.normal)})")
        groups, first = [], 0  # block_in_frame keeps the loops in profile order
        for prof in ext.profiles:
            groups.append(_outer_first(loops[first:first + len(prof.loops)]))
            first += len(prof.loops)
        names = []
        for j, group in enumerate(groups, 1):
            name = f"extrude_{i}" if len(groups) == 1 else f"extrude_{i}_{j}"
            names.append(name)
            lines.append(f"{name} = (")
            lines.append(f"    cq.Workplane(plane_{i})")
            for k, loop in enumerate(group):
                tag = "  # outer loop" if k == 0 else "  # hole"
                calls = _loop_calls(loop, to_mm)
                lines.append("    " + "".join(calls[:1]) + tag)
                lines += ["    " + c for c in calls[1:]]
            lines.append(f"    .extrude({_len(depth, to_mm)})")
            lines.append(")")
        if len(names) > 1:
            lines.append(f"extrude_{i} = " + ".union(".join(names) + ")" * (len(names) - 1))
        if i == 1:
            lines.append(f"result = extrude_{i}")
        else:
            lines.append(f"result = result.{_COMBINE[ext.operation]}(extrude_{i})")
        lines.append("")
    return "\n".join(lines)


def _outer_first(loops: list[Loop]) -> list[Loop]:
    k = g2.outer_loop_index(loops)
    return [loops[k]] + loops[:k] + loops[k + 1:]
