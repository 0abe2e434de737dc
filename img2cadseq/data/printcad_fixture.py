"""A stand-in for PrintCAD: generated parts with photo-like views, in the PrintCAD layout.

No real photos of printed parts are at hand, so the ingest path is exercised on views
that look less like clean renders: each part gets one to four views rendered on a key
colour, composited over a random two-colour gradient with noise, under a random light,
then blurred and saved as JPEG on a wider-than-square canvas (so the ingest's
crop-and-resize is exercised too). Half the parts carry a DeepCAD JSON program, the
other half a STEP file. See `sources.py` for the layout.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageFilter

from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import write_deepcad_json
from img2cadseq.cad.normalize import normalize
from img2cadseq.geometry.render import MeshRenderer, random_cameras
from img2cadseq.synth.families import generate_part

KEY = (1.0, 0.0, 1.0)  # magenta: never a shade of the grey part


def photo_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    a, b = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    angle = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:height, 0:width] / max(height, width)
    t = (np.cos(angle) * xx + np.sin(angle) * yy)
    t = (t - t.min()) / max(np.ptp(t), 1e-9)
    image = a + t[..., None] * (b - a) + rng.normal(0, 8, (height, width, 3))
    return np.clip(image, 0, 255)


def photo_like(view: np.ndarray, rng: np.random.Generator, width_pad: int) -> np.ndarray:
    """Composite a key-colour render over a random background, wider than tall."""
    h, w, _ = view.shape
    canvas = photo_background(rng, h, w + 2 * width_pad)
    part = ~np.all(view == np.array([255, 0, 255], np.uint8), axis=2)
    region = canvas[:, width_pad:width_pad + w]
    region[part] = view[part]
    return canvas.astype(np.uint8)


def write_printcad_fixture(out: str | Path, n: int, seed: int = 0, size: int = 256) -> list[Path]:
    """n model folders under out; returns them."""
    out = Path(out)
    rng = np.random.default_rng(seed)
    renderer = MeshRenderer(size, background=KEY)
    folders = []
    for i in range(n):
        program = normalize(generate_part(i, seed))[0]
        shape = kernel.compile_program(program)
        folder = out / f"print_{seed}_{i:04d}"
        folder.mkdir(parents=True, exist_ok=True)
        if i % 2:
            kernel.export_step(shape, folder / "model.step", to_mm=1.0)
        else:
            write_deepcad_json(program, folder / "model.json", kernel.bounding_box(shape))
        tess = kernel.tessellate(shape)
        cameras = random_cameras(int(rng.integers(1, 5)), rng, image_size=size, distance=3.0, view_angle_deg=45.0)
        for k, cam in enumerate(cameras):
            light = cam.position() / cam.distance + rng.normal(0.0, 0.5, 3)  # roughly from the camera's side
            view = renderer.render(tess.vertices, tess.triangles, [cam], normals=tess.normals,
                                   light_intensity=float(rng.uniform(0.6, 1.3)), light_direction=light)[0]
            photo = Image.fromarray(photo_like(view, rng, size // 8))
            photo = photo.filter(ImageFilter.GaussianBlur(float(rng.uniform(0.5, 1.5))))
            photo.save(folder / f"view_{k}.jpg", quality=90)
        folders.append(folder)
    return folders
