"""The OpenCascade kernel (through CadQuery's OCP bindings): program -> solid -> files.

- `compile_program` builds the solid in the program's own units (metres for DeepCAD).
  Bad programs raise a typed `CADError` with a one-line reason before OCC sees them
  where possible (non-finite numbers, degenerate curves, open loops, zero extents), and
  after (self-intersecting profiles, empty booleans, OCC failures).
- `solid_info` gives the checks: BRep validity, solids, faces, face types, hanging
  faces, volume and bounding box.
- `export_step` writes millimetres with the geometry scaled to match, so that a
  DeepCAD part in metres opens at its true size; `export_stl` and `tessellate` use the
  paper's tessellation (0.001 linear, 0.1 rad angular), the linear deflection being
  measured in the DeepCAD-normalised frame (see `normalized_length_unit`).
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from OCP.Bnd import Bnd_Box
from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepAlgoAPI import BRepAlgoAPI_Common, BRepAlgoAPI_Cut, BRepAlgoAPI_Fuse
from OCP.BRepBndLib import BRepBndLib
from OCP.BRepBuilderAPI import (
    BRepBuilderAPI_MakeEdge,
    BRepBuilderAPI_MakeFace,
    BRepBuilderAPI_MakeWire,
    BRepBuilderAPI_Transform,
)
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepGProp import BRepGProp
from OCP.BRepLib import BRepLib_ToolTriangulatedShape
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.BRepPrimAPI import BRepPrimAPI_MakePrism
from OCP.GC import GC_MakeArcOfCircle
from OCP.GeomAbs import GeomAbs_SurfaceType as ST
from OCP.gp import gp_Ax2, gp_Ax3, gp_Circ, gp_Dir, gp_Pln, gp_Pnt, gp_Trsf, gp_Vec
from OCP.GProp import GProp_GProps
from OCP.IFSelect import IFSelect_RetDone
from OCP.Interface import Interface_Static
from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain
from OCP.STEPControl import STEPControl_AsIs, STEPControl_Reader, STEPControl_Writer
from OCP.StlAPI import StlAPI_Writer
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_REVERSED, TopAbs_SOLID
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Shape
from OCP.TopTools import TopTools_IndexedMapOfShape, TopTools_ListOfShape

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.errors import (
    CADError,
    DegenerateCurveError,
    EmptyResultError,
    InvalidInputError,
    InvalidProgramError,
    KernelError,
    OpenLoopError,
    SelfIntersectionError,
    ZeroExtentError,
)
from img2cadseq.cad.normalize import NORM_FACTOR, normalization
from img2cadseq.cad.program import Arc, CADProgram, Circle, Extrude, Line, Loop, Operation, SketchPlane
from img2cadseq.reasons import plain_detail

# OCC's Precision::Confusion: shorter than this, an edge cannot exist.
CONFUSION = 1e-7
# Largest coordinate accepted, in program units; beyond it OCC tolerances break down.
MAX_COORD = 1e6
# Size limits far beyond DeepCAD (at most 59 operations): past them a program is more
# likely garbage than a part, and OCC would grind on it for minutes.
MAX_EXTRUDES = 500
MAX_CURVES = 20000
PAPER_LINEAR_DEFLECTION = 0.001
PAPER_ANGULAR_DEFLECTION = 0.1
METRES_TO_MM = 1000.0

FACE_TYPES = ("plane", "cylinder", "cone", "sphere", "torus", "bspline", "other")
_SURFACE_NAMES = {ST.GeomAbs_Plane: "plane", ST.GeomAbs_Cylinder: "cylinder",
                  ST.GeomAbs_Cone: "cone", ST.GeomAbs_Sphere: "sphere", ST.GeomAbs_Torus: "torus",
                  ST.GeomAbs_BezierSurface: "bspline", ST.GeomAbs_BSplineSurface: "bspline"}


# --- program checks (pure Python, before OCC) --------------------------------------

def _check_finite(values, where: str) -> None:
    for v in values:
        if not math.isfinite(v) or abs(v) > MAX_COORD:
            raise InvalidProgramError(f"{where}: value {v!r} is not a finite coordinate")


def _check_loop(loop: Loop, where: str) -> None:
    if not loop.curves:
        raise OpenLoopError(f"{where} has no curves")
    for k, c in enumerate(loop.curves, 1):
        if isinstance(c, Circle):
            _check_finite((*c.center, c.radius), where)
            if len(loop.curves) != 1:
                raise OpenLoopError(f"{where}: a full circle must be a loop of its own")
            if c.radius <= CONFUSION:
                raise DegenerateCurveError(f"{where}, curve {k}: circle of radius {c.radius:.3g}")
            continue
        _check_finite((*c.start, *c.end), where)
        if math.dist(c.start, c.end) <= CONFUSION:
            raise DegenerateCurveError(f"{where}, curve {k}: zero-length {type(c).__name__.lower()}")
        if isinstance(c, Arc):
            _check_finite((c.sweep,), where)
            if not (1e-9 < abs(c.sweep) < 2 * math.pi - 1e-9):
                raise DegenerateCurveError(f"{where}, curve {k}: arc sweep {c.sweep:.3g} rad is degenerate")
    for k, (a, b) in enumerate(zip(loop.curves, loop.curves[1:] + loop.curves[:1]), 1):
        gap = math.dist(a.end, b.start)
        if gap > CONFUSION:
            raise OpenLoopError(f"{where} is open: gap of {gap:.3g} after curve {k}")


def _check_plane(p: SketchPlane, where: str) -> None:
    _check_finite((*p.origin, *p.x_axis, *p.y_axis, *p.normal), where)
    for name, v in (("x axis", p.x_axis), ("y axis", p.y_axis), ("normal", p.normal)):
        if abs(math.hypot(*v) - 1.0) > 1e-6:
            raise InvalidProgramError(f"{where}: sketch {name} is not a unit vector")
    if abs(abs(p.handedness()) - 1.0) > 1e-6:
        raise InvalidProgramError(f"{where}: sketch axes are not orthonormal")


def feature_label(ext: Extrude, index: int) -> str:
    return f"'{ext.name}'" if ext.name else f"extrude {index + 1}"


def validate_program(program: CADProgram) -> None:
    """Raise a typed `CADError` for the first problem found; return None when clean."""
    if not program.extrudes:
        raise InvalidProgramError("the program has no extrude")
    if len(program.extrudes) > MAX_EXTRUDES or program.num_curves > MAX_CURVES:
        raise InvalidProgramError(f"the program is too large ({len(program.extrudes)} extrudes, "
                                  f"{program.num_curves} curves; limits {MAX_EXTRUDES} and {MAX_CURVES})")
    if program.extrudes[0].operation not in (Operation.NEW, Operation.JOIN):
        raise EmptyResultError(f"{feature_label(program.extrudes[0], 0)}: the first extrude "
                               f"is a {program.extrudes[0].operation.value} with no body to act on")
    for i, ext in enumerate(program.extrudes):
        where = feature_label(ext, i)
        _check_plane(ext.plane, where)
        _check_finite((ext.extent.distance_one, ext.extent.distance_two), where)
        lo, hi = ext.extent.interval()
        if hi - lo <= CONFUSION:
            raise ZeroExtentError(f"{where}: extrude extent is zero")
        if not ext.profiles:
            raise InvalidProgramError(f"{where} has no profiles")
        for j, prof in enumerate(ext.profiles, 1):
            for k, loop in enumerate(prof.loops, 1):
                _check_loop(loop, f"{where}, profile {j}, loop {k}")


# --- building ------------------------------------------------------------------------

def _pnt(p) -> gp_Pnt:
    return gp_Pnt(float(p[0]), float(p[1]), float(p[2]))


def _edge(c, plane: SketchPlane):
    if isinstance(c, Line):
        return BRepBuilderAPI_MakeEdge(_pnt(plane.to_world(c.start)), _pnt(plane.to_world(c.end))).Edge()
    if isinstance(c, Arc):
        arc = GC_MakeArcOfCircle(_pnt(plane.to_world(c.start)), _pnt(plane.to_world(c.mid)),
                                 _pnt(plane.to_world(c.end)))
        if not arc.IsDone():
            raise DegenerateCurveError("an arc's three points are collinear")
        return BRepBuilderAPI_MakeEdge(arc.Value()).Edge()
    ax = gp_Ax2(_pnt(plane.to_world(c.center)), gp_Dir(*plane.normal), gp_Dir(*plane.x_axis))
    edge = BRepBuilderAPI_MakeEdge(gp_Circ(ax, c.radius)).Edge()
    # gp_Circ runs counter-clockwise about the normal in a right-handed frame.
    return edge if c.ccw == _right_handed(plane) else TopoDS.Edge_s(edge.Reversed())


def _wire(loop: Loop, plane: SketchPlane, where: str):
    mk = BRepBuilderAPI_MakeWire()
    for c in loop.curves:
        mk.Add(_edge(c, plane))
    if not mk.IsDone():
        raise OpenLoopError(f"{where}: OCC could not connect the curves into a wire")
    wire = mk.Wire()
    if not BRep_Tool.IsClosed_s(wire):
        raise OpenLoopError(f"{where}: the wire is not closed")
    return wire


def _right_handed(plane: SketchPlane) -> bool:
    return plane.handedness() > 0


def profile_face(profile, plane: SketchPlane, where: str):
    """A planar face: the outer loop counter-clockwise about the normal, holes clockwise."""
    rh = _right_handed(plane)
    outer = g2.outer_loop_index(profile.loops)
    ax3 = gp_Ax3(_pnt(plane.origin), gp_Dir(*plane.normal), gp_Dir(*plane.x_axis))
    wires = []
    for k, loop in enumerate(profile.loops):
        want_ccw = (k == outer) == rh
        if (g2.loop_signed_area(loop) > 0) != want_ccw:
            loop = loop.reversed()
        wires.append(_wire(loop, plane, f"{where}, loop {k + 1}"))
    mk = BRepBuilderAPI_MakeFace(gp_Pln(ax3), wires[outer], True)
    for k, w in enumerate(wires):
        if k != outer:
            mk.Add(w)
    if not mk.IsDone():
        raise SelfIntersectionError(f"{where}: OCC could not make a face from the loops")
    face = mk.Face()
    if not BRepCheck_Analyzer(face).IsValid():
        raise SelfIntersectionError(f"{where}: the profile is self-intersecting or its loops cross")
    return face


def shifted_plane(plane: SketchPlane, offset: float) -> SketchPlane:
    o, n = plane.origin, plane.normal
    return SketchPlane((o[0] + offset * n[0], o[1] + offset * n[1], o[2] + offset * n[2]),
                       plane.x_axis, plane.y_axis, plane.normal)


def extrude_tools(ext: Extrude, where: str) -> list[TopoDS_Shape]:
    """One prism per profile, spanning the extent's interval along the normal."""
    lo, hi = ext.extent.interval()
    base = shifted_plane(ext.plane, lo)
    n = ext.plane.normal
    vec = gp_Vec(n[0] * (hi - lo), n[1] * (hi - lo), n[2] * (hi - lo))
    return [BRepPrimAPI_MakePrism(profile_face(p, base, f"{where}, profile {j}"), vec).Shape()
            for j, p in enumerate(ext.profiles, 1)]


