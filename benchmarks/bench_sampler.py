"""The sampler's draw: the two-step draw (unmask or not, then a token only where a position
unmasks: `AbsorbingSchedule.draw_masked`) against the Gumbel-max draw over all K + 1
posterior classes it replaced, timed alternately in one process on the same model.

    python benchmarks/bench_sampler.py [--run RUN] [--candidates 4] [--steps 10] [--truncation 0.8]
        [--repeats 10] [--threads 2] [-o OUT.json]

RUN defaults to the shipped model, the truncation to the product's. Each repeat samples `--candidates` sequences for one
condition (a random z_P-sized row: the draw's cost does not depend on it) with each
draw in turn; reported: the median seconds of a whole `sample` call with each draw, their
ratio, and the median seconds of the draws alone (summed over the steps).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch

from img2cadseq.models.diffusion import LOG_ZERO, AbsorbingSchedule, _log, _uniform, load_diffusion
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.runs.layout import SHIPPED_RUN, RunLayout, portable_name


def gumbel_draw(schedule: AbsorbingSchedule, log_p_x0: torch.Tensor, t: int, s: int, generator=None) -> torch.Tensor:
    """The draw before 2026-12-25 (reference): Gumbel-max over the K + 1 posterior classes."""
    device = log_p_x0.device
    ab_t = schedule.alpha_bar(torch.tensor([t], device=device))
    ab_s = schedule.alpha_bar(torch.tensor([s], device=device))
    log_denom = _log(1.0 - ab_t)
    log_p_x0 = log_p_x0.float().clamp(min=LOG_ZERO)
    log_post = torch.cat([log_p_x0 + (_log(ab_s - ab_t) - log_denom),
                          (_log(1.0 - ab_s) - log_denom) + torch.logsumexp(log_p_x0, dim=-1, keepdim=True)],
                         dim=-1).clamp(min=LOG_ZERO)
    if s == 0:
        log_post[..., schedule.mask_id] = float("-inf")
    u = _uniform(log_post.shape, generator, device)
    return (log_post - torch.log(-torch.log(u.clamp(min=1e-20)))).argmax(-1)


class TimedDraw:
    """Wraps a draw function, summing its seconds."""

    def __init__(self, fn):
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.seconds += time.perf_counter() - t0
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default=SHIPPED_RUN)
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--truncation", type=float, default=ReconstructOptions().truncation)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("-o", "--output")
    args = ap.parse_args(argv)
    if not RunLayout(args.run).diffusion_model.is_file():
        print(f"error: {args.run}: no diffusion model", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    model, _ = load_diffusion(RunLayout(args.run).diffusion_model)
    schedule = model.schedule
    cond = torch.randn(1, model.cfg.cond_width, generator=torch.Generator().manual_seed(0))
    two_step = TimedDraw(schedule.draw_masked)
    draws = {"two_step": two_step, "gumbel": TimedDraw(lambda *a, **k: gumbel_draw(schedule, *a, **k))}
    seconds = {name: [] for name in draws}
    draw_seconds = {name: [] for name in draws}
    for i in range(args.repeats + 1):  # the first round warms up
        for name, draw in draws.items():
            schedule.draw_masked = draw
            draw.seconds = 0.0
            t0 = time.perf_counter()
            model.sample(args.candidates, cond=cond.expand(args.candidates, -1), steps=args.steps,
                         truncation=args.truncation,
                         generator=torch.Generator().manual_seed(i))
            if i:
                seconds[name].append(time.perf_counter() - t0)
                draw_seconds[name].append(draw.seconds)
    schedule.draw_masked = two_step.fn
    out = {"run": portable_name(args.run), "candidates": args.candidates, "steps": args.steps,
           "truncation": args.truncation, "repeats": args.repeats,
           "threads": args.threads, "vocab_size": model.cfg.vocab_size, "seq_len": model.cfg.seq_len,
           **{f"{name}_sample_median_s": round(statistics.median(v), 4) for name, v in seconds.items()},
           **{f"{name}_draw_median_s": round(statistics.median(v), 4) for name, v in draw_seconds.items()}}
    out["sample_speedup"] = round(out["gumbel_sample_median_s"] / out["two_step_sample_median_s"], 3)
    out["draw_speedup"] = round(out["gumbel_draw_median_s"] / out["two_step_draw_median_s"], 2)
    print(json.dumps(out, indent=1))
    if args.output:
        with open(args.output, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
