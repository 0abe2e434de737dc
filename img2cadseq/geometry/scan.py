"""Read a scan, a triangle mesh, as a reconstruction input.

Accepted formats: STL (binary or ASCII), OBJ, PLY (ASCII or binary) and OFF, by their
suffix (`MESH_SUFFIXES`, any case). `load_scan` returns a `Scan`: Poisson-disk samples of
the cleaned surface in the mesh's own coordinates, and its size in millimetres from the
`units` its coordinates are in (`UNITS_MM`).

The steps, each of which may refuse the file with an `InputError` of one line naming it:

1. `triangle_count` reads the triangle count from the file without loading the mesh (the
   binary STL header or the ASCII STL facet lines, the PLY or OFF header, the OBJ face
   lines), so that a mesh over `max_triangles` is refused before it is loaded. The header
   counts are checked against the file's size first: pymeshlab does not return on a binary
   STL whose count is larger than the file holds, and allocates whatever an OFF header asks.
2. Loading. STL and PLY go through pymeshlab's readers, which drop the vertices they
   cannot read (NaN, infinite) and the faces using them without a word: the loaded counts
   are compared with the file's own. OBJ and OFF are read here (`read_obj`, `read_off`):
   pymeshlab's readers keep their out-of-range face indices (the process then crashes, in
   the reader or in the next filter) and renumber the faces after an unreadable vertex.
3. Cleaning with pymeshlab filters: duplicate vertices, zero-area faces, duplicate faces,
   unreferenced vertices, then the connected components whose diameter is below
   `small_component` times the bounding-box diagonal (scan debris). `Scan.cleaning`
   counts what each step removed. A mesh whose vertices all lie in one plane is refused.
4. Sampling. pymeshlab's `generate_sampling_poisson_disk` takes no seed and draws from a
   generator shared by the whole process, so the same file gives other points on every
   call; the Poisson-disk sampling here is its own (`poisson_disk`), seeded, so the same
   file and seed give the same points.
"""
from __future__ import annotations

import math
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from img2cadseq.config import ConfigError, InputError

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off")
UNITS_MM = {"mm": 1.0, "m": 1000.0, "in": 25.4}
DEFAULT_MAX_TRIANGLES = 2_000_000
SCAN_POINTS = 4096

PLANE_TOLERANCE = 1e-6        # thickness about the best-fit plane, times the largest extent: a plane
CANDIDATES_PER_POINT = 10     # uniform candidates drawn per Poisson-disk sample wanted
# The first radius tried for n samples is sqrt(FILL * area / n): dart throwing over this
# many candidates keeps a few more than n at it (n radius^2 / area nears random packing's
# 0.7 only with far more candidates). A radius that keeps fewer is shrunk and tried again.
FILL = 0.5
RADIUS_TRIES = 4

_CHUNK = 1 << 24              # bytes read at a time when counting lines of a text file
_HEAD = 1 << 16               # bytes read for a PLY or OFF header
_MAX_TOKEN = 64               # characters of one number in an OBJ or OFF
_STL_HEADER, _STL_RECORD = 84, 50
_STL_DTYPE = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
_PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
                   "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
                   "double": 8, "float64": 8}
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_OFF_KEYWORD = re.compile(r"(ST)?C?N?OFF")
_FACET = re.compile(rb"^[ \t]*facet\b", re.M | re.I)
_OBJ_VERTEX = re.compile(rb"^v[ \t]", re.M)
_OBJ_FACE = re.compile(rb"^f[ \t]+([^\r\n#]*)", re.M)
_STL_NONFINITE = re.compile(rb"^[ \t]*vertex[ \t][^\n]*?(?:(?<![\w.])[-+]?(?:nan|inf)|#(?:inf|qnan|ind))", re.M | re.I)
_COMMENT = re.compile(rb"#[^\n]*")
_OBJ_LINE = re.compile(rb"^([vf])[ \t]+([^\r\n]*)", re.M)


