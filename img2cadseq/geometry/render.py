"""Headless shaded views of a triangle mesh, with the cameras that made them.

Conventions:
- World frame: the normalised part frame (the part fits in [-0.75, 0.75]^3, centred at
  the origin), +z up. Every camera looks at the origin.
- `Camera` is placed by azimuth (about +z, from +x towards +y) and elevation (above the
  xy plane) in degrees, at `distance` from the origin. Its view-up is world +z, or world
  +y when the view direction is within ~0.06 deg of the z axis.
- Extrinsics are world->camera in the OpenCV convention: x right, y down, z forward
  (into the scene); X_cam = R @ X_world + t.
- Intrinsics are a pixel K with fx = fy = (size/2) / tan(fov/2) (fov vertical) and
  cx = cy = size/2: the origin is the top-left corner of the image, pixel (col, row)
  covers [col, col+1] x [row, row+1], so its centre is at (col+0.5, row+0.5).
- Images are (H, W, 3) uint8 RGB, row 0 at the top; `Camera.project` gives (u, v) =
  (column, row) in the same pixel frame.
- Rendering is VTK offscreen (EGL/OSMesa), with no multisampling, through one window
  reused across calls.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np
import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL backend)
from vtkmodules.util import numpy_support
from vtkmodules.vtkCommonCore import VTK_ID_TYPE, vtkObject, vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkRenderingCore import (
    vtkActor,
    vtkCamera,
    vtkLight,
    vtkPolyDataMapper,
    vtkRenderer,
    vtkRenderWindow,
    vtkWindowToImageFilter,
)

Color = tuple[float, float, float]

_POLE_EPS = 1e-3
_CLIP_MARGIN = 2.0
_MIN_NEAR = 0.05
_AMBIENT, _DIFFUSE, _SPECULAR, _SPECULAR_POWER = 0.25, 0.75, 0.15, 20.0


@dataclass(frozen=True)
class Camera:
    azimuth_deg: float
    elevation_deg: float
    distance: float = 2.5
    view_angle_deg: float = 40.0
    image_size: int = 224

    def position(self) -> np.ndarray:
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        return self.distance * np.array([math.cos(el) * math.cos(az),
                                         math.cos(el) * math.sin(az),
                                         math.sin(el)])

    def view_up(self) -> np.ndarray:
        """World up vector given to the renderer (+z, or +y looking straight up/down)."""
        el = math.radians(self.elevation_deg)
        return np.array([0.0, 1.0, 0.0]) if abs(math.cos(el)) < _POLE_EPS else np.array([0.0, 0.0, 1.0])

    def rotation(self) -> np.ndarray:
        """(3, 3) world->camera rotation; rows are the camera's right, down, forward axes."""
        forward = -self.position() / self.distance
        right = np.cross(forward, self.view_up())
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return np.stack([right, down, forward])

    def extrinsics(self) -> np.ndarray:
        rot = self.rotation()
        ext = np.eye(4)
        ext[:3, :3] = rot
        ext[:3, 3] = -rot @ self.position()
        return ext

    def focal_px(self) -> float:
        return (self.image_size / 2.0) / math.tan(math.radians(self.view_angle_deg) / 2.0)

    def intrinsics(self) -> np.ndarray:
        f, c = self.focal_px(), self.image_size / 2.0
        return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) pixel (u, v); meaningless for points behind the camera."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ext = self.extrinsics()
        cam = pts @ ext[:3, :3].T + ext[:3, 3]
        uvw = cam @ self.intrinsics().T
        return uvw[:, :2] / uvw[:, 2:3]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Camera:
        return cls(azimuth_deg=float(d["azimuth_deg"]), elevation_deg=float(d["elevation_deg"]),
                   distance=float(d.get("distance", 2.5)),
                   view_angle_deg=float(d.get("view_angle_deg", 40.0)),
                   image_size=int(d.get("image_size", 224)))


def random_cameras(n: int, rng: np.random.Generator,
                   elevation_range: tuple[float, float] = (-20.0, 60.0), distance: float = 2.5,
                   view_angle_deg: float = 40.0, image_size: int = 224) -> list[Camera]:
    azimuths = rng.uniform(0.0, 360.0, n)
    elevations = rng.uniform(elevation_range[0], elevation_range[1], n)
    return [Camera(float(a), float(e), distance, view_angle_deg, image_size)
            for a, e in zip(azimuths, elevations)]


def mesh_to_polydata(vertices: np.ndarray, triangles: np.ndarray,
                     normals: np.ndarray | None = None) -> vtkPolyData:
    verts = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
    tris = np.ascontiguousarray(triangles, dtype=np.int64).reshape(-1, 3)
    if tris.size and (tris.min() < 0 or tris.max() >= len(verts)):
        raise ValueError(f"triangle indices out of range for {len(verts)} vertices")
    points = vtkPoints()
    points.SetData(numpy_support.numpy_to_vtk(verts, deep=True))
    offsets = np.arange(0, 3 * len(tris) + 1, 3, dtype=np.int64)
    cells = vtkCellArray()
    cells.SetData(numpy_support.numpy_to_vtk(offsets, deep=True, array_type=VTK_ID_TYPE),
                  numpy_support.numpy_to_vtk(tris.ravel(), deep=True, array_type=VTK_ID_TYPE))
    poly = vtkPolyData()
    poly.SetPoints(points)
    poly.SetPolys(cells)
    if normals is not None:
        nrm = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
        if len(nrm) != len(verts):
            raise ValueError(f"normals has {len(nrm)} rows, expected one per vertex ({len(verts)})")
        vtk_normals = numpy_support.numpy_to_vtk(nrm, deep=True)
        vtk_normals.SetName("Normals")
        poly.GetPointData().SetNormals(vtk_normals)
    return poly


