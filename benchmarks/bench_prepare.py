"""Prepare-job throughput (models/s): the same per-model function four ways, in one run.

    python benchmarks/bench_prepare.py [--n 192] [--shard-size 8] [--repeat R]
        [--modes loop,pool,ray1,ray2,actors1,actors2] [--json FILE]

Every mode runs `data.shard_work.build_shard` (one `try_build_record` per item, one parquet
shard) over the same plan (`--source synth`, `--n` parts, `--seed`), each into its own
fresh folder under /tmp (deleted at the end):

- loop:  this process, shards one after another, one `MeshRenderer`;
- pool:  `multiprocessing` spawn Pool(2), one renderer per worker (initializer),
         `imap_unordered(chunksize=1)`;
- ray1 / ray2: `prepare(cfg)` with workers = num_cpus = 1 / 2 (other resources at their
         defaults: the Ray Data executor); actors1 / actors2 the same with
         `resources.executor = "actors"` (plain Ray actors fed by `ray.wait`); all inside a private Ray instance that this script starts before the
         clock (`ray.init(address="local", ..., log_to_driver=False)`: the actors' VTK
         warnings at shutdown would flood the output) and shuts down after.

Wall seconds run from just before the plan is made to the mtime of the last shard's
`.done.json`. They include worker start-up (spawn, imports, renderer, first frame) but
not `ray.init`. The loop runs in this process, which has already imported the package
(~2 s of cadquery); its renderer and first frame are counted.

Steady state: the window in which all W workers are busy, from the W-th `.done.json`
mtime (each worker has about finished its first shard: start-up is behind it) to the
W-th last (after it the pool drains with nothing left to hand out); steady models/s is
the models of the markers inside it over its length. Shards in flight at either end
are alike, so they cancel on average; every gap between shards (scheduling, the driver
loop) still counts, which is what Ray could add. `start` is the first marker's mtime
minus its build seconds (the first shard's start) after the clock started; `util` is
the shards' build seconds summed over W x wall (below 1: idle workers).

Where the time goes: the markers' `timing_ms` summed, in ms per model, beside the
one-core floors of perf-notes.md (a 3-extrude part; the synth parts vary in size).

Takes a few minutes at the defaults. Run it on an idle machine: Ray starts its workers
at nice 15, so any other load slows the Ray modes far more than loop and pool, and
compare runs of the same `--n` only (the parts differ in size).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shutil
import sys
import tempfile
import time
from pathlib import Path

from img2cadseq.config import PrepareConfig
from img2cadseq.data.plan import make_plan
from img2cadseq.data.prepare import prepare
from img2cadseq.data.shard_work import SHARD_DIR, build_shard

MODES = ("loop", "pool", "ray1", "ray2", "actors1", "actors2")
STEPS = ("load", "compile", "tessellate", "sample", "encode", "render")
FLOORS = {"compile": 21, "tessellate": 90, "sample": 1.5, "render": 4 * 3.7, "total": 130}
TARGETS = (("ray1", "loop", 0.85), ("ray2", "pool", 0.90), ("actors1", "loop", 0.85), ("actors2", "pool", 0.90),
           ("pool", "loop", None))

_renderer = None  # one per pool worker


def _init_worker(image_size: int) -> None:
    global _renderer
    from img2cadseq.geometry.render import MeshRenderer  # VTK: loaded only where it is needed
    _renderer = MeshRenderer(image_size)


def _pool_shard(args) -> int:
    k, items, cfg, out = args
    return len(build_shard(k, items, cfg, out, _renderer)["ids"])


def run_loop(cfg: PrepareConfig, out: Path) -> None:
    from img2cadseq.geometry.render import MeshRenderer  # VTK: loaded only where it is needed
    plan = make_plan(cfg, out)
    renderer = MeshRenderer(cfg.record.image_size)
    for k, items in enumerate(plan["shards"]):
        build_shard(k, items, cfg.record, out, renderer)


def run_pool(cfg: PrepareConfig, out: Path) -> None:
    plan = make_plan(cfg, out)
    jobs = [(k, items, cfg.record, out) for k, items in enumerate(plan["shards"])]
    with mp.get_context("spawn").Pool(2, _init_worker, (cfg.record.image_size,)) as pool:
        for _ in pool.imap_unordered(_pool_shard, jobs, chunksize=1):
            pass


def run_ray(cfg: PrepareConfig, out: Path) -> None:
    prepare(cfg, log=lambda msg: None)


def measure(mode: str, args, root: Path) -> dict:
    import ray  # Ray: loaded only where it is needed
    workers = 1 if mode in ("loop", "ray1", "actors1") else 2
    out = root / mode
    out.mkdir()
    cfg = PrepareConfig(source="synth", synth_n=args.n, synth_seed=args.seed, shard_size=args.shard_size,
                        output=str(out))
    cfg.resources.workers = cfg.resources.num_cpus = workers
    if mode.startswith("actors"):
        cfg.resources.executor = "actors"
    print(f"{mode}: {args.n} models, {workers} worker(s) ...", file=sys.stderr, flush=True)
    if ray.is_initialized():
        ray.shutdown()
    if mode.startswith(("ray", "actors")):
        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        t0 = time.time()
        {"loop": run_loop, "pool": run_pool}.get(mode, run_ray)(cfg, out)
        call_s = time.time() - t0
    finally:
        if ray.is_initialized():
            ray.shutdown()
    files = sorted((out / SHARD_DIR).glob("*.done.json"), key=lambda p: p.stat().st_mtime)
    markers = [json.loads(p.read_text()) for p in files]
    ends = [p.stat().st_mtime for p in files]
    sizes = [len(m["ids"]) + len(m["errors"]) for m in markers]
    wall = ends[-1] - t0
    a, b = min(workers, len(files)) - 1, max(len(files) - workers, workers - 1)
    steady = sum(sizes[a + 1:b + 1]) / (ends[b] - ends[a]) if b > a else float("nan")
    timing = {s: sum(m["timing_ms"].get(s, 0.0) for m in markers) for s in STEPS}
    n, ok = sum(sizes), sum(len(m["ids"]) for m in markers)
    return {"workers": workers, "models": n, "records": ok, "shards": len(files), "seconds": wall,
            "call_seconds": call_s, "models_per_s": n / wall, "steady_models_per_s": steady,
            "start_seconds": ends[0] - markers[0]["seconds"] - t0,
            "util": sum(m["seconds"] for m in markers) / (workers * wall),
            "ms_per_model": {s: v / max(ok, 1) for s, v in timing.items()}}


def report(res: dict) -> dict:
    print(f"\n{'mode':7} {'models':>6} {'failed':>6} {'seconds':>8} {'models/s':>9} {'steady/s':>9} {'start':>6} {'util':>5}")
    for mode, r in res.items():
        print(f"{mode:7} {r['models']:6d} {r['models'] - r['records']:6d} {r['seconds']:8.2f} "
              f"{r['models_per_s']:9.2f} {r['steady_models_per_s']:9.2f} {r['start_seconds']:6.2f} {r['util']:5.2f}")
    ratios = {}
    print()
    for a, b, target in TARGETS:
        if a in res and b in res:
            wall = res[a]["models_per_s"] / res[b]["models_per_s"]
            steady = res[a]["steady_models_per_s"] / res[b]["steady_models_per_s"]
            ratios[f"{a}/{b}"] = {"wall": wall, "steady": steady, "target": target}
            verdict = "" if target is None else (f"  target >= {target:.2f}: wall {'ok' if wall >= target else 'BELOW'}, "
                                                 f"steady {'ok' if steady >= target else 'BELOW'}")
            print(f"{a + ' / ' + b:12} wall {wall:5.2f}x  steady {steady:5.2f}x{verdict}")
    print(f"\nms per model (share){'':2}" + "".join(f"{m:>14}" for m in res) + f"{'floor':>8}")
    for step in (*STEPS, "total"):
        cells = ""
        for r in res.values():
            ms = r["ms_per_model"]
            v, tot = (sum(ms.values()) if step == "total" else ms[step]), sum(ms.values())
            cells += f"{v:8.1f} ({100 * v / tot:3.0f}%)" if tot else f"{'-':>14}"
        floor = FLOORS.get(step)
        print(f"  {step:20}" + cells + (f"{floor:8.1f}" if floor else f"{'-':>8}"))
    print("  (floors: one core, a 3-extrude part, tessellate = mesh 78 + copy 12, render = 4 x 3.7; "
          "the sample floor is trimesh's bare sampling, without normals, face ids or sharp-edge distances)")
    return ratios


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=192, help="synth parts")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shard-size", type=int, default=8, help="models per shard")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {','.join(MODES)}")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds of all modes, interleaved; each mode's median round is reported")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if bad := sorted(set(modes) - set(MODES)):
        ap.error(f"unknown mode(s) {', '.join(bad)}; choose from {', '.join(MODES)}")
    root = Path(tempfile.mkdtemp(prefix="bench_prepare-", dir="/tmp"))
    rounds: dict[str, list] = {m: [] for m in modes}
    try:
        for r in range(max(1, args.repeat)):
            (root / f"round{r}").mkdir()
            for m in modes:
                rounds[m].append(measure(m, args, root / f"round{r}"))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    # the machine's speed drifts between runs: interleaved rounds and medians damp it
    results = {m: sorted(runs, key=lambda x: x["models_per_s"])[len(runs) // 2] for m, runs in rounds.items()}
    if args.repeat > 1:
        for m, runs in rounds.items():
            print(f"{m}: models/s per round " + ", ".join(f"{x['models_per_s']:.2f}" for x in runs), file=sys.stderr)
    ratios = report(results)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "modes": results, "rounds": rounds,
                                               "ratios": ratios}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
