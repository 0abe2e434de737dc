"""Offscreen mesh rendering: camera math by known answers, and images that agree with it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from img2cadseq.geometry.render import Camera, MeshRenderer, random_cameras

WHITE = 255
CUBE_CENTRE = np.array([0.3, 0.0, 0.2])
CUBE_SIDE = 0.4


def box_mesh(centre: np.ndarray, side: float) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    vertices = (corners - 0.5) * side + centre
    triangles = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return vertices, triangles


def uv_sphere(n_lat: int, n_lon: int, radius: float = 0.6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    theta = np.linspace(0.0, np.pi, n_lat + 1)
    phi = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    normals = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    idx = np.arange((n_lat + 1) * n_lon).reshape(n_lat + 1, n_lon)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    triangles = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                                np.stack([b, c, d], -1).reshape(-1, 3)])
    return radius * normals, triangles, normals


def part_mask(image: np.ndarray, background: int = WHITE) -> np.ndarray:
    return (image != background).any(axis=-1)


@pytest.fixture(scope="module")
def renderer() -> MeshRenderer:
    return MeshRenderer()


@pytest.fixture(scope="module")
def cube() -> tuple[np.ndarray, np.ndarray]:
    return box_mesh(CUBE_CENTRE, CUBE_SIDE)


# --- camera math -------------------------------------------------------------------------

def test_front_camera_known_answers():
    cam = Camera(azimuth_deg=0, elevation_deg=0)
    np.testing.assert_allclose(cam.position(), [2.5, 0.0, 0.0], atol=1e-12)
    # Standing on +x looking at the origin with +z up: +z is up in the image (smaller row),
    # and right = forward x up = (-x) x z = +y, so +y goes to a larger column.
    origin, up, right = cam.project(np.array([[0, 0, 0], [0, 0, 0.5], [0, 0.5, 0]], dtype=float))
    np.testing.assert_allclose(origin, [112.0, 112.0], atol=1e-9)
    f = 112.0 / np.tan(np.radians(20.0))
    np.testing.assert_allclose(up, [112.0, 112.0 - f * 0.5 / 2.5], atol=1e-9)
    np.testing.assert_allclose(right, [112.0 + f * 0.5 / 2.5, 112.0], atol=1e-9)
    np.testing.assert_allclose(cam.intrinsics(), [[f, 0, 112], [0, f, 112], [0, 0, 1]])


def test_side_camera_known_answers():
    # From +y (azimuth 90), right = (-y) x z = -x: +x goes to a smaller column.
    cam = Camera(azimuth_deg=90, elevation_deg=0)
    u_plus_x = cam.project(np.array([[0.5, 0.0, 0.0]]))[0, 0]
    assert u_plus_x < 112.0 - 50


@pytest.mark.parametrize("az,el", [(0, 0), (37, 21), (250, -19), (123, 89.99), (10, 90), (0, -90)])
def test_extrinsics_rigid_and_consistent(az, el):
    cam = Camera(az, el, distance=2.2, view_angle_deg=35.0)
    ext = cam.extrinsics()
    rot, t = ext[:3, :3], ext[:3, 3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(ext[3], [0, 0, 0, 1])
    np.testing.assert_allclose(rot @ cam.position() + t, 0.0, atol=1e-12)
    # The origin is straight ahead, at the camera's distance.
    np.testing.assert_allclose(t, [0.0, 0.0, 2.2], atol=1e-12)
    pts = np.random.default_rng(0).uniform(-0.75, 0.75, (20, 3))
    homog = cam.intrinsics() @ ext[:3] @ np.c_[pts, np.ones(len(pts))].T
    np.testing.assert_allclose(cam.project(pts), (homog[:2] / homog[2]).T, atol=1e-9)


def test_image_down_axis_points_away_from_world_up():
    for cam in random_cameras(16, np.random.default_rng(3)):
        down = cam.extrinsics()[1, :3]
        assert down @ np.array([0.0, 0.0, 1.0]) < 0


def test_camera_dict_roundtrip_and_random_ranges():
    cams = random_cameras(200, np.random.default_rng(1), elevation_range=(-10.0, 30.0), distance=3.0)
    assert all(Camera.from_dict(c.to_dict()) == c for c in cams)
    az = np.array([c.azimuth_deg for c in cams])
    el = np.array([c.elevation_deg for c in cams])
    assert az.min() >= 0 and az.max() < 360 and np.ptp(az) > 300
    assert el.min() >= -10 and el.max() <= 30 and np.ptp(el) > 30
    assert all(c.distance == 3.0 for c in cams)


# --- rendering ---------------------------------------------------------------------------

@pytest.mark.parametrize("cam", [Camera(0, 0), Camera(30, 25), Camera(200, -15), Camera(10, 90),
                                 Camera(300, 40, distance=2.0, view_angle_deg=50.0)])
def test_silhouette_matches_projected_vertices(renderer, cube, cam):
    vertices, triangles = cube
    image = renderer.render(vertices, triangles, [cam])[0]
    rows, cols = np.nonzero(part_mask(image))
    u0, v0 = cam.project(vertices).min(axis=0)
    u1, v1 = cam.project(vertices).max(axis=0)
    # Pixel (c, r) is drawn when its centre (c+0.5, r+0.5) is inside the projection.
    rendered = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], dtype=float)
    expected = np.array([u0, v0, u1, v1])
    np.testing.assert_allclose(rendered, expected, atol=1.5)


def test_views_differ_and_are_shaded(renderer, cube):
    vertices, triangles = cube
    cams = random_cameras(2, np.random.default_rng(7))
    images = renderer.render(vertices, triangles, cams)
    assert images.shape == (2, 224, 224, 3) and images.dtype == np.uint8
    assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 1.0
    for image in images:
        mask = part_mask(image)
        assert mask.sum() > 1500
        grey = image[mask].mean(axis=-1)
        assert np.ptp(grey) > 20
        assert len(np.unique(grey.round())) >= 2


def test_background_colour_fills_the_corners(renderer, cube):
    vertices, triangles = cube
    image = renderer.render(vertices, triangles, [Camera(30, 25)], background=(0.0, 0.5, 1.0))[0]
    for corner in (image[0, 0], image[0, -1], image[-1, 0], image[-1, -1]):
        np.testing.assert_allclose(corner, [0, 128, 255], atol=1)
    mask = ~(image == image[0, 0]).all(axis=-1)
    assert mask.sum() > 1500


def test_brighter_light_brightens_the_part(renderer, cube):
    vertices, triangles = cube
    cams = [Camera(30, 25)]
    dim = renderer.render(vertices, triangles, cams, light_intensity=0.5)[0]
    bright = renderer.render(vertices, triangles, cams, light_intensity=1.0)[0]
    mask = part_mask(dim) & part_mask(bright)
    assert mask.sum() > 1500
    assert bright[mask].mean() > dim[mask].mean() + 20


def test_scene_light_direction_lights_the_facing_side(renderer, cube):
    vertices, triangles = cube
    cam = Camera(30, 25)
    top_centre = CUBE_CENTRE + [0, 0, CUBE_SIDE / 2]
    side_centre = CUBE_CENTRE + [CUBE_SIDE / 2, 0, 0]
    (ut, vt), (us, vs) = cam.project(np.array([top_centre, side_centre])).round().astype(int)

    def brightness(light_direction):
        image = renderer.render(vertices, triangles, [cam], light_direction=light_direction)[0]
        return image[vt, ut].mean(), image[vs, us].mean()

    top, side = brightness((0.0, 0.0, 1.0))
    assert top > side + 40
    top, side = brightness((1.0, 0.0, 0.0))
    assert side > top + 40


def test_smooth_normals_shade_smoothly(renderer):
    vertices, triangles, normals = uv_sphere(12, 24)
    cam = [Camera(20, 30)]
    flat = renderer.render(vertices, triangles, cam)[0].astype(float)
    smooth = renderer.render(vertices, triangles, cam, normals=normals)[0].astype(float)

    def roughness(image):
        grey, mask = image.mean(-1), part_mask(image)
        inner = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
        centre = grey[1:-1, 1:-1]
        jumps = np.maximum(np.abs(grey[1:-1, 2:] - centre), np.abs(grey[2:, 1:-1] - centre))
        return np.percentile(jumps[inner], 99)

    assert part_mask(smooth).sum() == pytest.approx(part_mask(flat).sum(), rel=0.02)
    assert roughness(smooth) < 0.6 * roughness(flat)


def test_renderer_is_reusable_without_accumulating(renderer, cube):
    cams = [Camera(30, 25), Camera(200, -15)]
    a_first = renderer.render(*cube, cams)
    b = renderer.render(*box_mesh(np.array([-0.3, 0.2, -0.1]), 0.3), cams)
    a_again = renderer.render(*cube, cams)
    np.testing.assert_array_equal(a_first, a_again)
    assert not np.array_equal(a_first, b)
    assert part_mask(b[0]).sum() < part_mask(a_first[0]).sum()


def test_rejects_mismatched_camera_size(renderer, cube):
    with pytest.raises(ValueError, match="image_size"):
        renderer.render(*cube, [Camera(0, 0, image_size=128)])


def test_first_window_in_a_process_prints_nothing():
    # VTK probes for an X display once per process, so only a fresh interpreter shows the warning.
    code = ("import numpy as np\n"
            "from img2cadseq.geometry.render import Camera, MeshRenderer\n"
            "v = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0.5]])\n"
            "img = MeshRenderer(image_size=32).render(v, np.array([[0, 1, 2]]), [Camera(0, 10, image_size=32)])\n"
            "assert (img != 255).any()\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert done.stdout == "" and done.stderr == ""
