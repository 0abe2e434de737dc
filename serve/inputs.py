"""An uploaded file, judged by its content (never by its name): an image (PNG, JPEG,
WebP), a scan (a triangle mesh: STL, or PLY, OFF, OBJ with faces; its units taken as mm)
or a point file (PLY, OFF, OBJ without faces, .npy, or x y z text), read with the same
checks as `img2cadseq reconstruct` (`inputs.load_image`, `geometry.scan.load_scan`,
`inputs.load_points`)."""
from __future__ import annotations

import struct
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from img2cadseq.config import InputError
from img2cadseq.geometry.scan import load_scan, triangle_count
from img2cadseq.pipeline.inputs import load_image, load_points

MESH_FORMATS = ("stl", "ply", "off", "obj")
# pymeshlab changes the process's working directory while it reads a file: one read at a time
_SCAN_LOCK = threading.Lock()

IMAGE_KINDS = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}


@dataclass
class Upload:
    kind: str                     # "image" | "points" (a scan's samples are points too)
    format: str                   # png | jpeg | webp | stl | ply | off | obj | npy | xyz | csv
    data: np.ndarray              # (S, S, 3) uint8 square image, or (N, 3) float64 points (mm)
    scan: dict | None = None      # a mesh's `Scan.summary()` (what cleaning removed, its size)


def _binary_stl(content: bytes) -> bool:
    return len(content) >= 84 and len(content) == 84 + 50 * struct.unpack("<I", content[80:84])[0]


def sniff(content: bytes) -> str:
    """The file's format from its first bytes (InputError when it is none we read)."""
    head = content[:512]
    for name, magic in IMAGE_KINDS.items():
        if head.startswith(magic):
            return name
    if _binary_stl(content) or head.lstrip().lower().startswith(b"solid"):
        return "stl"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if b"\x00" in head:
        raise InputError("not a PNG, JPEG or WebP image, nor a point file (binary content of no known kind)")
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = head[:-4].decode("utf-8", "replace")  # a multi-byte character cut at 512
    stripped = text.lstrip()
    if stripped.startswith("ply"):
        return "ply"
    if stripped.startswith(("OFF", "COFF", "NOFF")):
        return "off"
    lines = [ln.strip() for ln in stripped.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if lines and all(ln.split()[0] in ("v", "vn", "vt", "f", "o", "g", "s", "usemtl", "mtllib") for ln in lines[:-1]) \
            and lines[0].startswith("v "):
        return "obj"
    if lines and "," in lines[0]:
        return "csv"
    if lines:
        return "xyz"
    raise InputError("the file is empty (send an image or a point file)")


def read_upload(content: bytes, filename: str = "", max_pixels: int | None = None,
                max_triangles: int | None = None) -> Upload:
    """Upload from the raw bytes; InputError (one line, naming the file) when unusable."""
    label = Path(filename or "upload").name
    if not content:
        raise InputError(f"{label}: the file is empty")
    try:
        fmt = sniff(content)
    except InputError as e:
        raise InputError(f"{label}: {e}") from None
    suffix = {"jpeg": ".jpg", "xyz": ".xyz"}.get(fmt, f".{fmt}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"upload{suffix}"
        path.write_bytes(content)
        try:
            if fmt in ("png", "jpeg", "webp"):
                return Upload("image", fmt, load_image(path, max_pixels=max_pixels))
            if fmt in MESH_FORMATS and (fmt == "stl" or triangle_count(path) > 0):
                with _SCAN_LOCK:
                    scan = load_scan(path, **({"max_triangles": max_triangles} if max_triangles else {}))
                return Upload("points", fmt, scan.points * scan.mm_per_unit, scan.summary())
            return Upload("points", fmt, load_points(path))
        except InputError as e:
            # the temporary name means nothing to the sender: name their file instead
            raise InputError(str(e).replace(str(path), label)) from None
