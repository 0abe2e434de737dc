"""`python tests/one_ray_instance.py SCRIPT [ARGS...]`: run a job script as `python SCRIPT
ARGS...` would, inside one private local Ray instance started first (`ray_session`).

Every stage of a job opens `ray_session()`, which uses an instance that is already up as
it is (img2cadseq.ray_session); run on its own, each stage starts and stops a private
instance of its own instead (run_all: 13 times, about 5 s each on 2 CPUs, 15 s on a busy
machine). The instance is the one `python SCRIPT` would start: all CPUs, the dashboard on
a free port with Ray's State API pinned to it, worker output on this process's stderr.
"""
from __future__ import annotations

import runpy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from img2cadseq.ray_session import ray_session
    script, args = sys.argv[1], sys.argv[2:]
    with ray_session(dashboard=True):
        sys.argv = [script, *args]
        runpy.run_path(script, run_name="__main__")  # the script's sys.exit(main()) ends it


if __name__ == "__main__":
    main()
