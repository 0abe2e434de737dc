"""The prepare job: items -> records in parquet shards, on Ray Data.

Output folder:

    plan.json              the items, their splits and their shard (fixed on the first run)
    shards/shard-00000.parquet       records (see data/shards.py)
    shards/shard-00000.done.json     written last: ids built, errors, timings, host and Ray node
    errors.parquet         one row per failed model: id, source, path, error_type, reason
    manifest.json          counts, failures by reason, splits, config, package versions
    curation.json          (abc with curate) the CAD-220K tiers and the chosen ids

Each Ray Data row is one shard; a pool of `ShardBuilder` actors (persistent processes,
so OpenCascade never runs in a forked child) builds its records and writes the shard.
`resources.executor = "actors"` feeds the same actors with plain Ray calls instead,
which skips Ray Data's fixed start-up (docs/data.md has the measured difference).
A model that fails becomes an error row and the shard goes on. A shard counts as
finished when its `.done.json` exists, so a rerun on the same folder skips finished
shards and builds the rest.

Faults:
- a model that hangs (OpenCascade stuck on a bad program): each worker builds its models
  in one persistent child process (`data/model_worker.py`) under
  `resources.model_timeout_s`; past it the child is killed and replaced, the model
  becomes a `Timeout` error row and the shard goes on;
- a worker that dies on every try of a shard (native code crashing the worker itself):
  the shard is left unfinished (`ShardNotFinished` error rows; the CLI exits 1) and a
  rerun builds it;
- a node lost mid-job (a machine that crashes or is preempted: its workers cannot be
  reached): its shards are built again on the other nodes, within the same run (the
  actors executor resubmits each one, Ray Data gets one more pass over what it lost);
- a writer killed mid-write leaves only a hidden `.tmp` beside the shard (shards.py),
  never a file under the shard's name; a rerun removes it and rebuilds the shard;
- a shard that cannot be written (a full disk) stops the job with one line
  (`PrepareError`); finished shards are kept and a rerun resumes.

Test hooks (environment variables, forwarded to the job's Ray workers, never set in
production): `IMG2CADSEQ_TEST_HANG_IDS` (records.py), `IMG2CADSEQ_TEST_KILL_SHARD=<k>`
(the worker SIGKILLs itself on shard k, every try) and `IMG2CADSEQ_TEST_WORKER_FSIZE=
<bytes>` (the workers' RLIMIT_FSIZE from their first shard write on: Ray itself does not
start under one).
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import logging
import math
import os
import resource
import signal
import socket
import sys
import threading
import time
import warnings
from collections import Counter
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from img2cadseq.config import ConfigError, PrepareConfig, RecordConfig, from_dict, to_dict
from img2cadseq.data import splits as split_lib
from img2cadseq.data.curate import curate_cad220k
from img2cadseq.data.shards import (
    error_row,
    errors_to_table,
    temporary_leftovers,
    write_atomically,
    write_shard,
    write_text_atomically,
)
from img2cadseq.data.sources import SPLIT_FILE_NAME, list_items
from img2cadseq.isolated import IsolatedWorker, WorkerCrashed, WorkerError, WorkerTimeout
from img2cadseq.ray_session import ray_session

PLAN_FILE, MANIFEST_FILE, ERRORS_FILE = "plan.json", "manifest.json", "errors.parquet"
SHARD_DIR = "shards"
SHARD_RETRIES = 2  # reruns of a shard whose worker died, before it is left for a rerun
NODE_LOSS_PASSES = 1  # ray_data: extra passes over the shards lost with a node
CHILD_START_TIMEOUT_S = 300.0  # a fresh model child's imports (cadquery, VTK: seconds when idle, far more under load)
TEST_ENV_PREFIX = "IMG2CADSEQ_TEST_"


class PrepareError(RuntimeError):
    """The job cannot go on (a shard that cannot be written); one line, no traceback."""


class ShardWriteError(Exception):
    """A shard or its marker could not be written (the output's disk, not a model)."""


def shard_stem(k: int) -> str:
    return f"shard-{k:05d}"


def marker_path(out: Path, k: int) -> Path:
    """The `.done.json` of shard k: written last, so its presence means the shard is finished."""
    return out / SHARD_DIR / f"{shard_stem(k)}.done.json"


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- the per-shard work (runs in Ray actors, or in any process) ----------------------

def build_shard(k: int, items: list[dict], cfg: RecordConfig, out: Path, renderer=None, build_one=None) -> dict:
    """Build and write shard k; returns (and writes) its done marker.

    `build_one(item) -> (record, None) | (None, error row)` builds one model (default:
    `records.try_build_record` in this process). Raises ShardWriteError when the shard
    or its marker cannot be written."""
    if build_one is None:
        from img2cadseq.data.records import (
            try_build_record,  # OpenCascade: only where records are built, not in the driver
        )

        def build_one(item):
            return try_build_record(item, cfg, renderer)
    t0 = time.perf_counter()
    rows, errors, timing = [], [], Counter()
    for item in items:
        record, error = build_one(item)
        if record is None:
            errors.append(error)
            continue
        rows.append(record)
        timing.update({key[2:]: value for key, value in record.items() if key.startswith("t_")})
    file = f"{SHARD_DIR}/{shard_stem(k)}.parquet" if rows else None
    marker = {"shard": k, "file": file, "ids": [r["id"] for r in rows],
              "splits": [r["split"] for r in rows], "has_program": [bool(r["program_json"]) for r in rows],
              "errors": errors,
              "timing_ms": {key: round(v, 2) for key, v in timing.items()},
              "seconds": round(time.perf_counter() - t0, 3), **_where()}
    path = out / file if file else marker_path(out, k)
    try:
        _test_hook_before_write()
        if rows:
            write_shard(rows, path, cfg)
        path = marker_path(out, k)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, marker)
    except OSError as e:
        raise ShardWriteError(f"shard {k}: cannot write {path}: {_os_error(e)}") from None
    return marker


