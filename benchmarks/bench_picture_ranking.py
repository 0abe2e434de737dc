"""Ranking an image's candidates by the picture (`pipeline.picture`): measured, and the
weights chosen on validation renders, then reported on held-out ones.

    python benchmarks/bench_picture_ranking.py --data DATA [--data DATA2 ...] --out OUT.json
        [--run RUN] [--n 60] [--candidates 4] [--steps 10] [--photo-share 0.5]

For each part (DATA's rows in manifest order: even rows are the validation half, odd rows
the test half; `--split test` takes one split instead, all of it test), its view-0 render
(or, for --photo-share of them, the render pasted small on a textured background, JPEG,
like a photo: `data.augment.composite`) goes through the chain as `reconstruct` runs it,
at the product's candidates and steps without snapping or fitting (as the evaluation).
Each valid candidate is measured: its Chamfer to the predicted cloud, the picture's
silhouette IoU and outline Chamfer at the camera found, and, against the ground truth,
the evaluation's CD (10,000 points each, sampled as `metrics.reconstruction_metrics`
samples them). The rankings are
then compared offline on the same candidates:

- cloud: today's ranking (Chamfer to the predicted cloud);
- picture: IoU alone;
- combined: chamfer + w_iou (1 - IoU) + w_outline outline, the weights the grid search
  picks on the validation half (lowest mean CD of the chosen candidates);
- oracle: the candidate nearest the ground truth (what a perfect ranking could reach).

Reported per data set and half: the mean CD x10^2 of the chosen candidates with a 95%
bootstrap interval, the paired difference of each ranking against the cloud ranking, the
median IoU of the chosen candidate, the camera search's seconds per candidate, and the
counts. The chosen weights go to the output for the cpu profile's options.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.config import ConfigError
from img2cadseq.data.augment import composite
from img2cadseq.eval import metrics as M
from img2cadseq.eval.dataset import EvalData
from img2cadseq.eval.intervals import bootstrap_mean_ci, paired_difference, verdict
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.runs.layout import SHIPPED_RUN, resolve_run

IOU_WEIGHTS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
OUTLINE_WEIGHTS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
SCALE = M.PAPER_SCALE["cd"]
POINTS = 10_000  # per shape, as the evaluation's CD (`metrics.reconstruction_metrics`)


def measure(rec_model: Reconstructor, image: np.ndarray, truth, seed: int, k: int) -> dict:
    """One part's candidates through the chain, each measured (module docstring)."""
    t0 = time.perf_counter()
    rec = rec_model.reconstruct_image(image, k, seed)
    seconds = time.perf_counter() - t0
    pred_seed, truth_seed = np.random.SeedSequence(seed).spawn(2)  # as metrics.reconstruction_metrics
    truth_points = M.labelled_surface_points(_solid(truth), POINTS, truth_seed).points
    rows = []
    for c in rec.candidates_in_order:
        if not c.valid:
            continue
        pts = M.labelled_surface_points(c.solid(), POINTS, pred_seed).points
        gt = M.accuracy_error(pts, truth_points) + M.completeness_error(pts, truth_points)
        rows.append({"sample": c.sample, "chamfer": c.chamfer, "iou": c.picture["iou"] if c.picture else None,
                     "outline": c.picture["outline"] if c.picture else None, "cd": float(gt),
                     "search_s": c.picture.get("seconds") if c.picture else None})
    return {"candidates": rows, "k": k, "seconds": round(seconds, 3), "framed": bool(rec.framing[0]["framed"])}


def _solid(program):
    from img2cadseq.cad import kernel
    return kernel.compile_valid(program)[0]


def chosen(rows: list[dict], w_iou: float, w_outline: float) -> dict | None:
    scored = [r for r in rows if r["iou"] is not None]
    if not scored:
        return None
    return min(scored, key=lambda r: (r["chamfer"] + w_iou * (1 - r["iou"]) + w_outline * r["outline"], r["sample"]))


def rule_cds(parts: list[dict], rule) -> list[float | None]:
    return [None if (c := rule(p["candidates"])) is None else c["cd"] for p in parts]


def rules(w_iou: float, w_outline: float) -> dict:
    return {"cloud": lambda rows: chosen(rows, 0.0, 0.0),
            "picture": lambda rows: max((r for r in rows if r["iou"] is not None), key=lambda r: (r["iou"], -r["sample"]),
                                        default=None),
            "combined": lambda rows: chosen(rows, w_iou, w_outline),
            "oracle": lambda rows: min(rows, key=lambda r: r["cd"], default=None)}


def pick_weights(parts: list[dict]) -> tuple[float, float, float]:
    """(w_iou, w_outline, the validation mean CD) of the grid's best."""
    best = None
    for wi in IOU_WEIGHTS:
        for wo in OUTLINE_WEIGHTS:
            cds = [v for v in rule_cds(parts, lambda rows: chosen(rows, wi, wo)) if v is not None]
            if not cds:
                continue
            m = float(np.mean(cds))
            if best is None or m < best[2] - 1e-12:
                best = (wi, wo, m)
    if best is None:
        raise ConfigError("no validation part has a valid candidate: nothing to choose the weights on")
    return best


