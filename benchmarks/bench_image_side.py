"""The image side of a run on parts it never saw: how close each view's predicted cloud is
to the part, and whether z_P from it finds the part, for clean renders and photo-like ones.

    python benchmarks/bench_image_side.py --data DATA [--split all|test] [--run RUN] [--against RUN2] [--n 100]
        [--out OUT.json]

For each of the first --n parts of DATA's split (view 0): the render, and the same render pasted
small on a textured background and JPEG-compressed like a photo (`data.augment.composite`),
each through `chain.predict_clouds` (framed as the product frames it). Reported:

- cloud CD x10^2: the two-sided unsquared Chamfer between the predicted cloud and the
  part's prepared points (`geometry.distance.chamfer_distance`; the clouds as predicted,
  the points as prepared, both in the normalised part frame);
- z_P top-1: among the --n parts, the share whose z_P (UA-DGCNN of the predicted cloud,
  `chain.embed`) is nearest by cosine to the z_P of its own part's prepared points;
  chance is 1 / n;
- the ratio of the photos' mean cloud CD to the clean renders';
- with --against, the same for a second run on the same parts and photos, and the paired
  difference of the cloud CD (run - against) with its interval.

This is the baseline the image -> points issue compares a better cloud decoder with.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from img2cadseq.data.augment import composite
from img2cadseq.eval.dataset import EvalData
from img2cadseq.eval.intervals import bootstrap_mean_ci, paired_row
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.models.alignment import load_alignment
from img2cadseq.pipeline.chain import embed, predict_clouds
from img2cadseq.runs.layout import SHIPPED_RUN, RunLayout, resolve_run
from img2cadseq.runs.stages import load_image2points

SCALE = 100.0  # CD x10^2, as the reports


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--run", default=None, help="run folder (default: the shipped model)")
    ap.add_argument("--against", default=None,
                    help="a second run folder, measured on the same parts and photos; the report adds its "
                         "figures and the paired difference run - against")
    ap.add_argument("--split", default="all", help="the rows: all (a folder the run never saw) or one split "
                                                  "(test: cadprompt's held-out half)")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_grad_enabled(False)
    ds = EvalData(args.data)
    _, rows = ds.heldout_rows(args.split)
    rows = rows[:args.n]
    items = [ds.item(row) for row in rows]
    rng = np.random.default_rng(args.seed)
    photos = [composite(item["image"], rng)[0] for item in items]
    out = {"command": "python benchmarks/bench_image_side.py " + " ".join(argv or sys.argv[1:]),
           "run": str(args.run or "shipped"), "parts": len(rows), "chance_top1": round(1.0 / max(1, len(rows)), 4)}
    mine = measure(resolve_run(args.run or SHIPPED_RUN), items, photos, args.seed)
    out.update(summary(mine))
    if args.against:
        theirs = measure(resolve_run(args.against), items, photos, args.seed)
        out["against"] = {"run": args.against, **summary(theirs)}
        out["paired"] = {name: paired_row(mine["cd"][name], theirs["cd"][name]) for name in ("clean", "photo")}
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


def measure(run: Path, items: list[dict], photos: list[np.ndarray], seed: int) -> dict:
    """One run on the parts: {"cd": {"clean"|"photo": {id: cloud CD x10^2}}, "z": {"clean"|"photo"|"truth":
    [z_P]}} (view 0's render and its photo through `chain.predict_clouds`)."""
    i2p = load_image2points(run, torch.device("cpu"))
    align, _ = load_alignment(RunLayout(run).align_model)
    cds = {"clean": {}, "photo": {}}
    z = {"clean": [], "photo": [], "truth": []}
    for i, (item, photo) in enumerate(zip(items, photos)):
        truth = np.asarray(item["points"], np.float64)
        for name, image in (("clean", item["image"]), ("photo", photo)):
            cloud = predict_clouds(i2p, [image])[0][0]
            cds[name][item["id"]] = float(chamfer_distance(cloud, truth, squared=False)) * SCALE
            z[name].append(_z(align, cloud, seed + i))
        z["truth"].append(_z(align, truth.astype(np.float32), seed + i))
        print(f"{run.name} {i + 1}/{len(items)} {item['id']}: cloud CD x10^2 clean {cds['clean'][item['id']]:.2f}, "
              f"photo {cds['photo'][item['id']]:.2f}", flush=True)
    return {"cd": cds, "z": z}


def summary(measured: dict) -> dict:
    """The report's figures of one `measure`: per input kind the mean cloud CD with its
    interval, the median, z_P top-1 among the parts; the photos' mean over the clean one's."""
    bank = torch.nn.functional.normalize(torch.stack(measured["z"]["truth"]), dim=-1)
    out = {}
    for name in ("clean", "photo"):
        vals = np.array(list(measured["cd"][name].values()))
        q = torch.nn.functional.normalize(torch.stack(measured["z"][name]), dim=-1)
        top1 = float((torch.argmax(q @ bank.T, dim=1) == torch.arange(len(vals))).float().mean())
        ci = bootstrap_mean_ci(vals)
        out[name] = {"cloud_cd": round(float(vals.mean()), 3), "interval": [round(v, 3) for v in ci] if ci else None,
                     "cloud_cd_median": round(float(np.median(vals)), 3), "z_top1": round(top1, 4)}
    out["photo_over_clean"] = round(out["photo"]["cloud_cd"] / out["clean"]["cloud_cd"], 3)
    return out


def _z(align, cloud: np.ndarray, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(int(seed))
    out, _ = embed(align, cloud, gen)
    return out["z"][0].float()


if __name__ == "__main__":
    sys.exit(main())
