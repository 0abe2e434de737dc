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
- picture: IoU alone (each candidate at its own camera); picture_at_cloud_camera: IoU
  alone at the predicted cloud's camera, refined near it;
- combined: chamfer + w_iou (1 - IoU) + w_outline outline, the weights and the camera
  (each candidate's own or the cloud's) the grid search picks on the validation half
  (lowest mean CD of the chosen candidates);
- oracle: the candidate nearest the ground truth (what a perfect ranking could reach).

With --fit-weight, each part is also reconstructed three ways with the fit (2 best
candidates, as the product): "full_fit" (the cloud ranking, fitted to the cloud: today's
product), "picture_rank_fit" (the picture ranking, fitted to the cloud) and "picture_fit@W"
(the picture ranking, with the picture's term in the fit at weight W: `cad.fit.PictureTerm`),
each scored by the CD of its best candidate.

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
from img2cadseq.eval.intervals import bootstrap_mean_ci, paired_row
from img2cadseq.models.image2points import prepare_image
from img2cadseq.pipeline.picture import measure_picture, picture_view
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
                     "outline": c.picture["outline"] if c.picture else None,
                     "cloud_iou": c.picture.get("cloud_iou") if c.picture else None,
                     "cloud_outline": c.picture.get("cloud_outline") if c.picture else None, "cd": float(gt),
                     "search_s": c.picture.get("seconds") if c.picture else None})
    return {"candidates": rows, "k": k, "seconds": round(seconds, 3), "framed": bool(rec.framing[0]["framed"]),
            "truth_iou": truth_iou(rec_model, image, truth)}


def truth_iou(rec_model: Reconstructor, image: np.ndarray, truth) -> float | None:
    """The ground-truth part's own silhouette IoU with the picture's mask at its best camera:
    the ceiling of the IoU (the mask is found from the picture, not given)."""
    framed, framing = prepare_image(rec_model.image2points.cfg, image)
    found = measure_picture(_solid(truth), [picture_view(image, framed, framing)])
    return None if found is None else found["iou"]


def _solid(program):
    from img2cadseq.cad import kernel
    return kernel.compile_valid(program)[0]


def chosen(rows: list[dict], w_iou: float, w_outline: float, cloud_camera: bool = False) -> dict | None:
    """The candidate the combined score ranks first (cloud_camera: its IoU and outline at the cloud's camera)."""
    iou, outline = ("cloud_iou", "cloud_outline") if cloud_camera else ("iou", "outline")
    scored = [r for r in rows if r[iou] is not None]
    if not scored:
        return None
    return min(scored, key=lambda r: (r["chamfer"] + w_iou * (1 - r[iou]) + w_outline * r[outline], r["sample"]))


def rule_cds(parts: list[dict], rule) -> list[float | None]:
    return [None if (c := rule(p["candidates"])) is None else c["cd"] for p in parts]


def _most(rows: list[dict], key: str) -> dict | None:
    return max((r for r in rows if r[key] is not None), key=lambda r: (r[key], -r["sample"]), default=None)


def rules(w_iou: float, w_outline: float, cloud_camera: bool) -> dict:
    return {"cloud": lambda rows: chosen(rows, 0.0, 0.0),
            "picture": lambda rows: _most(rows, "iou"),
            "picture_at_cloud_camera": lambda rows: _most(rows, "cloud_iou"),
            "combined": lambda rows: chosen(rows, w_iou, w_outline, cloud_camera),
            "oracle": lambda rows: min(rows, key=lambda r: r["cd"], default=None)}


def pick_weights(parts: list[dict]) -> tuple[float, float, bool, float]:
    """(w_iou, w_outline, cloud_camera, the validation mean CD) of the grid's best; ties go
    to the smaller weights (the cloud ranking first)."""
    best = None
    for cam in (False, True):
        for wi in IOU_WEIGHTS:
            for wo in OUTLINE_WEIGHTS:
                cds = [v for v in rule_cds(parts, lambda rows: chosen(rows, wi, wo, cam)) if v is not None]
                if not cds:
                    continue
                m = float(np.mean(cds))
                if best is None or m < best[3] - 1e-12:
                    best = (wi, wo, cam, m)
    if best is None:
        raise ConfigError("no validation part has a valid candidate: nothing to choose the weights on")
    return best


def _rounded(ci) -> list[float] | None:
    return None if ci is None else [round(v, 3) for v in ci]


def mean_row(by_id: dict) -> dict:
    """{part id: CD x10^2} -> its mean, median and 95% interval."""
    vals = list(by_id.values())
    return {"cd": round(float(np.mean(vals)), 3), "median": round(float(np.median(vals)), 3),
            "interval": _rounded(bootstrap_mean_ci(vals))}


