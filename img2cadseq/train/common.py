"""What every training stage shares: the Ray Train launcher, checkpoints, the learning-rate
schedule, mixed precision and the per-run metrics file.

A stage folder (`<run>/<stage>/`) holds:
- `ray/`            Ray Train's storage (checkpoints; a rerun with the same folder resumes),
                    unless a storage root puts it elsewhere (`train_storage`);
- `metrics.csv`     one row per logged step (rank 0), for plotting;
- `events.jsonl`    starts, resumes and the end, one JSON object per line;
- `workers/`        each training worker of the current attempt: rank<N>.pid, and
                    rank<N>.json with its pid, host and Ray node id;
- `model.pt`        the exported model once training has finished.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
import posixpath
import socket
import tempfile
import time
from pathlib import Path

import pyarrow.fs
import torch

from img2cadseq.config import ConfigError
from img2cadseq.plainfile import load_plain
from img2cadseq.ray_session import ray_session


# a profile's warm-up is sized for its own step count; a run capped to fewer steps warms
# up over at most this share of them (300 steps under a 200-step warm-up spent two thirds
# of the run below the set learning rate)
MAX_WARMUP_SHARE = 0.1


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up to 1, then cosine decay to 0 at `total` steps; the warm-up is at
    most MAX_WARMUP_SHARE of `total` (at least one step)."""
    warmup = min(warmup, max(1, int(total * MAX_WARMUP_SHARE)))
    if step < warmup:
        return (step + 1) / max(1, warmup)
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast on CUDA; a no-op elsewhere (CPU training stays in float32)."""
    if enabled and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


class StageLog:
    """Rank 0's metrics.csv and events.jsonl of one stage folder."""

    def __init__(self, stage_dir: str | Path, enabled: bool = True):
        self.dir = Path(stage_dir)
        self.enabled = enabled
        self.csv_path = self.dir / "metrics.csv"

    def event(self, kind: str, **data) -> None:
        if self.enabled:
            with open(self.dir / "events.jsonl", "a") as f:
                f.write(json.dumps({"event": kind, "time": time.time(), **data}) + "\n")

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after `step` (they are recomputed after a resume)."""
        if not (self.enabled and self.csv_path.is_file()):
            return
        with open(self.csv_path) as f:
            rows = list(csv.DictReader(f))
        kept = [r for r in rows if int(r["step"]) <= step]
        if rows:
            self._write(list(rows[0]), kept, "w")

    def row(self, values: dict) -> None:
        if not self.enabled:
            return
        values = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in values.items()}
        if self.csv_path.is_file():
            with open(self.csv_path) as f:
                header = next(csv.reader(f), None)
            if header == list(values):
                self._write(header, [values], "a", header=False)
                return
            # a new column: rewrite with the union of the headers
            with open(self.csv_path) as f:
                rows = list(csv.DictReader(f))
            keys = list(dict.fromkeys([*(header or []), *values]))
            self._write(keys, rows + [values], "w")
        else:
            self._write(list(values), [values], "w")

    def _write(self, keys, rows, mode, header=True):
        with open(self.csv_path, mode, newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            if header:
                w.writeheader()
            w.writerows(rows)


def write_worker_pid(stage_dir: str | Path, rank: int) -> None:
    """workers/rank<N>.pid (the pid alone) and workers/rank<N>.json: pid, host and Ray node
    id of this attempt's worker of rank N (which machine a rank runs on, in a multi-node run)."""

    import ray  # Ray: loaded only where it is needed
    d = Path(stage_dir) / "workers"
    d.mkdir(parents=True, exist_ok=True)
    (d / f"rank{rank}.pid").write_text(str(os.getpid()))
    node = ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    info = {"rank": rank, "pid": os.getpid(), "host": socket.gethostname(), "node_id": node, "time": time.time()}
    tmp = d / f".rank{rank}.json.tmp"
    tmp.write_text(json.dumps(info))
    tmp.replace(d / f"rank{rank}.json")  # whole or absent: another process may be reading it


def report(metrics: dict, state: dict | None, rank: int) -> None:
    """ray.train.report on every worker (it is a barrier); rank 0 attaches `state` as a
    checkpoint (state.pt) when one is given."""
    import ray.train  # Ray: loaded only where it is needed
    if state is not None and rank == 0:
        with tempfile.TemporaryDirectory() as tmp:
            torch.save(state, os.path.join(tmp, "state.pt"))
            ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(tmp))
    else:
        ray.train.report(metrics)


