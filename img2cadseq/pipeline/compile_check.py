"""Compile decoded programs in parallel on Ray tasks and say which ones are valid.

A program is valid when OpenCascade builds it into a non-empty solid that passes
BRepCheck (`kernel.compile_valid`). Each task compiles a chunk of programs in
its own (spawned) worker process, so OCC never runs in a forked child; with `out_dir`
the valid ones are written there as <name>.step (mm) and <name>.json (DeepCAD), and
with `render_size` each valid one also comes back as a small shaded render.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from img2cadseq.cad.deepcad_json import write_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.pipeline.candidates import Candidate, SnapSettings, snap_candidate
from img2cadseq.ray_session import run_chunks
from img2cadseq.reasons import plain_reason

_RENDERER = {}


# Generated programs live in the normalised frame (largest half-extent 0.75) and have no
# absolute size: STEP files are written at 1 unit = 100 mm, i.e. parts about 150 mm across.
UNIT_MM = 100.0


def check_program(program, out_dir: str | None = None, render_size: int = 0, snap: bool = False) -> dict:
    """{"name", "valid", "reason", "solids", "faces", "image" (H, W, 3) uint8 or None, and
    with snap "snap": what snapping did}. snap: the program snapped first as `reconstruct`
    snaps a candidate without a scale (`candidates.snap_candidate`: kept when its solid is
    valid; one made valid is kept too), and the snapped one checked and written."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    name = getattr(program, "name", "")
    result = {"name": name, "valid": False, "reason": "", "solids": 0, "faces": 0, "image": None}
    if isinstance(program, Exception):
        result["reason"] = plain_reason(program, name)
        return result
    try:
        shape, info = kernel.compile_valid(program)
    except (CADError, ValueError, RuntimeError) as e:
        shape, result["reason"] = None, plain_reason(e, name)
    if snap:
        cand = snap_candidate(Candidate(0, 0, [], shape is not None, result["reason"], program=program, shape=shape),
                              None, 0, 0, SnapSettings())
        result["snap"] = cand.snap
        if cand.snap["applied"]:
            program, shape, result["reason"] = cand.program, cand.shape, ""
            info = kernel.solid_info(shape)
    if shape is None:
        return result
    result.update(solids=info.solids, faces=info.faces, valid=True)
    if out_dir:
        write_deepcad_json(program, Path(out_dir) / f"{program.name}.json", info.bbox)
        kernel.export_step(shape, Path(out_dir) / f"{program.name}.step", to_mm=UNIT_MM)
    if render_size:
        result["image"] = render_shape(shape, render_size)
    return result


def render_shape(shape, size: int) -> np.ndarray:
    """(size, size, 3) uint8: a shaded view of the solid, normalised, from azimuth 45 / elevation 30."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    from img2cadseq.geometry.render import Camera, MeshRenderer  # VTK: loaded only where it is needed
    renderer = _RENDERER.get(size)
    if renderer is None:
        renderer = _RENDERER[size] = MeshRenderer(size)
    norm, _, _ = kernel.normalized_shape(shape)
    tess = kernel.tessellate(norm, linear=0.005, angular=0.3)
    cam = Camera(azimuth_deg=45.0, elevation_deg=30.0, distance=3.0, view_angle_deg=45.0, image_size=size)
    return renderer.render(tess.vertices, tess.triangles, [cam], normals=tess.normals)[0]


def _check_chunk(programs, out_dir, render_size, snap=False):
    return [check_program(p, out_dir, render_size, snap) for p in programs]


def check_programs(programs: list, out_dir: str | Path | None = None, render_size: int = 0,
                   chunk_size: int = 8, cpus_per_task: float = 1.0, snap: bool = False) -> list[dict]:
    """check_program over `programs` (CADProgram or the Exception that stood in its way)
    on Ray tasks, in order; Ray must be initialised."""
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        out_dir = str(Path(out_dir).resolve())
    return run_chunks(_check_chunk, programs, chunk_size, out_dir, render_size, snap, cpus=cpus_per_task)
