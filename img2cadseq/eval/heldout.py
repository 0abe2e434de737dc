"""Reconstruct held-out renders of a prepared dataset and measure whether the condition
is used.

For each of n held-out models (`split`, as EvalData.heldout_rows reads it: by default the
test split, else val; view 0) the reconstructor turns the render into a STEP file; its
surface is compared with the model's ground-truth points (Chamfer distance, unsquared,
the paper's image-conditioned CD, in the normalised frame where the part's largest
half-extent is 0.75). The same model is also scored against:
- `unconditional`: the first valid of K samples drawn with the null condition;
- `unconditional_ranked`: K unconditional samples ranked by the predicted cloud, like the
  reconstructor ranks its own (what ranking alone buys, without the condition);
- `conditional_first`: the first valid conditional sample, unranked (the condition alone);
- `random_training_part`: the points of a random training model;
- `predicted_cloud`: the image -> points output itself;
- `point_conditioned`: K samples conditioned on the ground-truth cloud itself (the
  point-cloud-conditioned task), ranked by it: what a good cloud buys.

Writes OUT/<id>.step (+ .json, .py, .report.json), OUT/<id>.png (input image |
predicted points coloured by importance | rendered reconstruction | ground truth) and
OUT/summary.json (per model and mean of each score).

With `reference` (another run folder, the shipped model in the demo) each render is also
reconstructed by that run, scored the same way ("reference" in the summary) and drawn as
a column of its own, before the ground truth; OUT/sheet.png stacks every example's row.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.eval.dataset import EvalData
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.geometry.sheets import example_sheet, points_image, stack_rows
from img2cadseq.pipeline.candidates import ranking_points
from img2cadseq.pipeline.compile_check import render_shape
from img2cadseq.pipeline.outputs import write_result
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.reasons import plain_reason
from img2cadseq.runs.layout import portable_name


def _first_valid(rec):
    """The first valid candidate in sampling order (no ranking)."""
    return next((c for c in rec.candidates_in_order if c.valid), None)


def reconstruct_heldout(run: str | Path, data: str | Path, out: str | Path, n: int = 8, candidates: int = 8,
                        seed: int = 0, steps: int | None = 50, guidance_scale: float = 1.0, sheet_size: int = 160,
                        reference: str | Path | None = None, reference_label: str = "shipped model",
                        split: str = "auto", log=print) -> dict:
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    run, out = Path(run), Path(out)
    ds = EvalData(data)
    split, rows = ds.heldout_rows(split)
    train_rows = ds.rows("train") or rows
    rows = rows[::max(1, len(rows) // n)][:n]  # spread over the split (ids are grouped by part family)
    rec = Reconstructor(run, steps=steps, guidance=guidance_scale, snap=False, fit=False, retrieved=0)
    ref = None if reference is None else Reconstructor(reference, steps=steps, guidance=guidance_scale, snap=False,
                                                       fit=False, retrieved=0)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    t0 = time.time()
    def best_tile(result):
        return render_shape(result.best.solid(), sheet_size) if result.best is not None else None

    results, sheet_rows = [], []
    for n_done, i in enumerate(rows):
        seed_i = seed + n_done  # every example its own draws (one fixed seed would repeat the baselines)
        item = ds.item(i)
        model_id, image, gt = item["id"], item["image"], item["points"]
        r = rec.reconstruct_image(image, candidates, seed_i)
        write_result(r, out / model_id)
        uncond = rec.reconstruct_cloud(r.coarse_points, candidates, seed_i, conditional=False)
        # point-cloud-conditioned: the ground-truth cloud itself as the input
        from_points = rec.reconstruct_cloud(gt, candidates, seed_i, kind="points")

        def cd(c):
            if c is None or not c.valid:
                return None
            return float(chamfer_distance(ranking_points(c.solid(), len(gt), rng), gt, squared=False))

        others = [j for j in train_rows if j != i]  # never the model itself (tiny sets hold out nothing)
        other = ds.item(int(rng.choice(others)))["points"] if others else None
        scores = {"reconstruction": cd(r.best), "conditional_first": cd(_first_valid(r)),
                  "unconditional": cd(_first_valid(uncond)),
                  "unconditional_ranked": cd(uncond.best),
                  "random_training_part": None if other is None else float(chamfer_distance(other, gt, squared=False)),
                  "predicted_cloud": float(chamfer_distance(r.coarse_points, gt, squared=False)),
                  "point_conditioned": cd(from_points.best)}
        truth = None
        try:
            program = program_from_deepcad(json.loads(ds.programs[model_id]), name=model_id)
            truth = render_shape(kernel.compile_program(program), sheet_size)
        except Exception as e:  # the sheet shows a crossed tile; the scores above do not need it
            log(f"{model_id}: no ground-truth render ({plain_reason(e)})")
        tiles = [image, points_image(r.coarse_points, r.scores, sheet_size), best_tile(r)]
        labels = ["input", "predicted points", "this run" if ref is not None else "reconstruction"]
        if ref is not None:
            ref_r = ref.reconstruct_image(image, candidates, seed_i)
            scores["reference"] = cd(ref_r.best)
            tiles.append(best_tile(ref_r))
            labels.append(reference_label)
        row = example_sheet([*tiles, truth], [*labels, "ground truth"], sheet_size)
        row.save(out / f"{model_id}.png")
        sheet_rows.append(row)
        valid = sum(c.valid for c in r.candidates)
        results.append({"id": model_id, "valid_candidates": valid, "candidates": candidates, **scores})
        log(f"{model_id}: {valid}/{candidates} valid, CD reconstruction {scores['reconstruction']}, "
            f"unconditional {scores['unconditional']}, random part {scores['random_training_part']}")

    def mean(key):
        vals = [x[key] for x in results if x[key] is not None]
        return {"mean": float(np.mean(vals)) if vals else None, "median": float(np.median(vals)) if vals else None,
                "models": len(vals)}

    keys = ("reconstruction", "conditional_first", "unconditional", "unconditional_ranked",
            "random_training_part", "predicted_cloud", "point_conditioned") + (("reference",) if ref else ())
    if sheet_rows:
        stack_rows(sheet_rows).save(out / "sheet.png")
    summary = {"run": str(run), "data": str(data), "split": split, "n": len(results), "candidates": candidates,
               "seed": seed, "guidance_scale": guidance_scale, "steps": steps,
               "cd": "unsquared Chamfer (sum of the two mean nearest distances), normalised frame",
               "means": {k: mean(k) for k in keys},
               "reconstructed": sum(x["reconstruction"] is not None for x in results),
               **({"reference": {"run": portable_name(Path(reference)), "label": reference_label,
                                 "reconstructed": sum(x["reference"] is not None for x in results)}} if ref else {}),
               "seconds": round(time.time() - t0, 1), "models": results}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    log(f"held-out reconstruction: {summary['reconstructed']}/{len(results)} reconstructed; mean CD "
        + ", ".join(f"{k} {v['mean']:.4f} (median {v['median']:.4f})" for k, v in summary["means"].items()
                    if v["mean"] is not None))
    return summary
