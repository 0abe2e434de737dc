"""A scan (a triangle mesh file) as a reconstruction input: img2cadseq/geometry/scan.py.

Fixtures are real files written with trimesh (or by hand) into tmp_path; the real meshes
are the CADPrompt STLs in ../shared/data/cadprompt beside the clone.
"""
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from img2cadseq.config import InputError
from img2cadseq.geometry.scan import MESH_SUFFIXES, SCAN_POINTS, UNITS_MM, load_scan, triangle_count

CADPROMPT = Path(__file__).resolve().parents[2] / "shared" / "data" / "cadprompt"
# the first few by name, and the two thinnest (smallest extent under 0.3% of the largest)
CADPROMPT_PARTS = ("00000007", "00000633", "00001411", "00000960", "00038614")
BOX = (20.0, 10.0, 5.0)


def box(extents=BOX) -> trimesh.Trimesh:
    return trimesh.creation.box(extents)


def write(mesh, path: Path, **kwargs) -> Path:
    with np.errstate(invalid="ignore"):  # trimesh's normals of a NaN vertex
        mesh.export(path, **kwargs)
    return path


def refused(path, pattern: str, **kwargs) -> str:
    """load_scan's InputError: one line, naming the file, matching pattern."""
    with pytest.raises(InputError, match=pattern) as e:
        load_scan(path, **kwargs)
    message = str(e.value)
    assert "\n" not in message and str(path) in message, message
    return message


def distance_to_box(points: np.ndarray, extents=BOX) -> np.ndarray:
    """Distance of each point to the surface of the box centred at the origin."""
    half = np.asarray(extents) / 2
    outside = np.linalg.norm(np.maximum(np.abs(points) - half, 0.0), axis=1)
    inside = np.min(half - np.abs(points), axis=1)
    return np.where(outside > 0, outside, inside)


