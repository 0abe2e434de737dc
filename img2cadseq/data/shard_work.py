"""The per-shard work of the prepare job (`data.prepare`): build a shard's records and
write the shard, then its `.done.json` marker (written last: its presence means the shard
is finished). `build_shard` runs in any process; `ShardBuilder` is the Ray actor both
executors (`data.executors`) run it in, with each model built in a persistent child
process under a time limit (`data/model_worker.py`). The test hooks the workers obey
(`IMG2CADSEQ_TEST_KILL_SHARD`, `IMG2CADSEQ_TEST_WORKER_FSIZE`) are here too.
"""
from __future__ import annotations

import errno
import json
import os
import resource
import signal
import socket
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from img2cadseq.config import RecordConfig, from_dict
from img2cadseq.data.shards import error_row, write_shard, write_text_atomically
from img2cadseq.isolated import IsolatedWorker, WorkerCrashed, WorkerError, WorkerTimeout

SHARD_DIR = "shards"
CHILD_START_TIMEOUT_S = 300.0  # a fresh model child's imports (cadquery, VTK: seconds when idle, far more under load)
TEST_ENV_PREFIX = "IMG2CADSEQ_TEST_"


class ShardWriteError(Exception):
    """A shard or its marker could not be written (the output's disk, not a model)."""


def shard_stem(k: int) -> str:
    return f"shard-{k:05d}"


def marker_path(out: Path, k: int) -> Path:
    """The `.done.json` of shard k: written last, so its presence means the shard is finished."""
    return out / SHARD_DIR / f"{shard_stem(k)}.done.json"


def write_json(path: Path, data) -> None:
    write_text_atomically(json.dumps(data, indent=1), path)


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
        raise ShardWriteError(f"shard {k}: cannot write {path}: {describe_os_error(e)}") from None
    return marker


def _where() -> dict:
    """The machine that built a shard: host name and Ray node id (None outside Ray)."""
    ray = sys.modules.get("ray")  # a Ray worker has it imported; the driver need not
    node = ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else None
    return {"host": socket.gethostname(), "node_id": node}


def describe_os_error(e: OSError) -> str:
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
