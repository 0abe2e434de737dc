"""The camera of a picture, found by the silhouette: which view of a mesh best covers the
picture's foreground mask.

A user's photo has an unknown camera, so the search assumes nothing of it: every azimuth
and every elevation from below to straight above are tried on a coarse grid (roll 0, the
picture's scale and offset set by matching the silhouette's bounding box to the mask's,
as framing centres and scales the part), at a coarse resolution; the best few are then
refined at full resolution by a pattern search over all six parameters (azimuth,
elevation, roll, scale and offset), each round trying a step either way along each and
halving the steps when none helps. What is matched is the intersection over union of the
two masks; the outline Chamfer (the mean distance between the two outlines, in pixels)
is measured at the camera found.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from PIL import Image

from img2cadseq.geometry.silhouette import (View, distance_to, boundary, iou, normalised_projection, outline_chamfer,
                                            silhouettes)

SIZE = 128                                   # the resolution a silhouette is matched at
COARSE_SIZE = 32                             # the coarse grid's resolution
AZIMUTHS = tuple(range(0, 360, 20))          # the coarse grid (degrees)
ELEVATIONS = tuple(range(-40, 81, 20))
REFINE_SIZE = 64                             # the pattern search's resolution
STARTS = 2                                   # coarse cameras refined
# the pattern search's first steps (degrees, degrees, degrees, log scale, pixels, pixels)
# and the smallest, after which it stops
FIRST_STEPS = np.array([10.0, 10.0, 8.0, 0.06, 2.0, 2.0])
LAST_STEPS = np.array([1.25, 1.25, 1.0, 0.008, 0.5, 0.5])
MAX_ROUNDS = 20


@dataclass
class Target:
    """A picture's foreground mask at SIZE, with its outline and the distance to it (once per picture)."""
    mask: np.ndarray                 # (SIZE, SIZE) bool
    edge: np.ndarray                 # (SIZE, SIZE) bool: the mask's outline
    distance: np.ndarray             # (SIZE, SIZE) float: pixels to the outline
    coarse: np.ndarray               # (COARSE_SIZE, COARSE_SIZE) bool
    refine: np.ndarray               # (REFINE_SIZE, REFINE_SIZE) bool
    box: tuple[float, float, float]  # the mask's bounding box: centre x, centre y, longer side (pixels)

    @classmethod
    def from_mask(cls, mask: np.ndarray) -> "Target":
        """From a foreground mask (H, W) bool of a square picture, resampled to SIZE."""
        mask = resample_mask(mask, SIZE)
        if not mask.any():
            raise ValueError("the picture's foreground mask is empty")
        edge = boundary(mask)
        rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
        box = ((cols[0] + cols[-1] + 1) / 2.0, (rows[0] + rows[-1] + 1) / 2.0,
               float(max(cols[-1] + 1 - cols[0], rows[-1] + 1 - rows[0])))
        return cls(mask, edge, distance_to(edge), resample_mask(mask, COARSE_SIZE), resample_mask(mask, REFINE_SIZE),
                   box)


@dataclass
class Match:
    """The camera found for one mesh and one picture, and how well its silhouette matches."""
    view: View                       # in SIZE pixels
    iou: float
    outline_px: float                # the outline Chamfer at SIZE, in pixels
    silhouette: np.ndarray           # (SIZE, SIZE) bool at the view

    def summary(self) -> dict:
        return {"camera": self.view.to_dict(), "iou": round(float(self.iou), 4),
                "outline": round(float(self.outline_px) / SIZE, 5)}


def resample_mask(mask: np.ndarray, size: int) -> np.ndarray:
    """(H, W) bool -> (size, size) bool by area (a pixel is in when at least half of it is)."""
    mask = np.asarray(mask, bool)
    if mask.shape == (size, size):
        return mask.copy()
    img = Image.fromarray(mask.astype(np.uint8) * 255)
    return np.asarray(img.resize((size, size), Image.Resampling.BOX)) >= 128


def _box_views(vertices: np.ndarray, az: np.ndarray, el: np.ndarray, roll: np.ndarray, box, size: int) -> list[View]:
    """The views at these angles whose silhouette's bounding box has the target box's centre
    and longer side (box in SIZE pixels, the views in `size` pixels)."""
    xy = normalised_projection(vertices, az, el, roll)  # (C, V, 2)
    lo, hi = xy.min(1), xy.max(1)
    side = np.maximum((hi - lo).max(1), 1e-9)
    k = size / SIZE
    scale = box[2] * k / side
    centre = (lo + hi) / 2.0
    cx, cy = box[0] * k - scale * centre[:, 0], box[1] * k - scale * centre[:, 1]
    return [View(float(a), float(e), float(r), float(s), float(x), float(y))
            for a, e, r, s, x, y in zip(az, el, roll, scale, cx, cy)]


def _rescaled(view: View, k: float) -> View:
    """The view for a picture k times as large."""
    return replace(view, scale=view.scale * k, cx=view.cx * k, cy=view.cy * k)


def _moved(view: View, delta: np.ndarray) -> View:
    return View(view.azimuth_deg + delta[0], float(np.clip(view.elevation_deg + delta[1], -89.0, 89.0)),
                view.roll_deg + delta[2], view.scale * float(np.exp(delta[3])), view.cx + delta[4], view.cy + delta[5])


