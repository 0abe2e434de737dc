"""Time and effect of fitting the best candidates (pipeline.fit_candidate), per part:

    python benchmarks/bench_fit.py [--run RUN] [--n 20] [--candidates 8] [--fit 2] [--steps 10] [--out bench.json]

Parts never seen in training (the generator's families with seed 999; the shipped model
trained on seed 0) are sampled as clouds of 4,096 surface points in mm and reconstructed
as `reconstruct --points` does; the K best candidates are then fitted as `reconstruct`
fits them, in the isolated child with its time limit. Prints, in one run: the sampling
(and compile and rank) seconds and the fit seconds per part (mean, max) and their ratio,
and the best candidate's Chamfer to the cloud before and after the fit.
"""
import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from img2cadseq.cad import kernel  # noqa: E402
from img2cadseq.cad.synth import generate_part  # noqa: E402
from img2cadseq.pipeline import Reconstructor  # noqa: E402
from img2cadseq.runs import resolve_run  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--fit", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=999)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    rec = Reconstructor(resolve_run(args.run), steps=args.steps, image2points=False)
    rows = []
    for i in range(args.n):
        shape, _ = kernel.compile_valid(generate_part(i, seed=args.seed))
        cloud = kernel.surface_samples(shape, 4096, np.random.default_rng(i)) * 1000.0
        t0 = time.perf_counter()
        result = rec.reconstruct_points(cloud, args.candidates, i)
        t1 = time.perf_counter()
        before = result.best.chamfer if result.best else None
        ranked = rec.sampler.fit_ranked(result.candidates, result.coarse_points, i, mm_per_unit=1.0 / result.scale,
                                        k=args.fit)
        t2 = time.perf_counter()
        after = ranked[0].chamfer if ranked and ranked[0].valid else None
        rows.append({"part": i, "sample_s": t1 - t0, "fit_s": t2 - t1, "chamfer_before": before, "chamfer_after": after,
                     "fitted": sum(bool(c.fit and c.fit["applied"]) for c in ranked),
                     "reverted": [c.fit["reverted"] for c in ranked if c.fit and c.fit["reverted"]]})
        print(f"part {i}: sample {t1 - t0:.2f} s, fit {t2 - t1:.2f} s, chamfer {before} -> {after}", flush=True)
    fit_s = np.array([r["fit_s"] for r in rows])
    sample_s = np.array([r["sample_s"] for r in rows])
    pairs = [(r["chamfer_before"], r["chamfer_after"]) for r in rows if r["chamfer_before"] is not None]
    summary = {"parts": len(rows), "fit_s_mean": float(fit_s.mean()), "fit_s_max": float(fit_s.max()),
               "sample_s_mean": float(sample_s.mean()), "fit_over_sample": float(fit_s.mean() / sample_s.mean()),
               "chamfer_before_mean": float(np.mean([b for b, _ in pairs])) if pairs else None,
               "chamfer_after_mean": float(np.mean([a for _, a in pairs])) if pairs else None,
               "candidates": args.candidates, "fit": args.fit, "steps": args.steps}
    print(json.dumps(summary, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
