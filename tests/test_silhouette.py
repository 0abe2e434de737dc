"""Silhouettes and the camera search (geometry.silhouette, geometry.camera_search): the
rasteriser against known pixel counts and against VTK's render of the same camera, and the
search recovering the camera of a render it was not told."""
import numpy as np
import pytest

import shapes
from img2cadseq.cad.program import CADProgram, Extent, ExtentType, Extrude, Line, Loop, Operation, Profile, SketchPlane
from img2cadseq.cad import kernel
from img2cadseq.geometry import camera_search as CS
from img2cadseq.geometry import silhouette as S
from img2cadseq.geometry.framing import foreground_mask, frame_image
from img2cadseq.geometry.render import Camera, MeshRenderer


def _mesh(program):
    """The program's tessellation, normalised and halved so the part sits well inside a render."""
    shape, _ = kernel.compile_valid(program)
    shape, _, _ = kernel.normalized_shape(shape)
    tess = kernel.tessellate(shape, 0.005, 0.3)
    tess.vertices[:] *= 0.5
    return tess


def test_a_square_of_two_triangles_covers_the_pixels_whose_centres_it_holds():
    # the square [2, 6] x [1, 4]: centres 2.5..5.5 by 1.5..3.5 -> 4 columns x 3 rows
    tri = np.array([[[2, 1], [6, 1], [6, 4]], [[2, 1], [6, 4], [2, 4]]], float)
    mask = S.rasterize(tri, np.array([0, 0]), 1, 8)[0]
    expected = np.zeros((8, 8), bool)
    expected[1:4, 2:6] = True
    assert (mask == expected).all()
    # a triangle wholly outside, and one of zero area, draw nothing
    off = np.array([[[-5, -5], [-1, -5], [-1, -1]], [[1, 1], [3, 3], [5, 5]]], float)
    assert not S.rasterize(off, np.array([0, 0]), 1, 8).any()


def test_the_outline_of_a_block_of_pixels_is_its_four_sides():
    mask = np.zeros((6, 6), bool)
    mask[1:3, 2:5] = True
    segments = S.outline_segments(mask)
    assert sorted(segments) == sorted([[2.0, 1.0, 5.0, 1.0], [2.0, 3.0, 5.0, 3.0], [2.0, 1.0, 2.0, 3.0],
                                       [5.0, 1.0, 5.0, 3.0]])


@pytest.mark.parametrize("program", [shapes.tilted_boss(), shapes.plate_with_hole()], ids=["tilted_boss", "plate"])
def test_a_silhouette_is_the_render_of_the_same_camera(program):
    tess = _mesh(program)
    cam = Camera(35.0, 25.0, S.DISTANCE, 40.0, 160)
    image = MeshRenderer(160).render(tess.vertices, tess.triangles, [cam], normals=tess.normals)[0]
    rendered = (image.astype(int).sum(-1) < 3 * 250)  # the white background is (255, 255, 255)
    view = S.View(35.0, 25.0, 0.0, cam.focal_px(), 80.0, 80.0)
    mine = S.silhouettes(tess.vertices, tess.triangles, [view], 160)[0]
    assert rendered.sum() > 1000
    assert S.iou(mine, rendered) > 0.99
    # the projection is render.Camera's
    pts = tess.vertices[:50]
    assert np.abs(S.project(pts, view) - cam.project(pts)).max() < 1e-9


def _asymmetric_part():
    """An L of unequal arms with a boss near one end: no mirror or turn maps it onto itself."""
    arm = [(0, 0), (0.05, 0), (0.05, 0.012), (0.012, 0.012), (0.012, 0.03), (0, 0.03)]
    loop = Loop(tuple(Line(a, b) for a, b in zip(arm, arm[1:] + arm[:1])))
    top = SketchPlane((0.0, 0.0, 0.012), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    boss = Extrude(top, (Profile((shapes.circle_loop(0.042, 0.006, 0.005),)),), Extent(ExtentType.ONE_SIDE, 0.02),
                   Operation.JOIN, "Boss")
    return CADProgram((shapes.one_extrude([loop], 0.012), boss), "asymmetric")


def test_the_search_finds_the_camera_of_a_framed_render_it_was_not_told():
    tess = _mesh(_asymmetric_part())
    truth = Camera(130.0, 35.0, S.DISTANCE, 40.0, 224)
    image = MeshRenderer(224).render(tess.vertices, tess.triangles, [truth], normals=tess.normals)[0]
    framed, _ = frame_image(image, 224)  # as the model sees it: recentred and rescaled
    mask, why = foreground_mask(framed)
    assert why is None
    found = CS.match(tess.vertices, tess.triangles, CS.Target.from_mask(mask))
    # the mask is found from the picture (about a pixel off along its outline), so even the
    # true camera's silhouette is at IoU ~0.95 with it
    assert found.iou > 0.9
    assert found.outline_px < 1.5
    assert S.degrees_apart(found.view.azimuth_deg, 130.0) < 10.0
    assert abs(found.view.elevation_deg - 35.0) < 10.0
    assert abs(found.view.roll_deg) < 10.0
    # a wrong part matches worse at its own best camera
    other = _mesh(shapes.rounded_slot())
    assert CS.match(other.vertices, other.triangles, CS.Target.from_mask(mask)).iou < found.iou - 0.05


def test_the_clouds_camera_is_found_from_its_points_alone():
    tess = _mesh(_asymmetric_part())
    truth = Camera(130.0, 35.0, S.DISTANCE, 40.0, 224)
    image = MeshRenderer(224).render(tess.vertices, tess.triangles, [truth], normals=tess.normals)[0]
    framed, _ = frame_image(image, 224)
    mask, _ = foreground_mask(framed)
    target = CS.Target.from_mask(mask)
    shape, _ = kernel.compile_valid(_asymmetric_part())
    shape, _, _ = kernel.normalized_shape(shape)
    cloud = kernel.surface_samples(shape, 2048, np.random.default_rng(0)) * 0.5  # as _mesh scales it
    view = CS.cloud_view(cloud, target)
    assert S.degrees_apart(view.azimuth_deg, 130.0) < 15.0 and abs(view.elevation_deg - 35.0) < 15.0
    # a mesh's search seeded there stays near it and covers the mask as well as the free one
    seeded = CS.match(tess.vertices, tess.triangles, target, seed=view)
    free = CS.match(tess.vertices, tess.triangles, target)
    assert seeded.iou > free.iou - 0.03
    assert S.degrees_apart(seeded.view.azimuth_deg, view.azimuth_deg) < 15.0