def _where() -> dict:
    """The machine that built a shard: host name and Ray node id (None outside Ray)."""
    ray = sys.modules.get("ray")  # a Ray worker has it imported; the driver need not
    node = ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else None
    return {"host": socket.gethostname(), "node_id": node}


def _os_error(e: OSError) -> str:
    """'File too large (EFBIG)': pyarrow's own wording wraps the system's."""
    if e.errno:
        return f"{os.strerror(e.errno)} ({errno.errorcode.get(e.errno, e.errno)})"
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _model_error(item: dict, e: Exception, timeout: float) -> dict:
    if isinstance(e, WorkerTimeout):
        return error_row(item, "Timeout", f"no record in {timeout:g} s (stuck in OpenCascade?); "
                                          "its process was killed and replaced")
    if isinstance(e, WorkerCrashed):
        return error_row(item, "WorkerCrashed", "the process building it died (a crash in native code?); "
                                                "it was replaced")
    assert isinstance(e, WorkerError)
    reason = str(e).splitlines()[0] if str(e) else e.type_name
    return error_row(item, f"internal:{e.type_name}", reason)


def _test_hook_before_write() -> None:
    limit = os.environ.get(TEST_ENV_PREFIX + "WORKER_FSIZE")
    if limit:  # a full disk for this worker's writes (not its model child's, started before): EFBIG past `limit`
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # CPython ignores it already; make sure
        resource.setrlimit(resource.RLIMIT_FSIZE, (int(limit), resource.getrlimit(resource.RLIMIT_FSIZE)[1]))


def _test_hooks_on_shard(k: int) -> None:
    if os.environ.get(TEST_ENV_PREFIX + "KILL_SHARD") == str(k):
        os.kill(os.getpid(), signal.SIGKILL)