def _boolean(op_cls, objects: list, tools: list) -> TopoDS_Shape:
    args, tls = TopTools_ListOfShape(), TopTools_ListOfShape()
    for s in objects:
        args.Append(s)
    for s in tools:
        tls.Append(s)
    op = op_cls()
    op.SetArguments(args)
    op.SetTools(tls)
    op.SetRunParallel(False)  # one core per model: the data jobs parallelise across models
    op.Build()
    if not op.IsDone():
        raise KernelError(f"OCC boolean {op_cls.__name__} failed")
    return op.Shape()


_BOOLEANS = {Operation.NEW: BRepAlgoAPI_Fuse, Operation.JOIN: BRepAlgoAPI_Fuse,
             Operation.CUT: BRepAlgoAPI_Cut, Operation.INTERSECT: BRepAlgoAPI_Common}


def count_subshapes(shape: TopoDS_Shape, kind) -> int:
    m = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, kind, m)
    return m.Extent()


def face_count(shape: TopoDS_Shape) -> int:
    return count_subshapes(shape, TopAbs_FACE)


def volume(shape: TopoDS_Shape, rel_precision: float | None = 1e-9) -> float:
    """Volume by adaptive Gauss integration to `rel_precision`; None is OCC's quick
    fixed-order rule, which is off by ~1e-6 relative on some curved parts."""
    props = GProp_GProps()
    if rel_precision is None:
        BRepGProp.VolumeProperties_s(shape, props)
    else:
        BRepGProp.VolumeProperties_s(shape, props, rel_precision, False)
    return props.Mass()


