"""write_result, the chain's last step: the best candidate's files and the report, in the
input's own units, the same from the command line and the server (`write_result`); and
the 3D view and render of one candidate (`write_candidate_views`)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import write_deepcad_json
from img2cadseq.cad.normalize import transform_program
from img2cadseq.cad.variables import part_variables
from img2cadseq.geometry.sheets import contact_sheet
from img2cadseq.pipeline.candidates import Reconstruction
from img2cadseq.pipeline.compile_check import render_shape
from img2cadseq.pipeline.picture import measure_picture, picture_summary
from img2cadseq.reasons import plain_reason

IMAGE_UNIT_MM = 100.0              # as compile_check.UNIT_MM
PREVIEW_SIZE = 256
SHEET_TILE = 160
# every radius, depth and circle centre of the part is a variable of its script (the page's
# form and `cad.variables` edit them)
SCRIPT_MIN_USES = 1
# what write_result writes beside BASE (BASE.step, ...), in this order
RESULT_FILES = ("step", "json", "py", "stl", "glb", "points.ply", "preview.png", "variables.json", "report.json")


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
                    size_mm: float | None = None, min_uses: int = SCRIPT_MIN_USES) -> dict:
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


def variable_unit(input_kind: str, size_mm: float | None) -> str:
    """The unit of a part's variables: mm when its scale is known (a point file or scan is
    in mm; a photo only with size_mm), else mm at the assumed 1 unit = 100 mm."""
    return "mm" if input_kind != "image" or size_mm else "mm (assumed scale)"


def write_views(shape, to_mm: float, cloud, glb: Path, stl: Path | None = None) -> None:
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
    Path(glb).write_bytes(scene.export(file_type="glb"))


def write_preview(shape, path: str | Path) -> None:
    """A PREVIEW_SIZE shaded render of the solid as a PNG (`compile_check.render_shape`)."""
    Image.fromarray(render_shape(shape, PREVIEW_SIZE)).save(path)


def write_candidate_views(shape, cloud: np.ndarray | None, png: str | Path) -> None:
    """One candidate's render (png) and its 3D view beside it (the .glb: the part in the
    normalised frame with the cloud it is ranked against)."""
    write_preview(shape, png)
    write_views(shape, 1.0, cloud, Path(png).with_suffix(".glb"))


def write_sheet(tiles: list[tuple[str | None, str]], path: str | Path) -> None:
    """A contact sheet of (PNG path or None, label) tiles, in order."""
    images = []
    for png, _ in tiles:
        if png and Path(png).is_file():
            with Image.open(png) as im:
                images.append(np.asarray(im.convert("RGB").resize((SHEET_TILE, SHEET_TILE))))
        else:
            images.append(None)
    contact_sheet(images, [label for _, label in tiles], SHEET_TILE).save(path)


def write_variables(script: Path, out: Path, unit: str) -> list[dict]:
    """The script's named dimensions (`cad.variables.part_variables`) as JSON; returns them."""
    variables = [v.to_dict() for v in part_variables(script.read_text(), unit)]
    out.write_text(json.dumps(variables, indent=1))
    return variables


def write_result(rec: Reconstruction, base: str | Path, size_mm: float | None = None,
                 all_candidates: bool = False, previews: dict[int, str] | None = None) -> dict:
    """write_result: the best candidate as BASE.step, BASE.json (DeepCAD), BASE.py (CadQuery,
    every dimension named), BASE.stl and BASE.glb (the part, the glb with the cloud as
    points: the 3D view), BASE.points.ply (the cloud it was conditioned on and ranked
    against, in the STEP's frame and units), BASE.preview.png and BASE.variables.json (the
    script's named dimensions); and always BASE.report.json: every candidate's rank,
    validity, reason, Chamfer, what snapping and fitting did, for images how each was
    framed and, with the picture on (the default), the best's camera and outline in each
    view ("picture": `picture.measure_picture`), the files (named relative to BASE's folder). BASE keeps every dot of its name
    (part.v2 -> part.v2.step). With all_candidates also BASE_candidates/candidate_<rank>.*;
    with previews ({sample: PNG path} of the candidates' renders) also
    BASE.candidates.png, a sheet of them in rank order. Returns the report."""
    base = Path(base)
    base.parent.mkdir(parents=True, exist_ok=True)
    report = {"input": rec.input_kind, "candidates": [c.summary() for c in rec.candidates],
              "units": units_note(rec.input_kind, size_mm), "variable_unit": variable_unit(rec.input_kind, size_mm),
              "best": None}
    if rec.framing:
        report["framing"] = rec.framing
    report.update(rec.notes)
    best = rec.best
    if best is not None:
        shape = best.solid()
        write_candidate(best.program, shape, base, rec.input_kind, rec.scale, rec.translate, size_mm)
        _, framed, to_mm = output_frame(best.program, shape, rec.input_kind, rec.scale, rec.translate, size_mm)
        cloud = cloud_to_output(rec.coarse_points, shape, rec.input_kind, rec.scale, rec.translate, size_mm)
        write_cloud(cloud, with_extension(base, ".points.ply"))
        write_views(framed, to_mm, cloud, with_extension(base, ".glb"), with_extension(base, ".stl"))
        write_preview(shape, with_extension(base, ".preview.png"))
        variables = write_variables(with_extension(base, ".py"), with_extension(base, ".variables.json"),
                                    report["variable_unit"])
        report["best"] = {"rank": 0, "sample": best.sample, "chamfer": best.chamfer, "faces": best.faces,
                          "snapped": bool(best.snap and best.snap["applied"]),
                          "fitted": bool(best.fit and best.fit["applied"]), "variables": variables,
                          "files": {ext: base.name + "." + ext for ext in RESULT_FILES}}
        if best.picture is None and rec.picture:  # not measured to rank (the weights off): the best alone
            try:
                best.picture = measure_picture(shape, rec.picture)
                report["candidates"][0]["picture"] = picture_summary(best.picture)
            except (ValueError, RuntimeError) as e:  # the part's files are written all the same
                report["picture_error"] = plain_reason(e, "measuring the part against the picture")
        if best.picture is not None:
            report["picture"] = {k: best.picture[k] for k in ("iou", "outline", "views")}
    if previews:
        write_sheet([(previews.get(c.sample) if c.valid else None,
                      f"#{c.rank} " + (f"CD {c.chamfer:.3f}" if c.valid else "invalid")) for c in rec.candidates],
                    with_extension(base, ".candidates.png"))
    if all_candidates:
        folder = with_extension(base, "_candidates")
        folder.mkdir(exist_ok=True)
        for c in rec.candidates:
            if c.valid:
                paths = write_candidate(c.program, c.solid(), folder / f"candidate_{c.rank:02d}", rec.input_kind,
                                        rec.scale, rec.translate, size_mm)
                report["candidates"][c.rank]["files"] = {k: str(Path(v).relative_to(base.parent))
                                                         for k, v in paths.items()}
    with_extension(base, ".report.json").write_text(json.dumps(report, indent=1))
    return report
