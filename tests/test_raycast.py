"""Known answers for the dense targets: ray-cast front/back layers of a box (img2cadseq/geometry/raycast.py)
and their framing into training targets (img2cadseq/data/augment.py)."""
import numpy as np
import torch
import pytest
import trimesh

from img2cadseq.data.augment import training_view
from img2cadseq.geometry.raycast import layer_points, pixel_rays, ray_layers
from img2cadseq.geometry.render import Camera

BOX = (1.0, 0.6, 0.4)  # x, y, z extents, centred at the origin


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box(BOX)


def test_rays_go_through_their_cell_centres():
    cam = Camera(30.0, 20.0, 3.0, 45.0, 224)
    origin, dirs = pixel_rays(cam, 8)
    np.testing.assert_allclose(origin, cam.position())
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    uv = cam.project(origin + 2.5 * dirs).reshape(8, 8, 2)
    centres = (np.arange(8) + 0.5) * 28.0
    np.testing.assert_allclose(uv[..., 0], np.broadcast_to(centres, (8, 8)), atol=1e-9)  # columns
    np.testing.assert_allclose(uv[..., 1], np.broadcast_to(centres[:, None], (8, 8)), atol=1e-9)  # rows


def test_box_front_and_back_layers_along_x(box):
    cam = Camera(0.0, 0.0, 3.0, 45.0, 224)  # on +x, looking down -x
    depth = ray_layers(box.vertices, box.faces, [cam], 64)[0]
    centre = depth[:, 31:33, 31:33]
    # the central rays are nearly along -x: the first hit is the x = +0.5 face, the last x = -0.5
    np.testing.assert_allclose(centre[0], 2.5, atol=2e-3)
    np.testing.assert_allclose(centre[1], 3.5, atol=5e-3)
    pts = layer_points(depth, cam.intrinsics(), cam.extrinsics(), 224)
    hit = depth[0] > 0
    np.testing.assert_allclose(pts[0][hit][:, 0], 0.5, atol=1e-3)   # every front hit on the near face
    # every back hit is on the surface: the far face, or a side face for rays leaving through it
    assert np.isclose(np.abs(pts[1][hit]), np.array(BOX) / 2, atol=1e-3).any(1).all()
    far = np.abs(pts[0][hit][:, 1:]).max(1) < 0.1  # rays entering near the centre leave through x = -0.5
    np.testing.assert_allclose(pts[1][hit][far][:, 0], -0.5, atol=1e-3)
    assert np.all(depth[1][hit] >= depth[0][hit])
    assert not depth[:, ~hit].any()  # a miss is 0 in both layers
    # the hit cells are the near face's projection (the far face's is smaller and inside it)
    u, v = cam.project(np.array([[0.5, 0.3, 0.2], [0.5, -0.3, -0.2]])).T
    cols = (np.arange(64) + 0.5) * 3.5
    inside = (cols[None, :] > min(u)) & (cols[None, :] < max(u)) & (cols[:, None] > min(v)) & (cols[:, None] < max(v))
    assert (inside != hit).sum() <= 2 * 64 * 0.05  # only cells on the silhouette's edge may differ


def test_a_mesh_with_no_triangles_gives_no_hits():
    out = ray_layers(np.zeros((0, 3)), np.zeros((0, 3), np.int64), [Camera(0.0, 0.0)], 8)
    assert out.shape == (1, 2, 8, 8) and not out.any()


def test_framed_targets_stay_on_their_pixels(box):
    """A clean training view: the front-layer target of each hit cell projects back, through
    the crop, into that cell (image and targets framed by the same box)."""
    from img2cadseq.geometry.framing import part_box
    from img2cadseq.geometry.render import MeshRenderer
    cam = Camera(35.0, 25.0, 3.0, 45.0, 224)
    image = MeshRenderer(224).render(box.vertices, box.faces, [cam])[0]
    depth = ray_layers(box.vertices, box.faces, [cam], 96)[0]
    grid = 32
    out = training_view(image, depth, cam.intrinsics(), cam.extrinsics(), 64, grid, np.random.default_rng(0))
    assert out["known"] and out["image"].shape == (3, 64, 64) and out["targets"].shape == (2, grid, grid, 3)
    assert torch.allclose(out["rotation"], torch.tensor(cam.extrinsics()[:3, :3], dtype=torch.float32))
    b = part_box((image != 255).any(-1))
    hit = out["hit"].numpy()
    assert 0.25 < hit.mean() < 0.75  # framed: the part fills the crop
    uv = cam.project(out["targets"][0].numpy()[hit])  # source pixels
    cell = (uv - [b.cx - b.side / 2, b.cy - b.side / 2]) / b.side * grid  # crop cells (col, row)
    rows, cols = np.nonzero(hit)
    # nearest resampling from a 96-grid: within one source cell (224 / 96 px) of the crop cell's centre
    tol = 0.5 + (224 / 96) / b.side * grid
    assert np.abs(cell[:, 0] - (cols + 0.5)).max() < tol
    assert np.abs(cell[:, 1] - (rows + 0.5)).max() < tol
    # every target lies on the box's surface
    p = out["targets"][0].numpy()[hit]
    on_face = np.isclose(np.abs(p), np.array(BOX) / 2, atol=2e-3).any(1)
    assert on_face.all()
