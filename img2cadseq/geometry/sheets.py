"""Pictures of many parts at once: the contact sheet of generated samples, one row of an
example's tiles, and a point cloud drawn from the sheet's camera."""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw


def contact_sheet(images: list[np.ndarray | None], labels: list[str], tile: int):
    """A PIL image: one tile per sample (its render, or a crossed grey tile), label below."""
    cols = max(1, math.ceil(math.sqrt(len(images))))
    rows = max(1, math.ceil(len(images) / cols))
    sheet = Image.new("RGB", (cols * tile, rows * (tile + 14)), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (img, label) in enumerate(zip(images, labels)):
        x, y = (i % cols) * tile, (i // cols) * (tile + 14)
        if img is None:
            draw.rectangle([x + 2, y + 2, x + tile - 3, y + tile - 3], fill=(200, 200, 200))
            draw.line([x + 8, y + 8, x + tile - 9, y + tile - 9], fill=(170, 40, 40), width=3)
            draw.line([x + tile - 9, y + 8, x + 8, y + tile - 9], fill=(170, 40, 40), width=3)
        else:
            sheet.paste(Image.fromarray(img), (x, y))
        draw.text((x + 3, y + tile), label, fill=(0, 0, 0))
    return sheet


def stack_rows(rows: list) -> Image.Image:
    """PIL images one under another, left-aligned on white (one sheet of example rows)."""
    sheet = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows)), "white")
    y = 0
    for r in rows:
        sheet.paste(r, (0, y))
        y += r.height
    return sheet


def points_image(points: np.ndarray, scores: np.ndarray | None, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the points seen from the sheet's camera, far ones first,
    coloured from blue (score 0) to red (score 1)."""
    from img2cadseq.geometry.render import Camera  # VTK: loaded only where it is needed
    cam = Camera(azimuth_deg=45.0, elevation_deg=30.0, distance=3.0, view_angle_deg=45.0, image_size=size)
    uv = cam.project(points)
    depth = (np.asarray(points) - cam.position()) @ (-cam.position() / cam.distance)
    s = np.zeros(len(points)) if scores is None else np.clip(np.asarray(scores, float), 0, 1)
    im = Image.new("RGB", (size, size), "white")
    draw = ImageDraw.Draw(im)
    r = max(1, size // 128)
    for i in np.argsort(-depth):
        u, v = uv[i]
        colour = (int(40 + 200 * s[i]), 60, int(220 - 180 * s[i]))
        draw.ellipse([u - r, v - r, u + r, v + r], fill=colour)
    return np.asarray(im)


def example_sheet(tiles: list[np.ndarray | None], labels: list[str], size: int):
    """One row of tiles with a label under each; a missing tile is grey with a cross."""
    sheet = contact_sheet([None if t is None else np.asarray(Image.fromarray(t).resize((size, size)))
                           for t in tiles], labels, size)
    # contact_sheet lays tiles on a square grid; a sheet per example reads better as one row
    row = Image.new("RGB", (size * len(tiles), size + 14), "white")
    cols = max(1, int(np.ceil(np.sqrt(len(tiles)))))
    for i in range(len(tiles)):
        x, y = (i % cols) * size, (i // cols) * (size + 14)
        row.paste(sheet.crop((x, y, x + size, y + size + 14)), (i * size, 0))
    return row
