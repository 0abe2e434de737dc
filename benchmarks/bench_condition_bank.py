"""Condition-bank throughput (models/s): the former driver loop against the Ray Data actor
map, on the same models of a trained run, in one run.

    python benchmarks/bench_condition_bank.py --run RUN [--data RUN/data]
        [--n 300] [--draws 2] [--batch 16] [--modes loop,loop1,actors1,actors2]
        [--repeat R] [--json FILE]

The run needs align/model.pt and tokens/tokens.npz (and image2points/ for the view
embeddings). A scratch run under /tmp (deleted at the end) links those exports and keeps
the tokens of the first `--n` models of the data folder that have tokens, so every mode
embeds the same `--n` models x (draws + views) clouds; nothing is written to `--run`.

- loop:  the former `align_stage.build_condition_bank` (main before the actor map): this
         process, batches of `--batch` models through the networks, one generator
         walking the batches, torch's default threads (all cores);
- loop1: the same at one torch thread (the per-core figure);
- actors1 / actors2: `condition_bank.build_condition_bank` with 1 actor x 1 CPU / 2
         actors x 0.5 CPU (the 2-CPU default), one torch thread each, inside a private
         Ray instance (2 CPUs) started before the clock and shut down after.

Wall seconds cover the whole call: reading, actor start-up (each loads both models) and
the npz write, but not `ray.init`. The actor modes' banks are compared bit for bit (the
per-model seeds make them independent of the partitioning); the loop's draws differ from
theirs by design. Run it on an idle machine: Ray starts its workers at nice 15.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from img2cadseq.data.datasets import ImagePointDataset, PointDataset, image_tensor
from img2cadseq.models.alignment import embed_cloud, load_alignment
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.stages import load_image2points
from img2cadseq.train.condition_bank import BankRows, build_condition_bank
from img2cadseq.train.config import BankResources

MODES = ("loop", "loop1", "actors1", "actors2")
ACTORS = {"actors1": BankResources(workers=1, cpus_per_worker=1.0), "actors2": BankResources(workers=2, cpus_per_worker=0.5)}
RATIOS = (("actors1", "loop1"), ("actors2", "loop"), ("actors2", "actors1"), ("loop", "loop1"))


def scratch_run(run: Path, data: Path, n: int, root: Path) -> Path:
    """A run folder under `root` linking `run`'s exports, with the tokens of the first n
    models of `data` that have tokens."""
    src, out = RunLayout(run), RunLayout(root / "run")
    out.align.mkdir(parents=True)
    out.align_model.symlink_to(src.align_model.resolve())
    for mode in ("base", "lora"):
        if src.image2points(mode).is_dir():
            out.image2points(mode).symlink_to(src.image2points(mode).resolve(), target_is_directory=True)
    with np.load(src.tokens_npz) as t:
        have = set(t["ids"].tolist())
        keep = [m for m in BankRows(data, images=False).ids if m in have][:n]
        sel = np.isin(t["ids"], keep)
        out.tokens.mkdir(parents=True)
        np.savez(out.tokens_npz, **{k: t[k][sel] for k in t.files})
    return out.root


@torch.no_grad()
def driver_loop(run: Path, data: Path, draws: int, batch: int, seed: int = 0) -> np.ndarray:
    """The former driver implementation (main's align_stage.build_condition_bank), less its
    npz write: z (n, draws + views, D)."""
    paths = RunLayout(run)
    model, _ = load_alignment(paths.align_model)
    with np.load(paths.tokens_npz) as t:
        wanted = set(t["ids"].tolist())
    i2p = load_image2points(run, required=False)
    images = ImagePointDataset(data) if i2p is not None else None
    points = PointDataset(data)
    rows = [i for i, m in enumerate(points.ids) if m in wanted]
    n_views = 0
    if images is not None and rows:
        first_mask = images.row(rows[0])["view_mask"]
        n_views = int(first_mask.shape[0]) if first_mask.any() else 0
    gen = torch.Generator().manual_seed(seed)
    zs = []
    for a in range(0, len(rows), batch):
        chunk = rows[a:a + batch]
        views = [images.row(i) for i in chunk] if n_views else []
        clouds = torch.stack([torch.from_numpy(np.array(r["points"], np.float32)) for r in views] if views
                             else [points[i]["points"] for i in chunk])
        per_model = [embed_cloud(model, clouds, gen) for _ in range(draws)]
        for v in range(n_views):
            img = torch.stack([image_tensor(r["images"][v]) for r in views])
            z = embed_cloud(model, i2p(img), gen)
            mask = torch.tensor([bool(r["view_mask"][v]) for r in views])
            per_model.append(torch.where(mask[:, None], z, per_model[0]))
        zs.append(torch.stack(per_model, 1))
    return torch.cat(zs).numpy().astype(np.float32)


def measure(mode: str, run: Path, data: Path, args) -> tuple[dict, np.ndarray]:
    import ray  # Ray: loaded only where it is needed
    print(f"{mode}: {args.n} models ...", file=sys.stderr, flush=True)
    threads_before = torch.get_num_threads()
    if mode.startswith("actors"):
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    elif mode == "loop1":
        torch.set_num_threads(1)
    try:
        t0 = time.time()
        if mode.startswith("actors"):
            path = build_condition_bank(run, data, draws=args.draws, batch=args.batch, log=lambda *a: None,
                                        resources=ACTORS[mode])
            with np.load(path) as b:
                z = b["z"]
        else:
            z = driver_loop(run, data, args.draws, args.batch)
        wall = time.time() - t0
    finally:
        if ray.is_initialized():
            ray.shutdown()
        torch.set_num_threads(threads_before)
    res = ACTORS.get(mode)
    return {"models": len(z), "embeddings": int(z.shape[1]), "seconds": wall, "models_per_s": len(z) / wall,
            "actors": res.workers if res else 0, "threads": 1 if mode != "loop" else threads_before}, z


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a trained run (align/, tokens/, image2points/)")
    ap.add_argument("--data", help="its prepared data folder (default: RUN/data)")
    ap.add_argument("--n", type=int, default=300, help="models (the first with tokens)")
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16, help="models per network batch (loop) / per actor call")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated subset of {','.join(MODES)}")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of all modes, interleaved; medians reported")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if bad := sorted(set(modes) - set(MODES)):
        ap.error(f"unknown mode(s) {', '.join(bad)}; choose from {', '.join(MODES)}")
    run_src = Path(args.run).resolve()
    data = Path(args.data).resolve() if args.data else run_src / "data"
    root = Path(tempfile.mkdtemp(prefix="bench_bank-", dir="/tmp"))
    rounds: dict[str, list] = {m: [] for m in modes}
    banks: dict[str, np.ndarray] = {}
    try:
        run = scratch_run(run_src, data, args.n, root)
        for _ in range(max(1, args.repeat)):
            for m in modes:
                r, banks[m] = measure(m, run, data, args)
                rounds[m].append(r)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    results = {m: sorted(rs, key=lambda x: x["models_per_s"])[len(rs) // 2] for m, rs in rounds.items()}
    print(f"\n{'mode':8} {'models':>6} {'embeds':>6} {'actors':>6} {'threads':>7} {'seconds':>8} {'models/s':>9}")
    for m, r in results.items():
        print(f"{m:8} {r['models']:6d} {r['embeddings']:6d} {r['actors']:6d} {r['threads']:7d} {r['seconds']:8.2f} "
              f"{r['models_per_s']:9.2f}")
    ratios = {f"{a}/{b}": results[a]["models_per_s"] / results[b]["models_per_s"]
              for a, b in RATIOS if a in results and b in results}
    print()
    for k, v in ratios.items():
        print(f"{k:16} {v:5.2f}x")
    same = None
    if "actors1" in banks and "actors2" in banks:
        same = bool(np.array_equal(banks["actors1"], banks["actors2"]))
        print(f"\nactors1 and actors2 banks bit-identical: {same}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "modes": results, "rounds": rounds,
                                               "ratios": ratios, "actor_banks_identical": same}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