def _apply_camera(vtk_camera: vtkCamera, camera: Camera) -> None:
    vtk_camera.SetFocalPoint(0.0, 0.0, 0.0)
    vtk_camera.SetPosition(*camera.position())
    vtk_camera.SetViewUp(*camera.view_up())
    vtk_camera.SetViewAngle(camera.view_angle_deg)
    vtk_camera.SetClippingRange(max(camera.distance - _CLIP_MARGIN, _MIN_NEAR),
                                camera.distance + _CLIP_MARGIN)


def _make_light(intensity: float, direction: Sequence[float] | None) -> vtkLight:
    light = vtkLight()
    light.SetIntensity(intensity)
    if direction is None:
        light.SetLightTypeToHeadlight()
        return light
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    if not np.linalg.norm(d) > 0:
        raise ValueError(f"light_direction must be a non-zero 3-vector, got {d.tolist()}")
    light.SetLightTypeToSceneLight()
    light.PositionalOff()
    light.SetPosition(*(d / np.linalg.norm(d)))
    light.SetFocalPoint(0.0, 0.0, 0.0)
    return light


def _offscreen_window(image_size: int) -> vtkRenderWindow:
    """A window that never touches X; the X probe's 'bad X server connection' warning is muted."""
    warnings_were_on = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        window = vtkRenderWindow()
    finally:
        vtkObject.SetGlobalWarningDisplay(warnings_were_on)
    window.SetOffScreenRendering(1)
    window.SetMultiSamples(0)
    window.SetAlphaBitPlanes(0)
    window.SetSize(image_size, image_size)
    return window


class MeshRenderer:
    """One offscreen vtkRenderWindow reused for every call (the first frame pays for the window; later ones are cheap)."""

    def __init__(self, image_size: int = 224, background: Color = (1.0, 1.0, 1.0),
                 color: Color = (0.72, 0.74, 0.78)) -> None:
        self.image_size = image_size
        self.background = tuple(background)
        self.color = tuple(color)
        self._window = _offscreen_window(image_size)
        self._renderer = vtkRenderer()
        self._renderer.AutomaticLightCreationOff()
        self._renderer.TwoSidedLightingOn()
        self._window.AddRenderer(self._renderer)
        self._camera = vtkCamera()
        self._renderer.SetActiveCamera(self._camera)
        self._grabber = vtkWindowToImageFilter()
        self._grabber.SetInput(self._window)
        self._grabber.SetInputBufferTypeToRGB()
        self._grabber.ReadFrontBufferOff()
        self._grabber.ShouldRerenderOff()
        self._actor: vtkActor | None = None

    def render(self, vertices: np.ndarray, triangles: np.ndarray, cameras: list[Camera],
               normals: np.ndarray | None = None, background: Color | None = None,
               light_intensity: float = 1.0,
               light_direction: Sequence[float] | None = None) -> np.ndarray:
        """(len(cameras), H, W, 3) uint8 views; `light_direction` points from the part towards the light."""
        for cam in cameras:
            if cam.image_size != self.image_size:
                raise ValueError(f"camera image_size {cam.image_size} != renderer's {self.image_size}")
        self._set_mesh(mesh_to_polydata(vertices, triangles, normals))
        self._renderer.SetBackground(*(self.background if background is None else background))
        self._renderer.RemoveAllLights()
        self._renderer.AddLight(_make_light(light_intensity, light_direction))
        images = np.empty((len(cameras), self.image_size, self.image_size, 3), dtype=np.uint8)
        for i, cam in enumerate(cameras):
            _apply_camera(self._camera, cam)
            images[i] = self._grab()
        # Ray may run later calls, and the window's destructor, on another thread: an
        # EGL context still current here would then fail there (EGL_BAD_ACCESS).
        self._window.ReleaseCurrent()
        return images

    def _set_mesh(self, poly: vtkPolyData) -> None:
        if self._actor is not None:
            self._renderer.RemoveActor(self._actor)
        mapper = vtkPolyDataMapper()
        mapper.SetInputData(poly)
        mapper.ScalarVisibilityOff()
        actor = vtkActor()
        actor.SetMapper(mapper)
        prop = actor.GetProperty()
        prop.SetColor(*self.color)
        prop.SetAmbient(_AMBIENT)
        prop.SetDiffuse(_DIFFUSE)
        prop.SetSpecular(_SPECULAR)
        prop.SetSpecularPower(_SPECULAR_POWER)
        self._renderer.AddActor(actor)
        self._actor = actor

    def _grab(self) -> np.ndarray:
        self._window.Render()
        self._grabber.Modified()
        self._grabber.Update()
        image = self._grabber.GetOutput()
        width, height, _ = image.GetDimensions()
        pixels = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars())
        return pixels.reshape(height, width, -1)[::-1, :, :3]
