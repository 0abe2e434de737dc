"""Starting Ray the same way from jobs, the CLI and tests.

Under `ray job submit` (RAY_ADDRESS is set) the job joins its cluster with a bare
`ray.init()`; anywhere else it starts a private local instance with an explicit CPU
count (a bare `ray.init(num_cpus=...)` would try to join a running `ray start` cluster).
An instance that is already up (a test's, a notebook's) is used as it is.

Training stages ask for the dashboard: Ray Train's placement-group cleaner polls the
State API, which the dashboard serves (without it, it logs a warning every second). The
private instance's dashboard takes a free port, so it never shadows a `ray start`
cluster's job server on 8265.
"""
from __future__ import annotations

import contextlib
import os
import socket


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def ray_session(num_cpus: int | None = None, dashboard: bool = False):
    import ray
    if ray.is_initialized():
        yield
        return
    if os.environ.get("RAY_ADDRESS"):
        ray.init()
    else:
        extra = {"dashboard_port": free_port(), "dashboard_host": "127.0.0.1"} if dashboard else {}
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=dashboard,
                 log_to_driver=True, **extra)
    try:
        yield
    finally:
        ray.shutdown()
