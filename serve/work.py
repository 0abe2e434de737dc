"""What a compile-and-rank replica's isolated child runs beside the chain's steps: a served
result's part rebuilt with new values of its variables (`edit`). Plain data in, plain data
out, files written under a result's folder with the names `outputs.write_result` gives them.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import trimesh

from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import write_deepcad_json
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.variables import edited_program, mm_per_unit
from img2cadseq.pipeline.outputs import SCRIPT_MIN_USES, write_preview, write_variables, write_views
from img2cadseq.reasons import plain_reason

BASE = "model"                    # a result's files: model.step, model.json, ... (`outputs.write_result`)


def edit(job: dict) -> dict:
    """job: {"source" (a result folder with model.py), "folder" (the new one), "values"
    {name: number}, "unit"} -> the edited part's {"files", "variables"}, written in folder
    as `outputs.write_result` writes a part (the source's cloud and input image beside
    it), or {"error": one line naming the variables} when the values do not make a valid
    solid. The script is rebuilt as `cad import-script` reads it (`cad.variables`)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    source, folder = Path(job["source"]), Path(job["folder"])
    script = (source / f"{BASE}.py").read_text()
    program, _ = edited_program(script, job["values"], name=BASE)
    to_mm = mm_per_unit(script)
    named = ", ".join(f"{k} = {v:g}" for k, v in job["values"].items())
    try:
        shape, _ = kernel.compile_valid(program)
    except CADError as e:
        return {"error": f"{named}: the part is not a valid solid ({plain_reason(e)}); try other values"}
    kernel.export_step(shape, folder / f"{BASE}.step", to_mm=to_mm)
    write_deepcad_json(program, folder / f"{BASE}.json")
    (folder / f"{BASE}.py").write_text(program_to_cadquery_script(program, to_mm=to_mm, min_uses=SCRIPT_MIN_USES))
    cloud = None
    if (source / f"{BASE}.points.ply").is_file():
        cloud = np.asarray(trimesh.load(source / f"{BASE}.points.ply", process=False).vertices)
        shutil.copyfile(source / f"{BASE}.points.ply", folder / f"{BASE}.points.ply")
    if (source / "input.png").is_file():
        shutil.copyfile(source / "input.png", folder / "input.png")
    write_views(shape, to_mm, cloud, folder / f"{BASE}.glb", folder / f"{BASE}.stl")
    write_preview(shape, folder / f"{BASE}.preview.png")
    variables = write_variables(folder / f"{BASE}.py", folder / f"{BASE}.variables.json", job["unit"])
    return {"files": sorted(p.name for p in folder.iterdir()), "variables": variables}