@dataclass
class Header:
    """What a file says about itself before loading: its triangle count (a lower bound for
    PLY and OFF polygons), its vertex count where the format has one, and its kind."""
    triangles: int
    vertices: int | None
    kind: str                 # "binary STL", "ASCII STL", "OBJ", "PLY", "OFF"


@dataclass
class Scan:
    """A mesh read as a reconstruction input: `points` (N, 3) float64 Poisson-disk samples
    of the cleaned surface in the mesh's own coordinates; `vertices` and `triangles` of the
    cleaned mesh; `size_mm` its largest bounding-box extent in mm; `cleaning` what was
    removed (counts)."""
    points: np.ndarray
    vertices: int
    triangles: int
    units: str
    mm_per_unit: float
    size_mm: float
    cleaning: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """Plain JSON-able facts (the number of points, not the points)."""
        return {"n_points": int(len(self.points)), "vertices": int(self.vertices), "triangles": int(self.triangles),
                "units": self.units, "mm_per_unit": float(self.mm_per_unit), "size_mm": float(self.size_mm),
                "cleaning": {k: int(v) for k, v in self.cleaning.items()}}


# --- before loading ----------------------------------------------------------------------

def checked_suffix(path: Path) -> str:
    """The file's suffix, lower case, once the file exists and the suffix is a mesh's."""
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"{path}: unknown mesh file type {suffix or '(none)'}; use one of {', '.join(MESH_SUFFIXES)}")
    return suffix


def triangle_count(path: str | Path) -> int:
    """The number of triangles the file declares, read without loading the mesh (PLY and
    OFF count polygons, each at least one triangle). Raises InputError for a file that is
    not a mesh of its suffix's format or whose declared counts do not fit its size."""
    path = Path(path)
    return read_header(path, checked_suffix(path)).triangles


def read_header(path: Path, suffix: str) -> Header:
    """The file's `Header` (see `triangle_count`)."""
    return {".stl": _stl_header, ".obj": _obj_header, ".ply": _ply_header, ".off": _off_header}[suffix](path)


def _looks_like_text(data: bytes) -> bool:
    """No control bytes but whitespace: text (binary STLs and random bytes have plenty)."""
    return not re.search(rb"[\x00-\x08\x0e-\x1f\x7f]", data)


def _lines(path: Path, start: int = 0):
    """The file from byte `start` in blocks that end at a line end."""
    with path.open("rb") as f:
        f.seek(start)
        rest = b""
        while block := f.read(_CHUNK):
            block = rest + block
            cut = block.rfind(b"\n") + 1
            rest = block[cut:]
            if cut:
                yield block[:cut]
        if rest:
            yield rest


def _stl_header(path: Path) -> Header:
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(1024)
    count = struct.unpack("<I", head[80:84])[0] if size >= _STL_HEADER else None
    expected = _STL_HEADER + _STL_RECORD * count if count is not None else None
    if size == expected:  # first: binary files often start with "solid" too
        return Header(count, None, "binary STL")
    if _looks_like_text(head):
        if not head.lstrip().lower().startswith(b"solid"):
            raise InputError(f"{path}: not an STL file (text that does not start with 'solid')")
        return Header(sum(len(_FACET.findall(block)) for block in _lines(path)), None, "ASCII STL")
    if count is None:
        raise InputError(f"{path}: not an STL file ({size} bytes, shorter than a binary STL header)")
    raise InputError(f"{path}: binary STL of {count:,} triangles should be {expected:,} bytes, the file has {size:,} "
                     f"(truncated, or not an STL file)")


def _obj_header(path: Path) -> Header:
    vertices = triangles = 0
    for block in _lines(path):
        vertices += len(_OBJ_VERTEX.findall(block))
        faces = _OBJ_FACE.findall(block)
        # a polygon of n vertices is n - 2 triangles: all the tokens, less 2 a face
        triangles += max(0, len(b" ".join(faces).split()) - 2 * len(faces))
    return Header(triangles, vertices, "OBJ")


