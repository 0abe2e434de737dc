"""Time and effect of fitting the best candidates (candidates.fit_candidate), per part:

    python benchmarks/bench_fit.py [--run RUN] [--n 20] [--candidates 8] [--fit 2] [--steps 10] [--out bench.json]
    python benchmarks/bench_fit.py --methods [--n 8]     # gradient fit vs derivative-free search

Parts never seen in training (the generator's families with seed 999; the shipped model
trained on seed 0) are sampled as clouds of 4,096 surface points in mm and reconstructed
as `reconstruct --points` does; the K best candidates are then fitted as `reconstruct`
fits them, in the isolated child with its time limit. Prints, in one run: the sampling
(and compile and rank) seconds and the fit seconds per part (mean, max) and their ratio,
and the best candidate's Chamfer to the cloud before and after the fit.

--methods compares the two ways the fit could search, on generated parts whose every
distinct length was moved by 5% (+-0.01 of the part), equal values alike, fitted back to
the exact part's surface: `cad.fit.fit_program` (gradients through the attached samples)
and scipy's Powell search over the same shared variables, each evaluation compiling and
sampling the solid, given 3x the gradient fit's time. Prints each one's Chamfer to the
truth (the same 2,048-point stream for all, and the truth's own figure: the floor) and
seconds.
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from img2cadseq.cad import kernel
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.fit import SharedLengths, chamfer_loss, fit_program
from img2cadseq.cad.normalize import normalize
from img2cadseq.cad.snap_measure import perturb_consistently
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.runs.layout import resolve_run
from img2cadseq.synth.families import generate_part


def _powell(program, target, budget_s: float):
    """Derivative-free fit: Powell over the log-lengths, log-scale and shift, each
    evaluation a compiled solid sampled and scored; stops at the time budget."""

    lengths = SharedLengths(program)
    tree, target_t = cKDTree(target), torch.from_numpy(target)
    t0, best = time.perf_counter(), [np.inf, None]

    def objective(x):
        if time.perf_counter() - t0 > budget_s:
            raise TimeoutError
        theta = lengths.theta0 * np.exp(x[:lengths.size])
        prog = lengths.program_at(theta, float(np.exp(x[-4])), x[-3:])
        try:
            shape = kernel.compile_valid(prog)[0]
        except CADError:
            return 1e3
        pts = kernel.surface_samples(shape, 1024, np.random.default_rng(0))
        value = float(chamfer_loss(torch.from_numpy(pts), target_t, tree))
        if value < best[0]:
            best[:] = [value, prog]
        return value
    try:
        minimize(objective, np.zeros(lengths.size + 4), method="Powell", options={"xtol": 1e-3, "ftol": 1e-5})
    except TimeoutError:
        pass
    return best[1] or program, time.perf_counter() - t0


def compare_methods(n: int) -> dict:
    rows = []
    for i in range(n):
        truth = normalize(generate_part(i, seed=7))[0]
        shape = kernel.compile_valid(truth)[0]
        target = kernel.surface_samples(shape, 4000, np.random.default_rng(1))
        drawn = perturb_consistently(truth, lambda v, r: v * (1 + r.normal(0, 0.05)) + r.normal(0, 0.01), seed=i)
        try:
            drawn_shape = kernel.compile_valid(drawn)[0]
        except Exception:
            continue

        def cd(s):
            return float(chamfer_distance(kernel.surface_samples(s, 2048, np.random.default_rng(5)), target,
                                          squared=False))
        t0 = time.perf_counter()
        grad = fit_program(drawn, target).program
        grad_s = time.perf_counter() - t0
        powell, powell_s = _powell(drawn, target, 3.0 * grad_s)
        rows.append({"part": i, "floor": cd(shape), "drawn": cd(drawn_shape), "gradient": cd(kernel.compile_valid(grad)[0]),
                     "gradient_s": grad_s, "powell": cd(kernel.compile_valid(powell)[0]), "powell_s": powell_s})
        print(json.dumps({k: round(v, 4) for k, v in rows[-1].items()}), flush=True)
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "part"} | {"parts": len(rows)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--fit", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=999)
    ap.add_argument("--out")
    ap.add_argument("--methods", action="store_true", help="compare the gradient fit with derivative-free search")
    args = ap.parse_args(argv)
    if args.methods:
        summary = compare_methods(args.n)
        print(json.dumps(summary, indent=1))
        if args.out:
            Path(args.out).write_text(json.dumps(summary, indent=1))
        return 0
    rec = Reconstructor(resolve_run(args.run), steps=args.steps, image2points=False, fit=False, retrieved=0)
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
