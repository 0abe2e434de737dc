"""Image -> points: inference milliseconds per image, split into framing, network and
resampling, for each run's image -> points model; and the minutes its training stages took.

    python benchmarks/bench_image2points.py --run runs/dense1500 [--run img2cadseq/pretrained/cpu ...]
        [--data RUN/data] [--n 50] [--threads 1] [--json FILE]

Each model predicts the view-0 render of the first `--n` held-out models (val + test) of
the data folder, one image at a time after two warm-up calls, at `--threads` torch
threads (the server's image stage runs at one). All models run in this one process on
the same images, so their figures compare as ratios. Training minutes come from the
stage folders' metrics.json (train_seconds: the Ray Train fit, without the held-out
Chamfer before and after).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from img2cadseq.data.datasets import ImagePointDataset
from img2cadseq.models.image2points import image_batch, maps_to_points, prepare_image
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.stages import load_image2points


def heldout_renders(data: Path, n: int) -> list[np.ndarray]:
    ds = ImagePointDataset(data)
    splits = {m: s for shard in ds.manifest["shards"] for m, s in zip(shard["ids"], shard["splits"])}
    rows = [i for i, m in enumerate(ds.ids) if splits[m] in ("val", "test")][:n]
    return [np.asarray(ds.row(i)["images"][0]) for i in rows]


@torch.no_grad()
def time_model(model, images: list[np.ndarray]) -> dict:
    """Median milliseconds per image: framing (or resizing), the network, the resampling."""
    frame, net, resample = [], [], []
    for k, image in enumerate([images[0], images[0], *images]):
        t0 = time.perf_counter()
        prepared, _ = prepare_image(model.cfg, image)
        x = image_batch([prepared], "cpu")
        t1 = time.perf_counter()
        if model.dense:
            maps = model(x, maps=True)
            t2 = time.perf_counter()
            maps_to_points(maps, model.cfg.n_points)
        else:
            model(x)
            t2 = time.perf_counter()
        t3 = time.perf_counter()
        if k >= 2:  # after two warm-up calls
            frame.append(t1 - t0)
            net.append(t2 - t1)
            resample.append(t3 - t2)
    med = lambda xs: round(1e3 * float(np.median(xs)), 2)  # noqa: E731
    total = [a + b + c for a, b, c in zip(frame, net, resample)]
    return {"decoder": model.cfg.decoder, "framing": model.cfg.framing, "frame_ms": med(frame), "network_ms": med(net),
            "resample_ms": med(resample), "total_ms": med(total), "images": len(total)}


def training_minutes(run: Path) -> dict:
    out = {}
    for mode in ("base", "lora"):
        path = RunLayout(run).image2points(mode) / "metrics.json"
        if path.is_file():
            m = json.loads(path.read_text())
            out[mode] = {"minutes": round(m["train_seconds"] / 60, 1), "steps": m["steps"],
                         "val_chamfer": m.get("val_chamfer")}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="a run folder (repeat to compare)")
    ap.add_argument("--data", help="prepared data with renders (default: the first run's data/)")
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    data = Path(args.data or Path(args.run[0]) / "data")
    images = heldout_renders(data, args.n)
    results = {}
    for run in args.run:
        model = load_image2points(run, "cpu")
        results[run] = {**time_model(model, images), "training": training_minutes(Path(run))}
        print(f"{run}: {json.dumps(results[run])}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