class ShardBuilder:
    """The record-building actor of both executors.

    With a time limit (`model_timeout_s`, the default) the models are built in one
    persistent child process per actor (`model_worker.py`: its own renderer, replaced
    when a model overruns); without one (None) in the actor itself, with one renderer
    (one offscreen GL context) per process, made on the first shard that needs it."""

    def __init__(self, record_config: dict, output: str, model_timeout_s: float | None = None):
        self.record_config = record_config
        self.cfg = from_dict(RecordConfig, record_config)
        self.out = Path(output)
        self.timeout = model_timeout_s
        self._renderer = None
        self._child = None      # IsolatedWorker, when there is a time limit
        self._warm = None       # its restart count when its child was last warmed up
        self._warm_error = ""

    def _warm_up(self, renderer: bool) -> None:
        """Start a fresh child and run its imports (and make its renderer) now, so that a
        model's time limit counts the model alone. Called from the thread that builds the
        models: the child dies with the thread that started it (isolated.py)."""
        try:
            self._child.call("img2cadseq.data.model_worker:start", self.record_config, renderer,
                             timeout=CHILD_START_TIMEOUT_S)
        except (WorkerTimeout, WorkerCrashed, WorkerError) as e:
            self._warm_error = f"the process that builds records did not start: {e}"
            return
        self._warm = self._child.restarts

    def _needs_renderer(self, items: list[dict]) -> bool:
        return self.cfg.render and any(i["source"] != "printcad" for i in items)

    def renderer(self, items: list[dict]):
        if self._renderer is None and self._needs_renderer(items):
            from img2cadseq.geometry.render import MeshRenderer  # VTK: loaded only where it is needed
            self._renderer = MeshRenderer(self.cfg.image_size)
        return self._renderer

    def _build_isolated(self, item: dict, renderer: bool) -> tuple[dict | None, dict | None]:
        if self._child is None:
            self._child = IsolatedWorker()
        if self._warm != self._child.restarts:  # a fresh child: the first, or one after a kill
            self._warm_up(renderer)
            if self._warm != self._child.restarts:
                raise RuntimeError(self._warm_error)
        try:
            return self._child.call("img2cadseq.data.model_worker:build", item, self.record_config,
                                    timeout=self.timeout)
        except (WorkerTimeout, WorkerCrashed, WorkerError) as e:
            return None, _model_error(item, e, self.timeout)

    def build_shard(self, k: int, items: list[dict]) -> dict:
        _test_hooks_on_shard(k)
        if self.timeout is None:
            return build_shard(k, items, self.cfg, self.out, self.renderer(items))
        renderer = self._needs_renderer(items)
        return build_shard(k, items, self.cfg, self.out, build_one=lambda item: self._build_isolated(item, renderer))

    def __call__(self, batch: dict) -> dict:
        out = {"shard": [], "ok": [], "failed": [], "seconds": [], "error": []}
        for k, items_json in zip(batch["shard"], batch["items"]):
            items = json.loads(str(items_json))
            try:
                marker = self.build_shard(int(k), items)
                ok, failed, seconds, error = len(marker["ids"]), len(marker["errors"]), marker["seconds"], ""
            except ShardWriteError as e:  # the driver stops the job: the next shards would fail too
                ok, failed, seconds, error = 0, 0, 0.0, str(e)
            out["shard"].append(int(k))
            out["ok"].append(ok)
            out["failed"].append(failed)
            out["seconds"].append(seconds)
            out["error"].append(error)
        return out


# --- plan -----------------------------------------------------------------------------

def _fingerprint(cfg: PrepareConfig) -> dict:
    """What decides the content of the shards (resources do not)."""
    d = to_dict(cfg)
    d.pop("resources")
    d.pop("output")
    if d["synth_generator"] == "families":  # plans made before the option existed lack it
        d.pop("synth_generator")
    if d["input"]:
        d["input"] = str(Path(d["input"]).resolve())
    return d


