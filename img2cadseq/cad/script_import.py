"""Read an editable CadQuery script (the output of `cq_script.py`) back into a program.

`img2cadseq cad script` writes a program as CadQuery; `img2cadseq cad import-script`
reads that script back, with the user's edits to its numbers, as a `CADProgram`. The
file is parsed with `ast` and interpreted here: it is never executed, and CadQuery is
not needed. The round trip program -> script -> program is exact (1e-9 and better).

Accepted subset (anything else raises `ScriptImportError` "FILE:LINE: ..."):
- comments anywhere, and bare string statements (the module docstring);
- `import cadquery as cq`, the only import;
- `name = <number>`: numeric literals in any Python form (5, 5.0, 1e-3, 1_000, 0x10),
  names of earlier numeric assignments, unary + and -, binary + - * / and parentheses
  (e.g. `r_hole = 5.0` used by two circles, `depth = 2 * t`); a number may appear
  wherever the script has one;
- `name = cq.Plane(origin=(x, y, z), xDir=(x, y, z), normal=(x, y, z))` (keywords, or
  positional in that order);
- `cq.Workplane(plane)` and a chain on it: loops, each `.moveTo(x, y).circle(r)` or
  `.moveTo(x, y)` then `.lineTo(x, y)` / `.threePointArc((x, y), (x, y))` calls and
  `.close()` (which, as in CadQuery, adds a closing line when the pen is not back at the
  start), ended by `.extrude(depth)` with depth > 0; a chain may be split over
  assignments. The first loop of a chain is the outer one, the others its holes: one
  chain is one profile;
- `a.union(b)`, `a.cut(b)`, `a.intersect(b)` of extruded solids: a union of chains on the
  same plane variable with the same depth is one extrude with several profiles, anything
  else combines features;
- `result = ...`: the value `result` has at the end is the part.

Beyond the code, two kinds of comment written by `cq_script.py` are read:
- `# img2cadseq: 1 program unit = K mm`: every length is divided by K (1000 without it,
  i.e. the program is in metres);
- `# Extrude i (name): Operation, extent, depth D mm starting S mm along the normal`, the
  last one above a `cq.Plane`: the feature's name, its operation (New and Join are both
  `union` in CadQuery; a comment that disagrees with the code's combine is ignored), and
  its extent type. The code's plane and depth are the truth: for "symmetric" the plane
  moves to the middle of the depth, for "one side" a negative S flips the extent's sign,
  and for "two sides" S fixes the distance against the normal (d2 = -S). D, and the
  name of its shared variable after it (`depth 10 mm (depth_1)`), are not read.
  Without the comment an extrude is one-sided from its plane.

The program's loops come back outer loop first (the order the script draws them), and
its sketch frames right-handed (x from `xDir`, y = normal x x), as `cq.Plane` builds them.
"""
from __future__ import annotations

import ast
import io
import math
import re
import tokenize
from dataclasses import dataclass, field
from pathlib import Path

from img2cadseq.cad.errors import InvalidInputError
from img2cadseq.cad.frames import frame_from_hint
from img2cadseq.cad.program import (
    Arc,
    CADProgram,
    Circle,
    Extent,
    ExtentType,
    Extrude,
    Line,
    Loop,
    Operation,
    Profile,
    SketchPlane,
)

DEFAULT_MM_PER_UNIT = 1000.0

_UNITS = re.compile(r"#\s*img2cadseq:\s*1 program unit\s*=\s*(\S+)\s*mm\s*$")
_EXTRUDE = re.compile(r"#\s*Extrude\s+\d+\s+\((?P<name>.*)\):\s*(?P<op>New|Join|Cut|Intersect),\s*"
                      r"(?P<type>one side|symmetric|two sides),\s*depth\s+\S+\s+mm(?:\s+\(\w+\))?\s+starting\s+"
                      r"(?P<start>\S+)\s+mm along the normal\s*$")
_TYPES = {"one side": ExtentType.ONE_SIDE, "symmetric": ExtentType.SYMMETRIC, "two sides": ExtentType.TWO_SIDES}
_COMBINES = {"union": (Operation.JOIN, Operation.NEW), "cut": (Operation.CUT,),
             "intersect": (Operation.INTERSECT,)}
