"""The two ways the prepare job runs its pending shards on Ray (`resources.executor`):
`run_shards_on_ray_data` (a Ray Data actor pool, one row per shard) and
`run_shards_on_actors` (plain Ray actors fed one shard at a time), both with the
`ShardBuilder` actor (`data.shard_work`); how each deals with a worker that dies and with
a node lost mid-job; the progress lines.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import threading
import time
import warnings
from collections import Counter
from pathlib import Path

from img2cadseq.config import PrepareConfig, to_dict
from img2cadseq.data.shard_work import TEST_ENV_PREFIX, ShardBuilder, marker_path

SHARD_RETRIES = 2  # reruns of a shard whose worker died, before it is left for a rerun
NODE_LOSS_PASSES = 1  # ray_data: extra passes over the shards lost with a node


class PrepareError(RuntimeError):
    """The job cannot go on (a shard that cannot be written); one line, no traceback."""


def stderr_log(msg: str) -> None:
    """The job's default `log`: the line on stderr, flushed."""
    print(msg, file=sys.stderr, flush=True)


def _worker_options() -> dict:
    """Ray options of the record-building actors: the test hooks' variables travel with
    them (workers of a running instance do not see the driver's environment)."""
    env = {k: v for k, v in os.environ.items() if k.startswith(TEST_ENV_PREFIX)}
    return {"runtime_env": {"env_vars": env}} if env else {}


def _builder_args(cfg: PrepareConfig, out: Path) -> dict:
    return {"record_config": to_dict(cfg.record), "output": str(out.resolve()),
            "model_timeout_s": cfg.resources.model_timeout_s}


def _write_failed(error: str) -> PrepareError:
    return PrepareError(f"{error}; the job stopped (finished shards are kept): "
                        "free disk space and rerun the same command to resume")


def lost_with_node(e: BaseException) -> bool:
    """A worker's error that says its node went away (crashed, preempted, cut off), not
    that its own process died: Ray could not reach the actor (ActorUnavailableError: a
    crashed node's workers refuse connections until the cluster declares it dead, some
    seconds later, so retries on the same actor fail at once), or the actor died with
    its node. Such a shard is no suspect: it is built again elsewhere."""
    from ray.exceptions import ActorDiedError, ActorUnavailableError  # Ray: loaded only where it is needed
    if isinstance(e, ActorUnavailableError):
        return True
    return isinstance(e, ActorDiedError) and (e.preempted or "because its node has died" in str(e))


class _OneLineBlockErrors(logging.Filter):
    """Ray Data logs a skipped block (a shard whose worker died on every try) with the
    whole traceback; keep its line and the exception's first line. `lost_with_node`:
    how many of them were lost with their node (the log is where Ray Data reports them)."""

    lost_with_node = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and "was raised from a task of operator" in str(record.msg):
            e = record.exc_info[1]
            self.lost_with_node += lost_with_node(e)
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            record.msg, record.args = f"{record.getMessage()} ({type(e).__name__}: {first})", None
            record.exc_info = record.exc_text = None
        return True


@contextlib.contextmanager
def _one_line_block_errors():
    log = logging.getLogger("ray.data._internal.execution.streaming_executor_state")
    f = _OneLineBlockErrors()
    log.addFilter(f)
    try:
        yield f
    finally:
        log.removeFilter(f)


class _Progress:
    """One line per finished shard, with the running totals."""

    def __init__(self, shards: int, log):
        self.shards, self.log = shards, log
        self.t0, self.done, self.models, self.failed = time.perf_counter(), 0, 0, 0

    def shard_done(self, shard: int, ok: int, failed: int) -> None:
        self.done += 1
        self.models += ok + failed
        self.failed += failed
        rate = self.models / max(time.perf_counter() - self.t0, 1e-9)
        self.log(f"  shard {shard:5d} done ({ok} ok, {failed} failed) | {self.done}/{self.shards} shards, "
                 f"{self.models} models, {self.failed} failed, {rate:.2f} models/s")


def _shard_rows(plan: dict, pending: list[int]) -> list[dict]:
    return [{"shard": k, "items": json.dumps(plan["shards"][k])} for k in pending]