def resume_state(log: "StageLog | None" = None) -> dict | None:
    """The state of the checkpoint Ray Train resumes from, or None on a fresh start.

    A latest checkpoint that does not load (truncated, corrupted, or holding a pickled
    object: loading is weights_only=True) is skipped for the newest older one kept beside
    it in the run's storage (CheckpointConfig keeps two); `log` records the skip.
    """
    import ray.train  # Ray: loaded only where it is needed
    ckpt = ray.train.get_checkpoint()
    if ckpt is None:
        return None
    return first_loadable_state([ckpt, *older_checkpoints(ckpt)], log)


def older_checkpoints(ckpt) -> list:
    """The checkpoint_* folders beside `ckpt` in its storage (local or remote), newest
    first; Ray Train names them by time, so names sort by age."""

    from ray.train import Checkpoint  # Ray: loaded only where it is needed
    parent, name = posixpath.split(ckpt.path.rstrip("/"))
    infos = ckpt.filesystem.get_file_info(pyarrow.fs.FileSelector(parent))
    older = sorted((i.path for i in infos if i.type == pyarrow.fs.FileType.Directory
                    and i.base_name.startswith("checkpoint_") and i.base_name < name), reverse=True)
    return [Checkpoint(path=p, filesystem=ckpt.filesystem) for p in older]


def first_loadable_state(checkpoints: list, log: "StageLog | None" = None) -> dict:
    """state.pt of the first of `checkpoints` that loads; each one skipped is logged."""
    skipped = []
    for ckpt in checkpoints:
        with ckpt.as_directory() as d:
            try:
                state = load_plain(os.path.join(d, "state.pt"))
            except ConfigError as e:
                skipped.append((os.path.basename(ckpt.path.rstrip("/")), str(e)))
                continue
        for name, reason in skipped:
            _say(log, "checkpoint_unreadable", checkpoint=name, reason=reason,
                 resumed_from=os.path.basename(ckpt.path.rstrip("/")))
        return state
    raise RuntimeError("no checkpoint of this run loads: " + "; ".join(f"{n}: {r}" for n, r in skipped))


def _say(log, kind: str, **data) -> None:
    print(f"{kind}: " + ", ".join(f"{k} {v}" for k, v in data.items()), flush=True)
    if log is not None:
        log.event(kind, **data)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def run_trainer(loop, loop_config: dict, stage_dir: Path, resources, name: str = "ray", callbacks=()):
    """Fit a TorchTrainer (DDP: gloo on CPU, NCCL on GPU) whose storage is `stage_dir/ray`.
    callbacks: Ray Train callbacks (a sweep's TuneReportCallback forwards every report).

    Returns the Ray Train Result; raises RuntimeError with the workers' error when the
    run failed after its restarts.
    """
    import ray  # Ray: loaded only where it is needed
    from ray.train import (  # Ray: loaded only where it is needed
        CheckpointConfig,
        FailureConfig,
        RunConfig,
        ScalingConfig,
    )
    from ray.train.torch import TorchTrainer  # Ray: loaded only where it is needed
    check_fits(ray.cluster_resources(), resources)
    stage_dir.mkdir(parents=True, exist_ok=True)
    trainer = TorchTrainer(
        loop, train_loop_config=loop_config,
        scaling_config=ScalingConfig(num_workers=resources.num_workers, use_gpu=resources.use_gpu,
                                     resources_per_worker={"CPU": resources.cpus_per_worker},
                                     placement_strategy=resources.placement_strategy),
        run_config=RunConfig(name=name, storage_path=train_storage(stage_dir, resources.storage_path),
                             checkpoint_config=CheckpointConfig(num_to_keep=2),
                             failure_config=FailureConfig(max_failures=resources.max_failures),
                             callbacks=list(callbacks)))
    result = trainer.fit()
    if result.error is not None:
        raise RuntimeError(f"training failed: {result.error}")
    return result


STORAGE_ENV = "IMG2CADSEQ_STORAGE"