def coarse_views(vertices: np.ndarray, triangles: np.ndarray, target: Target, starts: int = STARTS) -> list[View]:
    """The best `starts` views (SIZE pixels) of the coarse grid, by IoU at COARSE_SIZE."""
    az, el = np.meshgrid(np.array(AZIMUTHS, float), np.array(ELEVATIONS, float), indexing="ij")
    az, el = az.ravel(), el.ravel()
    views = _box_views(vertices, az, el, np.zeros_like(az), target.box, COARSE_SIZE)
    scores = iou(silhouettes(vertices, triangles, views, COARSE_SIZE), target.coarse[None])
    best = np.argsort(-scores, kind="stable")[:starts]
    return [_rescaled(views[i], SIZE / COARSE_SIZE) for i in best]


def pattern_search(view: View, score, first_steps: np.ndarray = FIRST_STEPS) -> tuple[View, float]:
    """From view, a step either way along each of the six parameters, taking the best trial
    that scores higher, the steps halved when none does, down to LAST_STEPS:
    score(views) -> (C,) scores. -> (the best view, its score)."""
    best = float(score([view])[0])
    steps = np.array(first_steps, float)
    for _ in range(MAX_ROUNDS):
        trial = [_moved(view, d) for d in np.concatenate([np.diag(steps), -np.diag(steps)])]
        got = score(trial)
        i = int(np.argmax(got))
        if got[i] > best + 1e-6:
            view, best = trial[i], float(got[i])
            continue
        if np.all(steps <= LAST_STEPS):
            break
        steps = np.maximum(steps / 2.0, LAST_STEPS)
    return view, best


def refine(vertices: np.ndarray, triangles: np.ndarray, target: Target, view: View,
           first_steps: np.ndarray = FIRST_STEPS) -> tuple[View, float]:
    """The pattern search from view by the mesh's IoU at REFINE_SIZE: (the best view, its IoU there)."""
    k = REFINE_SIZE / SIZE
    return pattern_search(view, lambda views: iou(silhouettes(vertices, triangles, [_rescaled(v, k) for v in views],
                                                              REFINE_SIZE), target.refine[None]), first_steps)


# a seeded search stays near its seed: its first steps
SEEDED_STEPS = FIRST_STEPS / 4.0


def match(vertices: np.ndarray, triangles: np.ndarray, target: Target, seed: View | None = None) -> Match:
    """The camera of one picture for a mesh ((V, 3) vertices, (T, 3) triangles in the
    picture's world frame): the coarse grid's best STARTS refined, the best by IoU, with its
    outline Chamfer; with a seed (`cloud_view`), only the seed refined, in small steps."""
    if seed is not None:
        refined = [refine(vertices, triangles, target, seed, SEEDED_STEPS)]
    else:
        refined = [refine(vertices, triangles, target, v) for v in coarse_views(vertices, triangles, target)]
    view = max(refined, key=lambda r: r[1])[0]
    silhouette = silhouettes(vertices, triangles, [view], SIZE)[0]
    return Match(view, float(iou(silhouette, target.mask)), outline_chamfer(silhouette, target.distance, target.edge),
                 silhouette)


def point_silhouettes(points: np.ndarray, views: list[View], size: int) -> np.ndarray:
    """(N, 3) points splatted through C views (SIZE pixels) -> (C, size, size) bool, each
    point its pixel and the 8 around it (a cloud's silhouette, where there are no triangles)."""
    k = size / SIZE
    xy = normalised_projection(points, [v.azimuth_deg for v in views], [v.elevation_deg for v in views],
                               [v.roll_deg for v in views])
    scale = np.array([v.scale for v in views])[:, None, None] * k
    offset = np.array([[v.cx, v.cy] for v in views])[:, None, :] * k
    uv = np.floor(xy * scale + offset).astype(np.int64)  # (C, N, 2)
    out = np.zeros((len(views), size + 2, size + 2), bool)
    c = np.broadcast_to(np.arange(len(views))[:, None], uv.shape[:2])
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            u, v = uv[..., 0] + dx, uv[..., 1] + dy
            ok = (u >= 0) & (u < size + 2) & (v >= 0) & (v < size + 2)
            out[c[ok], v[ok], u[ok]] = True
    return out[:, 1:-1, 1:-1]


def cloud_view(points: np.ndarray, target: Target) -> View:
    """The camera of a picture for the cloud predicted from it ((N, 3), in the part frame the
    candidates share): the coarse grid and a pattern search as `match`, on the cloud's
    splatted silhouette. Seeding each candidate's search with it keeps the camera the
    cloud's, so a candidate turned away from the cloud's orientation matches worse."""
    az, el = np.meshgrid(np.array(AZIMUTHS, float), np.array(ELEVATIONS, float), indexing="ij")
    az, el = az.ravel(), el.ravel()
    views = [_rescaled(v, SIZE / COARSE_SIZE)
             for v in _box_views(points, az, el, np.zeros_like(az), target.box, COARSE_SIZE)]
    scores = iou(point_silhouettes(points, views, COARSE_SIZE), target.coarse[None])
    return pattern_search(views[int(np.argmax(scores))],
                          lambda vs: iou(point_silhouettes(points, vs, REFINE_SIZE), target.refine[None]))[0]


__all__ = ["SIZE", "COARSE_SIZE", "Target", "Match", "resample_mask", "coarse_views", "refine", "match",
           "point_silhouettes", "cloud_view"]
