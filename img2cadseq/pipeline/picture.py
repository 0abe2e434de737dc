"""The picture as evidence: each candidate seen from the camera that best explains the
input's silhouette, and scored by how well it covers it.

For an image input, each view's foreground mask (`picture_view`, from the model's framed
input) travels with the cloud. A valid candidate is tessellated and, per view, its camera
searched (`geometry.camera_search.match`: every azimuth and elevation, then refined with
roll, scale and offset); it gets the silhouette IoU and the outline Chamfer at that camera,
averaged over the views. The ranking then orders candidates by

    score = chamfer + iou_weight * (1 - IoU) + outline_weight * outline

(`PictureWeights`, chosen on validation renders: benchmarks/bench_picture_ranking.py),
where chamfer is the usual Chamfer to the predicted cloud, so a candidate must agree with
both the cloud and the picture. A point-file input has no picture: its score is its Chamfer.

The camera found and the outline drawn at it, in the pixels of the picture the user gave,
go to the report, so the page can draw what was matched over the input.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from img2cadseq.cad.fit import PictureTerm
from img2cadseq.geometry.camera_search import SIZE, Target, cloud_view, match, resample_mask
from img2cadseq.geometry.framing import Framing, foreground_mask
from img2cadseq.geometry.silhouette import DISTANCE, View, boundary, outline_segments, rotations

# the candidate's mesh for the silhouettes: a coarser tessellation than the exports' (a
# pixel at SIZE is about 1/100 of the part)
SILHOUETTE_DEFLECTION = (0.01, 0.5)


@dataclass(frozen=True)
class PictureWeights:
    """How much the picture counts beside the cloud Chamfer (module docstring)."""
    iou: float = 0.0
    outline: float = 0.0
    cloud_camera: bool = False   # score at the predicted cloud's camera (refined near it), not each candidate's own
    fit: float = 0.0             # the fit's pull of the part's silhouette onto the picture (`picture_terms`)

    @property
    def on(self) -> bool:
        """The ranking weighs the picture."""
        return self.iou > 0 or self.outline > 0

    @property
    def measured(self) -> bool:
        """Every valid candidate is measured against the picture: to rank, or to fit to it."""
        return self.on or self.fit > 0


@dataclass
class PictureView:
    """One view's evidence: its foreground mask at SIZE (None: no part was found in it),
    the square of the given picture that the model saw (centre x, centre y, side, in its
    pixels) and the given picture's width and height."""
    mask: np.ndarray | None
    box: tuple[float, float, float]
    size: tuple[int, int]
    cloud_camera: View | None = None     # the predicted cloud's camera in this view (`with_cloud_cameras`)


def picture_view(image: np.ndarray, framed: np.ndarray, framing: Framing) -> PictureView:
    """The picture given (H, W, 3), the model's input made from it (S, S, 3) uint8 and how
    it was made (`models.image2points.prepare_image`) -> the view's evidence."""
    h, w = image.shape[:2]
    box = (framing.box.cx, framing.box.cy, framing.box.side) if framing.box is not None else \
        (w / 2.0, h / 2.0, float(max(w, h)))  # resized whole: the square it was padded to
    mask, why = foreground_mask(framed)
    mask = resample_mask(mask, SIZE) if why is None else None
    if mask is not None and not mask.any():  # a part too thin to keep a pixel at SIZE
        mask = None
    return PictureView(mask, tuple(float(v) for v in box), (int(w), int(h)))


def with_cloud_cameras(views: list[PictureView], cloud: np.ndarray) -> list[PictureView]:
    """The views with the camera of the (fused) predicted cloud (N, 3) in each (`cloud_view`):
    the seed when candidates are scored at the cloud's camera."""
    return [v if v.mask is None or v.cloud_camera is not None else
            replace(v, cloud_camera=cloud_view(np.asarray(cloud, np.float64), Target.from_mask(v.mask)))
            for v in views]