def train_storage(stage_dir: Path, root: str = "") -> str:
    """Ray Train's storage_path for a stage: `<stage_dir>/ray`, or, with a storage root
    (`root`, else the IMG2CADSEQ_STORAGE variable: an s3:// or other pyarrow URI, or a
    path), `<root>/<run name>-<hash>/<stage>`. The hash of the stage folder's absolute
    path keeps two runs of one name apart (a shared name would silently resume the other
    run's checkpoints) and stays the same for a rerun, which then resumes.
    """
    stage_dir = Path(stage_dir).resolve()
    root = root or os.environ.get(STORAGE_ENV, "")
    if not root:
        return str(stage_dir / "ray")
    tag = hashlib.sha1(str(stage_dir).encode()).hexdigest()[:8]
    sub = f"{stage_dir.parent.name}-{tag}/{stage_dir.name}"
    if "://" in root:
        return f"{root.rstrip('/')}/{sub}"
    return str(Path(root).expanduser().resolve() / sub)


def fit_stage(loop, loop_config: dict, stage_dir: Path, resources, name: str = "ray",
              callbacks=()) -> tuple[dict, object]:
    """Run a stage's train loop in its own Ray session (dashboard on: Ray Train's State API
    wants it; inside a running one, such as a sweep's trial, in that one); returns (the last
    checkpoint's state, the Ray Train Result)."""
    with ray_session(dashboard=True):
        result = run_trainer(loop, loop_config, stage_dir, resources, name, callbacks)
    return result_state(result), result


def check_fits(cluster: dict, resources) -> None:
    """Refuse a worker group the cluster can never place (Ray would wait forever)."""
    need_cpu = resources.num_workers * resources.cpus_per_worker
    if need_cpu > cluster.get("CPU", 0) + 1e-9:
        raise ConfigError(f"{resources.num_workers} workers x {resources.cpus_per_worker} CPU need {need_cpu:g} CPUs; "
                          f"the Ray cluster has {cluster.get('CPU', 0):g} (lower --workers or --cpus-per-worker)")
    if resources.use_gpu and cluster.get("GPU", 0) < resources.num_workers:
        raise ConfigError(f"{resources.num_workers} GPU workers requested; the Ray cluster has "
                          f"{cluster.get('GPU', 0):g} GPUs (use --cpu or fewer --workers)")


def result_state(result) -> dict:
    """The state.pt of a Result's last checkpoint."""
    if result.checkpoint is None:
        raise RuntimeError("training finished without a checkpoint")
    with result.checkpoint.as_directory() as d:
        return load_plain(os.path.join(d, "state.pt"))


def worker_setup(config: dict) -> tuple[int, int, torch.device]:
    """(rank, world size, device) of this Ray Train worker; seeds torch per rank and
    records the worker's pid; threads follow the worker's CPU share."""
    import ray.train  # Ray: loaded only where it is needed
    import ray.train.torch  # Ray: loaded only where it is needed
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    torch.manual_seed(config["schedule"]["seed"] + 1000 * rank)
    torch.set_num_threads(max(1, int(config["resources"]["cpus_per_worker"])))
    write_worker_pid(config["stage_dir"], rank)
    return rank, world, ray.train.torch.get_device()


def accumulate_gradients(net, batches: list, loss_fn, device, amp: bool) -> tuple[dict, int]:
    """Forward and backward each of `batches` (one optimiser step's micro-batches) into the
    parameters' .grad; returns (the mean of each loss term over them, samples seen).

    Each loss is divided by the number of micro-batches, so the gradients add up to the
    mean over all their samples; under DDP only the last backward all-reduces (the others
    run under `no_sync`).
    """
    sums, seen, k = {}, 0, len(batches)
    for i, batch in enumerate(batches):
        local = i < k - 1 and hasattr(net, "no_sync")
        with net.no_sync() if local else contextlib.nullcontext():
            with autocast(device, amp):
                terms, n = loss_fn(batch)
            (terms["loss"] / k if k > 1 else terms["loss"]).backward()
        seen += n
        for name, v in terms.items():
            sums[name] = sums.get(name, 0.0) + v.detach()
    return {name: v / k for name, v in sums.items()}, seen


