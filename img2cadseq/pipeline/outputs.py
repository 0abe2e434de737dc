"""What the reconstructor writes: the STEP file, its DeepCAD JSON and CadQuery script,
the cloud, and the report, in the input's own units."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import write_deepcad_json
from img2cadseq.cad.normalize import transform_program
from img2cadseq.pipeline.candidates import Candidate
from img2cadseq.pipeline.reconstructor import Reconstruction

IMAGE_UNIT_MM = 100.0              # as compile_check.UNIT_MM


def with_extension(base: Path, ext: str) -> Path:
    """base + ext, keeping every dot of the name ("part.v2" -> "part.v2.step")."""
    return base.parent / (base.name + ext)


def output_frame(program, shape, input_kind: str, scale: float = 1.0, translate=None,
                 size_mm: float | None = None):
    """(program, shape, to_mm) in the frame a candidate is written in: a point file's own
    frame and units (taken as mm; the inverse of `normalize_points`), or for an image 1
    unit = 100 mm; with size_mm the part is scaled so that its longest side is that."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    to_mm = IMAGE_UNIT_MM
    if input_kind == "points":
        inv, shift = 1.0 / scale, -np.asarray(translate if translate is not None else np.zeros(3)) / scale
        program, shape, to_mm = transform_program(program, inv, shift), kernel.affine_shape(shape, inv, shift), 1.0
    if size_mm:
        lo, hi = np.array(kernel.bounding_box(shape)).reshape(2, 3)
        factor = float(size_mm) / (float((hi - lo).max()) * to_mm)
        program, shape = transform_program(program, factor, np.zeros(3)), kernel.affine_shape(shape, factor, np.zeros(3))
    return program, shape, to_mm


def cloud_to_output(points: np.ndarray, shape, input_kind: str, scale: float = 1.0, translate=None,
                    size_mm: float | None = None) -> np.ndarray:
    """A cloud (N, 3) in the normalised frame -> (N, 3) in the frame and units the STEP of
    `shape` is written in (`output_frame`, mm): the same affine map as the part's."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    pts = np.asarray(points, np.float64)
    to_mm, factor = IMAGE_UNIT_MM, 1.0
    if input_kind == "points":
        shift = -np.asarray(translate if translate is not None else np.zeros(3)) / scale
        pts, factor, to_mm = pts / scale + shift, 1.0 / scale, 1.0
    if size_mm:
        lo, hi = np.array(kernel.bounding_box(shape)).reshape(2, 3)
        pts = pts * float(size_mm) / (float((hi - lo).max()) * factor * to_mm)
    return pts * to_mm


def write_cloud(points: np.ndarray, path: str | Path) -> None:
    """(N, 3) points as a binary PLY point cloud."""
    trimesh.PointCloud(np.asarray(points, np.float64)).export(str(path))


def write_candidate(program, shape, base: str | Path, input_kind: str, scale: float = 1.0, translate=None,
                    size_mm: float | None = None, min_uses: int = 2) -> dict:
    """BASE.step, BASE.json (DeepCAD) and BASE.py (CadQuery; a dimension written at least
    `min_uses` times is a variable) of one candidate given in the normalised frame,
    written in the frame of `output_frame`. Returns their paths."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    base = Path(base)
    program, shape, to_mm = output_frame(program, shape, input_kind, scale, translate, size_mm)
    paths = {"step": with_extension(base, ".step"), "json": with_extension(base, ".json"),
             "cadquery": with_extension(base, ".py")}
    kernel.export_step(shape, paths["step"], to_mm=to_mm)
    write_deepcad_json(program, paths["json"])
    paths["cadquery"].write_text(program_to_cadquery_script(program, to_mm=to_mm, min_uses=min_uses))
    return {k: str(v) for k, v in paths.items()}


def units_note(input_kind: str, size_mm: float | None = None) -> str:
    if size_mm:
        return f"mm, scaled so that the longest side is {size_mm:g} mm"
    return "input units (mm)" if input_kind == "points" else f"1 unit = {IMAGE_UNIT_MM:g} mm"


def write_reconstruction(rec: Reconstruction, out_step: str | Path, all_candidates: bool = False,
                         size_mm: float | None = None) -> dict:
    """Write the best candidate as OUT.step, OUT.json (DeepCAD), OUT.py (CadQuery),
    OUT.points.ply (the cloud it was conditioned on and ranked against, in the STEP's
    frame and units) and OUT.report.json (every candidate's rank, validity, reason,
    Chamfer, and what snapping did to it when it was snapped; for images how each was
    framed); with
    all_candidates also OUT_candidates/candidate_<rank>.{step,json,py}. OUT keeps every
    dot of the name given (part.v2.step -> part.v2.json). Returns the report."""
    out_step = Path(out_step)
    out_step.parent.mkdir(parents=True, exist_ok=True)
    stem = out_step.with_suffix("")

    def write(c: Candidate, base: Path) -> dict:
        return write_candidate(c.program, c.solid(), base, rec.input_kind, rec.scale, rec.translate, size_mm)

    report = {"input": rec.input_kind, "candidates": [c.summary() for c in rec.candidates],
              "units": units_note(rec.input_kind, size_mm), "best": None}
    if rec.framing:
        report["framing"] = rec.framing
    report.update(rec.notes)
    if rec.best is not None:
        report["best"] = {"rank": 0, "chamfer": rec.best.chamfer, **write(rec.best, stem)}
        points = with_extension(stem, ".points.ply")
        write_cloud(cloud_to_output(rec.coarse_points, rec.best.solid(), rec.input_kind, rec.scale, rec.translate,
                                    size_mm), points)
        report["best"]["points"] = str(points)
        if rec.best.snap is not None:
            report["best"]["snapped"] = rec.best.snap["applied"]
    if all_candidates:
        folder = with_extension(stem, "_candidates")
        folder.mkdir(exist_ok=True)
        for c in rec.candidates:
            if c.valid:
                report["candidates"][c.rank].update(write(c, folder / f"candidate_{c.rank:02d}"))
    with_extension(stem, ".report.json").write_text(json.dumps(report, indent=1))
    return report