def summarise(parts: list[dict], w_iou: float, w_outline: float, cloud_camera: bool) -> dict:
    out = {"parts": len(parts), "scored": sum(1 for p in parts if p["candidates"])}
    table = {name: rule_cds(parts, rule) for name, rule in rules(w_iou, w_outline, cloud_camera).items()}
    by_rule = {name: {p["id"]: v * SCALE for p, v in zip(parts, cds) if v is not None} for name, cds in table.items()}
    for name, by_id in by_rule.items():
        if not by_id:
            continue
        out[name] = mean_row(by_id)
        if name != "cloud":
            out[name]["minus_cloud"] = paired_row(by_id, by_rule["cloud"])
    key = "cloud_iou" if cloud_camera else "iou"
    ious = [c[key] for p in parts if (c := chosen(p["candidates"], w_iou, w_outline, cloud_camera)) is not None]
    out["combined"]["median_iou"] = round(float(np.median(ious)), 4) if ious else None
    cloud_ious = [c["iou"] for p in parts if (c := chosen(p["candidates"], 0, 0)) is not None]
    out["cloud"]["median_iou"] = round(float(np.median(cloud_ious)), 4) if cloud_ious else None
    searches = [r["search_s"] for p in parts for r in p["candidates"] if r["search_s"] is not None]
    out["search_s_per_candidate"] = {"median": round(float(np.median(searches)), 4),
                                     "p90": round(float(np.percentile(searches, 90)), 4)} if searches else None
    out["request_s_median"] = round(float(np.median([p["seconds"] for p in parts])), 3)
    truth = [p["truth_iou"] for p in parts if p.get("truth_iou") is not None]
    out["truth_iou_median"] = round(float(np.median(truth)), 4) if truth else None
    return out


def fit_models(run, steps: int, weights: dict, fit_weights: list[float]) -> dict:
    """The product's chain with the fit, three ways (module docstring, --fit-weight): the
    picture's term at each of fit_weights."""
    rank = dict(picture_iou_weight=weights["iou"], picture_outline_weight=weights["outline"],
                picture_cloud_camera=weights["cloud_camera"])
    models = {"full_fit": Reconstructor(run, snap=False, steps=steps, picture=False, retrieved=0),
              "picture_rank_fit": Reconstructor(run, snap=False, steps=steps, retrieved=0, **rank)}
    for w in fit_weights:
        models[f"picture_fit@{w:g}"] = Reconstructor(run, snap=False, steps=steps, picture_fit_weight=w,
                                                      retrieved=0, **rank)
    return models


def measure_fits(models: dict, image: np.ndarray, truth, seed: int, k: int) -> dict:
    """{method: {"cd", "seconds", "fitted"}} of the best candidate of each way of fitting."""
    pred_seed, truth_seed = np.random.SeedSequence(seed).spawn(2)
    truth_points = M.labelled_surface_points(_solid(truth), POINTS, truth_seed).points
    out = {}
    for name, model in models.items():
        t0 = time.perf_counter()
        best = model.reconstruct_image(image, k, seed).best
        seconds = round(time.perf_counter() - t0, 3)
        if best is None:
            out[name] = {"cd": None, "seconds": seconds}
            continue
        pts = M.labelled_surface_points(best.solid(), POINTS, pred_seed).points
        out[name] = {"cd": float(M.accuracy_error(pts, truth_points) + M.completeness_error(pts, truth_points)),
                     "seconds": seconds, "fitted": bool(best.fit and best.fit["applied"]),
                     "iou": best.picture["iou"] if best.picture else None}
    return out


def summarise_fits(parts: list[dict]) -> dict:
    out = {"parts": len(parts)}
    by_method = {name: {p["id"]: p["fits"][name]["cd"] * SCALE for p in parts if p["fits"][name]["cd"] is not None}
                 for name in parts[0]["fits"]}
    for name, by_id in by_method.items():
        if not by_id:
            continue
        out[name] = {**mean_row(by_id), "scored": len(by_id),
                     "seconds_median": round(float(np.median([p["fits"][name]["seconds"] for p in parts])), 3)}
        if name != "full_fit":
            out[name]["minus_full_fit"] = paired_row(by_id, by_method["full_fit"])
    return out