# A program of this name hangs in compile_program, as a program OpenCascade never finishes
# would: the test hook of every per-model time limit (nothing generated or loaded is named so).
HANG_FOR_TESTS = "__img2cadseq_test_hang__"


def compile_program(program: CADProgram, clean: bool = True) -> TopoDS_Shape:
    """Build the program's solid (a compound when it has several bodies).

    `clean` merges coplanar / co-cylindrical faces left by the booleans
    (ShapeUpgrade_UnifySameDomain, as CadQuery's clean()).
    """
    validate_program(program)
    if program.name == HANG_FOR_TESTS:
        time.sleep(10 ** 6)
    body = None
    try:
        for i, ext in enumerate(program.extrudes):
            where = feature_label(ext, i)
            tools = extrude_tools(ext, where)
            if body is None:
                body = tools[0] if len(tools) == 1 else _boolean(BRepAlgoAPI_Fuse, tools[:1], tools[1:])
            else:
                body = _boolean(_BOOLEANS[ext.operation], [body], tools)
            removes = ext.operation in (Operation.CUT, Operation.INTERSECT)
            if count_subshapes(body, TopAbs_SOLID) == 0 or (removes and volume(body, None) <= 0.0):
                raise EmptyResultError(f"{where} ({ext.operation.value}) leaves an empty body")
        if clean:
            unify = ShapeUpgrade_UnifySameDomain(body, True, True, True)
            unify.Build()
            body = unify.Shape()
    except CADError:
        raise
    except Exception as e:  # OCP raises Standard_Failure subclasses for kernel errors
        detail = plain_detail(e)  # OCC's own exception type goes to the log
        raise KernelError("OpenCascade could not build the solid" + (f" ({detail})" if detail else "")) from None
    return body


