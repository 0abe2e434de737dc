"""What the reconstructor reads: an image, a point file, a cloud normalised into the
training frame. A bad file is an InputError with one line."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image, UnidentifiedImageError

from img2cadseq.config import InputError
from img2cadseq.reasons import plain_detail
from img2cadseq.geometry.framing import resize_square

MAX_IMAGE_PIXELS = 40_000_000      # a larger "photo" is refused (decompression bombs, mistakes)


MIN_IMAGE_SIDE = 8


MIN_POINTS = 16


POINT_FILE_SUFFIXES = (".ply", ".xyz", ".txt", ".csv", ".npy", ".pts", ".obj", ".off")


def load_image(path: str | Path, size: int | None = None, max_pixels: int | None = None) -> np.ndarray:
    """(S, S, 3) uint8: the image padded to a square with its border colour, then resized
    to size x size (kept at its own size when size is None; see `resize_square`). An
    image of more than max_pixels (default MAX_IMAGE_PIXELS) is refused before decoding."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    max_pixels = max_pixels or MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = max(MAX_IMAGE_PIXELS, max_pixels)
    try:
        with warnings.catch_warnings():  # PIL warns past the limit; the check below says why in one line
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
        with im:
            w, h = im.size
            if w * h > max_pixels:
                raise InputError(f"{path}: {w}x{h} pixels is more than the {max_pixels:,} accepted")
            if min(w, h) < MIN_IMAGE_SIDE:
                raise InputError(f"{path}: {w}x{h} pixels is too small (at least {MIN_IMAGE_SIDE} a side)")
            if im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info:
                # a cut-out part: transparent pixels become the white of the training renders
                rgba = im.convert("RGBA")
                im = Image.new("RGB", rgba.size, (255, 255, 255))
                im.paste(rgba, mask=rgba.getchannel("A"))
            else:
                im = im.convert("RGB")
            im.load()
    except Image.DecompressionBombError:  # PIL's own limit (2 x ours) stops it before it reads the size out
        raise InputError(f"{path}: more than the {max_pixels:,} pixels accepted") from None
    except UnidentifiedImageError as e:
        plain_detail(e)
        raise InputError(f"{path}: not a readable image (not a PNG, JPEG or other image format we read)") from None
    except (OSError, ValueError) as e:  # PIL raises ValueError on some broken headers (PPM)
        detail = plain_detail(e)
        raise InputError(f"{path}: not a readable image" + (f" ({detail})" if detail else "")) from None
    arr = np.asarray(im)
    border = np.concatenate([arr[0], arr[-1], arr[:, 0], arr[:, -1]]).reshape(-1, 3)
    fill = tuple(int(v) for v in np.median(border, axis=0))
    side = max(w, h)
    square = Image.new("RGB", (side, side), fill)
    square.paste(im, ((side - w) // 2, (side - h) // 2))
    return resize_square(np.asarray(square), size) if size else np.asarray(square)


def load_points(path: str | Path) -> np.ndarray:
    """(N, 3) float64 from a .ply/.obj/.off (vertices), .npy, or a text file with x y z
    in the first three columns."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in POINT_FILE_SUFFIXES:
        raise InputError(f"{path}: unknown point file type {suffix or '(none)'}; use one of "
                         f"{', '.join(POINT_FILE_SUFFIXES)}")
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix in (".ply", ".obj", ".off"):
            pts = np.asarray(trimesh.load(path, process=False).vertices)
        else:
            pts = np.loadtxt(path, delimiter="," if suffix == ".csv" else None, ndmin=2)[:, :3]
        pts = np.asarray(pts, dtype=np.float64)  # an .npy of strings or records fails here
    except Exception as e:  # every reader has its own error types
        detail = plain_detail(e)
        raise InputError(f"{path}: not a readable point file" + (f" ({detail[:120]})" if detail else "")) from None
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"{path}: expected N x 3 coordinates, got shape {pts.shape}")
    pts = pts[:, :3]
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: {int((~np.isfinite(pts)).any(1).sum())} points have NaN or infinite coordinates")
    if len(pts) < MIN_POINTS:
        raise InputError(f"{path}: {len(pts)} points; at least {MIN_POINTS} are needed")
    if not np.ptp(pts, axis=0).max() > 0:
        raise InputError(f"{path}: every point is the same")
    return pts


def normalize_points(points: np.ndarray, size: float = 0.75) -> tuple[np.ndarray, float, np.ndarray]:
    """(normalised points, scale, translate), normalised = scale * points + translate: the
    box centred at the origin, its largest half-extent `size` (the data's frame)."""
    lo, hi = points.min(0), points.max(0)
    scale = size / (0.5 * float((hi - lo).max()))
    translate = -scale * 0.5 * (lo + hi)
    return points * scale + translate, scale, translate
