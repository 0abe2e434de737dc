"""The design grid: the steps a designer's lengths lie on, and rounding onto them.

Two systems, their steps in mm, coarsest first: metric (`METRIC_STEPS_MM`: 1, 0.5,
0.1 mm) and inch (`INCH_STEPS_MM`: 1/8 down to 1/64 in). A value is on a step when it is
within a tenth of the step, 0.5 % of itself and the length tolerance. `design_grid` reads
which system a part's lengths are in, `exactly_on_grid` whether the part is exact already
(a designer's file: nothing of it should move), and `Rounder` takes each value to the
coarsest step it lies near without rounding two distinct values onto one. The snapping
(`cad.snap.snap_program`) rounds radii, extents and plane offsets with them.

`grid_text` and `designer_text` write a length as a designer would: 12.8, not
12.8000000000343, when it is on the finest metric or inch step
(float noise: 1e-11 of itself, never a real offset), else (`designer_text` only) to 4 significant digits.
"""
from __future__ import annotations

import math

# the design grids, coarsest step first, in mm
METRIC_STEPS_MM = (1.0, 0.5, 0.1)
INCH_STEPS_MM = tuple(25.4 / d for d in (8, 16, 32, 64))
# a value is on a step when within this fraction of the step, this fraction of itself (a
# decoded or measured value errs in proportion to its size), and the length tolerance
GRID_REACH = 0.1
VALUE_REACH = 0.005


# a value this close to a grid multiple (relative) is that multiple written with float noise
_TEXT_REACH = 1e-11
SIGNIFICANT_DIGITS = 4


def _fixed(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def grid_text(v_mm: float) -> str | None:
    """The text of a length in mm on the finest metric step (0.1 mm: one decimal) or inch
    step (1/64 in: its exact decimals in mm) to 1e-11 of itself, or None."""
    v = float(v_mm)
    if v == 0:
        return "0"
    for step, decimals in ((METRIC_STEPS_MM[-1], 1), (INCH_STEPS_MM[-1], 6)):
        on = round(v / step) * step
        if abs(v - on) <= _TEXT_REACH * abs(v):
            return _fixed(on, decimals)
    return None


def designer_text(v_mm: float) -> str:
    """`grid_text`, else the value to 4 significant digits (no exponent)."""
    text = grid_text(v_mm)
    if text is not None:
        return text
    v = float(v_mm)
    magnitude = math.floor(math.log10(abs(v))) if v else 0
    return _fixed(v, max(0, SIGNIFICANT_DIGITS - 1 - magnitude))


def _reach(v: float, step: float, tol: float) -> float:
    return min(GRID_REACH * step, VALUE_REACH * abs(v), tol)


def _on_step(v: float, step: float, tol: float) -> bool:
    return abs(v - round(v / step) * step) <= _reach(v, step, tol)


def exactly_on_grid(values_mm: list[float], steps_mm) -> bool:
    """True when a non-zero value lies on the finest step to 1e-9 of itself: the part is
    exact (a designer's file; noise leaves no value on the grid), and rounding would only
    move what was designed off the grid."""
    fine = steps_mm[-1]
    return any(abs(v - round(v / fine) * fine) <= 1e-9 * abs(v) for v in values_mm if abs(v) > 1e-9)


def design_grid(values_mm: list[float], tol_mm: float) -> tuple[str, tuple[float, ...]]:
    """("metric" | "inch", its steps in mm, coarsest first) for a part's lengths in mm: the
    system whose two coarsest steps hold more of the values (each value counted once, at
    its coarsest step, weighted 2 for the coarsest); metric on a tie."""
    def score(steps):
        total = 0
        for v in values_mm:
            if abs(v) <= 1e-9:
                continue
            total += 2 if _on_step(v, steps[0], tol_mm) else (1 if _on_step(v, steps[1], tol_mm) else 0)
        return total
    return ("inch", INCH_STEPS_MM) if score(INCH_STEPS_MM) > score(METRIC_STEPS_MM) else ("metric", METRIC_STEPS_MM)


class Rounder:
    """Round each value to the coarsest grid step (program units) it lies near (within
    GRID_REACH of the step and `tol`); never two clusters onto one value. tol 0: no rounding."""

    def __init__(self, steps, tol: float):
        self.steps, self.tol = tuple(steps), tol

    def _round(self, v: float) -> float:
        if self.tol <= 0:
            return v
        for step in self.steps:
            r = round(v / step) * step
            r = float(round(r, 12)) if abs(r) > 0 else 0.0
            if abs(r - v) <= _reach(v, step, self.tol) and abs(r) > 0:
                return r
        return v

    def round_all(self, values: list[float]) -> list[float]:
        rounded = [self._round(v) for v in values]
        seen: dict[float, int] = {}
        for i, r in enumerate(rounded):
            if r != values[i]:
                seen[r] = seen.get(r, 0) + 1
        collide = {r for r, n in seen.items() if n > 1} | {v for v in values if v in seen}
        return [values[i] if rounded[i] in collide else rounded[i] for i in range(len(values))]