def optimise(net, opt, loader, *, step: int, epoch: int, total: int, sched: dict, device, amp: bool,
             loss_fn, log: StageLog, rank: int, world: int, checkpoint, after_step=None, tags: dict | None = None) -> int:
    """The step loop every stage shares; returns the last step.

    loss_fn(batch) -> (terms with a "loss" entry, samples in the batch); after_step(step)
    -> extra metrics (run after each optimiser step); checkpoint(step, epoch, last) ->
    the state to save. Warm-up + cosine learning rate, gradient clipping, a metrics row
    every log_every steps, a checkpoint (and a Ray Train report, a barrier) every
    checkpoint_every steps and at the end. An optimiser step takes sched["accumulate"]
    micro-batches (`accumulate_gradients`; they may span an epoch's end).
    """
    accumulate = max(1, int(sched.get("accumulate", 1)))
    t0, seen, pending = time.time(), 0, []
    while step < total:
        if hasattr(loader.sampler, "set_epoch"):
            loader.sampler.set_epoch(epoch)
        for batch in loader:
            pending.append(batch)
            if len(pending) < accumulate:
                continue
            for g in opt.param_groups:
                g["lr"] = sched["lr"] * lr_factor(step, sched["warmup_steps"], total)
            net.train()
            opt.zero_grad(set_to_none=True)
            terms, n = accumulate_gradients(net, pending, loss_fn, device, amp)
            pending = []
            torch.nn.utils.clip_grad_norm_(net.parameters(), sched["grad_clip"])
            opt.step()
            step += 1
            seen += n * world
            extra = after_step(step) if after_step else {}
            last = step >= total
            if step % sched["log_every"] == 0 or last or step % sched["checkpoint_every"] == 0:
                metrics = {**(tags or {}), "step": step, "epoch": epoch, "lr": opt.param_groups[0]["lr"],
                           **{k: float(v) for k, v in terms.items()}, **extra,
                           "samples_per_s": seen / max(1e-9, time.time() - t0)}
                log.row(metrics)
                if step % sched["checkpoint_every"] == 0 or last:
                    report(metrics, checkpoint(step, epoch, last), rank)
            if last:
                break
        epoch += 1
    return step


def fit_module(config: dict, module: torch.nn.Module, loader, loss_fn, *, rank: int, world: int, device,
               log: StageLog, extra_state=None, find_unused: bool = False, after_step=None) -> torch.nn.Module:
    """The body of a one-model stage's train loop: resume, DDP, AdamW over the trainable
    parameters, the shared step loop, checkpoints; returns the trained module (unwrapped).

    loss_fn(net, batch) -> (terms with a "loss" entry, samples in the batch), where net is
    the DDP-wrapped module (call it, not `module`, so gradients are synchronised);
    extra_state() -> more entries for the checkpoint; after_step(net, step, total) -> extra
    metrics for the step's row and report.
    """
    import ray.train.torch  # Ray: loaded only where it is needed
    sched = config["schedule"]
    total = loader_total_steps(loader, sched)
    state = resume_state(log)
    step, epoch = 0, 0
    if state is not None:
        module.load_state_dict(state["model"])
        step, epoch = state["step"], state["epoch"]
        log.truncate_after(step)
        log.event("resume", step=step, epoch=epoch, world_size=world)
    else:
        log.event("start", world_size=world, total_steps=total, device=str(device), global_batch=global_batch(sched, world))
    net = ray.train.torch.prepare_model(module, parallel_strategy_kwargs={"find_unused_parameters": find_unused})
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=sched["lr"], weight_decay=sched["weight_decay"])
    if state is not None:
        opt.load_state_dict(state["optimizer"])

    def checkpoint(step, epoch, last):
        return {"model": unwrap(net).state_dict(), "optimizer": opt.state_dict(), "step": step,
                "epoch": epoch + (1 if last else 0), **(extra_state() if extra_state else {})}

    step = optimise(net, opt, loader, step=step, epoch=epoch, total=total, sched=sched, device=device,
                    amp=config["amp"], loss_fn=lambda batch: loss_fn(net, batch), log=log, rank=rank, world=world,
                    checkpoint=checkpoint,
                    after_step=(lambda s: after_step(net, s, total)) if after_step else None)
    log.event("end", step=step)
    return unwrap(net)


def global_batch(sched: dict, world: int) -> int:
    """Samples per optimiser step over all ranks: batch_size x world x accumulate."""
    return sched["batch_size"] * world * max(1, int(sched.get("accumulate", 1)))


def loader_total_steps(loader, sched: dict) -> int:
    """Optimiser steps: max_steps when set, capped by the steps in `epochs` passes over
    the loader (batches / accumulate; at least 1)."""
    per_epoch = max(1, sched["epochs"] * len(loader) // max(1, int(sched.get("accumulate", 1))))
    return min(sched["max_steps"] or per_epoch, per_epoch)
