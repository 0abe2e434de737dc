"""Silhouettes of a triangle mesh through a picture's camera, fast enough to search cameras.

The camera (`View`) is what a single photo leaves unknown: azimuth and elevation (as
`render.Camera`: about +z from +x, above the xy plane, looking at the origin from
`DISTANCE`), roll (about the viewing axis, positive turning the picture clockwise), and
the scale and offset of the picture in pixels. Projection is perspective, at the training
renders' distance: a pixel (u, v) = scale * (x / z, y / z) + (cx, cy), with (x, y, z) the
point in the OpenCV camera frame (x right, y down, z forward), the same pixel frame as
`render.Camera.project` (pixel (c, r) covers [c, c+1] x [r, r+1]).

`rasterize` fills many projected triangles into many masks in one vectorised pass (a pixel
is in when its centre is); `silhouettes` projects one mesh through many views at once.
Nothing here needs a GPU, OpenGL or OCC: a 128 x 128 silhouette of a few thousand
triangles is numpy work.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

DISTANCE = 2.5          # the camera's distance from the origin (the training renders')
_MAX_ELEVATION = 89.0   # the view-up (+z) is undefined straight above or below
_CHUNK = 4_000_000      # pixel tests per pass: bounds the rasteriser's memory


@dataclass(frozen=True)
class View:
    """A picture's camera: the rotation (degrees) and the similarity in pixels (module docstring)."""
    azimuth_deg: float
    elevation_deg: float
    roll_deg: float
    scale: float            # pixels per unit of x / z
    cx: float               # the image of the viewing axis, in pixels
    cy: float

    def to_dict(self) -> dict:
        return {k: round(float(v), 4) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "View":
        return cls(*(float(d[k]) for k in ("azimuth_deg", "elevation_deg", "roll_deg", "scale", "cx", "cy")))


def rotations(azimuth_deg, elevation_deg, roll_deg) -> np.ndarray:
    """(C,) angles in degrees -> (C, 3, 3) world->camera rotations; rows: right, down, forward."""
    az = np.radians(np.asarray(azimuth_deg, np.float64).reshape(-1))
    el = np.radians(np.clip(np.asarray(elevation_deg, np.float64).reshape(-1), -_MAX_ELEVATION, _MAX_ELEVATION))
    roll = np.radians(np.asarray(roll_deg, np.float64).reshape(-1))
    forward = -np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(forward, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    return np.stack([c * right - s * down, s * right + c * down, forward], 1)


def normalised_projection(points: np.ndarray, azimuth_deg, elevation_deg, roll_deg) -> np.ndarray:
    """(V, 3) world points through C rotations -> (C, V, 2) (x / z, y / z) at DISTANCE."""
    R = rotations(azimuth_deg, elevation_deg, roll_deg)
    cam = np.einsum("cij,vj->cvi", R, np.asarray(points, np.float64))
    z = cam[..., 2] + DISTANCE  # the camera sits at -DISTANCE along its own forward axis
    return cam[..., :2] / np.maximum(z, 1e-6)[..., None]


def project(points: np.ndarray, view: View) -> np.ndarray:
    """(N, 3) world points -> (N, 2) pixel (u, v) through one view."""
    xy = normalised_projection(points, [view.azimuth_deg], [view.elevation_deg], [view.roll_deg])[0]
    return xy * view.scale + np.array([view.cx, view.cy])


def rasterize(triangles: np.ndarray, image: np.ndarray, n_images: int, size: int) -> np.ndarray:
    """Projected triangles (M, 3, 2) in pixels, each drawn into mask image[m] of n_images ->
    (n_images, size, size) bool: a pixel is set when its centre is inside (or on) a triangle.

    By spans: each triangle crosses each pixel row's centre line in one interval, so a
    row's pixels are marked by +1 where an interval starts and -1 past where it ends, and a
    running sum along the row says which are covered. The work goes with the triangles'
    heights, not with their bounding boxes (long thin triangles are the rule on curved walls).
    """
    tri = np.asarray(triangles, np.float64)
    image = np.asarray(image, np.int64)
    x, y = tri[..., 0], tri[..., 1]
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    r0 = np.clip(np.ceil(y.min(1) - 0.5), 0, size).astype(np.int64)
    r1 = np.clip(np.floor(y.max(1) - 0.5), -1, size - 1).astype(np.int64)
    rows = np.where(np.abs(area) > 1e-12, np.maximum(r1 - r0 + 1, 0), 0)  # a triangle seen edge-on covers nothing
    counts = np.zeros(n_images * size * (size + 1), np.int64)
    total = int(rows.sum())
    start = 0
    bounds = np.concatenate([[0], np.cumsum(rows)])
    while total and start < len(tri):  # triangles in chunks of about _CHUNK rows
        stop = max(int(np.searchsorted(bounds, bounds[start] + _CHUNK, side="right")) - 1, start + 1)
        n = rows[start:stop]
        t = np.repeat(np.arange(start, stop), n)
        row = r0[t] + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
        yc = row + 0.5
        lo, hi = np.full(len(t), np.inf), np.full(len(t), -np.inf)
        for e in range(3):
            xa, ya = tri[t, e, 0], tri[t, e, 1]
            xb, yb = tri[t, (e + 1) % 3, 0], tri[t, (e + 1) % 3, 1]
            crosses = (np.minimum(ya, yb) <= yc) & (yc <= np.maximum(ya, yb)) & (ya != yb)
            x = xa + (xb - xa) * (yc - ya) / np.where(ya != yb, yb - ya, 1.0)
            lo = np.where(crosses, np.minimum(lo, x), lo)
            hi = np.where(crosses, np.maximum(hi, x), hi)
        c0 = np.clip(np.ceil(lo - 0.5), 0, size).astype(np.int64)
        c1 = np.clip(np.floor(hi - 0.5) + 1, 0, size).astype(np.int64)
        ok = np.isfinite(lo) & (c1 > c0)
        base = (image[t] * size + row) * (size + 1)
        counts += np.bincount((base + c0)[ok], minlength=len(counts))
        counts -= np.bincount((base + c1)[ok], minlength=len(counts))
        start = stop
    covered = np.cumsum(counts.reshape(n_images, size, size + 1), axis=-1)[..., :size] > 0
    return covered


def silhouettes(vertices: np.ndarray, triangles: np.ndarray, views: list[View], size: int) -> np.ndarray:
    """(V, 3) vertices, (T, 3) triangle indices through C views -> (C, size, size) bool."""
    az = [v.azimuth_deg for v in views]
    el = [v.elevation_deg for v in views]
    roll = [v.roll_deg for v in views]
    xy = normalised_projection(vertices, az, el, roll)
    scale = np.array([v.scale for v in views])[:, None, None]
    offset = np.array([[v.cx, v.cy] for v in views])[:, None, :]
    return silhouettes_of(xy * scale + offset, triangles, size)


def silhouettes_of(pixels: np.ndarray, triangles: np.ndarray, size: int) -> np.ndarray:
    """(C, V, 2) projected vertices in pixels, (T, 3) triangles -> (C, size, size) bool."""
    C = pixels.shape[0]
    tri = pixels[:, np.asarray(triangles, np.int64)]  # (C, T, 3, 2)
    image = np.repeat(np.arange(C), tri.shape[1])
    return rasterize(tri.reshape(-1, 3, 2), image, C, size)


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., H, W) bool masks -> (...,) intersection over union (1 where both are empty)."""
    inter = np.logical_and(a, b).sum((-2, -1))
    union = np.logical_or(a, b).sum((-2, -1))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def boundary(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> the mask's pixels that touch the outside (4-neighbourhood)."""
    return mask & ~ndimage.binary_erosion(mask, border_value=0)


def distance_to(mask_boundary: np.ndarray) -> np.ndarray:
    """(H, W) float: each pixel's distance to the nearest boundary pixel (inf-free: a mask
    without one gives the image's diagonal everywhere)."""
    if not mask_boundary.any():
        return np.full(mask_boundary.shape, float(np.hypot(*mask_boundary.shape)))
    return ndimage.distance_transform_edt(~mask_boundary)


def outline_chamfer(mask: np.ndarray, target_distance: np.ndarray, target_boundary: np.ndarray) -> float:
    """The two-sided mean distance, in pixels, between a mask's outline and a target's (its
    boundary and that boundary's `distance_to`, computed once per target)."""
    edge = boundary(mask)
    if not edge.any():
        return float(np.hypot(*mask.shape))
    there = float(target_distance[edge].mean())
    back = float(distance_to(edge)[target_boundary].mean()) if target_boundary.any() else there
    return 0.5 * (there + back)


def outline_segments(mask: np.ndarray) -> list[list[float]]:
    """A mask's outline as axis-aligned segments [x0, y0, x1, y1] along pixel edges, each
    run of one row's or one column's edge one segment (what the page draws over the picture)."""
    m = np.pad(np.asarray(mask, bool), 1)
    segments = []
    horizontal = m[1:, 1:-1] != m[:-1, 1:-1]   # (H + 1, W): the edge above each row
    vertical = m[1:-1, 1:] != m[1:-1, :-1]     # (H, W + 1): the edge left of each column
    for row in range(horizontal.shape[0]):
        for start, stop in _runs(horizontal[row]):
            segments.append([float(start), float(row), float(stop), float(row)])
    for col in range(vertical.shape[1]):
        for start, stop in _runs(vertical[:, col]):
            segments.append([float(col), float(start), float(col), float(stop)])
    return segments


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """The [start, stop) runs of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def degrees_apart(a: float, b: float) -> float:
    """The angle between two azimuths, in [0, 180]."""
    d = abs((a - b) % 360.0)
    return min(d, 360.0 - d)


__all__ = ["DISTANCE", "View", "rotations", "normalised_projection", "project", "rasterize", "silhouettes",
           "silhouettes_of", "iou", "boundary", "distance_to", "outline_chamfer", "outline_segments", "degrees_apart"]
