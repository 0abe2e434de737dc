"""Per-pixel surface layers of a mesh seen from a camera: the dense image -> points targets.

For each cell of a G x G grid laid over a view (cell (r, c) covers pixels
[c S/G, (c+1) S/G] x [r S/G, (r+1) S/G] of the S x S image, its ray goes through the cell's
centre), the distance along the ray from the camera centre to the first surface hit
(the front layer) and to the last one (the back layer); 0 where the ray misses. Points
are then `origin + depth * direction` in the world (normalised part) frame, the frame of
the cameras in `geometry.render`.

Rays are cast with trimesh's ray queries, on Embree (embreex, a dependency of the
package; trimesh's pure-numpy fallback would need rtree).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import trimesh

if TYPE_CHECKING:  # render imports VTK; the shard readers import this module for N_LAYERS
    from img2cadseq.geometry.render import Camera

N_LAYERS = 2  # front and back


def pixel_rays(camera: Camera, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), directions (grid * grid, 3) unit, row-major over the grid's cells)."""
    return matrix_rays(camera.intrinsics(), camera.extrinsics(), camera.image_size, grid)


def matrix_rays(intrinsics: np.ndarray, extrinsics: np.ndarray, image_size: int,
                grid: int) -> tuple[np.ndarray, np.ndarray]:
    """`pixel_rays` from a pixel K (3, 3) and a world->camera extrinsic (4, 4) (OpenCV axes)."""
    if grid < 1:
        raise ValueError(f"grid must be at least 1, got {grid}")
    K = np.asarray(intrinsics, np.float64)
    ext = np.asarray(extrinsics, np.float64)
    rot, t = ext[:3, :3], ext[:3, 3]
    centres = (np.arange(grid) + 0.5) * (image_size / grid)
    u, v = np.meshgrid(centres, centres)  # u: column, v: row
    pix = np.stack([u.ravel(), v.ravel(), np.ones(grid * grid)], axis=1)
    world = (pix @ np.linalg.inv(K).T) @ rot  # R^T applied to each camera-frame row
    return -rot.T @ t, world / np.linalg.norm(world, axis=1, keepdims=True)


def _intersector(vertices: np.ndarray, triangles: np.ndarray):
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(triangles, np.int64), process=False)
    return mesh.ray


def ray_layers(vertices: np.ndarray, triangles: np.ndarray, cameras: list[Camera], grid: int) -> np.ndarray:
    """(len(cameras), N_LAYERS, grid, grid) float32: the front and back hit distances of
    each cell's ray (module docstring), 0 where it misses the mesh."""
    out = np.zeros((len(cameras), N_LAYERS, grid, grid), np.float32)
    if len(triangles) == 0:
        return out
    rays = _intersector(vertices, triangles)
    for k, cam in enumerate(cameras):
        origin, dirs = pixel_rays(cam, grid)
        origins = np.broadcast_to(origin, dirs.shape)
        locations, ray_index, _ = rays.intersects_location(origins, dirs, multiple_hits=True)
        if not len(ray_index):
            continue
        dist = np.einsum("ij,ij->i", locations - origin, dirs[ray_index])
        front = np.full(grid * grid, np.inf)
        back = np.zeros(grid * grid)
        np.minimum.at(front, ray_index, dist)
        np.maximum.at(back, ray_index, dist)
        front[~np.isfinite(front)] = 0.0
        out[k, 0] = front.reshape(grid, grid)
        out[k, 1] = back.reshape(grid, grid)
    return out


def layer_points(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray,
                 image_size: int) -> np.ndarray:
    """depth (L, G, G) of one view, its camera's K (3, 3) and extrinsic (4, 4) -> (L, G, G, 3)
    float32 world points (0 where no hit)."""
    depth = np.asarray(depth, np.float64)
    grid = depth.shape[-1]
    origin, dirs = matrix_rays(intrinsics, extrinsics, image_size, grid)
    pts = origin + depth.reshape(len(depth), -1, 1) * dirs[None]
    pts[depth.reshape(len(depth), -1) <= 0] = 0.0
    return pts.reshape(len(depth), grid, grid, 3).astype(np.float32)


__all__ = ["N_LAYERS", "pixel_rays", "matrix_rays", "ray_layers", "layer_points"]
