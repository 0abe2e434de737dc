"""What the dense image -> points model trains on: a rendered view made to look like a
user's photo, framed as every input is, with its per-cell ray-cast targets cropped the
same way.

`training_view` takes one prepared view (a white-background render, its camera and its
front/back hit distances `layer_depth`) and returns the network input, the hit mask and
the part-frame target points at the decoder's grid. With an `AugmentConfig` it first
repaints the view: the part's colours (lighting), a new background (flat, gradient or
noise), lower resolution (a part small in its photo), JPEG compression; then it frames
it with a jittered box (`geometry.framing`). The targets stay exact: framing is the only
geometric change, and it is applied to image and targets alike.

`composite` builds the test pictures of the same kind from a render: the part scaled to
a share of a larger frame, off-centre, on a background, optionally JPEG-compressed.
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from img2cadseq.geometry.framing import Box, border_colour, crop_square, jittered_box, mask_bounds, part_box, to_tensor
from img2cadseq.geometry.raycast import layer_points

BACKGROUNDS = ("flat", "gradient", "noise")
RENDER_BACKGROUND = 255  # the renders' white, exactly: multisampling is off, so edges are never blended


@dataclass
class AugmentConfig:
    """Probabilities and ranges of the training repaint (`training_view`)."""
    background: float = 0.7       # a new background (else the render's white)
    lighting: float = 0.8         # the part's colours: gain, tint, gamma
    low_res: float = 0.4          # shrink and re-enlarge (the part few pixels wide in its photo)
    low_res_range: tuple[float, float] = (0.2, 0.8)
    jpeg: float = 0.3
    jpeg_quality: tuple[int, int] = (30, 90)
    box_scale: float = 0.15       # framing jitter (`jittered_box`)
    box_shift: float = 0.05


def render_mask(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 render on white -> (H, W) bool: the part's pixels."""
    return (np.asarray(image) != RENDER_BACKGROUND).any(-1)