_CHAIN_METHODS = ("moveTo", "lineTo", "threePointArc", "circle", "close", "extrude")
_BINOPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b,
           ast.Mult: lambda a, b: a * b, ast.Div: lambda a, b: a / b}


class ScriptImportError(InvalidInputError):
    """The script is not in the subset this module reads; the message names the line."""


class _Unsupported(Exception):
    def __init__(self, where, message: str):
        super().__init__(message)
        if isinstance(where, ast.Call) and isinstance(where.func, ast.Attribute):
            where = where.func  # a chain's method: the line of its name, not of the chain's start
            self.line = where.end_lineno or where.lineno
        else:
            self.line = where if isinstance(where, int) else getattr(where, "lineno", 0)


# --- values of the interpreted script ------------------------------------------------

@dataclass(eq=False)
class _Plane:
    origin: tuple[float, float, float]  # mm
    x_dir: tuple[float, float, float]
    normal: tuple[float, float, float]
    meta: dict | None  # the parsed "# Extrude" comment, or None


@dataclass(frozen=True)
class _Chain:
    """A Workplane chain being drawn: finished loops, and the loop in progress."""
    plane: _Plane
    loops: tuple[Loop, ...] = ()
    start: tuple[float, float] | None = None  # of the loop in progress (program units)
    pen: tuple[float, float] | None = None
    curves: tuple = ()


@dataclass(eq=False)
class _Group:
    """Extruded profiles on one plane with one depth: one extrude feature."""
    plane: _Plane
    depth: float  # mm
    profiles: list[Profile] = field(default_factory=list)


@dataclass(eq=False)
class _Body:
    """Features combined in order: (group, operation)."""
    features: list[tuple[_Group, Operation]]


class _Module:
    """The `cq` module object."""


def _what(node) -> str:
    if isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Attribute):
            return f"a call to '.{f.attr}()'"
        if isinstance(f, ast.Name):
            return f"a call to '{f.id}()'"
        return "a call"
    if isinstance(node, ast.Attribute):
        return f"attribute access '.{node.attr}'"
    return {ast.For: "a for loop", ast.While: "a while loop", ast.If: "an if statement",
            ast.FunctionDef: "a function definition", ast.ClassDef: "a class definition",
            ast.With: "a with statement", ast.Import: "an import", ast.ImportFrom: "an import",
            ast.Lambda: "a lambda", ast.Subscript: "a subscript", ast.AugAssign: "an augmented assignment",
            ast.List: "a list", ast.Dict: "a dict", ast.JoinedStr: "an f-string",
            ast.Try: "a try statement", ast.Delete: "a del statement"}.get(type(node), type(node).__name__)