def _split_file(cfg: PrepareConfig) -> Path | None:
    if cfg.split_file:
        path = split_lib.NAMED_SPLITS.get(cfg.split_file, Path(cfg.split_file))
        if not path.is_file():
            raise ConfigError(f"{path}: no such split file")
        return path
    if cfg.input and (Path(cfg.input) / SPLIT_FILE_NAME).is_file():
        return Path(cfg.input) / SPLIT_FILE_NAME
    return None


def make_plan(cfg: PrepareConfig, out: Path) -> dict:
    items = list_items(cfg.source, cfg.input, cfg.synth_n, cfg.synth_seed, None if cfg.curate else cfg.limit,
                       cfg.synth_generator)
    curation = None
    if cfg.curate:
        if cfg.source != "abc":
            raise ConfigError("--curate applies to --source abc only")
        curation = curate_cad220k(items, cfg.curation, cfg.resources, out)
        items = curation.pop("items")
        if cfg.limit is not None:
            items = items[:cfg.limit]
    split_path = _split_file(cfg)
    official = split_lib.load_official_split(split_path) if split_path else None
    split_summary = split_lib.assign_splits(items, official)
    split_summary["official_file"] = str(split_path) if split_path else None
    size = max(1, cfg.shard_size)
    shards = [items[i:i + size] for i in range(0, len(items), size)]
    plan = {"fingerprint": _fingerprint(cfg), "n_items": len(items), "splits": split_summary,
            "curation": curation, "shards": shards}
    write_json(out / PLAN_FILE, plan)
    return plan


def load_plan(cfg: PrepareConfig, out: Path) -> dict | None:
    path = out / PLAN_FILE
    if not path.is_file():
        return None
    plan = json.loads(path.read_text())
    mine = _fingerprint(cfg)
    if plan["fingerprint"] != mine:
        keys = sorted(k for k in mine if mine[k] != plan["fingerprint"].get(k))
        raise ConfigError(f"{out} was prepared with another config (differs in: {', '.join(keys)}); "
                          "use a new --output folder or delete this one")
    return plan


def write_json(path: Path, data) -> None:
    write_text_atomically(json.dumps(data, indent=1), path)


# --- the job ---------------------------------------------------------------------------

def pending_shards(plan: dict, out: Path) -> list[int]:
    return [k for k in range(len(plan["shards"])) if not marker_path(out, k).is_file()]


def remove_leftovers(pending: list[int], out: Path) -> int:
    """Delete what a stopped run left of the pending shards: the `.tmp` files of writers
    killed mid-write, and a shard file whose marker was never written (complete, but not
    counted: the shard is built again); returns the count."""
    folder, removed = out / SHARD_DIR, 0
    for k in pending:
        stale = [folder / f"{shard_stem(k)}.parquet"]
        for name in (f"{shard_stem(k)}.parquet", marker_path(out, k).name):
            stale += temporary_leftovers(folder, name) + sorted(folder.glob(f"{name}.tmp*"))  # .tmp*: older names
        for path in stale:
            if path.is_file():
                path.unlink()
                removed += 1
    return removed


def check_model_timeout(cfg: PrepareConfig) -> None:
    t = cfg.resources.model_timeout_s
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t <= 0):
        raise ConfigError(f"resources.model_timeout_s must be a positive number of seconds "
                          f"(or null: no limit), got {t!r}")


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