# --- checks --------------------------------------------------------------------------

@dataclass
class SolidInfo:
    valid: bool
    solids: int
    faces: int
    hanging_faces: int
    face_types: dict
    volume: float
    bbox: list  # [[xmin, ymin, zmin], [xmax, ymax, zmax]]

    def to_dict(self) -> dict:
        return asdict(self)

    def scaled(self, factor: float) -> "SolidInfo":
        """The same figures with lengths multiplied by `factor` (e.g. metres -> mm)."""
        return SolidInfo(self.valid, self.solids, self.faces, self.hanging_faces, dict(self.face_types),
                         self.volume * factor ** 3, [[v * factor for v in c] for c in self.bbox])


def bounding_box(shape: TopoDS_Shape) -> list:
    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    x0, y0, z0, x1, y1, z1 = box.Get()
    return [[x0, y0, z0], [x1, y1, z1]]


def bbox_rel_error(a, b) -> float:
    """Largest corner-coordinate difference of two boxes, over the diagonal of a."""
    return max(abs(p - q) for ca, cb in zip(a, b) for p, q in zip(ca, cb)) / math.dist(a[0], a[1])


def face_type(face) -> str:
    return _SURFACE_NAMES.get(BRepAdaptor_Surface(face).GetType(), "other")


def cylinder_radii(shape: TopoDS_Shape) -> list[float]:
    """The radius of every cylindrical face of the shape, sorted (the shape's units)."""
    faces = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, faces)
    radii = []
    for i in range(1, faces.Extent() + 1):
        surface = BRepAdaptor_Surface(TopoDS.Face_s(faces.FindKey(i)))
        if surface.GetType() == ST.GeomAbs_Cylinder:
            radii.append(surface.Cylinder().Radius())
    return sorted(radii)


def hanging_face_count(shape: TopoDS_Shape) -> int:
    """Faces with at least one edge that no other face shares (the paper's HF).

    An edge is counted once per face it bounds; a seam edge appears twice in its own
    face and so is not free. Degenerate edges (cone apex, sphere pole) are ignored.
    """
    faces = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, faces)
    edge_ids = TopTools_IndexedMapOfShape()  # identifies an edge whatever its orientation
    TopExp.MapShapes_s(shape, TopAbs_EDGE, edge_ids)
    uses: Counter = Counter()
    face_edges = []
    for i in range(1, faces.Extent() + 1):
        edges = []
        exp = TopExp_Explorer(faces.FindKey(i), TopAbs_EDGE)
        while exp.More():
            e = TopoDS.Edge_s(exp.Current())
            if not BRep_Tool.Degenerated_s(e):
                k = edge_ids.FindIndex(e)
                uses[k] += 1
                edges.append(k)
            exp.Next()
        face_edges.append(edges)
    return sum(1 for edges in face_edges if any(uses[k] < 2 for k in edges))


