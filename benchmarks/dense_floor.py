"""The dense representation's floor: each held-out model's view-0 ray layers themselves
(framed, at the decoder's grid) taken as the predicted cloud, farthest-point resampled to
the model's n_points: their Chamfer x10^2 to the ground truth and the z_P retrieval they
give among the held-out models, with a run's alignment model. What a dense model that
reached its targets would score.

    python benchmarks/dense_floor.py --run RUN [--data RUN/data] [--models 150] [--grid 64] [--size 128] [--points 1024]

The held-out models are chosen as `jobs/diagnose.py --split heldout --max-models` does
(spread over val + test of RUN/tokens).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from img2cadseq.data.datasets import DenseViewDataset
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.models.alignment import embed_cloud, load_alignment
from img2cadseq.models.point_ops import farthest_point_sample
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.stages import load_tokens


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a run with align/model.pt and tokens/tokens.npz")
    ap.add_argument("--data", help="prepared data with ray layers (default RUN/data)")
    ap.add_argument("--models", type=int, default=150)
    ap.add_argument("--grid", type=int, default=64, help="the decoder's grid (cpu profile: 64)")
    ap.add_argument("--size", type=int, default=128, help="the model's input size (cpu profile: 128)")
    ap.add_argument("--points", type=int, default=1024, help="n_points (cpu profile: 1024)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = Path(args.run)
    align, _ = load_alignment(RunLayout(run).align_model)
    arrays, _ = load_tokens(run)
    ids = [m for m, s in zip(arrays["ids"].tolist(), arrays["splits"].tolist()) if s in ("val", "test")]
    ids = ids[::max(1, len(ids) // args.models)][:args.models]
    ds = DenseViewDataset(args.data or run / "data", None, args.size, args.grid, view=0)
    index = {m: i for i, m in enumerate(ds.ids)}
    cds, truth, floor = [], [], []
    with torch.no_grad():
        for k, m in enumerate(ids):
            r = ds[index[m]]
            layers = r["targets"][:, r["hit"]].reshape(1, -1, 3)
            keep = farthest_point_sample(layers, torch.ones(layers.shape[:2], dtype=torch.bool), args.points)[0]
            cloud = layers[0, keep]
            cds.append(chamfer_distance(cloud.numpy(), r["points"].numpy(), squared=False))
            truth.append(embed_cloud(align, r["points"][None], torch.Generator().manual_seed(k))[0])
            floor.append(embed_cloud(align, cloud[None], torch.Generator().manual_seed(k + 10 ** 6))[0])
    keys = torch.nn.functional.normalize(torch.stack(truth), dim=1)
    query = torch.nn.functional.normalize(torch.stack(floor), dim=1)
    hit = (-(query @ keys.T)).argsort(1) == torch.arange(len(ids))[:, None]
    print(json.dumps({"models": len(ids), "cd_x100": round(100 * float(np.mean(cds)), 2),
                      "top1": round(hit[:, :1].any(1).float().mean().item(), 3),
                      "top5": round(hit[:, :5].any(1).float().mean().item(), 3)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
