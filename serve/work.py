"""What the compile-and-rank replicas run in their isolated child process (OpenCascade,
VTK): plain data in, plain data out, files written under a request's result folder.

A program travels as DeepCAD JSON (a dict), or as {"error": "<reason>"} when it did not
decode. `IMG2CADSEQ_TEST_HANG_SEED=<seed>` makes the compile of candidate 0 of every
request with that seed hang for good: a test hook for the per-part timeout (a program
that really hangs), never set in production.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from img2cadseq.cad.deepcad_json import program_from_deepcad, program_to_deepcad
from img2cadseq.cad.fit import FitSettings
from img2cadseq.geometry.sheets import contact_sheet
from img2cadseq.pipeline.candidates import Candidate, SnapSettings, evaluate_candidate, fit_candidate
from img2cadseq.pipeline.compile_check import render_shape
from img2cadseq.pipeline.outputs import cloud_to_output, output_frame, write_candidate, write_cloud

PREVIEW_SIZE = 256


def _program(program: dict, name: str):
    return program_from_deepcad(program, name=name)


def _hang_hook(index: int, seed: int) -> None:
    if index == 0 and os.environ.get("IMG2CADSEQ_TEST_HANG_SEED") == str(seed):
        time.sleep(10 ** 6)


def evaluate(job: dict) -> dict:
    """job: {"index", "tokens", "program", "target" (N, 3) float32 or None, "seed",
    "rank_points", "preview" (a path or None), "snap" (`SnapSettings` fields, or None: no
    snapping)} -> the candidate's summary {"sample", "valid", "reason", "chamfer",
    "faces", "snap"} and, when its snapped version was kept, that "program" (DeepCAD
    JSON: the one to export); a valid one's render goes to job["preview"]."""
    index, program = job["index"], job["program"]
    _hang_hook(index, job["seed"])
    if "error" in program:  # it did not decode: nothing to compile
        return {"sample": index, "valid": False, "reason": program["error"], "chamfer": None, "faces": 0, "snap": None}
    snap = SnapSettings(**job["snap"]) if job.get("snap") else None
    decoded = _program(program, f"candidate_{index:02d}")
    cand = evaluate_candidate(index, job["tokens"], decoded, job["target"], job["seed"], job["rank_points"], snap)
    out = {"sample": index, "valid": cand.valid, "reason": cand.reason, "chamfer": cand.chamfer, "faces": cand.faces,
           "snap": cand.snap}
    if cand.snap is not None and cand.snap["applied"]:
        plain = _plain_snapped(cand.program)
        if plain is None:  # it cannot travel as DeepCAD JSON: keep the program as decoded
            kept = evaluate({**job, "snap": None})
            kept["snap"] = {**cand.snap, "applied": False, "reverted": "not writable as DeepCAD JSON"}
            return kept
        out["program"] = plain
    if cand.valid and job.get("preview"):
        _save_png(_render(cand.shape, PREVIEW_SIZE), job["preview"])
    return out


def fit(job: dict) -> dict:
    """job: an `evaluate` job of a valid candidate, with "program" the one it kept (DeepCAD
    JSON), its "chamfer" and the fit's "budget_s" -> {"fit": what fitting did, and when the
    fitted program was kept: "program" (DeepCAD JSON), "chamfer", "faces"}; its preview
    is drawn again."""

    index = job["index"]
    snap = SnapSettings(**job["snap"]) if job.get("snap") else None
    cand = Candidate(0, index, job["tokens"], True, chamfer=job["chamfer"],
                     program=_program(job["program"], f"candidate_{index:02d}"))
    settings = replace(FitSettings(), time_budget_s=float(job["budget_s"]))
    cand = fit_candidate(cand, job["target"], job["seed"], job["rank_points"], settings, snap)
    out = {"fit": cand.fit}
    if cand.fit["applied"]:
        plain = _plain_snapped(cand.program)
        if plain is None:
            cand.fit.update(applied=False, reverted="not writable as DeepCAD JSON")
            return out
        out.update(program=plain, chamfer=cand.chamfer, faces=cand.faces)
        if job.get("preview"):
            _save_png(_render(cand.solid(), PREVIEW_SIZE), job["preview"])
    return out


def _plain_snapped(program) -> dict | None:
    """A snapped program as DeepCAD JSON (None when it cannot be written)."""
    try:
        return program_to_deepcad(program)
    except (ValueError, ArithmeticError):
        return None


def export(job: dict) -> dict:
    """job: {"program" (normalised frame), "folder", "input_kind", "scale", "translate",
    "size_mm", "sheet": [(png path or None, label), ...], "cloud": (N, 3) normalised} -> the
    names written in folder: model.step/.json/.py (`pipeline.write_candidate`), model.stl
    (a mesh for the 3D view), points.ply (the cloud, in the STEP's frame and units),
    preview.png (the best candidate) and candidates.png (every candidate)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    folder = Path(job["folder"])
    program = _program(job["program"], "model")
    shape, _ = kernel.compile_valid(program)
    write_candidate(program, shape, folder / "model", job["input_kind"], job["scale"], job["translate"],
                    job["size_mm"])
    _, framed, to_mm = output_frame(program, shape, job["input_kind"], job["scale"], job["translate"], job["size_mm"])
    lo, hi = np.array(kernel.bounding_box(framed)).reshape(2, 3)
    # as coarse as the ranking mesh: 0.005 of a normalised part (1.5 across)
    tess = kernel.tessellate(framed, linear=0.005 * float((hi - lo).max()) / 1.5, angular=0.3)
    _write_stl(tess.vertices * to_mm, tess.triangles, folder / "model.stl")
    write_cloud(cloud_to_output(job["cloud"], shape, job["input_kind"], job["scale"], job["translate"],
                                job["size_mm"]), folder / "points.ply")
    _save_png(_render(shape, PREVIEW_SIZE), folder / "preview.png")
    _write_sheet(job["sheet"], folder / "candidates.png")
    return {"files": ["model.step", "model.json", "model.py", "model.stl", "points.ply", "preview.png",
                      "candidates.png"]}


def _render(shape, size: int) -> np.ndarray:
    return render_shape(shape, size)


def _save_png(image: np.ndarray, path) -> None:
    Image.fromarray(image).save(path)


def _write_sheet(tiles: list, path) -> None:

    images = []
    for png, _ in tiles:
        if png and Path(png).is_file():
            with Image.open(png) as im:
                images.append(np.asarray(im.convert("RGB").resize((160, 160))))
        else:
            images.append(None)
    contact_sheet(images, [label for _, label in tiles], 160).save(path)


def _write_stl(vertices: np.ndarray, triangles: np.ndarray, path) -> None:
    trimesh.Trimesh(vertices=vertices, faces=triangles, process=False).export(path)
