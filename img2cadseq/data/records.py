"""One prepared model: the per-model function every data job maps over its items.

An *item* says where a model comes from (a small JSON-able dict); `build_record` turns
it into a *record* (a flat dict of numbers and arrays, one parquet row):

- the solid, normalised as in the CAD core (programs with `normalize.normalize`, STEP
  shapes with `kernel.normalized_shape`) so that points, renders and programs share one
  frame; `scale`, `translate` map the source units into it;
- points with normals, face ids, primitive types and sharp-edge distances
  (`geometry.sampling`), and the per-face primitive types;
- `n_views` shaded renders with their cameras (or, for PrintCAD, the photos);
- for programs: the DeepCAD JSON of the normalised program and its EB/SP/CC features;
- the milliseconds spent in each step (`t_*`), for the benchmark.

Items: {"id", "source": "synth", "index", "seed", "generator"?} | {"id", "source": "deepcad", "path"} |
{"id", "source": "abc", "path", "tier"?} | {"id", "source": "printcad", "path", "photos"}.

`IMG2CADSEQ_TEST_HANG_IDS=<id>,<id>,...` makes the compile of those models hang for good:
a test hook for the per-model time limit (a model that really hangs), never set in
production.
"""
from __future__ import annotations

import json
import os
import time
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import program_to_deepcad, read_deepcad_json
from img2cadseq.cad.errors import CADError, InvalidInputError
from img2cadseq.cad.normalize import normalize
from img2cadseq.config import RecordConfig
from img2cadseq.data.shards import error_row
from img2cadseq.data.sources import PROGRAM_SUFFIXES, STEP_SUFFIXES
from img2cadseq.encoding.hierarchy import encode_program
from img2cadseq.geometry.raycast import N_LAYERS, ray_layers
from img2cadseq.geometry.sampling import face_primitives, sample_surface
from img2cadseq.synth import generators


def model_rng(model_id: str, seed: int) -> np.random.Generator:
    """The same stream for a model whatever shard or worker builds it."""
    return np.random.default_rng([seed, zlib.crc32(model_id.encode())])


class _Timer:
    def __init__(self):
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, step: str):
        t0 = time.perf_counter()
        yield
        self.ms[step] = self.ms.get(step, 0.0) + (time.perf_counter() - t0) * 1e3


def load_item(item: dict):
    """(normalised program or None, normalised shape, scale, translate) of an item."""
    if item.get("error"):
        raise InvalidInputError(item["error"])
    source = item["source"]
    if source == "synth":
        program = generators.generate_part(int(item["index"]), int(item["seed"]),
                                           item.get("generator", generators.DEFAULT_GENERATOR),
                                           item.get("families"))
    else:
        path = Path(item["path"])
        suffix = path.suffix.lower()
        if suffix in STEP_SUFFIXES:
            shape, scale, translate = kernel.normalized_shape(kernel.read_step(path))
            return None, shape, scale, translate
        if suffix not in PROGRAM_SUFFIXES:
            raise InvalidInputError(f"{path.name}: expected a DeepCAD .json or a .step file")
        program = read_deepcad_json(path)
    program, scale, translate = normalize(program)
    return program, None, scale, translate


def _hang_hook(model_id: str) -> None:
    hang = os.environ.get("IMG2CADSEQ_TEST_HANG_IDS")
    if hang and model_id in hang.split(","):
        time.sleep(10 ** 6)


def build_record(item: dict, cfg: RecordConfig, renderer=None) -> dict:
    """The record of one item; raises CADError (or ValueError) when the model is unusable.

    `renderer` is a `geometry.render.MeshRenderer` reused across calls (one per
    process); PrintCAD items take their images from the photos instead.
    """
    timer = _Timer()
    with timer("load"):
        program, shape, scale, translate = load_item(item)
    with timer("compile"):
        _hang_hook(item["id"])
        if shape is None:
            shape = kernel.compile_program(program)
    with timer("tessellate"):
        tess = kernel.tessellate(shape, cfg.linear_deflection, cfg.angular_deflection)
    if not tess.face_types:
        raise CADError("the model has no faces")
    rng = model_rng(item["id"], cfg.seed)
    with timer("sample"):
        sample = sample_surface(tess, cfg.n_points, rng, cfg.sharp_angle_deg)
    record = {
        "id": item["id"], "source": item["source"], "split": item.get("split", ""),
        "tier": item.get("tier", ""), "scale": float(scale), "translate": np.asarray(translate, np.float64),
        "n_faces": len(tess.face_types), "face_primitive": face_primitives(tess),
        "points": sample.points, "normals": sample.normals, "face_id": sample.face_id,
        "primitive": sample.primitive, "sharp_distance": sample.sharp_distance,
    }
    with timer("encode"):
        record.update(_program_columns(program))
    with timer("render"):
        record.update(_image_columns(item, tess, cfg, rng, renderer))
    with timer("layers"):
        record["layer_depth"] = _layer_depth(record, tess, cfg)
    record.update({f"t_{k}": v for k, v in timer.ms.items()})
    return record