def summarise(parts: list[dict], w_iou: float, w_outline: float) -> dict:
    out = {"parts": len(parts), "scored": sum(1 for p in parts if p["candidates"])}
    table = {name: rule_cds(parts, rule) for name, rule in rules(w_iou, w_outline).items()}
    for name, cds in table.items():
        by_id = {p["id"]: v * SCALE for p, v in zip(parts, cds) if v is not None}
        if not by_id:
            continue
        vals = list(by_id.values())
        ci = bootstrap_mean_ci(vals)
        out[name] = {"cd": round(float(np.mean(vals)), 3), "median": round(float(np.median(vals)), 3),
                     "interval": None if ci is None else [round(v, 3) for v in ci]}
        if name != "cloud":
            cloud = {p["id"]: v * SCALE for p, v in zip(parts, table["cloud"]) if v is not None}
            diff = paired_difference(by_id, cloud)
            out[name]["minus_cloud"] = {"n": diff["n"], "mean": round(diff["mean"], 3),
                                        "interval": None if diff["ci"] is None else [round(v, 3) for v in diff["ci"]],
                                        "verdict": verdict(diff, "lower")}
    ious = [c["iou"] for p in parts if (c := chosen(p["candidates"], w_iou, w_outline)) is not None]
    out["combined"]["median_iou"] = round(float(np.median(ious)), 4) if ious else None
    cloud_ious = [c["iou"] for p in parts if (c := chosen(p["candidates"], 0, 0)) is not None]
    out["cloud"]["median_iou"] = round(float(np.median(cloud_ious)), 4) if cloud_ious else None
    searches = [r["search_s"] for p in parts for r in p["candidates"] if r["search_s"] is not None]
    out["search_s_per_candidate"] = {"median": round(float(np.median(searches)), 4),
                                     "p90": round(float(np.percentile(searches, 90)), 4)} if searches else None
    out["request_s_median"] = round(float(np.median([p["seconds"] for p in parts])), 3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", action="append", required=True, help="prepared data folder (repeatable)")
    ap.add_argument("--split", default="halves", help="halves (even rows validation, odd test) or one split name")
    ap.add_argument("--run", default=None, help="run folder (default: the shipped model)")
    ap.add_argument("--n", type=int, default=60, help="parts per data set (at most)")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--photo-share", type=float, default=0.0, help="share of the parts given as photo-like composites")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", default=None, help="w_iou,w_outline: use these instead of choosing them")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).with_suffix(".parts.jsonl").unlink(missing_ok=True)
    model = Reconstructor(resolve_run(args.run or SHIPPED_RUN), snap=False, fit=False, steps=args.steps,
                          picture_iou_weight=1.0, picture_outline_weight=1.0)
    out = {"command": "python benchmarks/bench_picture_ranking.py " + " ".join(argv or sys.argv[1:]),
           "run": str(args.run or "shipped"), "candidates": args.candidates, "steps": args.steps, "sets": {}}
    parts_by_set = {}
    for data in args.data:
        ds = EvalData(data)
        if args.split == "halves":
            _, rows = ds.heldout_rows("all")
        else:
            _, rows = ds.heldout_rows(args.split)
        rows = rows[:args.n]
        parts = []
        rng = np.random.default_rng(args.seed)
        for i, row in enumerate(rows):
            item = ds.item(row)
            photo = args.photo_share > 0 and (i // 2) % round(1 / args.photo_share) == 1  # both halves alike
            image = composite(item["image"], rng)[0] if photo else item["image"]
            truth = program_from_deepcad(json.loads(ds.programs[item["id"]]), name=item["id"])
            m = measure(model, image, truth, args.seed + i, args.candidates)
            m.update(id=item["id"], photo=photo,
                     half="val" if args.split == "halves" and i % 2 == 0 else "test")
            parts.append(m)
            with open(Path(args.out).with_suffix(".parts.jsonl"), "a") as f:  # a long run's progress
                f.write(json.dumps({"set": Path(data).name, **m}) + "\n")
            print(f"{Path(data).name} {i + 1}/{len(rows)} {item['id']}: {len(m['candidates'])} valid, "
                  f"{m['seconds']:.1f} s", flush=True)
        parts_by_set[Path(data).name] = parts
    val = [p for parts in parts_by_set.values() for p in parts if p["half"] == "val"]
    if args.weights:
        w_iou, w_outline = (float(v) for v in args.weights.split(","))
        out["weights"] = {"iou": w_iou, "outline": w_outline, "chosen_on": "given"}
    else:
        w_iou, w_outline, val_cd = pick_weights(val)
        out["weights"] = {"iou": w_iou, "outline": w_outline, "chosen_on": "validation halves",
                          "validation_cd": round(val_cd * SCALE, 3)}
    for name, parts in parts_by_set.items():
        for half in ("val", "test"):
            sel = [p for p in parts if p["half"] == half]
            if sel:
                out["sets"][f"{name}/{half}"] = summarise(sel, w_iou, w_outline)
                photos = [p for p in sel if p["photo"]]
                clean = [p for p in sel if not p["photo"]]
                if photos and clean:
                    out["sets"][f"{name}/{half}/photo"] = summarise(photos, w_iou, w_outline)
                    out["sets"][f"{name}/{half}/clean"] = summarise(clean, w_iou, w_outline)
    out["parts"] = parts_by_set
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "parts"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