def _ply_header(path: Path) -> Header:
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(_HEAD)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    newline = head.find(b"\n", end)
    body = size - (newline + 1 if newline >= 0 else len(head))
    fmt, elements = _ply_elements(path, head[:end].decode("ascii", "replace"))
    need = sum(count * _ply_record_bytes(path, name, props, fmt == "ascii") for name, count, props in elements)
    counts = {name: count for name, count, _ in elements}
    vertices, faces = counts.get("vertex", 0), counts.get("face", 0)
    if body < need:
        raise InputError(f"{path}: PLY header declares {vertices:,} vertices and {faces:,} faces (at least "
                         f"{need:,} bytes), the file has {max(body, 0):,} after its header")
    return Header(faces, vertices, "PLY")


def _ply_elements(path: Path, header: str) -> tuple[str, list]:
    """(format, [(element name, count, [property words])]) of a PLY header."""
    fmt, elements = None, []
    for line in header.splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) > 1:
            elements[-1][2].append(words[1:])
        else:
            raise InputError(f"{path}: not a PLY file (header line {line.strip()[:40]!r})")
    if fmt not in _PLY_FORMATS:
        raise InputError(f"{path}: not a PLY file (format {fmt!r}; expected one of {', '.join(_PLY_FORMATS)})")
    return fmt, elements


def _ply_record_bytes(path: Path, element: str, props: list, ascii: bool) -> int:
    """The fewest bytes one record of the element can take (a face: a triangle)."""
    total = 0
    for words in props:
        if words[0] == "list" and len(words) == 4:
            types, items = words[1:3], (3 if element == "face" else 0)
        elif words[0] != "list" and len(words) == 2:
            types, items = words[:1], 0
        else:
            raise InputError(f"{path}: not a PLY file (property {' '.join(words)[:40]!r})")
        unknown = [t for t in types if t not in _PLY_TYPE_BYTES]
        if unknown:
            raise InputError(f"{path}: not a PLY file (property type {unknown[0][:20]!r})")
        if ascii:  # a digit and a separator a number
            total += 2 * (1 + items if words[0] == "list" else 1)
        else:
            total += _PLY_TYPE_BYTES[types[0]] + items * _PLY_TYPE_BYTES[types[-1]]
    return total


def _off_header(path: Path) -> Header:
    with path.open("rb") as f:
        head = f.read(_HEAD)
    vertices, faces, _ = off_counts(path, _words(head, 3))
    need = 6 * vertices + 8 * faces  # "0 0 0\n" a vertex, "3 0 1 2\n" a face at the least
    size = path.stat().st_size
    if size < need:
        raise InputError(f"{path}: OFF header declares {vertices:,} vertices and {faces:,} faces (at least "
                         f"{need:,} bytes), the file has {size:,}")
    return Header(faces, vertices, "OFF")


def _words(data: bytes, max_lines: int | None = None) -> list[list[bytes]]:
    """The words of the non-empty lines (comments left out), the first max_lines of them."""
    out = []
    for line in data.splitlines():
        words = line.split(b"#", 1)[0].split()
        if words:
            out.append(words)
            if max_lines and len(out) == max_lines:
                break
    return out


def off_counts(path: Path, lines: list[list[bytes]]) -> tuple[int, int, int]:
    """(vertices, faces, index of the first body line) from an OFF file's first lines: the
    keyword, then the counts on its own line or the next."""
    if not lines or not _OFF_KEYWORD.fullmatch(lines[0][0].decode("ascii", "replace")):
        raise InputError(f"{path}: not an OFF file (it does not start with OFF)")
    if lines[0][1:2] == [b"BINARY"]:
        raise InputError(f"{path}: binary OFF is not supported; save it as ASCII OFF, PLY or STL")
    body = 1 if len(lines[0]) > 1 else 2
    counts = lines[0][1:] if body == 1 else (lines[1] if len(lines) > 1 else [])
    if len(counts) < 2 or not (counts[0].isdigit() and counts[1].isdigit()):
        raise InputError(f"{path}: not an OFF file (no vertex and face counts after OFF)")
    return int(counts[0]), int(counts[1]), body


