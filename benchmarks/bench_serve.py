"""Serving benchmark on a trained run (default runs/demo, after `make demo`):

1. requests/s and p50/p99 latency at concurrency 1, 4 and 16, with batching on (the
   config's batch sizes) and off (batch size 1 in PredictClouds and Sampler), in one
   process on one machine, so the two are compared as a ratio;
2. the warm latency of one request with 4 candidates (median of --repeats), with the fit
   of the 2 best (the default) and without (fit=false), alternating;
3. the Chamfer cost of fewer sampler steps on held-out renders (in-process, no server):
   the mean Chamfer distance of the best candidate to the ground-truth cloud at 100, 50,
   20 and 10 steps, and the fewest steps within 5% of 100.

    python benchmarks/bench_serve.py [--run runs/demo] [--data RUN/data] [--requests 32] [--skip-steps]
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import requests
from PIL import Image

from img2cadseq.data.datasets import ImagePointDataset
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.pipeline.candidates import ranking_points
from img2cadseq.pipeline.inputs import load_image
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.ray_session import free_port
from img2cadseq.runs.layout import portable_name
from serve.settings import read_config


def heldout_renders(data: Path, n: int) -> list[tuple[str, bytes, np.ndarray]]:
    """(id/view, PNG bytes, ground-truth points) of up to n held-out renders: every view
    of the test models, then of the val models (a small demo run holds out only a few)."""

    out = []
    for split in ("test", "val"):
        for view in range(4):
            try:
                ds = ImagePointDataset(data, split, view=view)
            except (ValueError, FileNotFoundError):
                continue
            for i in range(len(ds)):
                try:
                    item = ds[i]
                except IndexError:  # a model without this view
                    continue
                buf = io.BytesIO()
                img = (item["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                Image.fromarray(img).save(buf, "PNG")
                out.append((f"{item['id']}/view{view}", buf.getvalue(), item["points"].numpy()))
    ids = sorted({r[0].split("/")[0] for r in out})
    print(f"{len(out)} held-out renders of {len(ids)} models", flush=True)
    return out[::max(1, len(out) // n)][:n]


def load(url: str, images: list[bytes], concurrency: int, n_requests: int, candidates: int) -> dict:

    def one(i):
        t0 = time.perf_counter()
        r = requests.post(f"{url}/v1/reconstruct", files={"file": ("in.png", images[i % len(images)])},
                          data={"candidates": str(candidates), "seed": str(i)}, timeout=600)
        return time.perf_counter() - t0, r.status_code

    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(concurrency) as pool:
        results = list(pool.map(one, range(n_requests)))
    wall = time.perf_counter() - t0
    lat = sorted(t for t, _ in results)
    return {"concurrency": concurrency, "requests": n_requests, "errors": sum(s != 200 for _, s in results),
            "requests_per_s": round(n_requests / wall, 3), "p50_s": round(float(np.percentile(lat, 50)), 3),
            "p99_s": round(float(np.percentile(lat, 99)), 3)}


def serving(run: Path, images: list[bytes], n_requests: int, repeats: int, candidates: int,
            skip_load: bool = False) -> dict:
    import ray  # Ray: loaded only where it is needed
    from ray import serve  # Ray: loaded only where it is needed

    from serve.app import build_app  # Ray: loaded only where it is needed
    # a free port for Ray's own HTTP head, never a `ray start` cluster's 8265
    ray.init(address="local", num_cpus=2, include_dashboard=False, dashboard_port=free_port(), log_to_driver=False)
    port = free_port(18000, 18999)
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    url = f"http://127.0.0.1:{port}"
    base = read_config()[1]["args"]
    out = {"candidates": candidates, "steps": base["sampler"]["steps"]}
    try:
        for mode in ("batched",) if skip_load else ("batched", "unbatched"):
            args = json.loads(json.dumps(base))
            args["run"] = str(run)
            args["limits"]["max_inflight"] = 64
            if mode == "unbatched":
                for name in ("PredictClouds", "Sampler"):
                    args["deployments"][name]["max_batch_size"] = 1
            serve.run(build_app(args), name="img2cadseq", route_prefix="/")
            load(url, images, 4, 8, candidates)  # warm up every replica
            if not skip_load:
                out[mode] = [load(url, images, c, n_requests if c > 1 else max(8, n_requests // 4), candidates)
                             for c in (1, 4, 16)]
                print(mode, json.dumps(out[mode]), flush=True)
            if mode == "batched":
                lat, stages = {"true": [], "false": []}, {"true": [], "false": []}
                for i in range(repeats):
                    for fit in ("true", "false"):
                        t0 = time.perf_counter()
                        r = requests.post(f"{url}/v1/reconstruct", files={"file": ("in.png", images[i % len(images)])},
                                          data={"candidates": "4", "seed": str(i), "fit": fit}, timeout=600)
                        assert r.status_code == 200, r.text
                        lat[fit].append(time.perf_counter() - t0)
                        stages[fit].append(r.json()["timings"])
                for fit, key in (("true", "warm_single_4_candidates"), ("false", "warm_single_4_candidates_no_fit")):
                    # the server's own clock per stage (`timings` of each reply), median over the repeats
                    per_stage = {name: round(statistics.median(t.get(name, 0.0) for t in stages[fit]), 3)
                                 for name in dict.fromkeys(n for t in stages[fit] for n in t)}
                    out[key] = {"median_s": round(statistics.median(lat[fit]), 3), "min_s": round(min(lat[fit]), 3),
                                "repeats": repeats, "stages_median_s": per_stage}
                    print(key, out[key], flush=True)
                out["fit_over_no_fit"] = round(out["warm_single_4_candidates"]["median_s"] /
                                               out["warm_single_4_candidates_no_fit"]["median_s"], 2)
        if not skip_load:
            b16, u16 = out["batched"][-1]["requests_per_s"], out["unbatched"][-1]["requests_per_s"]
            out["batched_over_unbatched_at_16"] = round(b16 / u16, 2)
    finally:
        serve.shutdown()
        ray.shutdown()
    return out


def steps_sweep(run: Path, renders: list, candidates: int, steps_list=(100, 50, 20, 10)) -> dict:
    # the generator's Chamfer at each step count, as measured before snapping
    rec = Reconstructor(run, snap=False, fit=False, retrieved=0)
    out = {"models": len(renders), "candidates": candidates, "by_steps": {}}
    with tempfile.TemporaryDirectory() as tmp:
        images = []
        for k, (_, png, _) in enumerate(renders):
            path = Path(tmp) / f"{k}.png"
            path.write_bytes(png)
            images.append(load_image(path))
    for steps in steps_list:
        rec.options.steps = steps
        cds, t0 = [], time.perf_counter()
        for i, ((_, _, gt), image) in enumerate(zip(renders, images)):
            best = rec.reconstruct_image(image, candidates, seed=i).best
            if best is None:
                cds.append(None)
                continue
            pts = ranking_points(best.shape, 4096, np.random.default_rng(i))
            cds.append(float(chamfer_distance(pts, gt, squared=False)))
        scored = [c for c in cds if c is not None]
        out["by_steps"][steps] = {"mean_cd": round(float(np.mean(scored)), 5) if scored else None,
                                  "median_cd": round(float(np.median(scored)), 5) if scored else None,
                                  "scored": len(scored), "seconds_per_image": round((time.perf_counter() - t0) / len(renders), 3)}
        print(f"steps {steps}: {out['by_steps'][steps]}", flush=True)
    ref = out["by_steps"][max(steps_list)]["mean_cd"]
    ok = [s for s in steps_list if out["by_steps"][s]["mean_cd"] is not None and ref is not None
          and out["by_steps"][s]["mean_cd"] <= 1.05 * ref]
    out["fewest_steps_within_5pct_of_100"] = min(ok) if ok else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="runs/demo")
    ap.add_argument("--data", help="prepared data with the held-out renders (default RUN/data)")
    ap.add_argument("--requests", type=int, default=32, help="requests per load level (concurrency 4 and 16)")
    ap.add_argument("--repeats", type=int, default=10, help="sequential requests for the warm latency")
    ap.add_argument("--candidates", type=int, default=4)
    ap.add_argument("--heldout", type=int, default=32, help="held-out renders for the steps sweep")
    ap.add_argument("--skip-serving", action="store_true")
    ap.add_argument("--skip-steps", action="store_true")
    ap.add_argument("--skip-load", action="store_true", help="only the warm single-request latency")
    ap.add_argument("-o", "--output", help="write the figures as JSON here")
    args = ap.parse_args()
    run = Path(args.run).resolve()
    if not (run / "diffusion" / "model.pt").is_file():
        print(f"bench_serve: error: {run} is not a trained run (make demo)", file=sys.stderr)
        return 2
    renders = heldout_renders(Path(args.data) if args.data else run / "data", args.heldout)
    figures = {"run": portable_name(run)}
    if not args.skip_steps:
        figures["steps"] = steps_sweep(run, renders, args.candidates)
    if not args.skip_serving:
        figures["serving"] = serving(run, [png for _, png, _ in renders], args.requests, args.repeats, args.candidates,
                                     args.skip_load)
    print(json.dumps(figures, indent=1))
    if args.output:
        Path(args.output).write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
