"""Framing: a picture of a part cropped, recentred and rescaled the way the image models
see their training renders.

A training render shows the part somewhere in a 224 x 224 frame at whatever size its
camera gives; a photo shows it anywhere, at any size, on any background. Both go
through the same square crop before the network: centred on the part's bounding box,
with the box's longer side `FILL` of the crop's side. In training the box comes from the
render's exact mask (with a random jitter, `jittered_box`); for a user's image from
`foreground_mask`, which models the background from the image's border (a plane of
colour fitted to a band along the edges, so flat and gradient backgrounds both fit) and
takes what differs from it by more than the border's own noise.

`crop_square` is the one crop both use (torch `grid_sample`), for images (bilinear, the
outside filled with a colour) and for per-pixel target maps (nearest, the outside empty).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from scipy import ndimage

FILL = 0.8              # the part's bounding box, longer side, as a share of the crop's side
_BAND = 0.03            # the border band that models the background, as a share of the side
_MIN_PART = 0.002       # less foreground than this share of the image: no part found
_KEEP_COMPONENT = 0.1   # foreground components smaller than this share of the largest are noise
_FLOOR = 4.0            # grey levels: the least spread the background model allows (JPEG, sensor noise)


@dataclass(frozen=True)
class Box:
    """A square crop in pixel coordinates of the source image: centre (cx, cy) and side
    (x right, y down; pixel (c, r) covers [c, c+1] x [r, r+1])."""
    cx: float
    cy: float
    side: float


@dataclass
class Framing:
    """What framing did to one image, for the reconstruction report."""
    framed: bool
    box: Box | None = None                # the crop, in the pixels of the image given
    part_box: tuple[int, int, int, int] | None = None  # the part found: x0, y0, x1, y1 (exclusive)
    background: tuple[int, int, int] | None = None      # the border's median colour (fills the outside)
    warning: str | None = None            # why framing was skipped

    def to_dict(self) -> dict:
        d = asdict(self)
        if self.box is not None:
            d["box"] = {k: round(v, 2) for k, v in asdict(self.box).items()}
        return d


def mask_bounds(mask: np.ndarray) -> tuple[int, int, int, int]:
    """x0, y0, x1, y1 (exclusive) of a non-empty (H, W) bool mask's bounding box."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def part_box(mask: np.ndarray, fill: float = FILL) -> Box:
    """The crop that frames a foreground mask (H, W) bool: centred on its bounding box,
    the box's longer side `fill` of the crop's side."""
    x0, y0, x1, y1 = mask_bounds(mask)
    return Box((x0 + x1) / 2.0, (y0 + y1) / 2.0, max(x1 - x0, y1 - y0) / fill)


def jittered_box(box: Box, rng: np.random.Generator, scale: float = 0.15, shift: float = 0.05) -> Box:
    """box with its side times U(1 - scale, 1 + scale) and its centre moved by up to
    shift of the side each way: what training sees, so a slightly wrong crop is no surprise."""
    side = box.side * float(rng.uniform(1.0 - scale, 1.0 + scale))
    dx, dy = rng.uniform(-shift, shift, 2) * side
    return Box(box.cx + float(dx), box.cy + float(dy), side)


def _theta(box: Box, width: int, height: int) -> torch.Tensor:
    """The affine map from the crop's normalised coordinates to the source's (align_corners=False)."""
    return torch.tensor([[box.side / width, 0.0, 2.0 * box.cx / width - 1.0],
                         [0.0, box.side / height, 2.0 * box.cy / height - 1.0]], dtype=torch.float32)


def crop_square(x: torch.Tensor, box: Box, size: int, source_size: tuple[int, int] | None = None,
                mode: str = "bilinear", outside: torch.Tensor | float = 0.0) -> torch.Tensor:
    """x (C, H, W) float -> (C, size, size): the square `box` of it, resampled.

    source_size: (width, height) of the image the box is in pixels of, when x is a map
    over the same view at another resolution (default x's own). Outside the source the
    result is `outside` (a (C,) colour or a number).
    """
    C, H, W = x.shape
    width, height = source_size or (W, H)
    grid = F.affine_grid(_theta(box, width, height)[None], [1, C, size, size], align_corners=False)
    outside = torch.as_tensor(outside, dtype=x.dtype).reshape(-1, 1, 1)
    out = F.grid_sample((x - outside)[None], grid.to(x.dtype), mode=mode, padding_mode="zeros",
                        align_corners=False)[0]
    return out + outside


def _background_model(image: np.ndarray, band: int) -> tuple[np.ndarray, np.ndarray]:
    """(the fitted background (H, W, 3), the border band's mask): per channel a plane
    a + b x + c y fitted by least squares to the band's pixels."""
    H, W, _ = image.shape
    border = np.zeros((H, W), bool)
    border[:band], border[-band:], border[:, :band], border[:, -band:] = True, True, True, True
    ys, xs = np.nonzero(border)
    A = np.stack([np.ones(len(xs)), xs / W, ys / H], 1)
    coef, *_ = np.linalg.lstsq(A, image[ys, xs].astype(np.float64), rcond=None)
    yy, xx = np.mgrid[0:H, 0:W]
    full = coef[0] + (xx / W)[..., None] * coef[1] + (yy / H)[..., None] * coef[2]
    return full, border


def _pixel_features(image: np.ndarray, background: np.ndarray, window: int) -> np.ndarray:
    """(H, W, 4): each pixel's colour less the background plane, and the grey-level spread,
    both over a window x window neighbourhood."""
    x = image.astype(np.float64)
    residual = np.stack([ndimage.uniform_filter(x[..., c] - background[..., c], window) for c in range(3)], -1)
    grey = x.mean(-1)
    spread = np.sqrt(np.maximum(ndimage.uniform_filter(grey ** 2, window) - ndimage.uniform_filter(grey, window) ** 2,
                                0.0))
    return np.concatenate([residual, spread[..., None]], -1)


