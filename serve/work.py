"""What the compile-and-rank replicas run in their isolated child process (OpenCascade,
VTK): plain data in, plain data out, files written under a request's result folder.

A program travels as DeepCAD JSON (a dict), or as {"error": "<reason>"} when it did not
decode. `IMG2CADSEQ_TEST_HANG_SEED=<seed>` makes the compile of candidate 0 of every
request with that seed hang for good: a test hook for the per-part timeout (a program
that really hangs), never set in production.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import program_from_deepcad, program_to_deepcad, write_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.fit import FitSettings
from img2cadseq.cad.variables import edited_program, mm_per_unit, part_variables
from img2cadseq.geometry.sheets import contact_sheet
from img2cadseq.pipeline.candidates import Candidate, SnapSettings, evaluate_candidate, fit_candidate
from img2cadseq.pipeline.compile_check import render_shape
from img2cadseq.pipeline.outputs import cloud_to_output, output_frame, write_candidate, write_cloud

PREVIEW_SIZE = 256
# every radius, depth and circle centre of the served part is a variable of the page's form
SCRIPT_MIN_USES = 1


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
        _write_views(cand.shape, 1.0, job["target"], _glb_beside(job["preview"]))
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
            _write_views(cand.solid(), 1.0, job["target"], _glb_beside(job["preview"]))
    return out


def _plain_snapped(program) -> dict | None:
    """A snapped program as DeepCAD JSON (None when it cannot be written)."""
    try:
        return program_to_deepcad(program)
    except (ValueError, ArithmeticError):
        return None


def export(job: dict) -> dict:
    """job: {"program" (normalised frame), "folder", "input_kind", "scale", "translate",
    "size_mm", "unit" (of the variables), "sheet": [(png path or None, label), ...],
    "cloud": (N, 3) normalised} -> {"files": the names written in folder, "variables":
    the script's named dimensions}: model.step/.json/.py (`outputs.write_candidate`, every
    dimension of the script named), model.stl and model.glb (the part, the glb with the
    cloud as points, for the 3D view), points.ply (the cloud, in the STEP's frame and
    units), preview.png (the best candidate) and candidates.png (every candidate)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    folder = Path(job["folder"])
    program = _program(job["program"], "model")
    shape, _ = kernel.compile_valid(program)
    write_candidate(program, shape, folder / "model", job["input_kind"], job["scale"], job["translate"],
                    job["size_mm"], min_uses=SCRIPT_MIN_USES)
    _, framed, to_mm = output_frame(program, shape, job["input_kind"], job["scale"], job["translate"], job["size_mm"])
    cloud = cloud_to_output(job["cloud"], shape, job["input_kind"], job["scale"], job["translate"], job["size_mm"])
    write_cloud(cloud, folder / "points.ply")
    _write_views(framed, to_mm, cloud, folder / "model.glb", folder / "model.stl")
    _save_png(_render(shape, PREVIEW_SIZE), folder / "preview.png")
    _write_sheet(job["sheet"], folder / "candidates.png")
    variables = _write_variables(folder, job["unit"])
    return {"files": ["model.step", "model.json", "model.py", "model.stl", "model.glb", "points.ply", "preview.png",
                      "candidates.png"], "variables": variables}


def edit(job: dict) -> dict:
    """job: {"source" (a result folder with model.py), "folder" (the new one), "values"
    {name: number}, "unit"} -> the edited part's {"files", "variables"}, written in folder
    as `export` writes a part (the source's cloud and input image beside it), or
    {"error": one line naming the variables} when the values do not make a valid solid.
    The script is rebuilt as `cad import-script` reads it (`cad.variables`)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    source, folder = Path(job["source"]), Path(job["folder"])
    script = (source / "model.py").read_text()
    program, _ = edited_program(script, job["values"], name="model")
    to_mm = mm_per_unit(script)
    named = ", ".join(f"{k} = {v:g}" for k, v in job["values"].items())
    try:
        shape, _ = kernel.compile_valid(program)
    except CADError as e:
        return {"error": f"{named}: the part is not a valid solid ({type(e).__name__}: {' '.join(str(e).split())})"}
    kernel.export_step(shape, folder / "model.step", to_mm=to_mm)
    write_deepcad_json(program, folder / "model.json")
    (folder / "model.py").write_text(program_to_cadquery_script(program, to_mm=to_mm, min_uses=SCRIPT_MIN_USES))
    cloud = None
    if (source / "points.ply").is_file():
        cloud = np.asarray(trimesh.load(source / "points.ply", process=False).vertices)
        shutil.copyfile(source / "points.ply", folder / "points.ply")
    if (source / "input.png").is_file():
        shutil.copyfile(source / "input.png", folder / "input.png")
    _write_views(shape, to_mm, cloud, folder / "model.glb", folder / "model.stl")
    _save_png(_render(shape, PREVIEW_SIZE), folder / "preview.png")
    variables = _write_variables(folder, job["unit"])
    return {"files": sorted(p.name for p in folder.iterdir()), "variables": variables}


def _write_variables(folder: Path, unit: str) -> list[dict]:
    variables = [v.to_dict() for v in part_variables((folder / "model.py").read_text(), unit)]
    (folder / "variables.json").write_text(json.dumps(variables, indent=1))
    return variables


def _glb_beside(preview: str) -> Path:
    return Path(preview).with_suffix(".glb")


def _write_views(shape, to_mm: float, cloud, glb: Path, stl: Path | None = None) -> None:
    """The 3D view's files of one solid: glb (the part as triangles, and `cloud` (N, 3),
    already in the frame and units the part is written in, as points) and optionally the
    same mesh as an STL; the part's lengths are multiplied by to_mm."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    lo, hi = np.array(kernel.bounding_box(shape)).reshape(2, 3)
    # as coarse as the ranking mesh: 0.005 of a normalised part (1.5 across)
    tess = kernel.tessellate(shape, linear=0.005 * float((hi - lo).max()) / 1.5, angular=0.3)
    mesh = trimesh.Trimesh(vertices=tess.vertices * to_mm, faces=tess.triangles, process=False)
    if stl is not None:
        mesh.export(stl)
    scene = trimesh.Scene()
    scene.add_geometry(mesh, node_name="part", geom_name="part")
    if cloud is not None and len(cloud):
        scene.add_geometry(trimesh.PointCloud(np.asarray(cloud, np.float64)), node_name="cloud", geom_name="cloud")
    glb.write_bytes(scene.export(file_type="glb"))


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
