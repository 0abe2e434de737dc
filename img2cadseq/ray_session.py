"""Starting Ray the same way from jobs, the CLI and tests.

Under `ray job submit` (RAY_ADDRESS is set) the job joins its cluster with a bare
`ray.init()`; anywhere else it starts a private local instance with an explicit CPU
count (a bare `ray.init(num_cpus=...)` would try to join a running `ray start` cluster).
An instance that is already up (a test's, a notebook's) is used as it is.

Training stages ask for the dashboard: Ray Train's placement-group cleaner polls the
State API, which the dashboard serves (without it the cleaner logs a warning every
second). The private dashboard takes a free port, so it never shadows a `ray start`
cluster's job server on 8265, and Ray's own processes are told its address
(`state_api_pinned`), so that they never confuse it with another instance on the same
machine. Every instance also runs a dashboard agent on port 52365
(dashboard or not; ray.init cannot move it): a `ray start` cluster started on the same
machine while a private instance is up needs `--dashboard-agent-listen-port` elsewhere
(cluster/local.sh takes RAY_AGENT_PORT), or it never accepts jobs.
"""
from __future__ import annotations

import contextlib
import os
import socket


def free_port(low: int | None = None, high: int | None = None) -> int:
    """A port nothing listens on: any (from the OS) or the first free one in [low, high).

    Pick a port Ray will use later from a range below the OS's ephemeral ports (32768+):
    an ephemeral port that was free a moment ago may be handed to Ray's own processes.
    """
    candidates = range(low, high) if low is not None else [0]
    for port in candidates:
        with socket.socket() as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise OSError(f"no free port in [{low}, {high})")


@contextlib.contextmanager
def state_api_pinned(port: int):
    """RAY_API_SERVER_ADDRESS -> this instance's dashboard while it starts and runs.

    Ray's processes inherit it, so that Ray Train's placement-group cleaner (which asks
    the State API whether a stopped run's controller is dead) finds this instance. Without
    it, the cleaner fails with "Found multiple active Ray instances" whenever another Ray
    instance runs on the machine, the placement group of a run stopped from outside (a
    sweep's early-stopped trial) is never released, and the next run waits forever.
    """
    key = "RAY_API_SERVER_ADDRESS"
    before = os.environ.get(key)
    os.environ[key] = f"http://127.0.0.1:{port}"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = before


@contextlib.contextmanager
def ray_session(num_cpus: int | None = None, dashboard: bool = False):
    import ray  # Ray: loaded only where it is needed
    if ray.is_initialized():
        yield
        return
    if os.environ.get("RAY_ADDRESS"):
        ray.init()
        try:
            yield
        finally:
            ray.shutdown()
        return
    port = free_port()
    # the State API is the dashboard: without one there is nothing to pin
    with state_api_pinned(port) if dashboard else contextlib.nullcontext():
        extra = {"dashboard_port": port, "dashboard_host": "127.0.0.1"} if dashboard else {}
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=dashboard,
                 log_to_driver=True, **extra)
        try:
            yield
        finally:
            ray.shutdown()


def run_chunks(fn, items: list, chunk: int, *args, cpus: float = 1.0) -> list:
    """fn(items[a:a+chunk], *args) (a list per chunk) on Ray tasks of `cpus` CPUs each,
    the results flattened in order. Ray must be up. A task is retried once."""
    import ray  # Ray: loaded only where it is needed
    remote = ray.remote(num_cpus=cpus, max_retries=1)(fn)
    futures = [remote.remote(items[a:a + chunk], *args) for a in range(0, len(items), chunk)]
    return [r for part in ray.get(futures) for r in part]
