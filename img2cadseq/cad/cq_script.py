"""Export a program as a readable, editable CadQuery script.

The script rebuilds the same solid in millimetres and leaves it in `result`, as
CadQuery tools (CQ-editor, cq-cli) expect. Each extrude becomes one Workplane chain
per profile: its outer loop drawn first, then its holes, then `.extrude(depth)` from a
plane placed at the start of the extrude's swept interval.
"""
from __future__ import annotations

from . import geometry2d as g2
from .frames import block_in_frame
from .program import Arc, CADProgram, Circle, Line, Loop, Operation

_COMBINE = {Operation.NEW: "union", Operation.JOIN: "union", Operation.CUT: "cut",
            Operation.INTERSECT: "intersect"}


def _num(v: float) -> str:
    s = f"{v:.12g}"
    return "0" if s == "-0" else s


def _pt(p, k: float) -> str:
    return f"{_num(p[0] * k)}, {_num(p[1] * k)}"


def _vec(v, k: float = 1.0) -> str:
    return "(" + ", ".join(_num(x * k) for x in v) + ")"


def _loop_calls(loop: Loop, k: float) -> list[str]:
    c0 = loop.curves[0]
    if isinstance(c0, Circle):
        return [f".moveTo({_pt(c0.center, k)}).circle({_num(c0.radius * k)})"]
    calls = [f".moveTo({_pt(c0.start, k)})"]
    for c in loop.curves:
        if isinstance(c, Line):
            calls.append(f".lineTo({_pt(c.end, k)})")
        elif isinstance(c, Arc):
            calls.append(f".threePointArc(({_pt(c.mid, k)}), ({_pt(c.end, k)}))")
    calls.append(".close()")
    return calls


def program_to_cadquery_script(program: CADProgram, to_mm: float = 1000.0) -> str:
    """CadQuery source for the program; `to_mm` converts its units (metres: 1000)."""
    lines = [
        f'"""CadQuery script for {program.name or "a CAD program"}, written by img2cadseq.',
        "",
        "Units: millimetres. Edit the numbers and re-run; the solid is left in `result`.",
        '"""',
        "import cadquery as cq",
        "",
    ]
    for i, ext in enumerate(program.extrudes, 1):
        plane, loops, depth = block_in_frame(ext, ext.plane.x_axis)
        lo, _ = ext.extent.interval()
        ext_desc = {"OneSide": "one side", "Symmetric": "symmetric", "TwoSides": "two sides"}[ext.extent.type.value]
        lines.append(f"# Extrude {i} ({ext.name or 'unnamed'}): {ext.operation.value}, {ext_desc}, "
                     f"depth {_num(depth * to_mm)} mm starting {_num(lo * to_mm)} mm along the normal")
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
            lines.append(f"    .extrude({_num(depth * to_mm)})")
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