def random_background(height: int, width: int, rng: np.random.Generator, kind: str | None = None) -> np.ndarray:
    """(H, W, 3) float in [0, 1]: a flat colour, a linear gradient between two colours, or
    either with pixel noise and blotches."""
    kind = kind or BACKGROUNDS[int(rng.integers(len(BACKGROUNDS)))]
    if kind not in BACKGROUNDS:
        raise ValueError(f"background kind must be one of {', '.join(BACKGROUNDS)}, not {kind!r}")
    a = rng.uniform(0.0, 1.0, 3) * rng.uniform(0.3, 1.0)
    if kind == "flat":
        return np.broadcast_to(a, (height, width, 3)).copy()
    b = rng.uniform(0.0, 1.0, 3)
    angle = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:height, 0:width]
    t = (np.cos(angle) * xx / width + np.sin(angle) * yy / height)
    t = (t - t.min()) / max(float(np.ptp(t)), 1e-9)
    out = a + t[..., None] * (b - a)
    if kind == "noise":
        coarse = rng.normal(0.0, 0.15, (max(2, height // 16), max(2, width // 16), 3))
        blotch = torch.nn.functional.interpolate(torch.from_numpy(coarse).permute(2, 0, 1)[None], size=(height, width),
                                                 mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()
        out = out + blotch + rng.normal(0.0, rng.uniform(0.02, 0.12), (height, width, 3))
    return np.clip(out, 0.0, 1.0)


def _relight(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """float (H, W, 3) part colours -> the same under other light: gain, tint, gamma."""
    gain = rng.uniform(0.6, 1.3) * rng.uniform(0.85, 1.15, 3)
    gamma = rng.uniform(0.7, 1.4)
    return np.clip(image, 0, 1) ** gamma * gain


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    with Image.open(buf) as im:
        return np.asarray(im.convert("RGB"))


def _resample(image: np.ndarray, factor: float) -> np.ndarray:
    """(H, W, 3) uint8 shrunk by factor and enlarged back (antialiased)."""
    H, W, _ = image.shape
    im = Image.fromarray(image)
    small = im.resize((max(4, round(W * factor)), max(4, round(H * factor))), Image.Resampling.BILINEAR,
                      reducing_gap=2.0)
    return np.asarray(small.resize((W, H), Image.Resampling.BILINEAR))


def repaint(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """A render (H, W, 3) uint8 and its part mask -> the same view as a photo might show it."""
    x = image.astype(np.float64) / 255.0
    if rng.random() < cfg.lighting:
        x[mask] = _relight(x[mask], rng)
    if rng.random() < cfg.background:
        x[~mask] = random_background(*mask.shape, rng)[~mask]
    out = (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)
    if rng.random() < cfg.low_res:
        out = _resample(out, float(rng.uniform(*cfg.low_res_range)))
    if rng.random() < cfg.jpeg:
        out = _jpeg(out, int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1)))
    return out


def training_view(image: np.ndarray, depth: np.ndarray | None, intrinsics: np.ndarray, extrinsics: np.ndarray,
                  input_size: int, grid: int, rng: np.random.Generator,
                  augment: AugmentConfig | None = None) -> dict[str, torch.Tensor]:
    """One prepared view -> {"image" (3, input_size, input_size) in [0, 1], "hit" (grid,
    grid) bool, "targets" (N_LAYERS, grid, grid, 3) part-frame points, "rotation" (3, 3)
    the camera's part -> camera rotation (the identity without a camera), "known" bool}.

    image: the (S, S, 3) uint8 render on white; depth: its (N_LAYERS, G, G) hit distances
    (None, or a view without a camera: no targets, known False, and the image is only
    resized). Without `augment` the box is the exact part box (evaluation).
    """
    S = image.shape[0]
    mask = render_mask(image)
    has_camera = depth is not None and np.isfinite(intrinsics).all() and np.asarray(depth)[0].max() > 0
    if augment is not None:
        image = repaint(image, mask, rng, augment)
    if has_camera and mask.any():
        box = part_box(mask)
        if augment is not None:
            box = jittered_box(box, rng, augment.box_scale, augment.box_shift)
    else:
        box = Box(S / 2.0, S / 2.0, float(S))
    outside = torch.tensor(border_colour(image), dtype=torch.float32) / 255.0  # as frame_image fills it
    x = crop_square(to_tensor(image), box, input_size, outside=outside)
    L = 0 if depth is None else len(depth)
    if not has_camera:
        return {"image": x, "hit": torch.zeros(grid, grid, dtype=torch.bool),
                "targets": torch.zeros(max(L, 1), grid, grid, 3), "rotation": torch.eye(3),
                "known": torch.tensor(False)}
    depth = np.asarray(depth, np.float32)
    pts = torch.from_numpy(layer_points(depth, intrinsics, extrinsics, S))  # (L, G, G, 3)
    G = pts.shape[1]
    stacked = torch.cat([pts.permute(0, 3, 1, 2).reshape(L * 3, G, G), torch.from_numpy(depth[:1] > 0).float()])
    cropped = crop_square(stacked, box, grid, source_size=(S, S), mode="nearest")
    targets = cropped[:-1].reshape(L, 3, grid, grid).permute(0, 2, 3, 1).contiguous()
    rotation = torch.from_numpy(np.asarray(extrinsics, np.float32)[:3, :3].copy())
    return {"image": x, "hit": cropped[-1] > 0.5, "targets": targets, "rotation": rotation,
            "known": torch.tensor(True)}


def composite(render: np.ndarray, rng: np.random.Generator, canvas: int = 448, share: float = 0.4,
              background: str = "noise", jpeg_quality: int | None = 75) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """A test photo from a render on white: the render's part scaled so that the render's
    frame is `share` of a canvas x canvas picture, placed off-centre at random (inside
    the canvas), on a `background` (`random_background`), optionally JPEG-compressed.
    -> (the (canvas, canvas, 3) uint8 photo, the part's box in it: x0, y0, x1, y1)."""
    mask = render_mask(render)
    side = max(8, int(round(share * canvas)))
    small = np.asarray(Image.fromarray(render).resize((side, side), Image.Resampling.LANCZOS)).astype(np.float64)
    small_mask = np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize((side, side),
                                                                                Image.Resampling.BILINEAR)) / 255.0
    out = random_background(canvas, canvas, rng, background) * 255.0
    x0, y0 = (int(v) for v in rng.integers(0, canvas - side + 1, 2))
    alpha = small_mask[..., None]
    region = out[y0:y0 + side, x0:x0 + side]
    out[y0:y0 + side, x0:x0 + side] = alpha * small + (1 - alpha) * region
    out = (np.clip(out, 0, 255) + 0.5).astype(np.uint8)
    bx0, by0, bx1, by1 = mask_bounds(small_mask > 0.5)
    box = (x0 + bx0, y0 + by0, x0 + bx1, y0 + by1)
    return (_jpeg(out, jpeg_quality) if jpeg_quality else out), box


__all__ = ["AugmentConfig", "BACKGROUNDS", "render_mask", "random_background", "repaint", "training_view",
           "composite"]
