"""Run work that may hang or crash (OpenCascade on a generated program) in a child
process of its own, under a time limit.

`IsolatedWorker.call(function, *args, timeout=s)` runs a module-level function in a
persistent child process and returns its result (pass its "module:function" name instead
only where the caller must not import the module itself: OCC kept out of a parent that
forks). A call that runs past `timeout` kills
the child and raises `WorkerTimeout`; a child that dies raises `WorkerCrashed`. Either
way the next call gets a fresh child, so one stuck model costs its own call and nothing
else. Arguments and results cross a socket between our own two processes (pickled:
plain data, dicts, lists, numpy arrays, our dataclasses).

The child is a fresh interpreter (`python -c`), neither forked (forking after OCC has
run deadlocks) nor multiprocessing-spawned: spawn re-runs the caller's main script in
the child, which breaks any user script without an `if __name__ == "__main__"` guard.
It dies with its parent (PR_SET_PDEATHSIG on Linux), and its address space is capped
(`memory_limit_bytes`, RLIMIT_AS), so a program whose boolean balloons fails with an
error in the child instead of swapping the machine.
"""
from __future__ import annotations

import ctypes
import importlib
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

# what the reconstruction chain's OpenCascade work imports (`pipeline.chain`'s steps), loaded by
# the child before its first call so that no candidate's time limit pays for cadquery's
# imports; the evaluation's tasks import the metrics on their first call (under its own limit)
OCC_PRELOAD = ("img2cadseq.cad.kernel", "img2cadseq.cad.deepcad_json", "img2cadseq.pipeline.chain")


class WorkerTimeout(Exception):
    """The call ran past its time limit; the child that ran it was killed."""


class WorkerCrashed(Exception):
    """The child died during the call (a crash in native code, or killed from outside)."""


class WorkerError(Exception):
    """The function raised; `type_names` are the original exception's class names, its
    MRO most specific first (`reasons.plain_reason` reads them), `type_name` the first."""

    def __init__(self, type_names: list[str] | str, message: str):
        super().__init__(message)
        self.type_names = [type_names] if isinstance(type_names, str) else list(type_names)
        self.type_name = self.type_names[0]


# address space of one child: its imports (torch, cadquery) map a good part of it; the rest
# is room for one model's geometry, far above what any valid part needs
MEMORY_LIMIT_BYTES = 6 * 1024 ** 3

_CHILD_MAIN = "import sys; from img2cadseq.isolated import child_main; child_main(sys.argv[1:])"


def child_main(argv: list[str]) -> None:
    """The child's entry: argv = [socket fd, address-space limit in bytes (0: none), *preload]."""
    fd, limit, preload = int(argv[0]), int(argv[1]), tuple(argv[2:])
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the parent
        if os.getppid() == 1:  # the parent died before prctl took effect
            return
    if limit:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    _child(Connection(fd), preload)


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
        except (Exception, MemoryError) as e:  # every failure goes back to the caller as a typed result
            conn.send(("error", [c.__name__ for c in type(e).__mro__], str(e)))


# a child works on one part at a time with one thread: its results then do not depend on the
# parent's thread count (a fit's float sums differ between 1 and 2 threads), so the command
# line and a server replica (whose Ray actor has one) compute the same candidates
CHILD_THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _child_env() -> dict:
    """The parent's environment, with its sys.path as PYTHONPATH (as multiprocessing's
    spawn passes it: a module the parent imports from a path it added imports there too)
    and one thread (CHILD_THREADS)."""
    paths = [p for p in sys.path if p and os.path.isdir(p)]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths), **CHILD_THREADS}


class IsolatedWorker:
    """One child process (PR_SET_PDEATHSIG ties it to the thread that started it: a
    child whose thread ended is restarted before the next call); calls are serialised (one at a time, thread-safe)."""

    def __init__(self, preload: tuple[str, ...] = (), memory_limit_bytes: int | None = MEMORY_LIMIT_BYTES):
        self.preload = tuple(preload)
        self.memory_limit_bytes = memory_limit_bytes
        self._lock = threading.Lock()
        self._proc = self._conn = None
        self.restarts = 0

    def _start(self) -> None:
        parent, child = socket.socketpair()
        with child:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _CHILD_MAIN, str(child.fileno()), str(self.memory_limit_bytes or 0),
                 *self.preload], pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, env=_child_env())
        self._conn = Connection(parent.detach())

    def _alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def _kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait(5)
            self._conn.close()
        self._proc = self._conn = None
        self.restarts += 1

    def call(self, target, *args, timeout: float):
        """target: a module-level function (or its "module:function" name), run in the child."""
        if callable(target):
            target = f"{target.__module__}:{target.__qualname__}"
        with self._lock:
            if not self._alive():
                self._start()
            t0 = time.monotonic()
            try:
                self._conn.send((target, args))
                # the first call also waits for the child's imports (cadquery's are the slow ones)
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
                try:
                    self._proc.wait(2)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait(5)
                self._proc = self._conn = None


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
