"""A part's named dimensions, and the part rebuilt with some of them changed.

A script written by `cq_script.program_to_cadquery_script(..., min_uses=1)` names every
circle radius (`r_n`), extrude depth (`depth_n`) and circle centre (`cx_n`, `cy_n`) in
its block of variables; equal values share one name, so an edit keeps the relations
`cad snap` made exact. `part_variables` lists that block; `edited_program` writes new
values into it and reads the script back as `cad import-script` does, so an edited part
is exactly what a user gets by editing the script by hand.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass

from img2cadseq.cad.design_grid import designer_text
from img2cadseq.cad.errors import InvalidInputError
from img2cadseq.cad.program import CADProgram
from img2cadseq.cad.script_import import DEFAULT_MM_PER_UNIT, program_from_cadquery_script

_LINE = re.compile(r"^(?P<name>(?P<prefix>r|depth|cx|cy)_\d+) = (?P<value>\S+)  # (?P<where>.*)$")
KINDS = {"r": "radius", "depth": "extent", "cx": "length", "cy": "length"}
POSITIVE_KINDS = ("radius", "extent")
_UNITS = re.compile(r"^# img2cadseq: 1 program unit = (\S+) mm$", re.M)


class EditError(InvalidInputError):
    """An edit that cannot be made: the message is one line and names the variable."""


@dataclass(frozen=True)
class Variable:
    name: str
    value: float   # as the script writes it (the part's JSON keeps the program's own number)
    unit: str
    kind: str      # radius | extent | length
    where: str     # the features that use it, as the script's comment says
    text: str = ""  # the value as a designer writes it (`design_grid.designer_text`); set from value

    def __post_init__(self):
        if not self.text:
            object.__setattr__(self, "text", designer_text(self.value))

    def to_dict(self) -> dict:
        return asdict(self)


def part_variables(source: str, unit: str = "mm") -> list[Variable]:
    """The script's named dimensions, in the order it declares them."""
    out = []
    for line in source.splitlines():
        m = _LINE.match(line)
        if m:
            where = m["where"]
            if where == "centre y of the same" and out and out[-1].name.startswith("cx_"):
                where = out[-1].where.replace("centre x", "centre y", 1)
            out.append(Variable(m["name"], float(m["value"]), unit, KINDS[m["prefix"]], where))
    return out


def mm_per_unit(source: str) -> float:
    """The script's header `# img2cadseq: 1 program unit = K mm` (K; metres without one)."""
    m = _UNITS.search(source)
    return float(m.group(1)) if m else DEFAULT_MM_PER_UNIT


def checked_values(variables: list[Variable], values) -> dict[str, float]:
    """`values` ({name: number}) checked against the part's variables: EditError (one line)
    for no values, more than the part has, an unknown name, a non-number, a value that is
    not finite, or a radius or depth that is not positive."""
    if not isinstance(values, dict) or not values:
        raise EditError("give the new values as {\"variables\": {name: number, ...}}")
    if len(values) > len(variables):
        raise EditError(f"{len(values)} variables given; the part has {len(variables)}")
    known = {v.name: v for v in variables}
    out = {}
    for name, value in values.items():
        if name not in known:
            raise EditError(f"unknown variable {str(name)[:40]!r}; the part has {', '.join(known) or 'none'}")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise EditError(f"{name}: expected a number, got {str(value)[:40]!r}")
        if not math.isfinite(value):
            raise EditError(f"{name}: expected a finite number, got {value}")
        if known[name].kind in POSITIVE_KINDS and not value > 0:
            article = "an" if known[name].kind[0] in "aeiou" else "a"
            raise EditError(f"{name}: {article} {known[name].kind} must be positive, got {value:g}")
        out[name] = float(value)
    return out


def edited_script(source: str, values: dict[str, float]) -> str:
    """The script with each named variable's value replaced (values already checked)."""
    lines = source.splitlines()
    for i, line in enumerate(lines):
        m = _LINE.match(line)
        if m and m["name"] in values:
            lines[i] = f"{m['name']} = {values[m['name']]!r}  # {m['where']}"
    return "\n".join(lines) + ("\n" if source.endswith("\n") else "")


def edited_program(source: str, values: dict, name: str = "") -> tuple[CADProgram, str]:
    """(the program of the edited script, that script): values checked as `checked_values`."""
    checked = checked_values(part_variables(source), values)
    script = edited_script(source, checked)
    return program_from_cadquery_script(script, name=name), script
