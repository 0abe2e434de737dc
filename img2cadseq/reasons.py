"""The one error language: why something failed, in plain words, for a user, a report row
or the page; the exception's type and text go to the log, never into the reason.

A reason reads "<kind>: <what failed, where> (<what to do>)". The kind is a few plain
words (`kind_of(reason)` groups reasons in reports): "self-intersecting profile",
"time limit", "internal error", ... A CAD error's own message is ours, one line in
plain words (`img2cadseq.cad.errors`), so it is kept; any other exception's text is not.

It works from an exception's class names (its MRO), so that a failure in an isolated
child (`isolated.WorkerError.type_names`) reads the same as one raised here.
"""
from __future__ import annotations

import logging
import re

log = logging.getLogger("img2cadseq")

# class name -> (kind, what it means, whether its own message is ours and plain). The first
# of an exception's MRO names found here wins, so a subclass may refine its base.
KINDS: dict[str, tuple[str, str, bool]] = {
    "SelfIntersectionError": ("self-intersecting profile", "a sketch profile crosses itself or its loops cross", True),
    "DegenerateCurveError": ("degenerate curve", "a curve of a sketch has (almost) no length or sweep", True),
    "OpenLoopError": ("open loop", "a sketch loop does not close", True),
    "ZeroExtentError": ("zero-depth extrude", "an extrusion has no depth", True),
    "EmptyResultError": ("empty result", "the operations leave no solid", True),
    "EmptyProfileError": ("empty profile", "an extrusion names no profile", True),
    "InvalidProgramError": ("invalid program", "the program does not make a valid solid", True),
    "KernelError": ("kernel failure", "OpenCascade could not build the solid", True),
    "EditError": ("bad edit", "the new values cannot be used", True),
    "ScriptImportError": ("unreadable script", "the CadQuery script cannot be read", True),
    "InvalidInputError": ("unreadable program", "the program cannot be read", True),
    "UnsupportedFeatureError": ("unsupported feature", "the program uses a feature we do not carry", True),
    "GenerationError": ("generation failed", "the generator found no valid part", True),
    "CADError": ("invalid program", "the program does not make a valid solid", True),
    "TokenError": ("undecodable tokens", "the sampled tokens do not form a program", True),
    "InputError": ("bad input", "the input cannot be used", True),
    "ConfigError": ("bad setting", "a setting cannot be used", True),
    "WorkerTimeout": ("time limit", "it ran past its time limit and was stopped", False),
    "WorkerCrashed": ("crash", "the geometry kernel crashed on it and was restarted", False),
    "MemoryError": ("out of memory", "its geometry needed more memory than a part is allowed", False),
    "ArithmeticError": ("degenerate geometry", "a computation on near-degenerate geometry divided by zero "
                                               "or overflowed", False),
    "FileNotFoundError": ("missing file", "a file it needs is not there", False),
    "OSError": ("file error", "a file could not be read or written", False),
    "KeyError": ("incomplete data", "a field it needs is missing", False),
    "ValueError": ("invalid geometry", "the geometry cannot be measured or built", False),
    "RuntimeError": ("kernel failure", "OpenCascade could not build or measure the solid", False),
}
INTERNAL = ("internal error", "an unexpected failure (the details are in the log)", False)

# a Python exception's name in a message: never shown to a user
_EXCEPTION_NAME = re.compile(r"\b[A-Z][A-Za-z]*(Error|Exception|Warning)\b|"
                             r"\b(Timeout|WorkerTimeout|WorkerCrashed|KeyboardInterrupt|StopIteration)\b|\bStandard_\w+")


def type_names(e: BaseException) -> list[str]:
    """The class names of e's MRO, most specific first (a child's failure: as it sent them)."""
    names = getattr(e, "type_names", None)
    return list(names) if names else [c.__name__ for c in type(e).__mro__]


def names_a_python_exception(text: str) -> bool:
    """True when `text` names a Python exception type (what a reason never does)."""
    return bool(_EXCEPTION_NAME.search(text or ""))


def plain_reason(e: BaseException, where: str = "", todo: str = "") -> str:
    """"<kind>: <where>: <what happened> (<todo>)" for an exception; its type and text go to
    the log (info: a failing candidate is routine). `where`: which part or step
    ("candidate 3", "the ground truth"); `todo`: what the user can do, when there is
    something."""
    names = type_names(e)
    message = " ".join(str(e).split())
    log.info("%s%s: %s", f"{where}: " if where else "", names[0], message)
    kind, meaning, own = next((KINDS[n] for n in names if n in KINDS), INTERNAL)
    detail = message if own and message and not names_a_python_exception(message) else meaning
    return compose(kind, detail, where, todo)


def plain_detail(e: BaseException) -> str:
    """An exception's own text when it is plain words (ours), else "" (it went to the log)."""
    message = " ".join(str(e).split())
    log.info("%s: %s", type_names(e)[0], message)
    return "" if names_a_python_exception(message) else message[:200]


def kind_of(reason: str) -> str:
    """The kind a reason leads with ("self-intersecting profile"): what reports count."""
    return reason.split(":")[0].split(" (")[0].strip()


def compose(kind: str, detail: str, where: str = "", todo: str = "") -> str:
    """A reason in the house format, one line, at most 300 characters."""
    text = f"{kind}: " + (f"{where}: " if where else "") + detail + (f" ({todo})" if todo else "")
    return " ".join(text.split())[:300]