def check_header(path: Path, header: Header, max_triangles: int) -> None:
    """Refuse a mesh without triangles or over the limit, before loading it."""
    if header.triangles > max_triangles:
        raise InputError(f"{path}: {header.triangles:,} triangles, more than the {max_triangles:,} accepted")
    if header.triangles == 0:
        _no_triangles(path, header.vertices or 0, header.kind)


def _no_triangles(path: Path, vertices: int, kind: str):
    if vertices:
        raise InputError(f"{path}: no triangles: a point cloud, give it as --points")
    raise InputError(f"{path}: no triangles: an empty or unreadable {kind} mesh")


# --- loading -----------------------------------------------------------------------------

def load_mesh(path: Path, header: Header, max_triangles: int):
    """The checked mesh of the file in a pymeshlab MeshSet: triangles, face indices in
    range, every vertex read and finite. Returns (meshset, how many of the file's triangles
    were not loaded: degenerate ones pymeshlab drops, faces of fewer than 3 vertices).

    STL and PLY go through pymeshlab's readers. OBJ and OFF are read here: pymeshlab's
    readers keep their out-of-range face indices (its filters then crash the process, or
    the reader itself does) and renumber the faces after a vertex they cannot read."""
    import pymeshlab  # pymeshlab: loaded only where it is needed
    if header.kind in ("OBJ", "OFF"):
        vertices, faces, short = (read_obj if header.kind == "OBJ" else read_off)(path)
        check_arrays(path, vertices, faces, header.kind, max_triangles)
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32)))
        return ms, short
    ms = pymeshlab.MeshSet()
    cwd = os.getcwd()
    try:
        ms.load_new_mesh(str(path.resolve()))
    except Exception as e:  # PyMeshLabException, MemoryError (bad_alloc), ...
        raise InputError(f"{path}: not a readable {header.kind} mesh ({_pymeshlab_reason(e)})") from None
    finally:
        os.chdir(cwd)  # a failed load leaves the process in the file's folder
    m = ms.current_mesh()
    # pymeshlab drops the vertices it cannot read (NaN, infinite) and the faces using them
    if header.vertices is not None and m.vertex_number() < header.vertices:
        raise InputError(f"{path}: {header.vertices - m.vertex_number():,} of its {header.vertices:,} vertices have "
                         f"NaN, infinite or unreadable coordinates")
    if m.face_number() < header.triangles and _stl_has_nonfinite(path, header):
        raise InputError(f"{path}: some vertices have NaN or infinite coordinates")
    check_arrays(path, m.vertex_matrix(), m.face_matrix(), header.kind, max_triangles)
    return ms, max(0, header.triangles - m.face_number())


def check_arrays(path: Path, vertices: np.ndarray, faces: np.ndarray, kind: str, max_triangles: int) -> None:
    """Refuse no triangles, NaN or infinite vertices, face indices out of range, too many
    triangles (polygons split)."""
    if not len(faces):
        _no_triangles(path, len(vertices), kind)
    nonfinite = int((~np.isfinite(vertices)).any(1).sum())
    if nonfinite:
        raise InputError(f"{path}: {nonfinite:,} vertices have NaN or infinite coordinates")
    if faces.min() < 0:
        raise InputError(f"{path}: a face uses a vertex before the first one")
    if faces.max() >= len(vertices):
        raise InputError(f"{path}: a face uses vertex {int(faces.max()):,} (counting from 0), the file has "
                         f"{len(vertices):,} vertices")
    if len(faces) > max_triangles:
        raise InputError(f"{path}: {len(faces):,} triangles, more than the {max_triangles:,} accepted")