def _program_columns(program) -> dict:
    if program is None:
        empty = np.zeros(0, np.float32)
        return {"program_json": "", "eb": empty, "sp": empty, "cc": empty,
                "sp_block": np.zeros(0, np.int32), "cc_loop": np.zeros(0, np.int32)}
    feats = encode_program(program)
    return {"program_json": json.dumps(program_to_deepcad(program)),
            "eb": feats.eb.astype(np.float32).reshape(-1), "sp": feats.sp.astype(np.float32).reshape(-1),
            "cc": feats.cc.astype(np.float32).reshape(-1), "sp_block": feats.sp_block.astype(np.int32),
            "cc_loop": feats.cc_loop.astype(np.int32)}


def _image_columns(item: dict, tess, cfg: RecordConfig, rng, renderer) -> dict:
    from img2cadseq.geometry.render import random_cameras  # VTK: loaded only where it is needed
    v, s = cfg.n_views, cfg.image_size
    images = np.zeros((v, s, s, 3), np.uint8)
    intrinsics = np.full((v, 3, 3), np.nan, np.float32)
    extrinsics = np.full((v, 4, 4), np.nan, np.float32)
    angles = np.full((v, 2), np.nan, np.float32)  # azimuth, elevation (degrees)
    mask = np.zeros(v, bool)
    if item["source"] == "printcad":
        photos = item.get("photos", [])[:v]
        for k, path in enumerate(photos):
            images[k] = load_photo(path, s)
        mask[:len(photos)] = True
    elif cfg.render:
        if renderer is None:
            raise ValueError("rendering is on but no renderer was given")
        cameras = random_cameras(v, rng, tuple(cfg.elevation_range), cfg.camera_distance,
                                 cfg.view_angle_deg, s)
        images[:] = renderer.render(tess.vertices, tess.triangles, cameras, normals=tess.normals)
        for k, cam in enumerate(cameras):
            intrinsics[k], extrinsics[k] = cam.intrinsics(), cam.extrinsics()
            angles[k] = (cam.azimuth_deg, cam.elevation_deg)
        mask[:] = True
    return {"images": images, "view_mask": mask, "camera_intrinsics": intrinsics,
            "camera_extrinsics": extrinsics, "camera_angles": angles}


def _layer_depth(record: dict, tess, cfg: RecordConfig) -> np.ndarray:
    """(V, N_LAYERS, G, G) front/back ray-hit distances of each rendered view (zeros for a
    view without a camera: photos, or rendering off)."""
    from img2cadseq.geometry.render import Camera  # VTK: only the processes that build records load it
    v, g = cfg.n_views, cfg.layer_size
    depth = np.zeros((v, N_LAYERS, g, g), np.float32)
    angles = record["camera_angles"]
    views = [k for k in range(v) if np.isfinite(angles[k]).all()]
    if views:
        cams = [Camera(float(angles[k][0]), float(angles[k][1]), cfg.camera_distance, cfg.view_angle_deg,
                       cfg.image_size) for k in views]
        depth[views] = ray_layers(tess.vertices, tess.triangles, cams, g)
    return depth


def load_photo(path, size: int) -> np.ndarray:
    """A photo as (size, size, 3) uint8: centre-cropped to a square, then resized."""
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            w, h = im.size
            side = min(w, h)
            left, top = (w - side) // 2, (h - side) // 2
            im = im.crop((left, top, left + side, top + side)).resize((size, size), Image.Resampling.LANCZOS)
            return np.asarray(im, np.uint8)
    except (OSError, UnidentifiedImageError) as e:
        raise InvalidInputError(f"{Path(path).name}: not a readable image ({e})") from None


def try_build_record(item: dict, cfg: RecordConfig, renderer=None) -> tuple[dict | None, dict | None]:
    """(record, None) or (None, error row): a bad model never stops a batch."""
    try:
        return build_record(item, cfg, renderer), None
    except (CADError, ValueError) as e:
        kind, reason = type(e).__name__, str(e)
    except Exception as e:  # an unexpected failure is recorded too, marked as such
        kind, reason = f"internal:{type(e).__name__}", str(e)
    return None, error_row(item, kind, reason.splitlines()[0] if reason else kind)
