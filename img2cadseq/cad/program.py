"""The sketch-and-extrude program model: plain, immutable value objects.

A `CADProgram` is a sequence of `Extrude` features. Each extrude owns a `SketchPlane`
(a right-handed orthonormal frame in world space), one or more `Profile`s drawn in that
plane's local 2-D frame, an `Extent` along the plane normal, and a boolean `Operation`
against the body built so far.

Units are whatever the source uses; DeepCAD programs (and everything this package
generates) are in metres. Nothing here touches OpenCascade: compile with
`img2cadseq.cad.kernel.compile_program`.

Curve conventions (local 2-D frame of the sketch):
- `Line(start, end)`.
- `Arc(start, end, sweep)`: the circular arc leaving `start` and arriving at `end`,
  turning by `sweep` radians (positive = counter-clockwise, 0 < |sweep| < 2*pi).
  Centre and radius are derived, so neighbouring curves share endpoints exactly.
- `Circle(center, radius, ccw)`: a full circle; `ccw` is its traversal direction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum

Point2 = tuple[float, float]
Vec3 = tuple[float, float, float]

TWO_PI = 2.0 * math.pi


def _sub(a: Point2, b: Point2) -> Point2:
    return (a[0] - b[0], a[1] - b[1])


@dataclass(frozen=True)
class Line:
    start: Point2
    end: Point2

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def start_tangent(self) -> float:
        """Direction angle (radians) of travel at the start."""
        d = _sub(self.end, self.start)
        return math.atan2(d[1], d[0])

    def end_tangent(self) -> float:
        return self.start_tangent()

    def reversed(self) -> "Line":
        return Line(self.end, self.start)

    def point_at(self, t: float) -> Point2:
        return (self.start[0] + t * (self.end[0] - self.start[0]),
                self.start[1] + t * (self.end[1] - self.start[1]))


@dataclass(frozen=True)
class Arc:
    start: Point2
    end: Point2
    sweep: float  # signed turning angle, + is counter-clockwise

    @property
    def chord(self) -> float:
        return math.dist(self.start, self.end)

    @property
    def radius(self) -> float:
        return self.chord / (2.0 * abs(math.sin(self.sweep / 2.0)))

    @property
    def center(self) -> Point2:
        dx, dy = _sub(self.end, self.start)
        half = self.sweep / 2.0
        # centre = chord midpoint + left normal * (l/2)/tan(half); the sign of tan(half)
        # puts it on the correct side for cw/ccw and for arcs longer than a half circle.
        k = 0.5 / math.tan(half)
        return (0.5 * (self.start[0] + self.end[0]) - dy * k,
                0.5 * (self.start[1] + self.end[1]) + dx * k)

    @property
    def curvature(self) -> float:
        """Signed curvature: +1/r when turning left (ccw)."""
        return math.copysign(1.0 / self.radius, self.sweep)

    @property
    def length(self) -> float:
        return abs(self.sweep) * self.radius

    def start_tangent(self) -> float:
        # The chord leaves the start at half the sweep from the tangent.
        dx, dy = _sub(self.end, self.start)
        return math.atan2(dy, dx) - self.sweep / 2.0

    def end_tangent(self) -> float:
        return self.start_tangent() + self.sweep

    def reversed(self) -> "Arc":
        return Arc(self.end, self.start, -self.sweep)

    def point_at(self, t: float) -> Point2:
        c = self.center
        a0 = math.atan2(self.start[1] - c[1], self.start[0] - c[0])
        a = a0 + t * self.sweep
        r = self.radius
        return (c[0] + r * math.cos(a), c[1] + r * math.sin(a))

    @property
    def mid(self) -> Point2:
        return self.point_at(0.5)


@dataclass(frozen=True)
class Circle:
    center: Point2
    radius: float
    ccw: bool = True

    @property
    def start(self) -> Point2:
        """Traversal starts (and ends) at the left-most point."""
        return (self.center[0] - self.radius, self.center[1])

    @property
    def end(self) -> Point2:
        return self.start

    @property
    def sweep(self) -> float:
        return TWO_PI if self.ccw else -TWO_PI

    @property
    def curvature(self) -> float:
        return (1.0 if self.ccw else -1.0) / self.radius

    @property
    def length(self) -> float:
        return TWO_PI * self.radius

    def start_tangent(self) -> float:
        return -math.pi / 2.0 if self.ccw else math.pi / 2.0

    def end_tangent(self) -> float:
        return self.start_tangent()

    def reversed(self) -> "Circle":
        return Circle(self.center, self.radius, not self.ccw)

    def point_at(self, t: float) -> Point2:
        a = math.pi + t * self.sweep
        return (self.center[0] + self.radius * math.cos(a),
                self.center[1] + self.radius * math.sin(a))


Curve = Line | Arc | Circle


@dataclass(frozen=True)
class Loop:
    """A closed chain of curves: curve i ends where curve i+1 starts."""
    curves: tuple[Curve, ...]

    def reversed(self) -> "Loop":
        return Loop(tuple(c.reversed() for c in reversed(self.curves)))


@dataclass(frozen=True)
class Profile:
    """One planar region: an outer loop and the holes inside it, in any order.

    Which loop is outer is a property of the geometry (see
    `img2cadseq.cad.geometry2d.outer_loop_index`), never a stored flag.
    """
    loops: tuple[Loop, ...]


@dataclass(frozen=True)
class SketchPlane:
    origin: Vec3
    x_axis: Vec3
    y_axis: Vec3
    normal: Vec3

    def handedness(self) -> float:
        """(x_axis x y_axis) . normal: +1 for a right-handed frame, -1 for a mirrored one."""
        (ax, ay, az), (bx, by, bz), (nx, ny, nz) = self.x_axis, self.y_axis, self.normal
        return (ay * bz - az * by) * nx + (az * bx - ax * bz) * ny + (ax * by - ay * bx) * nz

    def to_world(self, p: Point2) -> Vec3:
        o, x, y = self.origin, self.x_axis, self.y_axis
        return (o[0] + p[0] * x[0] + p[1] * y[0],
                o[1] + p[0] * x[1] + p[1] * y[1],
                o[2] + p[0] * x[2] + p[1] * y[2])


XY_PLANE = SketchPlane((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class ExtentType(str, Enum):
    ONE_SIDE = "OneSide"      # [0, d1] along the normal (d1 < 0 flips the side)
    SYMMETRIC = "Symmetric"   # d1 on both sides of the sketch plane (total 2*d1), as DeepCAD stores it
    TWO_SIDES = "TwoSides"    # d1 along the normal and d2 against it


class Operation(str, Enum):
    NEW = "New"
    JOIN = "Join"
    CUT = "Cut"
    INTERSECT = "Intersect"


@dataclass(frozen=True)
class Extent:
    type: ExtentType
    distance_one: float
    distance_two: float = 0.0

    def interval(self) -> tuple[float, float]:
        """The swept interval [lo, hi] along the plane normal."""
        d1, d2 = self.distance_one, self.distance_two
        if self.type is ExtentType.ONE_SIDE:
            return (min(0.0, d1), max(0.0, d1))
        if self.type is ExtentType.SYMMETRIC:
            return (-abs(d1), abs(d1))
        lo, hi = -d2, d1
        return (min(lo, hi), max(lo, hi))


@dataclass(frozen=True)
class Extrude:
    plane: SketchPlane
    profiles: tuple[Profile, ...]
    extent: Extent
    operation: Operation
    name: str = ""

    @property
    def loops(self) -> tuple[Loop, ...]:
        return tuple(loop for p in self.profiles for loop in p.loops)


@dataclass(frozen=True)
class CADProgram:
    extrudes: tuple[Extrude, ...]
    name: str = ""
    meta: dict = field(default_factory=dict, compare=False, hash=False)

    def with_extrudes(self, extrudes) -> "CADProgram":
        return replace(self, extrudes=tuple(extrudes))

    @property
    def num_curves(self) -> int:
        return sum(len(loop.curves) for e in self.extrudes for loop in e.loops)