def _pymeshlab_reason(e: Exception) -> str:
    """One line of a pymeshlab error (its messages span several lines, the reason last)."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    details = [line.split(":", 1)[1].strip() for line in lines if line.startswith("Error details:")]
    return (details or lines[-1:] or [type(e).__name__])[0][:120]


def _stl_has_nonfinite(path: Path, header: Header) -> bool:
    """Whether an STL holds a NaN or infinite coordinate (pymeshlab drops those facets)."""
    if header.kind == "binary STL":
        records = np.memmap(path, dtype=_STL_DTYPE, mode="r", offset=_STL_HEADER, shape=(header.triangles,))
        return not np.isfinite(records["vertices"]).all()
    if header.kind == "ASCII STL":
        return any(_STL_NONFINITE.search(block) for block in _lines(path))
    return False


def _numbers(path: Path, tokens: list[bytes], dtype, what: str) -> np.ndarray:
    """The byte-string tokens as a flat array; InputError naming `what` where one is not a
    number."""
    # numpy's bytes array is as wide as the longest token, for every token
    if tokens and max(map(len, tokens)) > _MAX_TOKEN:
        raise InputError(f"{path}: {what} of more than {_MAX_TOKEN} characters")
    try:
        return np.array(tokens, dtype=bytes).astype(dtype)
    except (ValueError, OverflowError):
        raise InputError(f"{path}: {what} that are not numbers") from None


def fan_triangles(indices: np.ndarray, arity: np.ndarray) -> np.ndarray:
    """(T, 3) triangles of polygons given as their vertex indices one after another
    (`arity` vertices each; polygons of fewer than 3 vertices are left out)."""
    start = np.cumsum(arity) - arity
    keep = arity >= 3
    n_tri = arity[keep] - 2
    first = np.repeat(start[keep], n_tri)
    j = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    return indices[np.stack([first, first + j, first + j + 1], axis=1)]


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices, triangles, faces of fewer than 3 vertices) of an OBJ: its `v` and `f`
    lines (indices from 1, negative ones counting back from the last vertex so far)."""
    rows, faces, seen = [], [], []
    for kind, body in _OBJ_LINE.findall(_COMMENT.sub(b"", path.read_bytes())):
        if kind == b"v":
            rows.append(body.split()[:3])
        else:
            faces.append(body.split())
            seen.append(len(rows))
    if any(len(r) != 3 for r in rows):
        raise InputError(f"{path}: a vertex line without three coordinates")
    vertices = _numbers(path, [t for r in rows for t in r], np.float64, "vertex coordinates").reshape(-1, 3)
    arity = np.array([len(f) for f in faces], dtype=np.int64)
    index = _numbers(path, [t.split(b"/", 1)[0] for f in faces for t in f], np.int64, "face indices")
    if (index == 0).any():
        raise InputError(f"{path}: a face uses vertex 0 (OBJ counts from 1)")
    index = np.where(index < 0, np.repeat(np.array(seen, np.int64), arity) + index, index - 1)
    return vertices, fan_triangles(index, arity), int((arity < 3).sum())


