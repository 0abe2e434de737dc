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
- lengths written as a designer would where they are on the design grid: a length within
  1e-11 of itself of a 0.1 mm or 1/64 in multiple is that multiple, at its precision
  (12.8, not 12.8000000000343: `design_grid.grid_text`); any other with the fewest digits
  (12 significant, more where needed) from which `float(text) / K` gives back the
  program's number to 2 units in its last place (exactly for an arc's mid point, from
  which its sweep is computed, grid or not).

Equal dimensions are named once, in the block "# Shared dimensions (mm)" above the first
feature, so that editing one edits all its uses: a circle radius written by two or more
circles becomes `r_n`, an extrude depth written by two or more chains (several extrudes,
or the profiles of one) `depth_n`, and the centre of two or more circles concentric in
one extrude's sketch `cx_n, cy_n`; each line's comment says where it is used, and the
`# Extrude` comment names its depth's variable (`depth 10 mm (depth_1)`). "Equal" means
written with the same text (the digits above), so the variable carries that exact text
and the round trip is as exact as with literals; values that differ in the digits
written are not merged (snap near-equal values before writing), and values used once
stay literals (`min_uses=1` names every radius, depth and circle centre instead: the
form of the server's page edits those). Line and arc points are always literals.
"""
from __future__ import annotations

import math

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.design_grid import grid_text
from img2cadseq.cad.frames import block_in_frame
from img2cadseq.cad.program import Arc, CADProgram, Circle, Line, Loop, Operation

SHARED_HEADER = "# Shared dimensions (mm): edit one to change every feature that uses it"
_COMBINE = {Operation.NEW: "union", Operation.JOIN: "union", Operation.CUT: "cut",
            Operation.INTERSECT: "intersect"}


def _num(v: float) -> str:
    s = f"{v:.12g}"
    return "0" if s == "-0" else s


def _len(v: float, k: float, ulps: int = 2) -> str:
    """v * k on the design grid at its precision (ulps > 0 only: see the module docstring),
    else with 12 significant digits, or more where needed for float(text) / k to give
    back v to `ulps` units in its last place: 25.4, not 25.400000000000002, for 0.0254 m."""
    v = float(v)
    if ulps:
        on_grid = grid_text(v * k)
        if on_grid is not None:
            return on_grid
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


def _loop_calls(loop: Loop, k: float, names: dict | None = None) -> list[str]:
    """The chain calls drawing `loop`; `names` (see `_SharedDims.names`) maps the text of a
    circle's radius / centre coordinate to the variable written instead of it."""
    c0 = loop.curves[0]
    if isinstance(c0, Circle):
        names = names or {}
        cx, cy, r = _len(c0.center[0], k), _len(c0.center[1], k), _len(c0.radius, k)
        cx, cy = names.get(("cx", cx, cy), cx), names.get(("cy", cx, cy), cy)
        return [f".moveTo({cx}, {cy}).circle({names.get(('r', r), r)})"]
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


class _SharedDims:
    """Values written identically more than once, named as variables (see the module
    docstring): circle radii (`r_n`), extrude depths (`depth_n`) and the centre of circles
    concentric within one extrude's sketch (`cx_n`, `cy_n`)."""

    def __init__(self):
        self.uses: dict[tuple, list[tuple[str, str]]] = {}  # key -> [(chain, loop label)], in script order

    def use(self, key: tuple, chain: str, label: str = "") -> None:
        self.uses.setdefault(key, []).append((chain, label))

    def finish(self, min_uses: int = 2) -> None:
        """Name the keys used at least `min_uses` times, numbered per kind in first-use order."""
        self.names: dict[tuple, str] = {}
        self.block: list[str] = []
        count = {"r": 0, "depth": 0, "c": 0}
        for key, uses in self.uses.items():
            if len(uses) < min_uses:
                continue
            kind = key[0]
            count[kind] += 1
            n = count[kind]
            where = _where(uses)
            if kind == "r":
                self.names[key] = f"r_{n}"
                self.block.append(f"r_{n} = {key[1]}  # radius of {where}")
            elif kind == "depth":
                self.names[key] = f"depth_{n}"
                self.block.append(f"depth_{n} = {key[1]}  # depth of {where}")
            else:  # concentric circles: ("c", extrude index, x text, y text)
                self.names[("cx", key[2], key[3], key[1])] = f"cx_{n}"
                self.names[("cy", key[2], key[3], key[1])] = f"cy_{n}"
                what = "concentric " if len(uses) > 1 else ""
                self.block.append(f"cx_{n} = {key[2]}  # centre x of {what}{where}")
                self.block.append(f"cy_{n} = {key[3]}  # centre y of the same")

    def for_extrude(self, i: int) -> dict:
        """`names` for `_loop_calls` in extrude i: keys without the extrude index."""
        out = {k: v for k, v in self.names.items() if k[0] == "r"}
        out.update({k[:3]: v for k, v in self.names.items() if k[0] in ("cx", "cy") and k[3] == i})
        return out


def _where(uses: list[tuple[str, str]]) -> str:
    """Where `uses` are, by chain and loop: 'extrude_1 holes 1-3, extrude_2_1 to
    extrude_2_4 outer loop'; for depths (no loop labels), 'Extrude 2 (4 profiles)'."""
    if not any(label for _, label in uses):
        count: dict[str, int] = {}
        for chain, _ in uses:
            i = chain.split("_")[1]
            count[i] = count.get(i, 0) + 1
        return ", ".join(f"Extrude {i}" + (f" ({n} profiles)" if n > 1 else "") for i, n in count.items())
    by_chain: dict[str, list[str]] = {}
    for chain, label in uses:
        by_chain.setdefault(chain, []).append(label)
    runs: list[list] = []  # [first chain, last chain, words]: consecutive chains saying the same
    for chain, labels in by_chain.items():
        words = []
        if "outer loop" in labels:
            words.append("outer loop")
        holes = [int(x.split()[1]) for x in labels if x.startswith("hole ")]
        if holes:
            words.append(("hole " if len(holes) == 1 else "holes ") + _runs(holes))
        words = " and ".join(words)
        if runs and runs[-1][2] == words and _next_profile(runs[-1][1], chain):
            runs[-1][1] = chain
        else:
            runs.append([chain, chain, words])
    return ", ".join(f"{a} {w}" if a == b else f"{a} to {b} {w.replace('outer loop', 'outer loops')}"
                     for a, b, w in runs)


def _next_profile(a: str, b: str) -> bool:
    """b is the chain of the profile after a's in the same extrude (extrude_i_j)."""
    pa, pb = a.split("_"), b.split("_")
    return len(pa) == len(pb) == 3 and pa[1] == pb[1] and int(pb[2]) == int(pa[2]) + 1


def _runs(ns: list[int]) -> str:
    """[1, 2, 3, 5] -> '1-3, 5'."""
    out, first = [], 0
    for j in range(1, len(ns) + 1):
        if j == len(ns) or ns[j] != ns[j - 1] + 1:
            a, b = ns[first], ns[j - 1]
            out.append(str(a) if a == b else f"{a}, {b}" if b == a + 1 else f"{a}-{b}")
            first = j
    return ", ".join(out)


def program_to_cadquery_script(program: CADProgram, to_mm: float = 1000.0, min_uses: int = 2) -> str:
    """CadQuery source for the program; `to_mm` converts its units (metres: 1000). A
    radius, depth or circle centre written at least `min_uses` times is a variable."""
    k = to_mm
    # First pass: what each extrude writes, and which values it writes more than once.
    feats, shared = [], _SharedDims()
    for i, ext in enumerate(program.extrudes, 1):
        plane, loops, depth = block_in_frame(ext, ext.plane.x_axis)
        groups, first = [], 0  # block_in_frame keeps the loops in profile order
        for prof in ext.profiles:
            groups.append(_outer_first(loops[first:first + len(prof.loops)]))
            first += len(prof.loops)
        names = [f"extrude_{i}" if len(groups) == 1 else f"extrude_{i}_{j}" for j in range(1, len(groups) + 1)]
        d = _len(depth, k)
        for name, group in zip(names, groups):
            for m, loop in enumerate(group):
                c0 = loop.curves[0]
                if isinstance(c0, Circle):
                    label = "outer loop" if m == 0 else f"hole {m}"
                    shared.use(("c", i, _len(c0.center[0], k), _len(c0.center[1], k)), name, label)
                    shared.use(("r", _len(c0.radius, k)), name, label)
            shared.use(("depth", d), name)
        feats.append((i, ext, plane, groups, names, d))
    shared.finish(min_uses)

    lines = [
        f'"""CadQuery script for {program.name or "a CAD program"}, written by img2cadseq.',
        "",
        "Units: millimetres. Edit the numbers and re-run; the solid is left in `result`.",
        '"""',
        f"# img2cadseq: 1 program unit = {_num(to_mm)} mm",
        "import cadquery as cq",
        "",
    ]
    if shared.block:
        lines.append(SHARED_HEADER)
        lines += shared.block
        lines.append("")
    for i, ext, plane, groups, names, d in feats:
        lo, _ = ext.extent.interval()
        ext_desc = {"OneSide": "one side", "Symmetric": "symmetric", "TwoSides": "two sides"}[ext.extent.type.value]
        d_name = shared.names.get(("depth", d))
        lines.append(f"# Extrude {i} ({ext.name or 'unnamed'}): {ext.operation.value}, {ext_desc}, "
                     f"depth {d} mm{f' ({d_name})' if d_name else ''} starting {_len(lo, k)} mm along the normal")
        lines.append(f"plane_{i} = cq.Plane(origin={_vec(plane.origin, k)}, "
                     f"xDir={_vec(plane.x_axis)}, normal={_vec(plane.normal)})")
        loop_names = shared.for_extrude(i)
        for name, group in zip(names, groups):
            lines.append(f"{name} = (")
            lines.append(f"    cq.Workplane(plane_{i})")
            for m, loop in enumerate(group):
                tag = "  # outer loop" if m == 0 else f"  # hole {m}"
                calls = _loop_calls(loop, k, loop_names)
                lines.append("    " + "".join(calls[:1]) + tag)
                lines += ["    " + c for c in calls[1:]]
            lines.append(f"    .extrude({d_name or d})")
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
