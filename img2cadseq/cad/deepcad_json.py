"""Read and write DeepCAD `cad_json` (Onshape sketch-and-extrude exports, metres).

The reader is faithful to the geometry and survives the real-data quirks:
- an extrude with an empty `profiles` list raises `EmptyProfileError` naming it;
- sketches that no extrude uses (e.g. a trailing one) are ignored;
- curves inside a loop are chained by their endpoints (order and direction in the file
  are not trusted), and the outer loop is found from the geometry, not `is_outer`;
- entity ids are matched exactly first, then with their `_0`/`_1` suffix removed.

An extrude whose profiles live in several sketches becomes one `Extrude` per sketch,
with the same operation; this is exact for New/Join/Cut (a union of tools).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.errors import (
    DegenerateCurveError,
    EmptyProfileError,
    InvalidInputError,
    OpenLoopError,
    UnsupportedFeatureError,
)
from img2cadseq.cad.program import (
    Arc,
    CADProgram,
    Circle,
    Curve,
    Extent,
    ExtentType,
    Extrude,
    Line,
    Loop,
    Operation,
    Profile,
    SketchPlane,
)

_EXTENT_TYPES = {
    "OneSideFeatureExtentType": ExtentType.ONE_SIDE,
    "SymmetricFeatureExtentType": ExtentType.SYMMETRIC,
    "TwoSidesFeatureExtentType": ExtentType.TWO_SIDES,
}
_OPERATIONS = {
    "NewBodyFeatureOperation": Operation.NEW,
    "JoinFeatureOperation": Operation.JOIN,
    "CutFeatureOperation": Operation.CUT,
    "IntersectFeatureOperation": Operation.INTERSECT,
}
_SUFFIX = re.compile(r"_\d+$")

# Endpoints closer than this fraction of the loop's size are the same point.
CHAIN_TOLERANCE = 1e-6


# --- reading ---------------------------------------------------------------------

def _p2(d: dict) -> tuple[float, float]:
    return (float(d["x"]), float(d["y"]))


def _p3(d: dict) -> tuple[float, float, float]:
    return (float(d["x"]), float(d["y"]), float(d["z"]))


def _resolve(entities: dict, ref: str) -> str:
    if ref in entities:
        return ref
    base = _SUFFIX.sub("", ref)
    matches = [k for k in entities if _SUFFIX.sub("", k) == base]
    if len(matches) != 1:
        raise InvalidInputError(f"entity '{ref}' is not in the file")
    return matches[0]


def _curve(d: dict) -> Curve:
    kind = d.get("type")
    if kind == "Line3D":
        return Line(_p2(d["start_point"]), _p2(d["end_point"]))
    if kind == "Circle3D":
        return Circle(_p2(d["center_point"]), float(d["radius"]), True)
    if kind == "Arc3D":
        c, r = _p2(d["center_point"]), float(d["radius"])
        ref = _p2(d["reference_vector"])
        a0 = math.atan2(ref[1], ref[0]) + float(d["start_angle"])
        sweep = float(d["end_angle"]) - float(d["start_angle"])
        ccw_start = (c[0] + r * math.cos(a0), c[1] + r * math.sin(a0))
        start, end = _p2(d["start_point"]), _p2(d["end_point"])
        if not (math.isfinite(sweep) and math.isfinite(r)) or abs(sweep) <= 1e-12:
            raise DegenerateCurveError(f"arc with sweep {sweep!r} and radius {r!r}")
        if abs(sweep) >= 2 * math.pi - 1e-9:
            return Circle(c, r, True)  # a closed 'arc' is a circle
        # The file's start/end order is not the ccw order in every file.
        if math.dist(start, ccw_start) > math.dist(end, ccw_start):
            sweep = -sweep
        return Arc(start, end, sweep)
    raise UnsupportedFeatureError(f"curve type '{kind}' is not supported")


def _snap(c: Curve, start) -> Curve:
    if isinstance(c, Line):
        return Line(start, c.end)
    if isinstance(c, Arc):
        return Arc(start, c.end, c.sweep)
    return c


def _snap_end(c: Curve, end) -> Curve:
    if isinstance(c, Line):
        return Line(c.start, end)
    if isinstance(c, Arc):
        return Arc(c.start, end, c.sweep)
    return c


def chain_loop(curves: list[Curve], where: str = "loop") -> Loop:
    """Order and orient curves into a closed chain, snapping shared endpoints."""
    if not curves:
        raise OpenLoopError(f"{where} has no curves")
    if len(curves) == 1 and isinstance(curves[0], Circle):
        return Loop((curves[0],))
    if any(isinstance(c, Circle) for c in curves):
        raise OpenLoopError(f"{where} mixes a full circle with other curves")
    x0, y0, x1, y1 = g2.merge_bboxes(g2.curve_bbox(c) for c in curves)
    tol = max(CHAIN_TOLERANCE * math.hypot(x1 - x0, y1 - y0), 1e-12)
    rest = list(curves[1:])
    first = curves[0]
    # Orient the first curve so that its end leads on to another curve.
    if rest:
        d_end = min(min(math.dist(first.end, c.start), math.dist(first.end, c.end)) for c in rest)
        d_start = min(min(math.dist(first.start, c.start), math.dist(first.start, c.end)) for c in rest)
        if d_start < d_end:
            first = first.reversed()
    chain = [first]
    while rest:
        here = chain[-1].end
        best, best_d, flip = None, math.inf, False
        for k, c in enumerate(rest):
            for rev, p in ((False, c.start), (True, c.end)):
                d = math.dist(here, p)
                if d < best_d:
                    best, best_d, flip = k, d, rev
        if best_d > tol:
            raise OpenLoopError(f"{where} is open: gap of {best_d:.3g} after curve {len(chain)}")
        c = rest.pop(best)
        chain.append(_snap(c.reversed() if flip else c, here))
    gap = math.dist(chain[-1].end, chain[0].start)
    if gap > tol:
        raise OpenLoopError(f"{where} is open: its end is {gap:.3g} from its start")
    chain[-1] = _snap_end(chain[-1], chain[0].start)
    return Loop(tuple(chain))


def _plane(transform: dict) -> SketchPlane:
    return SketchPlane(_p3(transform["origin"]), _p3(transform["x_axis"]),
                       _p3(transform["y_axis"]), _p3(transform["z_axis"]))


def _profile(sketch: dict, profile_id: str, where: str) -> Profile:
    try:
        prof = sketch["profiles"][profile_id]
    except KeyError:
        raise InvalidInputError(f"{where}: profile '{profile_id}' is not in its sketch") from None
    loops = []
    for k, loop in enumerate(prof["loops"]):
        curves = [_curve(c) for c in loop["profile_curves"]]
        loops.append(chain_loop(curves, f"{where}, loop {k + 1}"))
    if not loops:
        raise InvalidInputError(f"{where}: profile '{profile_id}' has no loops")
    return Profile(tuple(loops))


def _distance(extent: dict | None) -> float:
    if not extent:
        return 0.0
    return float(extent.get("distance", {}).get("value", 0.0))


def program_from_deepcad(data: dict[str, Any], name: str = "") -> CADProgram:
    """Parse a DeepCAD cad_json dict into a `CADProgram`."""
    try:
        entities = data["entities"]
        sequence = data["sequence"]
    except (KeyError, TypeError):
        raise InvalidInputError("not a DeepCAD cad_json file: 'entities' or 'sequence' missing") from None
    extrudes: list[Extrude] = []
    try:
        for step in sequence:
            if step.get("type") != "ExtrudeFeature":
                continue  # sketches are read through the extrudes that use them
            eid = _resolve(entities, step["entity"])
            feat = entities[eid]
            fname = feat.get("name") or eid
            if not feat.get("profiles"):
                raise EmptyProfileError(fname)
            ext_type = _EXTENT_TYPES.get(feat.get("extent_type"))
            op = _OPERATIONS.get(feat.get("operation"))
            if ext_type is None or op is None:
                raise UnsupportedFeatureError(
                    f"'{fname}': extent '{feat.get('extent_type')}' or operation '{feat.get('operation')}' not supported")
            extent = Extent(ext_type, _distance(feat.get("extent_one")), _distance(feat.get("extent_two")))
            by_sketch: dict[str, list[Profile]] = {}
            for ref in feat["profiles"]:
                sid = _resolve(entities, ref["sketch"])
                by_sketch.setdefault(sid, []).append(
                    _profile(entities[sid], ref["profile"], f"'{fname}'"))
            if len(by_sketch) > 1 and op is Operation.INTERSECT:
                raise UnsupportedFeatureError(f"'{fname}': Intersect with profiles from several sketches")
            for sid, profiles in by_sketch.items():
                extrudes.append(Extrude(_plane(entities[sid]["transform"]), tuple(profiles),
                                        extent, op, fname))
        meta = {}
        bb = (data.get("properties") or {}).get("bounding_box")
        if bb:
            meta["bounding_box"] = [list(_p3(bb["min_point"])), list(_p3(bb["max_point"]))]
    except KeyError as e:
        raise InvalidInputError(f"malformed cad_json: missing field {e}") from None
    except (TypeError, ValueError, AttributeError, IndexError) as e:
        raise InvalidInputError(f"malformed cad_json: a field has the wrong type ({e})") from None
    if not extrudes:
        raise InvalidInputError("the program has no extrude feature")
    return CADProgram(tuple(extrudes), name, meta)


def read_deepcad_json(path: str | Path) -> CADProgram:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InvalidInputError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        where = f"line {e.lineno}" if isinstance(e, json.JSONDecodeError) else "not UTF-8 text"
        raise InvalidInputError(f"{path}: not valid JSON ({where})") from None
    return program_from_deepcad(data, name=path.stem)


# --- writing ---------------------------------------------------------------------

def _j2(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": 0.0}


def _j3(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _curve_json(c: Curve, cid: str, normal) -> dict:
    if isinstance(c, Line):
        return {"type": "Line3D", "curve": cid, "start_point": _j2(c.start), "end_point": _j2(c.end)}
    if isinstance(c, Circle):
        return {"type": "Circle3D", "curve": cid, "center_point": _j2(c.center),
                "radius": c.radius, "normal": _j3(normal)}
    center, r = c.center, c.radius
    ccw_start = c.start if c.sweep > 0 else c.end
    ref = ((ccw_start[0] - center[0]) / r, (ccw_start[1] - center[1]) / r)
    return {"type": "Arc3D", "curve": cid, "start_point": _j2(c.start), "end_point": _j2(c.end),
            "center_point": _j2(center), "radius": r, "normal": _j3(normal),
            "reference_vector": _j2(ref), "start_angle": 0.0, "end_angle": abs(c.sweep)}


def _distance_json(value: float, role: str) -> dict:
    return {"type": "DistanceExtentDefinition",
            "distance": {"type": "ModelParameter", "role": role, "name": "none", "value": value},
            "taper_angle": {"type": "ModelParameter", "role": "TaperAngle", "name": "none", "value": 0.0}}


def program_to_deepcad(program: CADProgram, bounding_box=None) -> dict:
    """Write a program as DeepCAD cad_json (one sketch per extrude)."""
    ext_names = {v: k for k, v in _EXTENT_TYPES.items()}
    op_names = {v: k for k, v in _OPERATIONS.items()}
    entities: dict[str, Any] = {}
    sequence = []
    for i, ex in enumerate(program.extrudes):
        sid, eid = f"S{i:03d}", f"E{i:03d}"
        profiles = {}
        for j, prof in enumerate(ex.profiles):
            outer = g2.outer_loop_index(prof.loops)
            loops = []
            for k, loop in enumerate(prof.loops):
                curves = [_curve_json(c, f"C{i}_{j}_{k}_{n}", ex.plane.normal) for n, c in enumerate(loop.curves)]
                loops.append({"is_outer": k == outer, "profile_curves": curves})
            profiles[f"P{j:03d}"] = {"loops": loops, "properties": {}}
        p = ex.plane
        entities[sid] = {"type": "Sketch", "name": f"Sketch {i + 1}", "profiles": profiles,
                         "transform": {"origin": _j3(p.origin), "x_axis": _j3(p.x_axis),
                                       "y_axis": _j3(p.y_axis), "z_axis": _j3(p.normal)},
                         "reference_plane": {}}
        entities[eid] = {"type": "ExtrudeFeature", "name": ex.name or f"Extrude {i + 1}",
                         "profiles": [{"profile": pid, "sketch": sid} for pid in profiles],
                         "extent_type": ext_names[ex.extent.type],
                         "extent_one": _distance_json(ex.extent.distance_one, "AlongDistance"),
                         "extent_two": _distance_json(ex.extent.distance_two, "AgainstDistance"),
                         "operation": op_names[ex.operation],
                         "start_extent": {"type": "ProfilePlaneStartDefinition"}}
        sequence += [{"index": 2 * i, "type": "Sketch", "entity": sid},
                     {"index": 2 * i + 1, "type": "ExtrudeFeature", "entity": eid}]
    data: dict[str, Any] = {"entities": entities, "sequence": sequence, "properties": {}}
    if bounding_box is not None:
        (x0, y0, z0), (x1, y1, z1) = bounding_box
        data["properties"]["bounding_box"] = {
            "type": "BoundingBox3D", "min_point": _j3((x0, y0, z0)), "max_point": _j3((x1, y1, z1))}
    return data


def write_deepcad_json(program: CADProgram, path: str | Path, bounding_box=None) -> None:
    Path(path).write_text(json.dumps(program_to_deepcad(program, bounding_box), indent=1))
