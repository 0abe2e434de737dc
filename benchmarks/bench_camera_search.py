"""The camera search's cost and what it finds, by the number of coarse cameras refined.

    python benchmarks/bench_camera_search.py --data DATA [--n 24] [--starts 1,2] [--out OUT.json]

For every 7th part of DATA (up to --n): its view-0 render is framed as the model sees it,
its foreground mask found, and the ground-truth part's own camera searched
(`geometry.camera_search.match`) with each number of starts, in one process, the starts
alternating part by part. Reported per setting: the median and mean IoU at the camera
found (the ground truth's own: the ceiling a candidate can reach), the median and p90
seconds of one search, and 4 times the median (a request's 4 candidates searched one after
another in one process).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.eval.dataset import EvalData
from img2cadseq.geometry import camera_search
from img2cadseq.geometry.framing import foreground_mask, frame_image
from img2cadseq.pipeline.picture import SILHOUETTE_DEFLECTION


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--starts", default="1,2")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    ds = EvalData(args.data)
    _, rows = ds.heldout_rows("all")
    items = []
    for row in rows[::7][:args.n]:
        item = ds.item(row)
        framed, _ = frame_image(item["image"], 224)
        mask, why = foreground_mask(framed)
        if why is not None:
            continue
        shape, _ = kernel.compile_valid(program_from_deepcad(json.loads(ds.programs[item["id"]])))
        tess = kernel.tessellate(shape, *SILHOUETTE_DEFLECTION)
        items.append((tess.vertices, tess.triangles, camera_search.Target.from_mask(mask)))
    settings = [int(s) for s in args.starts.split(",")]
    got = {s: {"iou": [], "seconds": []} for s in settings}
    for vertices, triangles, target in items:
        for s in settings:
            t0 = time.perf_counter()
            views = camera_search.coarse_views(vertices, triangles, target, s)
            refined = [camera_search.refine(vertices, triangles, target, v) for v in views]
            best = max(refined, key=lambda r: r[1])[0]
            sil = camera_search.silhouettes(vertices, triangles, [best], camera_search.SIZE)[0]
            got[s]["seconds"].append(time.perf_counter() - t0)
            got[s]["iou"].append(float(camera_search.iou(sil, target.mask)))
    out = {"command": "python benchmarks/bench_camera_search.py " + " ".join(argv or sys.argv[1:]),
           "parts": len(items), "default_starts": camera_search.STARTS, "by_starts": {}}
    for s, v in got.items():
        sec = np.array(v["seconds"])
        out["by_starts"][str(s)] = {"iou_median": round(float(np.median(v["iou"])), 4),
                                    "iou_mean": round(float(np.mean(v["iou"])), 4),
                                    "seconds_median": round(float(np.median(sec)), 4),
                                    "seconds_p90": round(float(np.percentile(sec, 90)), 4),
                                    "four_candidates_s_median": round(4 * float(np.median(sec)), 3)}
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
