"""Whether a program compiles to one valid solid, the check the snapping keeps its
changes by (`cad.snap.snap_program`) and `img2cadseq cad snap` reports.

`solid_problem` compiles in this process (OCC); `checker` and `checked_problem` run it in
an isolated child process under a time limit (a program can hang OpenCascade).
"""
from __future__ import annotations

from img2cadseq.cad.errors import CADError
from img2cadseq.cad.program import CADProgram
from img2cadseq.isolated import process_worker
from img2cadseq.reasons import plain_reason

COMPILE_TIMEOUT_S = 60.0


def solid_problem(program: CADProgram) -> str | None:
    """None when the program compiles to a valid solid, else the reason (runs OCC)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    try:
        kernel.compile_valid(program)
    except CADError as e:
        return plain_reason(e)
    return None


def checker(timeout_s: float | None):
    """A function program -> `solid_problem(program)`, run in an isolated child under
    `timeout_s` (a timeout or a crashed child is the problem then); None: in this process."""
    if timeout_s is None:
        return solid_problem

    def check(program):
        try:
            return process_worker(("img2cadseq.cad.kernel",)).call(
                "img2cadseq.cad.validity:solid_problem", program, timeout=timeout_s)
        except Exception as e:  # the time limit, a crashed child
            return plain_reason(e, "checking the part")
    return check


def checked_problem(program: CADProgram, timeout_s: float | None = COMPILE_TIMEOUT_S) -> str | None:
    """`solid_problem` under a time limit in an isolated child (None: in this process)."""
    return checker(timeout_s)(program)
