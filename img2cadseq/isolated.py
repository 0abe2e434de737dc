"""Run work that may hang or crash (OpenCascade on a generated program) in a child
process of its own, under a time limit.

`IsolatedWorker.call("module:function", *args, timeout=s)` runs the function in a
persistent spawned child (never forked: forking after OCC has run deadlocks) and returns
its result. A call that runs past `timeout` kills the child and raises `WorkerTimeout`;
a child that dies raises `WorkerCrashed`. Either way the next call gets a fresh child,
so one stuck model costs its own call and nothing else. Arguments and results cross a
pipe between our own two processes: plain data (dicts, lists, numpy arrays).
"""
from __future__ import annotations

import importlib
import multiprocessing
import threading
import time

# what the OpenCascade work of the evaluation and the reconstructor imports, loaded by the
# child before its first call so that no model's time limit pays for cadquery's imports
OCC_PRELOAD = ("img2cadseq.cad.kernel", "img2cadseq.cad.deepcad_json", "img2cadseq.eval.metrics",
               "img2cadseq.pipeline")


class WorkerTimeout(Exception):
    """The call ran past its time limit; the child that ran it was killed."""


class WorkerCrashed(Exception):
    """The child died during the call (a crash in native code, or killed from outside)."""


class WorkerError(Exception):
    """The function raised; `type_name` is the original exception's class name."""

    def __init__(self, type_name: str, message: str):
        super().__init__(message)
        self.type_name = type_name


def _child(conn, preload: tuple[str, ...]) -> None:
    for module in preload:
        importlib.import_module(module)
    functions = {}
    while True:
        try:
            target, args = conn.recv()
        except EOFError:
            return
        try:
            fn = functions.get(target)
            if fn is None:
                module, name = target.split(":")
                fn = functions[target] = getattr(importlib.import_module(module), name)
            conn.send(("ok", fn(*args)))
        except Exception as e:  # every failure goes back to the caller as a typed result
            conn.send(("error", type(e).__name__, str(e)))


class IsolatedWorker:
    """One spawned child process; calls are serialised (one at a time, thread-safe)."""

    def __init__(self, preload: tuple[str, ...] = ()):
        self.preload = tuple(preload)
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._proc = self._conn = None
        self.restarts = 0

    def _start(self) -> None:
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_child, args=(child, self.preload), daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent

    def _kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
            self._conn.close()
        self._proc = self._conn = None
        self.restarts += 1

    def call(self, target: str, *args, timeout: float):
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                self._start()
            t0 = time.monotonic()
            try:
                self._conn.send((target, args))
                # the first call also waits for the child's imports (cadquery: about 2 s)
                ready = self._conn.poll(timeout)
            except (BrokenPipeError, EOFError, OSError):
                self._kill()
                raise WorkerCrashed(f"{target}: the worker process died") from None
            if not ready:
                self._kill()
                raise WorkerTimeout(f"{target}: no answer in {timeout:g} s (worker killed and replaced)")
            try:
                reply = self._conn.recv()
            except (EOFError, OSError):
                self._kill()
                raise WorkerCrashed(f"{target}: the worker process died after {time.monotonic() - t0:.1f} s") from None
        if reply[0] == "ok":
            return reply[1]
        raise WorkerError(reply[1], reply[2])

    def warm_up(self, timeout: float = 120.0) -> None:
        """Start the child and finish its imports now rather than on the first call."""
        self.call("time:time", timeout=timeout)

    def close(self) -> None:
        with self._lock:
            if self._proc is not None:
                self._conn.close()
                self._proc.join(2)
                if self._proc.is_alive():
                    self._proc.kill()
                self._proc = self._conn = None


def failure_reason(e: Exception) -> str:
    """An error row's reason for a limited call that failed: "Timeout: ...",
    "WorkerCrashed: ...", or the function's own exception type and message."""
    if isinstance(e, WorkerTimeout):
        return f"Timeout: {e}"
    if isinstance(e, WorkerCrashed):
        return f"WorkerCrashed: {e}"
    if isinstance(e, WorkerError):
        return f"{e.type_name}: {e}"
    return f"{type(e).__name__}: {e}"


_PROCESS_WORKERS: dict[tuple[str, ...], IsolatedWorker] = {}
_PROCESS_LOCK = threading.Lock()


def process_worker(preload: tuple[str, ...] = OCC_PRELOAD) -> IsolatedWorker:
    """This process's IsolatedWorker for `preload`, created on first use: a Ray worker
    process keeps its child from one task to the next."""
    with _PROCESS_LOCK:
        worker = _PROCESS_WORKERS.get(tuple(preload))
        if worker is None:
            worker = _PROCESS_WORKERS[tuple(preload)] = IsolatedWorker(preload)
        return worker