def run_shards_on_ray_data(plan: dict, pending: list[int], cfg: PrepareConfig, out: Path, log=stderr_log,
                           node_loss_passes: int = NODE_LOSS_PASSES) -> None:
    """Ray Data: one row per shard, mapped by a fixed pool of ShardBuilder actors.

    Ray Data restarts a dead actor and retries its shard, but the retries of a shard whose
    node crashed are spent in a second, before the cluster declares the node dead and
    restarts the actor elsewhere; so when a shard was lost with its node, the shards left
    unfinished get one more pass (`node_loss_passes`) on a new pool."""
    import ray  # Ray: loaded only where it is needed
    from ray.data import ActorPoolStrategy, DataContext  # Ray: loaded only where it is needed
    res = cfg.resources
    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False  # one line per shard instead
    # A shard whose worker keeps dying (a model crashing native code) must not stop the
    # job or be retried forever: it is retried SHARD_RETRIES times, then skipped, and
    # the manifest lists it as unfinished. Read when the dataset is created.
    ctx.max_errored_blocks = len(pending)
    rows = _shard_rows(plan, pending)
    ds = ray.data.from_items(rows, override_num_blocks=len(rows))
    with warnings.catch_warnings():
        # Ray 2.61 has no named parameter for actor retries yet (ray is pinned).
        warnings.filterwarnings("ignore", message="`ray_remote_args` is deprecated")
        ds = ds.map_batches(
            ShardBuilder, batch_size=1, num_cpus=res.cpus_per_worker,
            max_restarts=-1, max_task_retries=SHARD_RETRIES, **_worker_options(),
            fn_constructor_kwargs=_builder_args(cfg, out),
            compute=ActorPoolStrategy(size=max(1, min(res.workers, len(rows))),
                                      max_tasks_in_flight_per_actor=res.batches_in_flight))
    progress = _Progress(len(rows), log)
    threads_before = set(threading.enumerate())
    with _one_line_block_errors() as block_errors:
        rows_out = iter(ds.iter_rows())
        try:
            for row in rows_out:
                if row["error"]:
                    raise _write_failed(row["error"])
                progress.shard_done(row["shard"], row["ok"], row["failed"])
        except BaseException:
            close = getattr(rows_out, "close", None)
            if close:
                close()  # stops the dataset's actors now, not when the iterator is collected
            # A stop before the end leaves the iterator's prefetch threads to wind down: one
            # still running when Ray shuts down (the CLI, next) ends the process from inside
            # Ray ("The core worker has already been shutdown"), before the error is printed.
            deadline = time.monotonic() + 5
            for t in set(threading.enumerate()) - threads_before:
                if t.daemon:
                    t.join(max(0.0, deadline - time.monotonic()))
            raise
    # by the markers, not the rows: a shard written just before its node went is finished, row or not
    unfinished = [k for k in pending if not marker_path(out, k).is_file()]
    if unfinished and block_errors.lost_with_node and node_loss_passes > 0:
        log(f"  {len(unfinished)} shard(s) lost with a node that went away: one more pass on the nodes left")
        return run_shards_on_ray_data(plan, unfinished, cfg, out, log, node_loss_passes - 1)
    for k in unfinished:
        log(f"  shard {k:5d} lost: its task failed every try (a worker that dies is retried "
            f"{SHARD_RETRIES} times); left for a rerun")


def run_shards_on_actors(plan: dict, pending: list[int], cfg: PrepareConfig, out: Path, log=stderr_log) -> None:
    """Plain Ray actors fed one shard at a time with `ray.wait`: none of Ray Data's
    start-up (its stats, autoscaling and location actors) and no queued tail, which
    matters on a small machine. A dead actor (a crash in native code) is replaced and
    its shard left unfinished, so the manifest lists it and a rerun retries it; a shard
    whose actor was lost with its node (`lost_with_node`) goes back to the queue, for a
    new actor on a node that is up (SHARD_RETRIES times)."""
    import ray  # Ray: loaded only where it is needed
    from ray.exceptions import RayActorError, RayTaskError  # Ray: loaded only where it is needed
    res = cfg.resources
    builder = ray.remote(num_cpus=res.cpus_per_worker, max_restarts=0, **_worker_options())(ShardBuilder)
    kwargs = _builder_args(cfg, out)
    queue = _shard_rows(plan, pending)
    node_losses: Counter = Counter()  # per shard
    running: dict = {}
    progress = _Progress(len(queue), log)

    def submit(actor) -> None:
        if queue:
            row = queue.pop(0)
            running[actor.__call__.remote({"shard": [row["shard"]], "items": [row["items"]]})] = (actor, row)

    actors = [builder.remote(**kwargs) for _ in range(max(1, min(res.workers, len(queue))))]
    try:
        for actor in actors:
            submit(actor)
        while running:
            [ref], _ = ray.wait(list(running), num_returns=1)
            actor, row = running.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as e:
                k = row["shard"]
                if lost_with_node(e) and node_losses[k] < SHARD_RETRIES:
                    node_losses[k] += 1
                    queue.insert(0, row)
                    log(f"  shard {k:5d}: its worker was lost with its node ({type(e).__name__}); "
                        f"building it again on a new worker (try {node_losses[k] + 1})")
                else:
                    log(f"  shard {k:5d} lost: its worker died ({type(e).__name__}); left for a rerun")
                ray.kill(actor)
                actor = builder.remote(**kwargs)
                actors.append(actor)
            except RayTaskError as e:  # a bug, not a model: the traceback is in the worker's log
                cause = e.cause if e.cause is not None else e
                first = str(cause).strip().splitlines()
                log(f"  shard {row['shard']:5d} lost: {type(cause).__name__}: {first[0] if first else ''}; "
                    "left for a rerun")
            else:
                if result["error"][0]:
                    raise _write_failed(result["error"][0])
                progress.shard_done(result["shard"][0], result["ok"][0], result["failed"][0])
            submit(actor)
    finally:
        for actor in actors:
            ray.kill(actor)


EXECUTORS = {"ray_data": run_shards_on_ray_data, "actors": run_shards_on_actors}
