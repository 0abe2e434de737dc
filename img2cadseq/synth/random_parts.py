"""A broad random part generator in the spirit of CAD-Recode's, beside the hand-written
families (`families`).

A part is 1-8 extrudes (mostly one or two, a tail to eight, as in DeepCAD): a New body
first, then Join and Cut features. Every sketch is a random 2-D region
(`random_regions.draw_region`: unions and differences of circles, rectangles, polygons,
stadiums and rounded rectangles) whose boundary is recovered as exact lines, arcs and
circles, 1-5 loops per sketch. Sketch planes:

- the first body: the XY, XZ or YZ plane (either normal), mostly through the origin,
  sometimes at an offset; one-sided, symmetric or two-sided;
- a feature: mostly on a face of the bounding box of the body built so far (a boss
  extruded outward, a pocket or hole cut inward), sometimes on a mid-plane through the
  body with a symmetric extent (a rib, a cross cut), and sometimes on an off-axis plane
  through the body's centre (a tilted normal).

Part sizes follow DeepCAD's metres: the largest dimension is log-normal around 0.1 m.

Validity: inside the part's own generator a candidate is drawn and compiled with the
kernel; a feature that makes the body invalid, split, or barely changed is drawn again,
and a whole part that fails the final check (`kernel.solid_info`: valid, exactly one
solid) is drawn again, up to `MAX_PART_TRIES` times, then `GenerationError`. Everything
comes from `np.random.default_rng([seed, index])`, so part i is the same whatever n is.
Compiling runs OpenCascade in this process: fork no process after calling it (spawn).

Near-duplicates: `signature` (extrudes, faces, volume and sorted box extents relative to
the largest extent, rounded) and `drop_near_duplicates`, which keeps the first part of
each signature; whether part j is dropped depends only on parts 0..j.
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from img2cadseq.cad import kernel
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.frames import canonical_frame
from img2cadseq.cad.geometry2d import transform_profile
from img2cadseq.cad.program import CADProgram, Extent, ExtentType, Extrude, Operation, Profile, SketchPlane
from img2cadseq.synth.random_regions import SketchRefused, draw_region, region_profiles

GENERATOR = "random"
# extrudes per part: P(1..8)
EXTRUDE_COUNT_P = (0.64, 0.25, 0.06, 0.025, 0.01, 0.007, 0.004, 0.004)
JOIN_SHARE = 0.65                # of the features after the first body; the rest are Cuts
OFF_AXIS_SHARE = 0.05            # of the features
MID_PLANE_SHARE = 0.15           # of the (axis-plane) features
MAX_PART_TRIES = 30
MAX_FEATURE_TRIES = 6
MAX_SKETCH_TRIES = 40
MIN_CHANGE = 0.005               # a feature must change the volume by this fraction at least

NEW, JOIN, CUT = Operation.NEW, Operation.JOIN, Operation.CUT
ONE_SIDE, SYMMETRIC, TWO_SIDES = ExtentType.ONE_SIDE, ExtentType.SYMMETRIC, ExtentType.TWO_SIDES
AXES = np.eye(3)


class GenerationError(CADError):
    """No valid single-solid part came out of the allowed number of draws."""


def part_name(index: int, seed: int = 0) -> str:
    return f"{GENERATOR}_{seed}_{index:05d}"


def is_random_name(name: str) -> bool:
    head, _, index = name.rpartition("_")
    gen, _, seed = head.rpartition("_")
    return gen == GENERATOR and seed.isdigit() and index.isdigit()


# --- planes ----------------------------------------------------------------------------

def _vec(v) -> tuple[float, float, float]:
    return tuple(float(c) + 0.0 for c in v)


def _plane(origin, normal) -> SketchPlane:
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    x, y = canonical_frame(n)
    return SketchPlane(_vec(origin), _vec(x), _vec(y), _vec(n))


def _local(plane: SketchPlane, p) -> tuple[float, float]:
    d = np.asarray(p, dtype=float) - np.asarray(plane.origin)
    return float(d @ np.asarray(plane.x_axis)), float(d @ np.asarray(plane.y_axis))


def _shifted(profiles: tuple[Profile, ...], du: float, dv: float) -> tuple[Profile, ...]:
    return tuple(transform_profile(p, (1.0, 0.0, 0.0, 1.0), (du, dv)) for p in profiles)


# --- sketches --------------------------------------------------------------------------

def _sketch(rng: np.random.Generator, w: float, h: float, single_face: bool) -> tuple[Profile, ...]:
    """Profiles of a random region in a w x h box about the local origin."""
    for _ in range(MAX_SKETCH_TRIES):
        region = draw_region(rng, w, h, single_face)
        try:
            return region_profiles(region, max(w, h), max_faces=1 if single_face else None)
        except SketchRefused:
            continue
    raise GenerationError("no usable sketch in the allowed draws")


def _rounded(x: float, size: float) -> float:
    """Round to a thousandth of the part size, as a designer would type a dimension."""
    q = 10 ** math.floor(math.log10(size / 1000))
    return round(x / q) * q


def _extent(rng: np.random.Generator, length: float, p_sym: float, p_two: float) -> Extent:
    r = rng.random()
    if r < p_sym:
        return Extent(SYMMETRIC, 0.5 * length)
    if r < p_sym + p_two:
        below = float(rng.uniform(0.2, 0.8)) * length
        return Extent(TWO_SIDES, length - below, below)
    return Extent(ONE_SIDE, length)


# --- the first body and the features ---------------------------------------------------

def _first_body(rng: np.random.Generator, size: float) -> Extrude:
    axis = int(rng.choice(3, p=[0.2, 0.2, 0.6]))  # mostly the XY plane (normal z)
    normal = AXES[axis] * (1.0 if rng.random() < 0.75 else -1.0)
    offset = 0.0 if rng.random() < 0.8 else float(rng.uniform(-0.5, 0.5)) * size
    plane = _plane(normal * offset, normal)
    w = size
    h = size * float(rng.uniform(0.3, 1.0)) if rng.random() < 0.6 else size
    if rng.random() < 0.5:
        w, h = h, w
    thickness = size * float(np.exp(rng.uniform(math.log(0.03), math.log(1.0))))
    profiles = _sketch(rng, w, h, single_face=True)
    if rng.random() < 0.3:  # the sketch away from the plane's origin
        profiles = _shifted(profiles, *(rng.uniform(-0.5, 0.5, 2) * size))
    extent = _extent(rng, _rounded(thickness, size), 0.06, 0.03)
    if extent.type is ONE_SIDE and rng.random() < 0.15:
        extent = Extent(ONE_SIDE, -extent.distance_one)
    return Extrude(plane, profiles, extent, NEW, "body")


def _box_feature(rng: np.random.Generator, bbox, op: Operation, size: float, k: int) -> Extrude:
    """A feature on an axis plane: on a face of the body's box, or through its middle."""
    lo, hi = np.asarray(bbox[0]), np.asarray(bbox[1])
    ext_ = hi - lo
    axis = int(rng.integers(3))
    u_axes = [a for a in range(3) if a != axis]
    span_u = ext_[u_axes]
    mid = rng.random() < MID_PLANE_SHARE
    side = 1.0 if rng.random() < 0.5 else -1.0
    normal = AXES[axis] * side
    at = (lo[axis] + hi[axis]) * 0.5 if mid else (hi[axis] if side > 0 else lo[axis])
    if mid:
        at = _rounded(lo[axis] + float(rng.uniform(0.3, 0.7)) * ext_[axis], size)
    origin = np.zeros(3)
    origin[axis] = at
    plane = _plane(origin, normal)
    scale = float(rng.uniform(0.2, 0.9)) if op is CUT else float(rng.uniform(0.2, 1.0))
    w, h = max(span_u[0] * scale, 0.05 * size), max(span_u[1] * scale, 0.05 * size)
    # in-plane local axes need not match the world order: measure the box in local terms
    centre = 0.5 * (lo + hi)
    jitter = np.zeros(3)
    for a, s in zip(u_axes, span_u):
        jitter[a] = float(rng.uniform(-0.3, 0.3)) * s
    cu, cv = _local(plane, centre + jitter)
    xl, yl = np.asarray(plane.x_axis), np.asarray(plane.y_axis)
    wl = abs(float(xl[u_axes] @ [w, h]))  # x_axis is one of the two in-plane world axes
    hl = abs(float(yl[u_axes] @ [w, h]))
    profiles = _shifted(_sketch(rng, _rounded(wl, size), _rounded(hl, size), single_face=False),
                        _rounded(cu, size), _rounded(cv, size))
    depth_box = ext_[axis]
    if mid:
        length = depth_box * float(rng.uniform(0.1, 0.6)) if op is JOIN else depth_box * 1.1
        extent = Extent(SYMMETRIC, _rounded(0.5 * length, size)) if rng.random() < 0.7 else \
            Extent(ONE_SIDE, _rounded(length, size) * (1 if rng.random() < 0.5 else -1))
    elif op is JOIN:
        height = size * float(np.exp(rng.uniform(math.log(0.05), math.log(0.6))))
        extent = _extent(rng, _rounded(height, size), 0.0, 0.05)
    else:
        through = rng.random() < 0.45
        depth = depth_box if through else depth_box * float(rng.uniform(0.15, 0.85))
        extent = Extent(ONE_SIDE, -_rounded(depth, size))
    return Extrude(plane, profiles, extent, op, f"{op.value.lower()}{k}")