def read_off(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices, triangles, faces of fewer than 3 vertices) of an ASCII OFF."""
    lines = _words(path.read_bytes())
    n_vertices, n_faces, body = off_counts(path, lines)
    vertex_lines, face_lines = lines[body:body + n_vertices], lines[body + n_vertices:body + n_vertices + n_faces]
    if len(vertex_lines) < n_vertices or len(face_lines) < n_faces:
        raise InputError(f"{path}: OFF header declares {n_vertices:,} vertices and {n_faces:,} faces, the file has "
                         f"{len(lines) - body:,} lines after it")
    if any(len(words) < 3 for words in vertex_lines):
        raise InputError(f"{path}: a vertex line without three coordinates")
    vertices = _numbers(path, [t for words in vertex_lines for t in words[:3]], np.float64,
                        "vertex coordinates").reshape(-1, 3)
    arity = _numbers(path, [words[0] for words in face_lines], np.int64, "face sizes")
    if (arity < 0).any() or any(len(words) <= k for words, k in zip(face_lines, arity)):
        raise InputError(f"{path}: a face line with fewer vertex indices than it declares")
    index = _numbers(path, [t for words, k in zip(face_lines, arity) for t in words[1:k + 1]], np.int64,
                     "face indices")
    return vertices, fan_triangles(index, arity), int((arity < 3).sum())


# --- cleaning ----------------------------------------------------------------------------

def _counts(ms) -> tuple[int, int]:
    m = ms.current_mesh()
    return m.vertex_number(), m.face_number()


def component_count(faces: np.ndarray, n_vertices: int) -> int:
    """Connected components of the faces (vertices joined by an edge), unreferenced
    vertices left out."""
    if not len(faces):
        return 0
    a = np.concatenate([faces[:, 0], faces[:, 1]])
    b = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_vertices, n_vertices))
    labels = connected_components(graph, directed=False)[1]
    return len(np.unique(labels[faces.ravel()]))


def clean(ms, small_component: float) -> dict:
    """Run the cleaning filters on the current mesh; what they removed."""
    import pymeshlab  # pymeshlab: loaded only where it is needed

    def removed(filter_name: str, **params) -> tuple[int, int]:
        before = _counts(ms)
        getattr(ms, filter_name)(**params)
        after = _counts(ms)
        return before[0] - after[0], before[1] - after[1]

    merged, collapsed = removed("meshing_remove_duplicate_vertices")  # drops the faces merging collapses
    null = removed("meshing_remove_null_faces")[1]
    duplicate = removed("meshing_remove_duplicate_faces")[1]
    unreferenced = removed("meshing_remove_unreferenced_vertices")[0]
    m = ms.current_mesh()
    components = component_count(m.face_matrix(), m.vertex_number())
    small = removed("meshing_remove_connected_component_by_diameter",
                    mincomponentdiag=pymeshlab.PercentageValue(100.0 * small_component), removeunref=True)[1]
    m = ms.current_mesh()
    return {"duplicate_vertices": merged, "unreferenced_vertices": unreferenced, "zero_area_faces": collapsed + null,
            "duplicate_faces": duplicate,
            "small_components": components - component_count(m.face_matrix(), m.vertex_number()),
            "small_component_faces": small}


def normalised(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(local, centre, scale), vertices = local * scale + centre: the bounding box centred,
    its largest extent 1 (areas and spreads of huge or tiny coordinates stay finite)."""
    lo, hi = vertices.min(0), vertices.max(0)
    centre = 0.5 * lo + 0.5 * hi
    scale = float(np.max(hi - lo))
    return (vertices - centre) / (scale if scale > 0 else 1.0), centre, scale


def check_not_planar(path: Path, local: np.ndarray) -> None:
    """Refuse vertices (`normalised`) that all lie in one plane, on a line or at a point."""
    centred = local - local.mean(0)
    axes = np.linalg.eigh(centred.T @ centred)[1]       # columns, the smallest spread first
    extents = np.ptp(centred @ axes, axis=0)
    if not extents[2] > 0:
        raise InputError(f"{path}: every vertex is at the same point")
    if extents[0] < PLANE_TOLERANCE * extents[2]:
        raise InputError(f"{path}: every vertex lies in one plane: a flat sheet, not a part's surface")


# --- sampling ----------------------------------------------------------------------------