def foreground_mask(image: np.ndarray) -> tuple[np.ndarray, str | None]:
    """(H, W, 3) uint8 -> (mask (H, W) bool of the part, None) or (empty mask, why none
    was found).

    Each pixel's neighbourhood is described by its colour less the border's colour plane
    (`_background_model`) and its texture (grey-level spread); the border band's
    descriptors give a Gaussian model of the background, and a pixel is part where it is
    far from that model (Mahalanobis distance, hysteresis between the border's own 99th
    and 99.9th percentiles). A flat background's model is floored at a few grey levels,
    a textured one's is as wide as its texture, so smooth grey parts stand out of both.
    """
    H, W, _ = image.shape
    side = min(H, W)
    band = max(2, int(round(_BAND * side)))
    background, border = _background_model(image, band)
    window = max(3, side // 64) | 1
    feats = _pixel_features(image, background, window)
    ref = feats[border]
    mean = ref.mean(0)
    cov = np.cov(ref, rowvar=False) + np.diag([_FLOOR ** 2] * 3 + [(_FLOOR / 2) ** 2])
    d = feats - mean
    dist = np.sqrt(np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d))
    on_border = dist[border]
    # hysteresis: confident seeds (past anything the border shows), grown through pixels
    # past most of it, so a part's darker faces join its bright ones but stray pixels do not
    high = max(3.0, float(np.percentile(on_border, 99.9)))
    low = max(2.0, float(np.percentile(on_border, 99.0)))
    seeds = ndimage.binary_opening(dist > high, iterations=max(1, window // 3))
    mask = ndimage.binary_fill_holes(ndimage.binary_closing(ndimage.binary_propagation(seeds, mask=dist > low),
                                                            iterations=max(1, window // 2)))
    labels, n = ndimage.label(mask)
    if n == 0 or mask.sum() < _MIN_PART * H * W:
        return np.zeros((H, W), bool), "no part found (the image looks like its border everywhere)"
    sizes = ndimage.sum(mask, labels, index=np.arange(1, n + 1))
    keep = np.flatnonzero(sizes >= _KEEP_COMPONENT * sizes.max()) + 1
    mask = np.isin(labels, keep)
    edges = (mask[0].any(), mask[-1].any(), mask[:, 0].any(), mask[:, -1].any())
    if all(edges):
        return np.zeros((H, W), bool), "the part touches every border (it fills the frame, or the background varies)"
    # the window smeared the part outwards by about half its size: take that back
    eroded = ndimage.binary_erosion(mask, iterations=window // 2)
    return (eroded if eroded.any() else mask), None


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.array(image, np.uint8)).permute(2, 0, 1).float() / 255.0


def to_uint8(x: torch.Tensor) -> np.ndarray:
    """(3, H, W) float in [0, 1] -> (H, W, 3) uint8."""
    return (x.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy()


def border_colour(image: np.ndarray) -> tuple[int, int, int]:
    """The median colour of an (H, W, 3) uint8 picture's border band: what fills the
    outside of a crop or the padding to a square."""
    H, W, _ = image.shape
    band = max(2, int(round(_BAND * min(H, W))))
    edge = np.concatenate([image[:band].reshape(-1, 3), image[-band:].reshape(-1, 3),
                           image[:, :band].reshape(-1, 3), image[:, -band:].reshape(-1, 3)])
    return tuple(int(v) for v in np.median(edge, axis=0))


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) uint8: padded to a square with its
    `border_colour` (when it is not one), then resized (Lanczos)."""
    image = np.asarray(image, np.uint8)
    H, W, _ = image.shape
    if H != W:
        square = np.empty((max(H, W), max(H, W), 3), np.uint8)
        square[:] = border_colour(image)
        top, left = (max(H, W) - H) // 2, (max(H, W) - W) // 2
        square[top:top + H, left:left + W] = image
        image = square
    if image.shape[0] == size:
        return image
    return np.asarray(Image.fromarray(image).resize((size, size), Image.Resampling.LANCZOS))


def frame_image(image: np.ndarray, size: int) -> tuple[np.ndarray, Framing]:
    """A user's (H, W, 3) uint8 picture -> ((size, size, 3) uint8 framed as the training
    inputs are, what was done). With no part found the whole image is resized instead
    (padded to a square with its border colour), and the Framing says why."""
    H, W, _ = image.shape
    colour = border_colour(image)
    mask, why = foreground_mask(image)
    if why is None:
        box = part_box(mask)
        framing = Framing(True, box, mask_bounds(mask), colour)
    else:
        box = Box(W / 2.0, H / 2.0, float(max(W, H)))
        framing = Framing(False, box, None, colour, warning=f"framing skipped: {why}")
    x = to_tensor(image)
    factor = 2.0 * size / box.side
    if factor < 1.0:  # grid_sample does not antialias: shrink a large picture first
        x = F.interpolate(x[None], scale_factor=factor, mode="bilinear", antialias=True, align_corners=False)[0]
        box = Box(box.cx * x.shape[2] / W, box.cy * x.shape[1] / H, box.side * x.shape[2] / W)
    out = crop_square(x, box, size, mode="bilinear", outside=torch.tensor(colour, dtype=torch.float32) / 255.0)
    return to_uint8(out), framing


__all__ = ["FILL", "Box", "Framing", "mask_bounds", "part_box", "jittered_box", "crop_square", "foreground_mask",
           "frame_image", "resize_square", "border_colour", "to_tensor", "to_uint8"]
