"""Time per 1,000 shapes of the evaluation metrics, on generated parts.

    python benchmarks/bench_metrics.py [--shapes 20] [--json]

Measured in one run, single process: sampling 10,000 surface points per shape (compile
+ tessellate + sample), the image-conditioned metrics of a (prediction, truth) pair at
10,000 points, and the pairwise Chamfer matrix of the unconditional metrics at 2,000
points (per 1,000 x 1,000 pairs, extrapolated from an n x n block).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from img2cadseq.synth.families import generate_part


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    from img2cadseq.eval import metrics  # OCC: loaded only where it is needed
    shapes = [kernel.compile_program(generate_part(i, 0)) for i in range(args.shapes)]
    t0 = time.perf_counter()
    dense = [metrics.labelled_surface_points(s, metrics.IMAGE_POINTS, seed=i) for i, s in enumerate(shapes)]
    t_sample = (time.perf_counter() - t0) / len(shapes)
    t0 = time.perf_counter()
    for a, b in zip(shapes[:-1], shapes[1:]):
        metrics.reconstruction_metrics(a, b)
    t_pair = (time.perf_counter() - t0) / (len(shapes) - 1)
    sparse = [metrics.fit_unit_cube(d.points[:metrics.UNCONDITIONAL_POINTS]) for d in dense]
    t0 = time.perf_counter()
    metrics.pairwise_chamfer(sparse, sparse)
    t_cd = (time.perf_counter() - t0) / len(sparse) ** 2
    result = {"shapes": len(shapes),
              "sample_10k_points_s_per_1000_shapes": round(1000 * t_sample, 1),
              "image_metrics_s_per_1000_pairs": round(1000 * t_pair, 1),
              "pairwise_chamfer_2k_s_per_1000x1000": round(1e6 * t_cd, 1)}
    print(json.dumps(result) if args.json else "\n".join(f"{k}: {v}" for k, v in result.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