def measure_picture(shape, views: list[PictureView]) -> dict | None:
    """A valid candidate's solid against the views: {"iou", "outline" (mean over the views
    with a mask; the outline as a share of the picture's side), "views": [{"camera", "iou",
    "outline", "picture_size" ([width, height]), "segments" (the silhouette's outline at that
    camera, [x0, y0, x1, y1] in the given picture's pixels)} or None], "seconds"}; None when
    no view has a mask."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    usable = [v for v in views if v.mask is not None]
    if not usable:
        return None
    t0 = time.perf_counter()
    tess = kernel.tessellate(shape, *SILHOUETTE_DEFLECTION)
    out = []
    for view in views:
        if view.mask is None:
            out.append(None)
            continue
        target = Target.from_mask(view.mask)
        found = match(tess.vertices, tess.triangles, target)
        row = {**found.summary(), "picture_size": list(view.size),
               "segments": _in_picture(outline_segments(found.silhouette), view.box, view.size)}
        if view.cloud_camera is not None:
            at_cloud = match(tess.vertices, tess.triangles, target, seed=view.cloud_camera)
            row["at_cloud_camera"] = {**at_cloud.summary(),
                                      "segments": _in_picture(outline_segments(at_cloud.silhouette), view.box,
                                                              view.size)}
        out.append(row)
    scored = [v for v in out if v is not None]
    seeded = [v["at_cloud_camera"] for v in scored if "at_cloud_camera" in v]
    result = {"iou": float(np.mean([v["iou"] for v in scored])), "outline": float(np.mean([v["outline"] for v in scored])),
              "views": out, "seconds": round(time.perf_counter() - t0, 4)}
    if len(seeded) == len(scored):
        result["cloud_iou"] = float(np.mean([v["iou"] for v in seeded]))
        result["cloud_outline"] = float(np.mean([v["outline"] for v in seeded]))
    return result


def _in_picture(segments: list[list[float]], box: tuple[float, float, float],
                size: tuple[int, int]) -> list[list[float]]:
    """Segments in SIZE pixels of the framed view -> in the given picture's pixels (size:
    width, height), 2 decimals, clipped to the picture: the framed view can reach past the
    picture's edge where the part is near it, and what lies outside is not drawn."""
    cx, cy, side = box
    k = side / SIZE
    width, height = size
    out = []
    for x0, y0, x1, y1 in segments:
        x0, x1 = cx + (x0 - SIZE / 2) * k, cx + (x1 - SIZE / 2) * k
        y0, y1 = cy + (y0 - SIZE / 2) * k, cy + (y1 - SIZE / 2) * k
        if y0 == y1:  # a row's edge: kept where it runs inside the picture
            if not 0 <= y0 <= height:
                continue
            x0, x1 = max(x0, 0.0), min(x1, float(width))
        else:
            if not 0 <= x0 <= width:
                continue
            y0, y1 = max(y0, 0.0), min(y1, float(height))
        if x1 - x0 > 0 or y1 - y0 > 0:
            out.append([round(x0, 2), round(y0, 2), round(x1, 2), round(y1, 2)])
    return out


def combined_score(chamfer: float | None, picture: dict | None, weights: PictureWeights) -> float | None:
    """The ranking's score (module docstring); the Chamfer alone without a picture."""
    if chamfer is None or picture is None or not weights.on:
        return chamfer
    iou, outline = (picture["cloud_iou"], picture["cloud_outline"]) if weights.cloud_camera and "cloud_iou" in picture \
        else (picture["iou"], picture["outline"])
    return float(chamfer + weights.iou * (1.0 - iou) + weights.outline * outline)


def picture_summary(picture: dict | None) -> dict | None:
    """A candidate's picture record without the outlines (the per-candidate report rows)."""
    if picture is None:
        return None
    out = {"iou": round(picture["iou"], 4), "outline": round(picture["outline"], 5),
           "cameras": [None if v is None else v["camera"] for v in picture["views"]]}
    if "cloud_iou" in picture:
        out.update(cloud_iou=round(picture["cloud_iou"], 4), cloud_outline=round(picture["cloud_outline"], 5))
    return out


def picture_terms(picture: dict | None, views: list[PictureView] | None, weight: float,
                  cloud_camera: bool = False) -> tuple[PictureTerm, ...]:
    """The fit's picture terms (`cad.fit.PictureTerm`) for a candidate measured by
    `measure_picture`: each view's mask through the camera found for it (at the cloud's
    camera with cloud_camera); () without a picture or with weight 0."""
    if not picture or not views or not weight > 0:
        return ()
    terms = []
    for view, found in zip(views, picture["views"]):
        if view.mask is None or found is None:
            continue
        camera = found["at_cloud_camera"]["camera"] if cloud_camera and "at_cloud_camera" in found else found["camera"]
        v = View.from_dict(camera)
        outline = np.argwhere(boundary(view.mask))[:, ::-1] + 0.5  # (u, v) pixel centres
        terms.append(PictureTerm(rotations([v.azimuth_deg], [v.elevation_deg], [v.roll_deg])[0], DISTANCE, v.scale,
                                 v.cx, v.cy, ndimage.distance_transform_edt(~view.mask), outline, float(weight)))
    return tuple(terms)
