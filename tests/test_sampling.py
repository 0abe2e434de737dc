"""Known-answer tests for surface points, labels and sharp-edge distances."""
import numpy as np
import pytest
import shapes

from img2cadseq.cad import kernel
from img2cadseq.cad.normalize import normalize
from img2cadseq.geometry.sampling import (PRIMITIVE_INDEX, point_mesh_distance, sample_surface, sharp_edges,
                                          triangle_areas)


def normalized_solid(program):
    return kernel.compile_program(normalize(program)[0])


@pytest.fixture(scope="module")
def plate():
    """Plate 60 x 40 x 8 mm with a 6 mm hole at its centre, normalised: the plate spans
    [-0.75, 0.75] x [-0.5, 0.5] x [-0.1, 0.1] and the hole has radius 0.15 about z."""
    shape = normalized_solid(shapes.plate_with_hole())
    tess = kernel.tessellate(shape)
    return shape, tess, sample_surface(tess, 4096, np.random.default_rng(0))


def test_points_on_the_hole_wall_are_cylinder_with_radial_unit_normals(plate):
    _, _, s = plate
    radial = np.hypot(s.points[:, 0], s.points[:, 1])
    on_wall = (radial < 0.16) & (np.abs(s.points[:, 2]) < 0.1 - 1e-6)
    assert on_wall.sum() > 30
    cylinder = s.primitive == PRIMITIVE_INDEX["cylinder"]
    assert np.array_equal(on_wall, cylinder)
    n = s.normals[cylinder]
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
    assert np.abs(n[:, 2]).max() < 1e-5
    # outward from the solid is towards the hole's axis: -(x, y) / r exactly
    inward = -s.points[cylinder, :2] / radial[cylinder, None]
    assert np.einsum("ij,ij->i", n[:, :2], inward).min() > 1 - 1e-6


def test_plane_points_have_axis_normals_and_labels_match_faces(plate):
    _, tess, s = plate
    plane = s.primitive == PRIMITIVE_INDEX["plane"]
    assert np.allclose(np.abs(s.normals[plane]).max(axis=1), 1.0, atol=1e-6)
    face_types = np.array([PRIMITIVE_INDEX[t] for t in tess.face_types])
    assert np.array_equal(face_types[s.face_id], s.primitive)
    top = s.points[:, 2] > 0.1 - 1e-9
    assert np.allclose(s.normals[top], [0, 0, 1], atol=1e-6)


def test_points_lie_on_the_surface(plate):
    shape, tess, s = plate
    lo, hi = np.array(kernel.bounding_box(shape))
    diag = np.linalg.norm(hi - lo)
    sub = s.points[::8].astype(np.float64)
    assert point_mesh_distance(sub, tess.vertices, tess.triangles).max() < 1e-4 * diag
    # and on the exact solid: planes exactly, the hole within the tessellation's chord error
    assert np.all(np.abs(s.points).max(axis=0) <= [0.75 + 1e-6, 0.5 + 1e-6, 0.1 + 1e-6])
    cyl = s.primitive == PRIMITIVE_INDEX["cylinder"]
    r = np.hypot(s.points[cyl, 0], s.points[cyl, 1])
    assert np.all((r <= 0.15 + 1e-6) & (r > 0.15 - kernel.PAPER_LINEAR_DEFLECTION))


def test_sampling_is_uniform_over_area_and_deterministic():
    tess = kernel.tessellate(normalized_solid(shapes.box()))
    a = sample_surface(tess, 4000, np.random.default_rng(3))
    b = sample_surface(tess, 4000, np.random.default_rng(3))
    assert np.array_equal(a.points, b.points)
    areas = np.bincount(tess.face_id, weights=triangle_areas(tess.vertices, tess.triangles))
    share = areas / areas.sum()
    counts = np.bincount(a.face_id, minlength=len(share))
    sigma = np.sqrt(4000 * share * (1 - share))
    assert np.all(np.abs(counts - 4000 * share) < 4 * sigma + 1)


def test_sharp_distance_on_a_box_is_the_distance_to_the_face_border():
    shape = normalized_solid(shapes.box())
    s = sample_surface(kernel.tessellate(shape), 2000, np.random.default_rng(1))
    lo, hi = np.array(kernel.bounding_box(shape))
    to_faces = np.sort(np.minimum(s.points - lo, hi - s.points), axis=1)
    # a point on a face is 0 from that face; the nearest edge is the next nearest face
    assert np.allclose(s.sharp_distance, to_faces[:, 1], atol=1e-6)


def test_cylinder_seam_is_not_sharp_but_rims_are():
    """A cylinder r=0.02 h=0.05 normalises to r=0.3, z in [-0.75, 0.75]."""
    tess = kernel.tessellate(normalized_solid(shapes.cylinder()))
    edges = sharp_edges(tess)
    assert np.allclose(np.abs(edges[..., 2]), 0.75, atol=1e-9)  # only the two rim circles
    s = sample_surface(tess, 2000, np.random.default_rng(2))
    side = s.primitive == PRIMITIVE_INDEX["cylinder"]
    expected = 0.75 - np.abs(s.points[side, 2])
    assert np.allclose(s.sharp_distance[side], expected, atol=1e-5)


def test_an_empty_mesh_cannot_be_sampled():
    tess = kernel.Tessellation(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64),
                               np.zeros((0, 3)), ())
    with pytest.raises(ValueError, match="no surface"):
        sample_surface(tess, 10, np.random.default_rng(0))