def solid_info(shape: TopoDS_Shape) -> SolidInfo:
    faces = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, faces)
    types = Counter(face_type(TopoDS.Face_s(faces.FindKey(i))) for i in range(1, faces.Extent() + 1))
    return SolidInfo(
        valid=bool(BRepCheck_Analyzer(shape).IsValid()),
        solids=count_subshapes(shape, TopAbs_SOLID),
        faces=faces.Extent(),
        hanging_faces=hanging_face_count(shape),
        face_types={t: types.get(t, 0) for t in FACE_TYPES},
        volume=volume(shape),
        bbox=bounding_box(shape),
    )


def compile_valid(program: CADProgram) -> tuple[TopoDS_Shape, SolidInfo]:
    """Compile and require what the invalid rate counts as valid: at least one solid, and
    BRepCheck accepts the result. Raises CADError (InvalidProgramError for a compiled
    shape that fails the check)."""
    shape = compile_program(program)
    info = solid_info(shape)
    if not (info.valid and info.solids >= 1):
        raise InvalidProgramError(f"invalid solid (valid={info.valid}, solids={info.solids})")
    return shape, info


# --- files ---------------------------------------------------------------------------

def scaled_shape(shape: TopoDS_Shape, factor: float) -> TopoDS_Shape:
    t = gp_Trsf()
    t.SetScale(gp_Pnt(0, 0, 0), factor)
    return BRepBuilderAPI_Transform(shape, t, True).Shape()


def normalized_shape(shape: TopoDS_Shape, size: float = NORM_FACTOR) -> tuple[TopoDS_Shape, float, tuple]:
    """The normalisation of programs (`normalize.normalization`) applied to a shape read
    from a STEP file, on its exact box; returns (shape, scale, translate) with
    normalised = scale * original + translate."""
    try:
        scale, translate = normalization(bounding_box(shape), size)
    except ValueError:
        raise EmptyResultError("the shape has an empty bounding box") from None
    return affine_shape(shape, scale, translate), scale, translate


def affine_shape(shape: TopoDS_Shape, scale: float, translate) -> TopoDS_Shape:
    """A copy of the shape mapped by x -> scale * x + translate."""
    t = gp_Trsf()
    t.SetScale(gp_Pnt(0, 0, 0), scale)
    t.SetTranslationPart(gp_Vec(*(float(v) for v in translate)))
    return BRepBuilderAPI_Transform(shape, t, True).Shape()


def export_step(shape: TopoDS_Shape, path: str | Path, to_mm: float = METRES_TO_MM) -> None:
    """Write AP214 STEP in millimetres; `to_mm` converts the shape's units (metres: 1000)."""
    writer = STEPControl_Writer()
    Interface_Static.SetCVal_s("write.step.unit", "MM")
    Interface_Static.SetCVal_s("write.step.schema", "AP214IS")
    with _native_stdout_silenced():  # OCC reports each transfer and write on stdout
        writer.Transfer(scaled_shape(shape, to_mm) if to_mm != 1.0 else shape, STEPControl_AsIs)
        status = writer.Write(str(path))
    if status != IFSelect_RetDone:
        raise KernelError(f"could not write STEP file {path}")


@contextlib.contextmanager
def _native_stdout_silenced():
    """Point file descriptor 1 at /dev/null for the duration (native code writes there).

    Output that other threads of the process send to stdout meanwhile is lost too."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def read_step(path: str | Path) -> TopoDS_Shape:
    """Read a STEP file; OCC converts its geometry to millimetres."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInputError(f"{path}: no such file")
    reader = STEPControl_Reader()
    with _native_stdout_silenced():  # OCC's parser prints its complaints on stdout
        status = reader.ReadFile(str(path))
    if status != IFSelect_RetDone:
        raise InvalidInputError(f"{path}: not a readable STEP file")
    reader.TransferRoots()
    shape = reader.OneShape()
    if shape.IsNull():
        raise InvalidInputError(f"{path}: the STEP file holds no shape")
    return shape