class _Interpreter:
    def __init__(self, source: str, k_default: float):
        self.names: dict[str, object] = {}
        self.comments = _comments(source)
        self.k = k_default
        units = [m for _, c in self.comments if (m := _UNITS.match(c))]
        if units:
            try:
                self.k = float(units[0].group(1))
            except ValueError:
                self.k = math.nan
            if not (math.isfinite(self.k) and self.k > 0):
                line = next(ln for ln, c in self.comments if _UNITS.match(c))
                raise _Unsupported(line, "the unit comment needs a positive number of mm")
        self.extrude_comments = [(ln, m) for ln, c in self.comments if (m := _EXTRUDE.match(c))]
        self.last_plane_line = 0

    # statements
    def run(self, tree: ast.Module) -> None:
        for stmt in tree.body:
            self.statement(stmt)

    def statement(self, s) -> None:
        if isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant) and isinstance(s.value.value, str):
            return  # docstring
        if isinstance(s, ast.Import):
            if [(a.name, a.asname) for a in s.names] != [("cadquery", "cq")]:
                raise _Unsupported(s, "only 'import cadquery as cq' may be imported")
            self.names["cq"] = _Module()
            return
        if isinstance(s, ast.Assign):
            if len(s.targets) != 1 or not isinstance(s.targets[0], ast.Name):
                raise _Unsupported(s, "assign to one plain name")
            self.names[s.targets[0].id] = self.expr(s.value, s)
            return
        if isinstance(s, ast.Expr):
            raise _Unsupported(s, f"{_what(s.value)} as a statement")
        raise _Unsupported(s, _what(s))

    # expressions
    def number(self, node) -> float:
        v = self.expr(node)
        if not isinstance(v, float):
            raise _Unsupported(node, "a number is expected here")
        return v

    def point(self, node, n: int) -> tuple[float, ...]:
        if not isinstance(node, ast.Tuple) or len(node.elts) != n:
            raise _Unsupported(node, f"a tuple of {n} numbers is expected here")
        return tuple(self.number(e) for e in node.elts)

    def expr(self, node, stmt=None):
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise _Unsupported(node, f"the constant {v!r} (only numbers)")
            return float(v)
        if isinstance(node, ast.Name):
            if node.id not in self.names:
                raise _Unsupported(node, f"name '{node.id}' is not defined above")
            return self.names[node.id]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = self.number(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            a, b = self.number(node.left), self.number(node.right)
            if isinstance(node.op, ast.Div) and b == 0.0:
                raise _Unsupported(node, "division by zero")
            v = _BINOPS[type(node.op)](a, b)
            if not math.isfinite(v):
                raise _Unsupported(node, "the arithmetic overflows")
            return v
        if isinstance(node, ast.Call):
            return self.call(node, stmt)
        if isinstance(node, ast.BinOp):
            raise _Unsupported(node, f"the operator {type(node.op).__name__} (only + - * /)")
        raise _Unsupported(node, _what(node))

    def call(self, node: ast.Call, stmt):
        f = node.func
        if not isinstance(f, ast.Attribute):
            raise _Unsupported(node, _what(node))
        if any(isinstance(a, ast.Starred) for a in node.args) or any(kw.arg is None for kw in node.keywords):
            raise _Unsupported(node, "* or ** arguments")
        if isinstance(f.value, ast.Name) and isinstance(self.names.get(f.value.id), _Module):
            if f.attr == "Plane":
                return self.plane(node, stmt)
            if f.attr == "Workplane":
                if node.keywords or len(node.args) != 1:
                    raise _Unsupported(node, "cq.Workplane takes one plane")
                plane = self.expr(node.args[0])
                if not isinstance(plane, _Plane):
                    raise _Unsupported(node, "cq.Workplane needs a cq.Plane variable")
                return _Chain(plane)
            raise _Unsupported(node, f"'cq.{f.attr}' (only cq.Plane and cq.Workplane)")
        obj = self.expr(f.value)
        if isinstance(obj, _Chain):
            if f.attr not in _CHAIN_METHODS:
                raise _Unsupported(node, f"the method '.{f.attr}()' on a Workplane")
            if node.keywords:
                raise _Unsupported(node, f"keyword arguments to '.{f.attr}()'")
            return self.chain_call(obj, f.attr, node)
        if isinstance(obj, (_Group, _Body)):
            if f.attr not in _COMBINES:
                raise _Unsupported(node, f"the method '.{f.attr}()' on a solid (only union, cut, intersect)")
            if node.keywords or len(node.args) != 1:
                raise _Unsupported(node, f"'.{f.attr}()' takes one solid")
            return self.combine(obj, f.attr, self.expr(node.args[0]), node)
        raise _Unsupported(node, f"the method '.{f.attr}()' on {_kind(obj)}")

    def plane(self, node: ast.Call, stmt):
        params = ("origin", "xDir", "normal")
        if len(node.args) > 3:
            raise _Unsupported(node, "cq.Plane takes origin, xDir and normal")
        given = dict(zip(params, node.args))
        for kw in node.keywords:
            if kw.arg not in params or kw.arg in given:
                raise _Unsupported(node, f"cq.Plane argument '{kw.arg}'")
            given[kw.arg] = kw.value
        if set(given) != set(params):
            raise _Unsupported(node, "cq.Plane needs origin, xDir and normal")
        origin, x_dir, normal = (self.point(given[p], 3) for p in params)
        line = (stmt or node).lineno
        meta = None
        for ln, m in self.extrude_comments:
            if self.last_plane_line < ln < line:
                meta = m.groupdict()
        self.last_plane_line = line
        n = math.sqrt(sum(c * c for c in normal))
        x_off = [x - sum(a * b for a, b in zip(x_dir, normal)) / (n * n) * c for x, c in zip(x_dir, normal)] \
            if n > 0 else [0.0]
        if n < 1e-12 or math.sqrt(sum(c * c for c in x_off)) < 1e-9 * max(1.0, math.sqrt(sum(c * c for c in x_dir))):
            raise _Unsupported(node, "cq.Plane needs a non-zero normal and an xDir not along it")
        return _Plane(origin, x_dir, normal, meta)

    def chain_call(self, ch: _Chain, method: str, node: ast.Call) -> _Chain | _Group:
        k = self.k
        args = node.args

        def xy(a):
            p = self.point(a, 2)
            return (p[0] / k, p[1] / k)

        def want(n):
            if len(args) != n:
                raise _Unsupported(node, f"'.{method}()' takes {n} argument{'s' if n != 1 else ''}")

        if method == "moveTo":
            want(2)
            if ch.curves:
                raise _Unsupported(node, "'.moveTo()' before the loop in progress was closed")
            p = (self.number(args[0]) / k, self.number(args[1]) / k)
            return _Chain(ch.plane, ch.loops, p, p, ())
        if method == "circle":
            want(1)
            if ch.pen is None or ch.curves:
                raise _Unsupported(node, "'.circle()' must follow '.moveTo(x, y)' (its centre)")
            r = self.number(args[0]) / k
            if not r > 0:
                raise _Unsupported(node, "a circle's radius must be positive")
            return _Chain(ch.plane, ch.loops + (Loop((Circle(ch.pen, r, True),)),))
        if method in ("lineTo", "threePointArc"):
            if ch.pen is None:
                raise _Unsupported(node, f"'.{method}()' before '.moveTo()'")
            if method == "lineTo":
                want(2)
                end = (self.number(args[0]) / k, self.number(args[1]) / k)
                if end == ch.pen:
                    raise _Unsupported(node, "a line of zero length")
                curve = Line(ch.pen, end)
            else:
                want(2)
                mid, end = xy(args[0]), xy(args[1])
                curve = _arc(ch.pen, mid, end, node)
            return _Chain(ch.plane, ch.loops, ch.start, end, ch.curves + (curve,))
        if method == "close":
            want(0)
            if not ch.curves:
                raise _Unsupported(node, "'.close()' with no lines or arcs to close")
            curves = list(ch.curves)
            size = max(max(abs(c) for c in p) for cv in curves for p in (cv.start, cv.end))
            if math.dist(ch.pen, ch.start) <= 1e-12 * max(size, 1e-300):
                last = curves[-1]  # back at the start: snap it shut
                curves[-1] = (Line(last.start, ch.start) if isinstance(last, Line)
                              else Arc(last.start, ch.start, last.sweep))
            else:
                curves.append(Line(ch.pen, ch.start))  # CadQuery closes with a line
            return _Chain(ch.plane, ch.loops + (Loop(tuple(curves)),))
        # extrude
        want(1)
        if ch.curves or ch.pen is not None:
            raise _Unsupported(node, "'.extrude()' with a loop not closed (end it with '.close()')")
        if not ch.loops:
            raise _Unsupported(node, "'.extrude()' with nothing drawn")
        depth = self.number(args[0])
        if not depth > 0:
            raise _Unsupported(node, "the extrude depth must be positive")
        return _Group(ch.plane, depth, [Profile(ch.loops)])

    def combine(self, a, method: str, b, node) -> _Group | _Body:
        if not isinstance(b, _Group):
            raise _Unsupported(node, f"'.{method}()' of {_kind(b)} (only of one extruded chain or union of chains)")
        if method == "union" and isinstance(a, _Group) and a.plane is b.plane and a.depth == b.depth:
            return _Group(a.plane, a.depth, a.profiles + b.profiles)  # several profiles, one extrude
        body = a if isinstance(a, _Body) else _Body([(a, _first_operation(a))])
        allowed = _COMBINES[method]
        said = _comment_operation(b)
        return _Body(body.features + [(b, said if said in allowed else allowed[0])])

    # the program
    def program(self, name: str, last_line: int) -> CADProgram:
        result = self.names.get("result")
        if isinstance(result, _Group):
            result = _Body([(result, _first_operation(result))])
        if not isinstance(result, _Body):
            raise _Unsupported(last_line, "the script must leave the part in 'result'" if result is None
                               else f"'result' is {_kind(result)}, not an extruded solid")
        return CADProgram(tuple(self.extrude(g, op) for g, op in result.features), name)

    def extrude(self, g: _Group, op: Operation) -> Extrude:
        k, meta = self.k, g.plane.meta or {}
        h = g.depth / k
        start = _comment_number(meta.get("start")) / k
        kind = _TYPES.get(meta.get("type"), ExtentType.ONE_SIDE)
        if kind is ExtentType.SYMMETRIC:
            extent, lo = Extent(kind, h / 2.0), -h / 2.0
        elif kind is ExtentType.TWO_SIDES:
            extent, lo = Extent(kind, h + start, -start), start
        elif start < 0:
            extent, lo = Extent(kind, -h), -h
        else:
            extent, lo = Extent(kind, h), 0.0
        n = _unit(g.plane.normal)
        x, y = frame_from_hint(n, g.plane.x_dir)
        origin = tuple(o / k - lo * c for o, c in zip(g.plane.origin, n))
        plane = SketchPlane(origin, tuple(x.tolist()), tuple(y.tolist()), n)
        name = meta.get("name", "")
        return Extrude(plane, tuple(g.profiles), extent, op, "" if name == "unnamed" else name)


def _kind(v) -> str:
    return {_Plane: "a plane", _Chain: "a Workplane", _Group: "a solid", _Body: "a solid",
            _Module: "the cq module", float: "a number"}.get(type(v), type(v).__name__)


def _unit(v) -> tuple[float, float, float]:
    n = math.sqrt(sum(c * c for c in v))
    return tuple(c / n for c in v)


def _comment_number(s) -> float:
    try:
        v = float(s) if s is not None else 0.0
    except ValueError:
        return 0.0
    return v if math.isfinite(v) else 0.0


def _comment_operation(g: _Group) -> Operation | None:
    op = (g.plane.meta or {}).get("op")
    return Operation(op) if op else None


def _first_operation(g: _Group) -> Operation:
    return _comment_operation(g) or Operation.NEW


def _arc(start, mid, end, node) -> Arc:
    """The arc start -> mid -> end: the turn between its two chords is half its sweep."""
    ax, ay = mid[0] - start[0], mid[1] - start[1]
    bx, by = end[0] - mid[0], end[1] - mid[1]
    half = math.atan2(ax * by - ay * bx, ax * bx + ay * by)
    if start == mid or mid == end or start == end or abs(half) < 1e-15:
        raise _Unsupported(node, "'.threePointArc()' through collinear or repeated points")
    return Arc(start, end, 2.0 * half)


def _comments(source: str) -> list[tuple[int, str]]:
    out = []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                out.append((tok.start[0], tok.string))
    except (tokenize.TokenError, SyntaxError):
        pass  # ast.parse has already accepted the file; be lenient here
    return out


def program_from_cadquery_script(source: str, filename: str = "<script>", name: str = "",
                                 mm_per_unit: float = DEFAULT_MM_PER_UNIT) -> CADProgram:
    """The program an img2cadseq CadQuery script builds; never executes it."""
    try:
        tree = ast.parse(source, filename=filename)
    except SyntaxError as e:
        raise ScriptImportError(f"{filename}:{e.lineno or 0}: not valid Python: {e.msg}") from None
    except ValueError as e:  # e.g. a NUL byte
        raise ScriptImportError(f"{filename}:0: not valid Python: {e}") from None
    try:
        interp = _Interpreter(source, mm_per_unit)
        interp.run(tree)
        return interp.program(name, max([getattr(s, "end_lineno", 0) or 0 for s in tree.body] or [0]))
    except _Unsupported as e:
        raise ScriptImportError(f"{filename}:{e.line}: unsupported construct: {e}") from None
    except RecursionError:
        raise ScriptImportError(f"{filename}:0: unsupported construct: nesting too deep") from None


def read_cadquery_script(path: str | Path) -> CADProgram:
    path = Path(path)
    try:
        source = path.read_text()
    except FileNotFoundError:
        raise InvalidInputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InvalidInputError(f"{path}: is a directory") from None
    except UnicodeDecodeError:
        raise InvalidInputError(f"{path}:0: not valid Python: not UTF-8 text") from None
    return program_from_cadquery_script(source, str(path), path.stem)