def distance_to_mesh(points: np.ndarray, mesh: trimesh.Trimesh, chunk: int = 256) -> np.ndarray:
    """Exact distance of each point to the nearest triangle."""
    tri = mesh.triangles
    out = []
    for p in np.array_split(points, max(1, len(points) // chunk)):
        closest = trimesh.triangles.closest_point(np.tile(tri, (len(p), 1, 1)), np.repeat(p, len(tri), axis=0))
        out.append(np.linalg.norm(closest - np.repeat(p, len(tri), axis=0), axis=1).reshape(len(p), -1).min(1))
    return np.concatenate(out)


# --- a box in every format -------------------------------------------------------------------

FORMATS = {"binary.stl": {}, "ascii.stl": {"file_type": "stl_ascii"}, "box.obj": {},
           "binary.ply": {"encoding": "binary"}, "ascii.ply": {"encoding": "ascii"}, "box.off": {}}


@pytest.mark.parametrize("name", FORMATS)
def test_a_box_in_each_format_is_sampled_on_its_surface(tmp_path, name):
    path = write(box(), tmp_path / name, **FORMATS[name])
    assert triangle_count(path) == 12
    scan = load_scan(path)
    assert scan.points.shape == (SCAN_POINTS, 3) and scan.points.dtype == np.float64
    assert (scan.vertices, scan.triangles) == (8, 12)
    assert scan.size_mm == pytest.approx(20.0) and scan.units == "mm" and scan.mm_per_unit == 1.0
    assert distance_to_box(scan.points).max() < 1e-6 * 20.0
    assert not any(scan.cleaning.values()), scan.cleaning


def test_samples_are_poisson_disk_and_reproducible(tmp_path):
    path = write(box(), tmp_path / "box.stl")
    a, b, other = load_scan(path, seed=3), load_scan(path, seed=3), load_scan(path, seed=4)
    assert np.array_equal(a.points, b.points)
    assert not np.array_equal(a.points, other.points)
    # no two samples closer than a share of the spacing n points need on the area (uniform
    # random samples of this many have pairs a hundred times closer)
    spacing = np.sqrt(box().area / SCAN_POINTS)
    nearest = cKDTree(a.points).query(a.points, k=2)[0][:, 1]
    assert nearest.min() > 0.5 * spacing
    few = load_scan(path, n_points=50)
    assert len(few.points) == 50 and distance_to_box(few.points).max() < 1e-6 * 20.0


@pytest.mark.parametrize("units, size_mm", [("mm", 20.0), ("m", 20000.0), ("in", 508.0)])
def test_units_give_the_size_in_mm(tmp_path, units, size_mm):
    scan = load_scan(write(box(), tmp_path / "box.stl"), units=units)
    assert scan.size_mm == pytest.approx(size_mm) and scan.mm_per_unit == UNITS_MM[units]
    assert distance_to_box(scan.points).max() < 1e-6 * 20.0  # the points stay in the file's units


def test_cleaning_removes_duplicates_and_a_floating_fragment(tmp_path):
    part = box()
    unmerged = trimesh.Trimesh(part.triangles.reshape(-1, 3), np.arange(36).reshape(-1, 3), process=False)
    fragment = box((0.2, 0.2, 0.2))
    fragment.apply_translation((12.0, 0.0, 0.0))  # outside the box: it would widen the size to 22.1
    mesh = trimesh.util.concatenate([unmerged, fragment])
    mesh = trimesh.Trimesh(mesh.vertices, np.vstack([mesh.faces, mesh.faces[:1]]), process=False)  # a face twice
    path = write(mesh, tmp_path / "scan.ply")
    scan = load_scan(path)
    assert scan.cleaning == {"duplicate_vertices": 28, "unreferenced_vertices": 0, "zero_area_faces": 0,
                             "duplicate_faces": 1, "small_components": 1, "small_component_faces": 12,
                             "faces_not_loaded": 0}
    assert (scan.vertices, scan.triangles) == (8, 12) and scan.size_mm == pytest.approx(20.0)
    assert distance_to_box(scan.points).max() < 1e-6 * 20.0
    # small_component=0 keeps the fragment
    kept = load_scan(path, small_component=0.0)
    assert kept.cleaning["small_components"] == 0 and kept.size_mm == pytest.approx(22.1)


def test_summary_is_plain_json_without_the_points(tmp_path):
    summary = load_scan(write(box(), tmp_path / "box.stl"), units="in").summary()
    assert json.loads(json.dumps(summary)) == summary
    assert summary["n_points"] == SCAN_POINTS and summary["size_mm"] == pytest.approx(508.0)
    assert summary["triangles"] == 12 and "points" not in summary and set(summary["cleaning"]) >= {
        "duplicate_vertices", "unreferenced_vertices", "zero_area_faces", "duplicate_faces", "small_components",
        "small_component_faces"}


def test_triangle_count_reads_headers_and_face_lines(tmp_path):
    assert triangle_count(write(box(), tmp_path / "b.stl")) == 12
    assert triangle_count(write(box(), tmp_path / "a.stl", file_type="stl_ascii")) == 12
    assert triangle_count(write(box(), tmp_path / "b.ply", encoding="binary")) == 12
    assert triangle_count(write(box(), tmp_path / "b.off")) == 12
    quads = tmp_path / "quads.obj"  # a quad is 2 triangles, a pentagon 3
    quads.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1 2 5\nf 1 2 3 4 5 # five\n")
    assert triangle_count(quads) == 6


def test_a_thin_part_passes_the_plane_check(tmp_path):
    thin = box((100.0, 50.0, 0.5))  # 0.5 % of its length thick, tilted off the axes
    thin.apply_transform(trimesh.transformations.rotation_matrix(0.7, (1.0, 2.0, 3.0)))
    scan = load_scan(write(thin, tmp_path / "thin.stl"))
    assert scan.triangles == 12 and scan.size_mm > 50.0


# --- refused ---------------------------------------------------------------------------------

def test_a_missing_file_and_an_unknown_suffix_are_refused(tmp_path):
    refused(tmp_path / "nothere.stl", "no such file")
    refused(write(box(), tmp_path / "box.glb"), r"unknown mesh file type \.glb; use one of \.stl")
    assert MESH_SUFFIXES == (".stl", ".obj", ".ply", ".off")


def test_unknown_units_are_refused(tmp_path):
    refused(write(box(), tmp_path / "box.stl"), "unknown units 'cm'; use one of mm, m, in", units="cm")


@pytest.mark.parametrize("name, data", [
    ("zero.stl", b"\0" * 80 + struct.pack("<I", 0)),
    ("empty_ascii.stl", b"solid empty\nendsolid empty\n"),
    ("empty.obj", b""),
    ("nofaces.off", b"OFF\n0 0 0\n"),
])
def test_an_empty_mesh_is_refused(tmp_path, name, data):
    (tmp_path / name).write_bytes(data)
    refused(tmp_path / name, "no triangles")


def nan_box() -> trimesh.Trimesh:
    part = box()
    vertices = part.vertices.copy()
    vertices[3, 1] = np.nan
    vertices[5, 0] = np.inf
    return trimesh.Trimesh(vertices, part.faces, process=False)


@pytest.mark.parametrize("name", FORMATS)
def test_nan_or_infinite_vertices_are_refused(tmp_path, name):
    # pymeshlab drops such vertices and their faces without a word: the counts show them
    refused(write(nan_box(), tmp_path / name, **FORMATS[name]), "NaN")


def test_a_mesh_over_the_triangle_limit_is_refused_before_loading(tmp_path):
    refused(write(box(), tmp_path / "box.stl"), r"12 triangles, more than the 11 accepted", max_triangles=11)
    # read from the header: a file that loading would refuse for its NaNs is refused for its size
    refused(write(nan_box(), tmp_path / "nan.stl"), r"more than the 11 accepted", max_triangles=11)
    bad = tmp_path / "bad.obj"  # faces of vertices that do not exist: never read
    bad.write_text("v 0 0 0\n" + "f 1 2 3\n" * 20)
    refused(bad, r"20 triangles, more than the 11 accepted", max_triangles=11)
    assert load_scan(tmp_path / "box.stl", max_triangles=12).triangles == 12


def test_a_truncated_binary_stl_is_refused(tmp_path):
    data = write(box(), tmp_path / "box.stl").read_bytes()
    (tmp_path / "cut.stl").write_bytes(data[:-7])
    refused(tmp_path / "cut.stl", f"binary STL of 12 triangles should be 684 bytes, the file has {684 - 7}")
    # a count that the file cannot hold (pymeshlab does not return on this one)
    (tmp_path / "count.stl").write_bytes(data[:80] + struct.pack("<I", 2 ** 32 - 1) + data[84:])
    refused(tmp_path / "count.stl", "should be 214,748,364,834 bytes")


@pytest.mark.parametrize("make", ["flat grid", "tilted square"])
def test_a_plane_is_refused(tmp_path, make):
    if make == "flat grid":
        g = np.stack(np.meshgrid(np.arange(6.0), np.arange(4.0)), -1).reshape(-1, 2)
        mesh = trimesh.Trimesh(np.c_[g, np.full(len(g), 2.0)], _grid_faces(6, 4), process=False)
    else:
        mesh = trimesh.Trimesh([[0, 0, 0], [30, 0, 0], [30, 20, 0], [0, 20, 0]], [[0, 1, 2], [0, 2, 3]])
        mesh.apply_transform(trimesh.transformations.rotation_matrix(1.1, (3.0, -1.0, 2.0)))
    refused(write(mesh, tmp_path / "plane.stl"), "one plane")


def _grid_faces(nx: int, ny: int) -> np.ndarray:
    i = np.arange(nx * ny).reshape(ny, nx)[:-1, :-1].ravel()
    return np.concatenate([np.c_[i, i + 1, i + nx + 1], np.c_[i, i + nx + 1, i + nx]])


@pytest.mark.parametrize("suffix", MESH_SUFFIXES)
def test_a_file_that_is_not_a_mesh_is_refused(tmp_path, suffix):
    noise = tmp_path / f"noise{suffix}"
    noise.write_bytes(np.random.default_rng(0).bytes(2000))
    refused(noise, "not an? (STL|OBJ|PLY|OFF)|no triangles|should be")
    text = tmp_path / f"text{suffix}"
    text.write_text("Dear customer,\nplease find the drawing attached.\n")
    refused(text, "not an? (STL|OBJ|PLY|OFF)|no triangles")


def test_a_point_cloud_ply_is_refused_as_points(tmp_path):
    cloud = trimesh.PointCloud(np.random.default_rng(0).normal(size=(100, 3)))
    refused(write(cloud, tmp_path / "cloud.ply"), "no triangles: a point cloud, give it as --points")


@pytest.mark.parametrize("name, text", [
    ("far.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 9\n"),
    ("negative.off", "OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 -1\n"),
    ("short.off", "OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n5 0 1 2\n"),
    ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 0\n"),
    ("far.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 99999999999\n"),
    ("back.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 -5\n"),
])
def test_faces_of_missing_vertices_are_refused(tmp_path, name, text):
    # pymeshlab's OBJ and OFF readers keep such indices and crash the process (read here)
    (tmp_path / name).write_text(text)
    refused(tmp_path / name, "vertex|vertices|indices")


def test_obj_polygons_and_relative_indices_are_read(tmp_path):
    path = tmp_path / "tetra.obj"
    path.write_text("v 0 0 0\nv 4 0 0\nv 0 4 0\nf -3 -2 -1\nv 0 0 4\nf 1 2 4\nf 1/1 3/1 4/1\nf 2//1 3//1 4//1\n")
    scan = load_scan(path)
    assert (scan.vertices, scan.triangles) == (4, 4) and scan.size_mm == pytest.approx(4.0)


# --- real meshes -----------------------------------------------------------------------------

@pytest.mark.parametrize("name", CADPROMPT_PARTS)
def test_real_meshes_are_sampled_on_their_surface(name):
    path = CADPROMPT / f"{name}.stl"
    if not CADPROMPT.is_dir():
        pytest.skip(f"the CADPrompt meshes are not at {CADPROMPT}")
    if not path.is_file():
        pytest.skip(f"{path} is not there")
    mesh = trimesh.load(path)
    scan = load_scan(path)
    size = float(mesh.extents.max())
    assert abs(len(scan.points) - SCAN_POINTS) <= 0.05 * SCAN_POINTS
    assert scan.size_mm == pytest.approx(size, rel=1e-6)
    assert distance_to_mesh(scan.points, mesh).max() < 1e-6 * size
    assert scan.triangles <= len(mesh.faces)