def _off_axis_feature(rng: np.random.Generator, bbox, op: Operation, size: float, k: int) -> Extrude:
    """A feature on a plane with a tilted normal through the body's centre."""
    lo, hi = np.asarray(bbox[0]), np.asarray(bbox[1])
    axis = AXES[int(rng.integers(3))]
    tilt = math.radians(float(rng.uniform(15, 60)))
    perp = canonical_frame(axis)[int(rng.integers(2))]
    normal = math.cos(tilt) * axis + math.sin(tilt) * perp
    plane = _plane(0.5 * (lo + hi), normal)
    span = float(np.linalg.norm(hi - lo))
    m = float(min(hi - lo)) * float(rng.uniform(0.3, 0.8))
    profiles = _sketch(rng, _rounded(max(m, 0.05 * size), size), _rounded(max(m * float(rng.uniform(0.5, 1.5)), 0.05 * size), size),
                       single_face=False)
    if op is JOIN:
        extent = Extent(ONE_SIDE, _rounded(0.5 * span * float(rng.uniform(0.7, 1.2)), size))
    else:
        extent = Extent(SYMMETRIC, _rounded(0.6 * span, size)) if rng.random() < 0.5 else \
            Extent(ONE_SIDE, _rounded(0.6 * span, size))
    return Extrude(plane, profiles, extent, op, f"{op.value.lower()}{k}")