def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def uniform_samples(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly over the surface (triangles drawn by area)."""
    areas = triangle_areas(vertices, faces)
    tri = rng.choice(len(areas), size=n, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, vertices[faces[tri]])


def dart_throw(points: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the points that dart throwing in index order keeps: each point unless an
    earlier kept one is closer than `radius`. Computed in rounds (a point is decided once
    every earlier neighbour is), which gives the same set as the one-by-one loop."""
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")   # i < j
    state = np.zeros(len(points), np.int8)                               # 0 open, 1 kept, -1 dropped
    while len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        waits = np.zeros(len(points), bool)
        waits[j] = True                       # has an open earlier neighbour
        kept = (state == 0) & ~waits
        state[kept] = 1
        state[j[kept[i]]] = -1
        pairs = pairs[(state[i] == 0) & (state[j] == 0)]
    return np.flatnonzero(state >= 0)


def poisson_disk(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points over the surface, no two closer than a radius chosen for n (dart
    throwing over area-weighted uniform candidates); topped up with the remaining
    candidates when the surface cannot hold n at the smallest radius tried."""
    candidates = uniform_samples(vertices, faces, CANDIDATES_PER_POINT * n, rng)
    radius = math.sqrt(FILL * triangle_areas(vertices, faces).sum() / n)
    for _ in range(RADIUS_TRIES):
        kept = dart_throw(candidates, radius)
        if len(kept) >= n:
            return candidates[kept[:n]]
        radius *= 0.9 * math.sqrt(len(kept) / n)
    rest = np.setdiff1d(np.arange(len(candidates)), kept)
    return candidates[np.sort(np.concatenate([kept, rest[:n - len(kept)]]))]


# --- the whole ---------------------------------------------------------------------------

def _check_options(path: Path, units: str, max_triangles: int, n_points: int, small_component: float) -> float:
    if units not in UNITS_MM:
        raise InputError(f"{path}: unknown units {units!r}; use one of {', '.join(UNITS_MM)}")
    if not (isinstance(max_triangles, int) and max_triangles > 0):
        raise ConfigError(f"max_triangles must be a positive integer, not {max_triangles!r}")
    if not (isinstance(n_points, int) and n_points > 0):
        raise ConfigError(f"n_points must be a positive integer, not {n_points!r}")
    if not 0.0 <= small_component < 1.0:
        raise ConfigError(f"small_component must be in [0, 1), not {small_component!r}")
    return UNITS_MM[units]


def load_scan(path: str | Path, units: str = "mm", max_triangles: int = DEFAULT_MAX_TRIANGLES,
              n_points: int = SCAN_POINTS, seed: int = 0, small_component: float = 0.02) -> Scan:
    """The `Scan` of a mesh file: checked, cleaned and Poisson-disk sampled (see the module
    docstring). `units`: what one unit of the file's coordinates is (a key of UNITS_MM).
    `small_component`: components whose diameter is below this share of the bounding-box
    diagonal are removed. The same file and seed give the same points. Raises InputError
    (one line naming the file) for every file or units it cannot use."""
    path = Path(path)
    mm_per_unit = _check_options(path, units, max_triangles, n_points, small_component)
    header = read_header(path, checked_suffix(path))
    check_header(path, header, max_triangles)
    ms, not_loaded = load_mesh(path, header, max_triangles)
    try:
        cleaning = {"faces_not_loaded": not_loaded, **clean(ms, small_component)}
    except Exception as e:  # a pymeshlab filter that fails on this mesh
        raise InputError(f"{path}: the mesh could not be cleaned ({_pymeshlab_reason(e)})") from None
    m = ms.current_mesh()
    vertices, faces = m.vertex_matrix(), m.face_matrix()
    if not len(faces):
        what = (f"every connected component is below {small_component:g} of the bounding-box diagonal"
                if cleaning["small_component_faces"] else "no triangles with an area")
        raise InputError(f"{path}: {what} left after cleaning")
    local, centre, scale = normalised(vertices)
    size_mm = scale * mm_per_unit
    if not math.isfinite(size_mm):
        raise InputError(f"{path}: coordinates too large (the bounding box overflows)")
    check_not_planar(path, local)
    points = poisson_disk(local, faces, n_points, np.random.default_rng(seed)) * scale + centre
    return Scan(points=points, vertices=len(vertices), triangles=len(faces), units=units, mm_per_unit=mm_per_unit,
                size_mm=size_mm, cleaning=cleaning)
