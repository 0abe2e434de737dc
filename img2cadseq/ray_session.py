"""Starting Ray the same way from jobs, the CLI and tests.

Under `ray job submit` (RAY_ADDRESS is set) the job joins its cluster with a bare
`ray.init()`; anywhere else it starts a private local instance with an explicit CPU
count (a bare `ray.init(num_cpus=...)` would try to join a running `ray start` cluster).
An instance that is already up (a test's, a notebook's) is used as it is.

The private instance runs without a dashboard: with one, its dashboard agent takes the
fixed port 52365 (ray.init cannot move it), and a `ray start` cluster on the same
machine then never gets a job agent ("No available agent to submit job").
"""
from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def ray_session(num_cpus: int | None = None):
    import ray
    if ray.is_initialized():
        yield
        return
    if os.environ.get("RAY_ADDRESS"):
        ray.init()
    else:
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                 log_to_driver=True)
    try:
        yield
    finally:
        ray.shutdown()