def run_shards_on_ray_data(plan: dict, pending: list[int], cfg: PrepareConfig, out: Path, log=_log,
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


def run_shards_on_actors(plan: dict, pending: list[int], cfg: PrepareConfig, out: Path, log=_log) -> None:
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


def prepare(cfg: PrepareConfig, log=_log) -> dict:
    """Run (or resume) the job; returns the manifest."""
    check_model_timeout(cfg)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    for name in (PLAN_FILE, MANIFEST_FILE, ERRORS_FILE):  # what a driver killed mid-write left
        for stale in temporary_leftovers(out, name):
            stale.unlink(missing_ok=True)
    t0 = time.perf_counter()
    plan = load_plan(cfg, out)
    with contextlib.ExitStack() as ray_up:  # Ray starts at most once, and only when needed
        if plan is None:
            if cfg.curate:  # curation counts faces on Ray
                ray_up.enter_context(ray_session(cfg.resources.num_cpus))
            plan = make_plan(cfg, out)
        pending = pending_shards(plan, out)
        log(f"prepare {cfg.source}: {plan['n_items']} models in {len(plan['shards'])} shards; "
            f"{len(plan['shards']) - len(pending)} already done, {len(pending)} to build")
        if pending:
            removed = remove_leftovers(pending, out)
            if removed:
                log(f"removed {removed} partial file(s) of unfinished shards (a writer stopped mid-write)")
            ray_up.enter_context(ray_session(cfg.resources.num_cpus))  # no-op when already up
            EXECUTORS[cfg.resources.executor](plan, pending, cfg, out, log)
    try:
        manifest = write_manifest(cfg, plan, out, time.perf_counter() - t0,
                                  resumed=len(plan["shards"]) - len(pending))
    except OSError as e:
        raise PrepareError(f"cannot write the manifest in {out}: {_os_error(e)}; "
                           "the shards are kept: free disk space and rerun the same command") from None
    log(f"wrote {out / MANIFEST_FILE}: {manifest['counts']['records']} records, "
        f"{manifest['counts']['failed']} failed ({', '.join(f'{k}: {v}' for k, v in manifest['failures_by_reason'].items()) or 'none'})")
    return manifest


def package_versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for name in ("img2cadseq", "ray", "torch", "cadquery", "cadquery-ocp", "vtk", "numpy", "pyarrow", "scipy",
                 "trimesh", "pillow"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def write_manifest(cfg: PrepareConfig, plan: dict, out: Path, seconds: float, resumed: int) -> dict:
    markers = []
    for k in range(len(plan["shards"])):
        path = marker_path(out, k)
        if path.is_file():
            markers.append(json.loads(path.read_text()))
        else:  # the job stopped before this shard finished (e.g. a worker died)
            markers.append({"shard": k, "file": None, "ids": [], "splits": [], "has_program": [],
                            "timing_ms": {}, "seconds": 0,
                            "errors": [error_row(i, "ShardNotFinished", f"shard {k} did not finish; rerun to resume")
                                       for i in plan["shards"][k]]})
    errors = [e for m in markers for e in m["errors"]]
    write_atomically(errors_to_table(errors), out / ERRORS_FILE)
    timing = Counter()
    for m in markers:
        timing.update(m["timing_ms"])
    records = sum(len(m["ids"]) for m in markers)
    by_split = Counter(s for m in markers for s in m["splits"])
    manifest = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": cfg.source, "input": cfg.input,
        "generator": cfg.synth_generator if cfg.source == "synth" else None,
        "counts": {"models": plan["n_items"], "records": records, "failed": len(errors),
                   "by_split": {s: by_split.get(s, 0) for s in split_lib.SPLITS},
                   "shards": len(plan["shards"]), "shards_resumed": resumed},
        "failures_by_reason": dict(Counter(e["error_type"] for e in errors).most_common()),
        "errors_table": ERRORS_FILE,
        "splits": plan["splits"],
        "curation": plan["curation"] and {k: v for k, v in plan["curation"].items() if k not in ("ids", "faces")},
        "shards": [{"file": m["file"], "rows": len(m["ids"]), "ids": m["ids"], "splits": m["splits"],
                    "has_program": m["has_program"]} for m in markers if m["file"]],
        "timing_ms_total": {k: round(v, 1) for k, v in timing.items()},
        "seconds_this_run": round(seconds, 2),
        "config": to_dict(cfg),
        "record_config": dataclasses.asdict(cfg.record),
        "versions": package_versions(),
    }
    write_json(out / MANIFEST_FILE, manifest)
    return manifest