def normalized_length_unit(shape: TopoDS_Shape) -> float:
    """One unit of the DeepCAD-normalised frame in the shape's units (max half-extent / 0.75)."""
    (x0, y0, z0), (x1, y1, z1) = bounding_box(shape)
    return max(x1 - x0, y1 - y0, z1 - z0) / 2.0 / NORM_FACTOR


def mesh(shape: TopoDS_Shape, linear: float = PAPER_LINEAR_DEFLECTION,
         angular: float = PAPER_ANGULAR_DEFLECTION) -> None:
    """Triangulate in place; `linear` is in normalised units, scaled to the shape's size."""
    BRepMesh_IncrementalMesh(shape, linear * normalized_length_unit(shape), False, angular, False)


@dataclass
class Tessellation:
    """A triangulated solid.

    vertices (V, 3) float64; triangles (T, 3) int64, wound so that normals point out of
    the solid; face_id (T,) int64, the BRep face of each triangle in TopExp.MapShapes
    order (1-based there, 0-based here); normals (V, 3) float64, the exact unit surface
    normal at each vertex (outward); face_types (F,) the surface type of each face.
    Every face has its own vertices, so normals do not blur across edges.
    """
    vertices: np.ndarray
    triangles: np.ndarray
    face_id: np.ndarray
    normals: np.ndarray
    face_types: tuple


def _face_arrays(face):
    """(nodes (n, 3), triangles (t, 3) 0-based local, normals (n, 3)) of a meshed face, or None."""
    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(face, loc)
    if tri is None or tri.NbTriangles() == 0:
        return None
    if not tri.HasNormals():
        BRepLib_ToolTriangulatedShape.ComputeNormals_s(face, tri)
    trsf = loc.Transformation()
    n = tri.NbNodes()
    nodes = np.array([tri.Node(k).Transformed(trsf).Coord() for k in range(1, n + 1)])
    normals = np.array([tri.Normal(k).Transformed(trsf).Coord() for k in range(1, n + 1)])
    t = np.array([tri.Triangle(k).Get() for k in range(1, tri.NbTriangles() + 1)], dtype=np.int64) - 1
    if face.Orientation() == TopAbs_REVERSED:
        t = t[:, ::-1]
        normals = -normals
    return nodes, t, normals


def tessellate(shape: TopoDS_Shape, linear: float = PAPER_LINEAR_DEFLECTION,
               angular: float = PAPER_ANGULAR_DEFLECTION) -> Tessellation:
    """Mesh the shape with the paper's deflections (`linear` in normalised units)."""
    mesh(shape, linear, angular)
    faces = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, faces)
    verts, tris, ids, normals, types = [], [], [], [], []
    offset = 0
    for i in range(1, faces.Extent() + 1):
        face = TopoDS.Face_s(faces.FindKey(i))
        types.append(face_type(face))
        arrays = _face_arrays(face)
        if arrays is None:
            continue
        nodes, t, nrm = arrays
        verts.append(nodes)
        tris.append(t + offset)
        normals.append(nrm)
        ids.append(np.full(len(t), i - 1, dtype=np.int64))
        offset += len(nodes)
    if not verts:
        return Tessellation(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64),
                            np.zeros((0, 3)), tuple(types))
    return Tessellation(np.concatenate(verts), np.concatenate(tris), np.concatenate(ids),
                        np.concatenate(normals), tuple(types))


def surface_samples(shape: TopoDS_Shape, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly (by area) over a solid's surface, from a coarse mesh (0.005
    normalised units, 0.3 rad): enough to rank candidates and to fit them."""
    tess = tessellate(shape, linear=0.005, angular=0.3)
    a, b, c = (tess.vertices[tess.triangles[:, k]] for k in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not len(areas) or not areas.sum() > 0:
        raise ValueError("the solid has no surface")
    tri = rng.choice(len(areas), size=n, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, tess.vertices[tess.triangles[tri]])


def export_stl(shape: TopoDS_Shape, path: str | Path, to_mm: float = METRES_TO_MM,
               linear: float = PAPER_LINEAR_DEFLECTION, angular: float = PAPER_ANGULAR_DEFLECTION) -> None:
    """Binary STL in millimetres, tessellated with the paper's settings."""
    out = scaled_shape(shape, to_mm) if to_mm != 1.0 else shape
    mesh(out, linear, angular)
    writer = StlAPI_Writer()
    writer.ASCIIMode = False
    if not writer.Write(out, str(path)):
        raise KernelError(f"could not write STL file {path}")