def latency(run, images: list[np.ndarray], weights: dict, fit_weight: float, repeats: int) -> dict:
    """Warm seconds of one request in one process at the product's settings (4 candidates,
    10 steps, snap, fit of 2), the picture off and on, alternating over the images
    (`repeats` each, after one warm-up), as medians and their ratio."""
    on = dict(picture_iou_weight=weights["iou"], picture_outline_weight=weights["outline"],
              picture_cloud_camera=weights["cloud_camera"], picture_fit_weight=fit_weight)
    models = {"off": Reconstructor(run, picture=False, retrieved=0),
              "on": Reconstructor(run, retrieved=0, **on)}
    for m in models.values():
        m.reconstruct_image(images[0], seed=0)
    times = {k: [] for k in models}
    for i in range(repeats):
        for name, m in models.items():
            t0 = time.perf_counter()
            m.reconstruct_image(images[i % len(images)], seed=i)
            times[name].append(time.perf_counter() - t0)
    med = {k: round(float(np.median(v)), 3) for k, v in times.items()}
    return {"median_s": med, "ratio_on_off": round(med["on"] / med["off"], 3), "repeats": repeats,
            "settings": "4 candidates, 10 steps, snap, fit of 2 (the product's), in one process on this machine"}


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
    ap.add_argument("--weights", default=None,
                    help="w_iou,w_outline,free|cloud: use these instead of choosing them on the validation halves")
    ap.add_argument("--fit-weight", default=None,
                    help="W[,W...]: also reconstruct each part with the fit: the product's fit to the cloud; "
                         "after the picture ranking; with the picture's term in the fit at each weight W "
                         "(the ranking's weights from --weights)")
    ap.add_argument("--latency", type=int, default=0,
                    help="instead: warm request seconds at the product's settings, picture off and on, this many "
                         "each (needs --weights and --fit-weight)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).with_suffix(".parts.jsonl").unlink(missing_ok=True)
    run = resolve_run(args.run or SHIPPED_RUN)
    model = Reconstructor(run, snap=False, fit=False, retrieved=0, steps=args.steps, picture_iou_weight=1.0,
                          picture_outline_weight=1.0)
    given = None
    if args.weights:
        w_iou, w_outline, cam = args.weights.split(",")
        given = {"iou": float(w_iou), "outline": float(w_outline), "cloud_camera": cam == "cloud"}
    if args.fit_weight is not None and given is None:
        raise SystemExit("--fit-weight needs --weights (the ranking's, chosen on validation)")
    if args.latency:
        if given is None or args.fit_weight is None:
            raise SystemExit("--latency needs --weights and --fit-weight")
        ds = EvalData(args.data[0])
        images = [ds.item(r)["image"] for r in ds.heldout_rows("all")[1][:args.latency]]
        out = {"command": "python benchmarks/bench_picture_ranking.py " + " ".join(argv or sys.argv[1:]),
               "latency": latency(run, images, given, float(args.fit_weight.split(",")[0]), args.latency)}
        Path(args.out).write_text(json.dumps(out, indent=1))
        print(json.dumps(out, indent=1))
        return 0
    fit_weights = [float(w) for w in args.fit_weight.split(",")] if args.fit_weight is not None else None
    fits = fit_models(run, args.steps, given, fit_weights) if fit_weights else None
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
            if fits is not None:
                m["fits"] = measure_fits(fits, image, truth, args.seed + i, args.candidates)
            parts.append(m)
            with open(Path(args.out).with_suffix(".parts.jsonl"), "a") as f:  # a long run's progress
                f.write(json.dumps({"set": Path(data).name, **m}) + "\n")
            print(f"{Path(data).name} {i + 1}/{len(rows)} {item['id']}: {len(m['candidates'])} valid, "
                  f"{m['seconds']:.1f} s", flush=True)
        parts_by_set[Path(data).name] = parts
    val = [p for parts in parts_by_set.values() for p in parts if p["half"] == "val"]
    if given is not None:
        w_iou, w_outline, cam = given["iou"], given["outline"], given["cloud_camera"]
        out["weights"] = {**given, "chosen_on": "given"}
    else:
        w_iou, w_outline, cam, val_cd = pick_weights(val)
        out["weights"] = {"iou": w_iou, "outline": w_outline, "cloud_camera": cam, "chosen_on": "validation halves",
                          "validation_cd": round(val_cd * SCALE, 3)}
    for name, parts in parts_by_set.items():
        for half in ("val", "test"):
            sel = [p for p in parts if p["half"] == half]
            if sel:
                out["sets"][f"{name}/{half}"] = summarise(sel, w_iou, w_outline, cam)
                if fits is not None:
                    out["sets"][f"{name}/{half}"]["fits"] = summarise_fits(sel)
                photos = [p for p in sel if p["photo"]]
                clean = [p for p in sel if not p["photo"]]
                if photos and clean:
                    out["sets"][f"{name}/{half}/photo"] = summarise(photos, w_iou, w_outline, cam)
                    out["sets"][f"{name}/{half}/clean"] = summarise(clean, w_iou, w_outline, cam)
    out["parts"] = parts_by_set
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "parts"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