def _body(program: CADProgram):
    """(shape, bbox, volume) of a program, or None when it is not one solid."""
    try:
        shape = kernel.compile_program(program, clean=False)
    except CADError:
        return None
    from OCP.TopAbs import TopAbs_SOLID  # OCC: loaded only where it is needed
    if kernel.count_subshapes(shape, TopAbs_SOLID) != 1:
        return None
    return shape, kernel.bounding_box(shape), kernel.volume(shape, None)


def _candidate(rng: np.random.Generator, name: str) -> CADProgram:
    size = float(np.exp(rng.normal(math.log(0.1), 0.75)))
    size = min(max(size, 0.01), 2.0)
    count = 1 + int(rng.choice(len(EXTRUDE_COUNT_P), p=np.asarray(EXTRUDE_COUNT_P) / sum(EXTRUDE_COUNT_P)))
    extrudes = [_first_body(rng, size)]
    state = _body(CADProgram(tuple(extrudes)))
    if state is None:
        raise GenerationError("the first body is not one solid")
    for k in range(1, count):
        for _ in range(MAX_FEATURE_TRIES):
            op = JOIN if rng.random() < JOIN_SHARE else CUT
            try:
                make = _off_axis_feature if rng.random() < OFF_AXIS_SHARE else _box_feature
                ext = make(rng, state[1], op, size, k)
            except GenerationError:
                continue
            after = _body(CADProgram(tuple(extrudes + [ext])))
            if after is None:
                continue
            change = (after[2] - state[2]) / state[2]
            if (op is JOIN and change > MIN_CHANGE) or (op is CUT and -0.9 < change < -MIN_CHANGE):
                extrudes.append(ext)
                state = after
                break
    return CADProgram(tuple(extrudes), name, {"generator": GENERATOR})


def generate_random_part(index: int, seed: int = 0) -> CADProgram:
    """Random part `index` of seed `seed`: one valid solid, its `meta` holding the
    generator name, the signature and the attempt that succeeded."""
    rng = np.random.default_rng([seed, index])
    name = part_name(index, seed)
    last = "no attempt"
    for attempt in range(1, MAX_PART_TRIES + 1):
        try:
            program = _candidate(rng, name)
            info = kernel.solid_info(kernel.compile_program(program))
        except CADError as e:
            last = f"{type(e).__name__}: {e}"
            continue
        if info.valid and info.solids == 1 and info.hanging_faces == 0:
            meta = {"generator": GENERATOR, "attempt": attempt, "signature": signature(program, info)}
            return CADProgram(program.extrudes, name, meta)
        last = f"valid={info.valid}, solids={info.solids}, hanging faces={info.hanging_faces}"
    raise GenerationError(f"{name}: no valid single-solid part in {MAX_PART_TRIES} draws (last: {last})")


# --- near-duplicates -------------------------------------------------------------------

def signature(program: CADProgram, info: kernel.SolidInfo) -> tuple:
    """A cheap shape fingerprint, blind to scale: (extrudes, faces, volume over the
    largest extent cubed, the sorted box extents over the largest), rounded."""
    lo, hi = np.asarray(info.bbox[0]), np.asarray(info.bbox[1])
    ext = np.sort(hi - lo)
    big = float(ext[-1])
    return (len(program.extrudes), info.faces, round(info.volume / big ** 3, 2),
            *(round(float(e / big), 1) for e in ext[:2]))


def drop_near_duplicates(parts: Iterable, key=lambda p: p.meta.get("signature")) -> tuple[list, list]:
    """(kept, dropped) in order: a part whose signature an earlier part has is dropped,
    so whether part j is kept depends only on parts before it. `dropped` holds
    (part, the name of the part it repeats); parts without a signature are kept."""
    seen: dict = {}
    kept, dropped = [], []
    for part in parts:
        sig = key(part)
        sig = tuple(sig) if isinstance(sig, list) else sig
        if sig is not None and sig in seen:
            dropped.append((part, seen[sig]))
            continue
        if sig is not None:
            seen[sig] = part.name
        kept.append(part)
    return kept, dropped


def generate_random(n: int, seed: int = 0, dedupe: bool = True) -> list[CADProgram]:
    """Parts 0..n-1 (near-duplicates dropped unless `dedupe` is False)."""
    parts = [generate_random_part(i, seed) for i in range(n)]
    return drop_near_duplicates(parts)[0] if dedupe else parts
